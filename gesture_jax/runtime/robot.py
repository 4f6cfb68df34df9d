"""The robot adapter interface and a simulated arm (thesis ch. 3.5; SPEC 7).

The controller talks to a robot through ``RobotAdapter``: once per control
period it reads the end-effector pose and the external force, and sends a
Cartesian velocity command. The thesis ran a Kuka LWR 4+ through FRI at a
5 ms control rate, with the external force estimated by the arm's embedded
controller from its joint torques (ch. 3.5).

Binding a real controller: subclass ``RobotAdapter`` and implement the four
members over the robot's API. ``send_velocity`` must hand the command to the
robot's real-time loop and return within one period (with FRI: write the
command, then wait for the next cycle); ``read_pose`` and
``read_external_force`` return the latest measured values in the robot's
base frame; ``period_s`` is the loop's period. Joint-space limits, the
inverse kinematics and the robot's own safety functions stay in the robot's
controller (OpenPHRI in the thesis); the runtime only limits the Cartesian
velocity it sends.

``SimulatedArm`` is the built-in implementation: a point-mass end effector
in 3D whose velocity tracks the command with a first-order lag (time
constant ``lag_s``, exact discretization) and an acceleration limit, with
scripted external forces and, optionally, a work surface (a horizontal
spring below the arm, ``surface_reaction``: what the force task presses
on). Its step is the pure ``arm_step``; each step moves
the velocity towards the command along the straight line between them, so
the speed never exceeds the larger of the current speed and the commanded
one, and a stop takes ``stopping_time`` to bring the speed below a
threshold.

Example::

    from gesture_jax.runtime import robot

    arm = robot.SimulatedArm(forces=[(1.0, 1.5, (0.0, 0.0, -20.0))])
    for _ in range(400):                        # 2 s at 5 ms
      arm.send_velocity(np.array([0.1, 0.0, 0.0]))
    arm.read_pose(), arm.read_external_force()  # [3] m, [3] N
    robot.stopping_time(0.3, arm.config)        # s from 0.3 m/s to < 1e-3 m/s
"""

from __future__ import annotations

import abc
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

# ch. 3.5: "The control rate is set to 5ms".
PERIOD_S = 0.005
# The simulated arm's dynamics: velocity time constant and acceleration
# limit, typical of a torque-controlled arm's Cartesian velocity loop.
LAG_S = 0.02
MAX_ACCELERATION = 2.0  # m/s^2
# Below this speed the arm counts as stopped (m/s).
STOPPED_SPEED = 1e-3


class RobotAdapter(abc.ABC):
  """What the controller needs from a robot (see the module docstring)."""

  @property
  @abc.abstractmethod
  def period_s(self) -> float:
    """The control period, seconds."""

  @abc.abstractmethod
  def send_velocity(self, velocity: np.ndarray) -> None:
    """Commands the end-effector velocity [3] (m/s, base frame) for the next period."""

  @abc.abstractmethod
  def read_pose(self) -> np.ndarray:
    """The measured end-effector position [3], metres, base frame."""

  @abc.abstractmethod
  def read_external_force(self) -> np.ndarray:
    """The external force [3] at the end effector, newtons, base frame."""


# ----------------------------------------------------------------------------
# The simulated arm: pure pieces
# ----------------------------------------------------------------------------


class ArmConfig(NamedTuple):
  """Simulated arm settings (a pytree of floats)."""
  period_s: float = PERIOD_S
  lag_s: float = LAG_S
  max_acceleration: float = MAX_ACCELERATION


class ArmState(NamedTuple):
  step: jax.Array  # [] int32, control periods since start
  position: jax.Array  # [3] m
  velocity: jax.Array  # [3] m/s


class ForceSchedule(NamedTuple):
  """Scripted external forces: force i acts for start_s[i] <= t < end_s[i]; overlaps add."""
  start_s: jax.Array  # [N]
  end_s: jax.Array  # [N]
  force: jax.Array  # [N, 3] N


