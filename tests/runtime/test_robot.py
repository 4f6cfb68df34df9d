"""Tests for gesture_jax.runtime.robot: the simulated arm's step, stopping time, the adapter."""

import math

import jax
import numpy as np
import pytest

from gesture_jax.runtime import robot

CONFIG = robot.ArmConfig()  # 5 ms, lag 20 ms, 2 m/s^2
GAIN = 1 - math.exp(-0.25)  # 0.2211992
simulate = jax.jit(robot.simulate)


def _speeds(states):
  return np.linalg.norm(np.asarray(states.velocity), axis=-1)


def test_one_step_hand_values():
  rest = robot.init_arm((1.0, 2.0, 3.0))
  # Small command: the lag alone (0.2212 x 0.01 m/s is under 2 m/s^2 x 5 ms = 0.01 m/s).
  small = robot.arm_step(rest, np.array([0.01, 0.0, 0.0]), CONFIG)
  np.testing.assert_allclose(small.velocity, [GAIN * 0.01, 0, 0], rtol=1e-6)
  np.testing.assert_allclose(small.position, [1.0 + 0.005 * GAIN * 0.01, 2, 3], rtol=1e-6)
  assert int(small.step) == 1
  # Large command: the acceleration limit, 0.01 m/s per step, along the command.
  large = robot.arm_step(rest, np.array([0.0, 3.0, 4.0]), CONFIG)
  np.testing.assert_allclose(large.velocity, [0, 0.006, 0.008], rtol=1e-6)
  assert robot.lag_gain(CONFIG) == pytest.approx(GAIN)


def test_jit_equals_eager():
  state = robot.init_arm()._replace(velocity=np.array([0.1, -0.2, 0.05], np.float32))
  command = np.array([0.3, 0.1, -0.1], np.float32)
  eager = robot.arm_step(state, command, CONFIG)
  jitted = jax.jit(robot.arm_step)(state, command, CONFIG)
  for a, b in zip(eager, jitted):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-7)


def test_velocity_converges_to_a_constant_command():
  states = simulate(robot.init_arm(), np.tile([0.1, -0.05, 0.02], (400, 1)), CONFIG)
  np.testing.assert_allclose(states.velocity[-1], [0.1, -0.05, 0.02], atol=1e-6)
  # The position integrates the velocity: sum of v_k * dt.
  np.testing.assert_allclose(states.position[-1],
                             np.asarray(states.velocity).sum(0) * 0.005, rtol=1e-4)


def test_stopping_time_hand_computed():
  """From 0.3 m/s: 26 periods at the acceleration limit (0.3 - 0.26 = 0.04 m/s, under
  0.01 / 0.2212 = 0.0452), then 0.04 x 0.7788^k < 1e-3 at k = 15: 41 periods, 0.205 s."""
  assert robot.stopping_time(0.3, CONFIG) == pytest.approx(41 * 0.005)
  assert robot.stopping_time(5e-4, CONFIG) == 0.0
  # Stopped while still at the acceleration limit: 0.3 - 20 x 0.01 < 0.105.
  assert robot.stopping_time(0.3, CONFIG, threshold=0.105) == pytest.approx(20 * 0.005)


def _cruise(speed, direction=(0.6, 0.0, 0.8)):
  """The arm moving steadily at ``speed`` along ``direction``."""
  v = speed * np.asarray(direction, np.float32)
  return robot.ArmState(np.int32(0), np.zeros(3, np.float32), v)


@pytest.mark.parametrize('speed', [0.3, 0.02, 0.05, 0.1, 0.5, 1.0])
def test_stopping_time_matches_the_simulation(speed):
  states = simulate(_cruise(speed), np.zeros((400, 3)), CONFIG)
  speeds = _speeds(states)
  first_stopped = int(np.argmax(speeds < robot.STOPPED_SPEED)) + 1  # periods after the command
  assert speeds.min() < robot.STOPPED_SPEED
  assert first_stopped == round(robot.stopping_time(speed, CONFIG) / 0.005)
  assert (np.diff(speeds) <= 1e-9).all()  # a stop only ever slows the arm
  assert (speeds[first_stopped:] < robot.STOPPED_SPEED).all()