def check_arm_config(config: ArmConfig) -> ArmConfig:
  """Returns ``config`` if every value is a finite positive number; else ValueError naming it."""
  for name, value in config._asdict().items():
    try:
      ok = math.isfinite(float(value)) and float(value) > 0
    except (TypeError, ValueError):
      ok = False
    if not ok:
      raise ValueError(f'arm config: {name} = {value!r} must be a positive number')
  return config


def init_arm(position=(0.0, 0.0, 0.0)) -> ArmState:
  """An arm at rest at ``position`` [3] m, at step 0."""
  return ArmState(jnp.int32(0),
                  jnp.asarray(position, jnp.float32).reshape(3), jnp.zeros(3, jnp.float32))


def lag_gain(config: ArmConfig) -> float:
  """The fraction of the velocity error closed per period: 1 - exp(-period / lag)."""
  return 1.0 - math.exp(-config.period_s / config.lag_s)


def arm_step(state: ArmState, command, config: ArmConfig) -> ArmState:
  """One control period of the simulated arm.

  The velocity moves towards the command by ``lag_gain`` of the error (the
  exact discretization of a first-order lag), shortened to at most
  ``max_acceleration * period_s``; the position integrates the new velocity.

  Args:
    state: the arm now.
    command: [3] commanded velocity, m/s.
    config: the arm's dynamics.

  Returns:
    The arm one period later.
  """
  command = jnp.asarray(command, jnp.float32)
  gain = 1.0 - jnp.exp(-config.period_s / config.lag_s)
  change = gain * (command - state.velocity)
  size = jnp.linalg.norm(change)
  most = config.max_acceleration * config.period_s
  change = change * jnp.where(size > most, most / jnp.where(size > 0, size, 1.0), 1.0)
  velocity = state.velocity + change
  return ArmState(state.step + 1, state.position + config.period_s * velocity, velocity)


def simulate(state: ArmState, commands, config: ArmConfig) -> ArmState:
  """``arm_step`` over commands [T, 3]; returns the states after each step (leading T)."""

  def body(s, command):
    s = arm_step(s, command, config)
    return s, s

  return jax.lax.scan(body, state, jnp.asarray(commands, jnp.float32))[1]


def make_schedule(forces: Sequence) -> ForceSchedule:
  """A ``ForceSchedule`` from ``[(t_start, t_end, (fx, fy, fz)), ...]``.

  Raises:
    ValueError: naming the entry that is not (start < end, a finite 3-vector).
  """
  starts, ends, vectors = [], [], []
  for i, entry in enumerate(forces):
    try:
      start, end, vector = entry
      start, end = float(start), float(end)
      vector = np.asarray(vector, np.float64)
    except (TypeError, ValueError):
      raise ValueError(f'forces[{i}] = {entry!r} is not (t_start, t_end, force[3])') from None
    if vector.shape != (3,) or not np.isfinite(vector).all():
      raise ValueError(f'forces[{i}]: force {vector.tolist()} is not a finite 3-vector')
    if not (math.isfinite(start) and math.isfinite(end) and start < end):
      raise ValueError(f'forces[{i}]: needs finite t_start < t_end, got {start}, {end}')
    starts.append(start)
    ends.append(end)
    vectors.append(vector)
  return ForceSchedule(
      jnp.asarray(starts, jnp.float32).reshape(-1),
      jnp.asarray(ends, jnp.float32).reshape(-1),
      jnp.asarray(vectors, jnp.float32).reshape(-1, 3))


def external_force(time_s, schedule: ForceSchedule) -> jax.Array:
  """The scripted force [3] (N) at ``time_s``: the sum of the entries active then."""
  time_s = jnp.asarray(time_s, jnp.float32)
  active = (schedule.start_s <= time_s) & (time_s < schedule.end_s)
  return jnp.where(active[:, None], schedule.force, 0.0).sum(0)