def test_speed_never_exceeds_the_commanded_limit():
  rng = np.random.default_rng(0)
  limit = 0.1
  for _ in range(5):
    # Commands of random direction and size up to the limit, switching every
    # 1 to 40 periods (abrupt reversals included), from rest.
    holds = rng.integers(1, 40, 60)
    directions = rng.normal(size=(60, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    commands = np.repeat(directions * rng.uniform(0, limit, (60, 1)), holds, axis=0)[:1000]
    commands = np.pad(commands, ((0, 1000 - len(commands)), (0, 0)))
    speeds = _speeds(simulate(robot.init_arm(), commands.astype(np.float32), CONFIG))
    assert speeds.max() <= limit * (1 + 1e-6)
    assert speeds.max() > 0.5 * limit


def test_scripted_forces_add_and_hold_on_half_open_intervals():
  schedule = robot.make_schedule([(1.0, 2.0, (0, 0, -20)), (1.5, 3.0, (5, 0, 0))])
  force = jax.jit(robot.external_force)
  cases = {
      0.99: [0, 0, 0], 1.0: [0, 0, -20], 1.6: [5, 0, -20], 2.0: [5, 0, 0], 2.99: [5, 0, 0],
      3.0: [0, 0, 0]
  }
  for t, expected in cases.items():
    np.testing.assert_allclose(force(t, schedule), expected, err_msg=str(t))
  np.testing.assert_array_equal(robot.external_force(1.0, robot.make_schedule([])), [0, 0, 0])


@pytest.mark.parametrize('entry, match', [
    ((2.0, 1.0, (0, 0, 1)), r'forces\[1\]: needs finite t_start < t_end'),
    ((0.0, 1.0, (0, 1)), r'forces\[1\]: force \[0.0, 1.0\] is not a finite 3-vector'),
    ((0.0, 1.0, (0, np.nan, 1)), r'forces\[1\]: force'),
    ((0.0, 1.0), r'forces\[1\] = \(0.0, 1.0\) is not'),
])
def test_bad_force_script_names_the_entry(entry, match):
  with pytest.raises(ValueError, match=match):
    robot.make_schedule([(0.0, 1.0, (0, 0, 1)), entry])


def test_simulated_arm_adapter():
  arm = robot.SimulatedArm(forces=[(0.5, 1.0, (0, 0, -30))], position=(0.4, 0, 0.3))
  assert isinstance(arm, robot.RobotAdapter) and arm.period_s == 0.005
  commands = np.tile(np.float32([0.05, 0, 0]), (150, 1))
  forces = []
  for command in commands:
    arm.send_velocity(command)
    forces.append(arm.read_external_force()[2])
  assert arm.time_s == pytest.approx(0.75)
  expected = simulate(robot.init_arm((0.4, 0, 0.3)), commands, CONFIG)
  np.testing.assert_allclose(arm.read_pose(), expected.position[-1], rtol=1e-6)
  np.testing.assert_allclose(arm.read_velocity(), expected.velocity[-1], rtol=1e-6)
  # The force acts from the 100th period (t = 0.5 s) on.
  assert forces[98] == 0 and forces[99] == -30 and forces[-1] == -30


def test_adapter_rejects_bad_commands_and_configs():
  arm = robot.SimulatedArm()
  for bad in ([0.1, 0.0], [np.nan, 0, 0], [[0.1, 0, 0]]):
    with pytest.raises(ValueError, match='send_velocity'):
      arm.send_velocity(bad)
  assert arm.time_s == 0.0
  with pytest.raises(ValueError, match='lag_s'):
    robot.SimulatedArm(robot.ArmConfig(lag_s=0.0))
  with pytest.raises(TypeError):
    robot.RobotAdapter()