def stopping_time(speed: float, config: ArmConfig, threshold: float = STOPPED_SPEED) -> float:
  """Seconds until the arm, commanded to stop at ``speed``, moves slower than ``threshold``.

  Under a zero command, the speed s falls by ``max_acceleration * period``
  per period while ``lag_gain * s`` exceeds that (the acceleration limit),
  then by the factor ``1 - lag_gain`` per period (the lag). This counts the
  periods of both phases in closed form.

  Args:
    speed: the speed when the stop is commanded, m/s.
    config: the arm's dynamics.
    threshold: the speed that counts as stopped, m/s (> 0).

  Returns:
    The time, a whole number of periods.
  """
  gain = lag_gain(config)
  decrement = config.max_acceleration * config.period_s
  switch = decrement / gain  # above this speed, the acceleration limit binds
  if speed < threshold:
    return 0.0
  periods, s = 0, speed
  if s > switch:
    if threshold > switch:  # stopped while still decelerating at the limit
      return (math.floor((s - threshold) / decrement) + 1) * config.period_s
    periods = math.ceil((s - switch) / decrement)
    s -= periods * decrement
  if s >= threshold:
    periods += math.floor(math.log(threshold / s) / math.log(1.0 - gain)) + 1
  return periods * config.period_s


def surface_reaction(position, surface_z_m: float, stiffness_n_per_m: float) -> np.ndarray:
  """The work surface's push [3] (N) on an end effector at ``position`` [3] m; pure.

  The surface is the plane z = ``surface_z_m`` (base frame, z up), a spring
  of ``stiffness_n_per_m``: below it, it pushes up in proportion to the
  depth; above it, nothing.
  """
  depth = max(float(surface_z_m) - float(np.asarray(position)[2]), 0.0)
  return np.array([0.0, 0.0, float(stiffness_n_per_m) * depth])


# ----------------------------------------------------------------------------
# The simulated arm: adapter
# ----------------------------------------------------------------------------

_arm_step = jax.jit(arm_step)
_external_force = jax.jit(external_force)


class SimulatedArm(RobotAdapter):
  """A ``RobotAdapter`` over ``arm_step``; each ``send_velocity`` is one control period.

  Args:
    config: the arm's dynamics (``ArmConfig``).
    forces: scripted external forces, ``[(t_start, t_end, (fx, fy, fz)), ...]``
      in seconds of simulated time and newtons.
    position: the initial end-effector position [3], metres.
    surface: ``(z_m, stiffness_n_per_m)`` of a work surface below the arm
      (``surface_reaction``), or None for free space.
  """

  def __init__(self, config: ArmConfig = ArmConfig(), forces: Sequence = (),
               position=(0.0, 0.0, 0.0), surface=None):
    self.config = check_arm_config(config)
    self.schedule = make_schedule(forces)
    self.state = init_arm(position)
    self.surface = None
    if surface is not None:
      z, stiffness = (float(v) for v in surface)
      if not (math.isfinite(z) and math.isfinite(stiffness) and stiffness > 0):
        raise ValueError(f'surface = {tuple(surface)!r}: needs a finite height and a positive '
                         'stiffness (z_m, stiffness_n_per_m)')
      self.surface = (z, stiffness)

  @property
  def period_s(self) -> float:
    return self.config.period_s

  @property
  def time_s(self) -> float:
    """Simulated time, seconds."""
    return int(self.state.step) * self.config.period_s

  def send_velocity(self, velocity) -> None:
    velocity = np.asarray(velocity, np.float64)
    if velocity.shape != (3,) or not np.isfinite(velocity).all():
      raise ValueError(f'send_velocity: needs a finite velocity [3], got {velocity.tolist()}')
    self.state = _arm_step(self.state, velocity.astype(np.float32), self.config)

  def read_pose(self) -> np.ndarray:
    return np.asarray(self.state.position)

  def read_velocity(self) -> np.ndarray:
    """The end-effector velocity [3], m/s (the simulator knows it exactly)."""
    return np.asarray(self.state.velocity)

  def read_external_force(self) -> np.ndarray:
    force = np.asarray(_external_force(self.time_s, self.schedule), np.float64)
    if self.surface is not None:
      force = force + surface_reaction(self.read_pose(), *self.surface)
    return force
