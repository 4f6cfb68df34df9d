"""The controller node: FSM + speed and separation monitoring + robot, every 5 ms (ch. 3.5).

One control period (``period_s``, 5 ms as the thesis's FRI loop):

  1. take the messages that arrived: the newest skeleton (keypoints and
     their measured depths), every gesture (logged; activated ones become
     ``fsm.Gesture`` events with the end-effector pose), supervisor commands
     (``halt`` / ``resume`` about dead nodes, ``shutdown``);
  2. fail-safe: once perception is live, a stream silent for longer than
     its timeout is an ``fsm.Fault`` (cleared by the next message);
  3. robot events: arrival at the target waypoint, the end of the force
     task, contacts (external force above ``contact_threshold_n``, ending
     below half of it; during the task, less the surface's reaction to it);
  4. FSM transitions, whose actions set the motion (``Motion``,
     ``motion_velocity``): hand guiding (admittance: velocity =
     ``admittance`` x external force), going to a waypoint (proportional,
     at most ``max_speed``), the task (force regulation along its axis),
     back to the waypoint after it, stopped (easing off a press beyond the
     task's force);
  5. safety: the velocity limit of the closest confident, unoccluded body
     part (``safety.separation_monitor``, jitted) scales the command of
     every autonomous motion; hand guiding follows the force as in ch. 3.5
     unless ``ssm_in_teach`` (``applied_scaling``);
  6. send the command to the robot adapter and log the period.

The robot is ``controller.robot``: ``'simulated'`` (``robot.SimulatedArm``),
``'scenario'`` (the simulated arm with the scripted person's hands on it,
``scenario.ScenarioArm``), or ``'<module>:<Class>'``: your ``RobotAdapter``
subclass, built with no arguments (``runtime.robot`` shows how).

The robot's box in the camera (``camera.robot_size_m`` around the end
effector's projection, base at ``camera.base_in_camera``) is the occlusion
rule of ``safety``. The session log (``<run_dir>/session.json``,
``timeline`` format) is written every few seconds and at the end;
``log_window_s`` > 0 bounds it to that many recent seconds.
"""

from __future__ import annotations

import importlib
import logging
import math
import os
import threading
import time
from typing import NamedTuple

import jax
import numpy as np

from gesture_jax import files
from gesture_jax.runtime import debounce, fsm, messages, robot, safety, transport

log = logging.getLogger(__name__)

LOG_EVERY_S = 5.0
STATUS_EVERY_S = 0.05


def make_robot(cfg) -> robot.RobotAdapter:
  """The robot adapter of ``controller.robot``."""
  kind = cfg['robot']
  arm_config = robot.check_arm_config(robot.ArmConfig(**cfg['arm']))
  start = tuple(cfg['start'])
  surface = cfg.get('surface')
  surface = None if not surface else (surface['z_m'], surface['stiffness_n_per_m'])
  if kind == 'simulated':
    return robot.SimulatedArm(arm_config, position=start, surface=surface)
  if kind == 'scenario':
    from gesture_jax.runtime import scenario  # pylint: disable=import-outside-toplevel
    return scenario.ScenarioArm(arm_config, position=start, surface=surface)
  module, sep, name = kind.partition(':')
  if not sep:
    raise ValueError(f"controller.robot = {kind!r}: use 'simulated', 'scenario' or "
                     "'<module>:<RobotAdapter class>'")
  cls = getattr(importlib.import_module(module), name)
  if not (isinstance(cls, type) and issubclass(cls, robot.RobotAdapter)):
    raise ValueError(f'controller.robot = {kind!r} is not a RobotAdapter subclass')
  return cls()


def robot_box(position, camera) -> tuple[tuple[float, float, float, float], float]:
  """The end effector's pixel box (x0, y0, x1, y1) and depth (m) in the camera."""
  x, y, z = (float(v) for v in position)
  ox, oy, oz = camera['base_in_camera']
  cam = np.array([-y + ox, -z + oy, x + oz])
  if cam[2] <= 0.05:
    return (0.0, 0.0, 0.0, 0.0), math.inf
  f = camera['focal_px']
  u = camera['width'] / 2 + f * cam[0] / cam[2]
  v = camera['height'] / 2 + f * cam[1] / cam[2]
  half = 0.5 * f * camera['robot_size_m'] / cam[2]
  return (u - half, v - half, u + half, v + half), float(cam[2])


# ----------------------------------------------------------------------------
# One control period's motion: pure pieces (the loop below and the tests use them)
# ----------------------------------------------------------------------------


class Motion(NamedTuple):
  """What the arm is doing, as the FSM's actions set it.

  Attributes:
    guiding: hand guiding (TEACH).
    stopped: soft or monitored stop.
    goal: ``('goto', index, pose [3])`` (to a waypoint, or back to it after
      its task), ``('task', index)`` (the force task there) or None.
    task_elapsed: seconds of the force task done.
    pressing: the force task, or the way back up from it to its waypoint.
  """
  guiding: bool = False
  stopped: bool = False
  goal: tuple | None = None
  task_elapsed: float = 0.0
  pressing: bool = False


class MotionConfig(NamedTuple):
  """The controller's motion settings (``controller.*`` of the runtime config).

  Attributes:
    admittance: hand guiding, m/s per N: the velocity follows the force (ch. 3.5).
    position_gain: going to a waypoint, 1/s (ours).
    max_speed: every command's cap, m/s (ch. 3.5: the highest limit, 0.3 m/s).
    task_admittance: the force task's regulation, m/s per N of force error (ours).
    task_force_n, task_axis: the task (ch. 3.5: 30 N downwards).
    ssm_in_teach: also scale hand guiding by speed and separation
      monitoring. False (the default): in TEACH "the velocity simply follows
      the force applied to the robot" (ch. 3.5, Fig. 3.15); see the README.
  """
  admittance: float = 0.01
  position_gain: float = 2.0
  max_speed: float = safety.FAR_VELOCITY
  task_admittance: float = 0.002
  task_force_n: float = fsm.TASK_FORCE_N
  task_axis: tuple[float, float, float] = fsm.TASK_AXIS
  ssm_in_teach: bool = False


def apply_actions(motion: Motion, actions, state: fsm.FsmState) -> Motion:
  """The motion after the FSM's ``actions``, which led to ``state``; pure."""
  for action in actions:
    if isinstance(action, fsm.HandGuiding):
      motion = motion._replace(guiding=action.on)
    elif isinstance(action, fsm.GoTo):
      motion = motion._replace(goal=('goto', action.index, np.asarray(action.pose, np.float64)),
                               stopped=False)
    elif isinstance(action, fsm.ApplyForce):
      motion = motion._replace(goal=('task', state.target), task_elapsed=0.0)
    elif isinstance(action, (fsm.SoftStop, fsm.MonitoredStop)):
      motion = motion._replace(stopped=True)
    elif isinstance(action, fsm.Resume):
      motion = motion._replace(stopped=False)
    elif isinstance(action, fsm.End):
      motion = motion._replace(goal=None, guiding=False)
  if state.phase is fsm.Phase.DONE:
    motion = motion._replace(goal=None)
  pressing = motion.goal is not None and state.step in (fsm.Step.TASK, fsm.Step.RETURN)
  return motion._replace(pressing=pressing)


def robot_events(motion: Motion, phase: fsm.Phase, pose, *, period_s: float, tolerance_m: float,
                 task_duration_s: float) -> tuple[Motion, tuple]:
  """Arrival at the goal's waypoint, the end of the force task; pure.

  The task's time runs only while the replay moves (not while stopped) and
  counts from its start, the approach to the surface included (ours: a task
  that finds no surface still ends).

  Returns:
    ``(motion, events)``: at most one ``WaypointReached`` or ``TaskDone``.
  """
  if phase is not fsm.Phase.REPLAY or motion.stopped or motion.goal is None:
    return motion, ()
  if motion.goal[0] == 'goto':
    near = np.linalg.norm(motion.goal[2] - np.asarray(pose, np.float64)) < tolerance_m
    return motion, ((fsm.WaypointReached(motion.goal[1]),) if near else ())
  elapsed = motion.task_elapsed + period_s
  motion = motion._replace(task_elapsed=elapsed)
  return motion, ((fsm.TaskDone(motion.goal[1]),) if elapsed >= task_duration_s else ())


def step_fsm(state: fsm.FsmState, motion: Motion, event,
             fsm_config: fsm.FsmConfig) -> tuple[fsm.FsmState, Motion, tuple]:
  """One FSM transition and the motion its actions set: ``(state, motion, actions)``; pure."""
  new, actions = fsm.transition(state, event, fsm_config)
  if len(actions) == 1 and isinstance(actions[0], fsm.Ignored):
    return new, motion, actions
  return new, apply_actions(motion, actions, new), actions


def robot_step(state: fsm.FsmState, motion: Motion, contact: bool, pose, force, *,
               fsm_config: fsm.FsmConfig, motion_cfg: MotionConfig, period_s: float,
               tolerance_m: float, threshold_n: float):
  """A control period's robot events (contact, arrival, task end) through the FSM; pure.

  Args:
    state, motion: the FSM state and the motion now.
    contact: whether a contact is in progress (started above ``threshold_n``,
      it ends below half of it; ``contact_force`` measures it).
    pose, force: the arm's position [3] (m) and external force [3] (N).
    fsm_config, motion_cfg: the session's settings.
    period_s, tolerance_m: the control period; how near a waypoint counts
      as reached.
    threshold_n: the contact threshold.

  Returns:
    ``(state, motion, contact, steps)``; ``steps`` are the transitions made,
    ``(before, event, after, actions)`` in order.
  """
  steps = []

  def fold(event):
    nonlocal state, motion
    before = state
    state, motion, actions = step_fsm(state, motion, event, fsm_config)
    steps.append((before, event, state, actions))

  touch_n = contact_force(force, motion, motion_cfg)
  if not contact and touch_n > threshold_n:
    contact = True
    fold(fsm.ContactStart())
  elif contact and touch_n < threshold_n / 2:
    contact = False
    fold(fsm.ContactEnd())
  motion, events = robot_events(motion, state.phase, pose, period_s=period_s,
                                tolerance_m=tolerance_m, task_duration_s=fsm_config.task_duration_s)
  for event in events:
    fold(event)
  return state, motion, contact, tuple(steps)


def task_reaction(force, axis) -> float:
  """How hard the surface pushes back against the task's push (N, >= 0): -force . axis."""
  return max(-float(np.dot(np.asarray(force, np.float64), axis)), 0.0)


def contact_force(force, motion: Motion, config: MotionConfig) -> float:
  """The external force (N) that counts as a contact this period.

  During the force task and the way back from it, the surface's reaction
  along the task axis, up to the task's force, is the task's own and does
  not count; the rest does (a lateral push, a pull, a reaction beyond the
  task's force). A push along the axis while the task presses hides in the
  task's force: only the force sensor's excess over it can tell.
  """
  force = np.asarray(force, np.float64)
  if not motion.pressing:
    return float(np.linalg.norm(force))
  axis = np.asarray(config.task_axis, np.float64)
  explained = -min(task_reaction(force, axis), config.task_force_n) * axis
  return float(np.linalg.norm(force - explained))


def motion_velocity(motion: Motion, phase: fsm.Phase, pose, force,
                    config: MotionConfig) -> np.ndarray:
  """The commanded velocity [3] (m/s) before safety scaling, at most ``max_speed``; pure.

  Hand guiding (TEACH): ``admittance`` x the external force. To a waypoint:
  ``position_gain`` x the way left. The force task: along its axis,
  ``task_admittance`` x (task force - the surface's reaction), so the arm
  presses until the surface pushes back with the task's force. Stopped while
  pressing, it only eases off a press beyond the task's force (ours: a hand
  caught under the tool, or one that pushed it down and let go, is freed).
  """
  velocity = np.zeros(3)
  moving = phase is fsm.Phase.REPLAY and not motion.stopped and motion.goal is not None
  axis = np.asarray(config.task_axis, np.float64)
  error = config.task_force_n - task_reaction(force, axis)
  if phase is fsm.Phase.TEACH and motion.guiding:
    velocity = config.admittance * np.asarray(force, np.float64)
  elif moving and motion.goal[0] == 'goto':
    velocity = config.position_gain * (motion.goal[2] - np.asarray(pose, np.float64))
  elif moving:
    velocity = config.task_admittance * error * axis
  elif motion.stopped and motion.pressing:
    velocity = config.task_admittance * min(error, 0.0) * axis
  norm = float(np.linalg.norm(velocity))
  if norm > config.max_speed:
    velocity = velocity * (config.max_speed / norm)
  return velocity


def applied_scaling(scaling: float, motion: Motion, phase: fsm.Phase,
                    config: MotionConfig) -> float:
  """The speed and separation factor the command gets: ``scaling``, or 1 while hand guiding.

  Speed and separation monitoring scales every autonomous motion (INIT,
  the replay's moves, its force task). Hand guiding follows the force
  (ch. 3.5) unless ``config.ssm_in_teach``.
  """
  if phase is fsm.Phase.TEACH and motion.guiding and not config.ssm_in_teach:
    return 1.0
  return float(scaling)


def motion_config(cfg, fsm_config: fsm.FsmConfig) -> MotionConfig:
  """The ``MotionConfig`` of a ``controller`` config mapping; ValueError naming a bad key."""
  values = {}
  for key in ('admittance', 'position_gain', 'max_speed', 'task_admittance'):
    value = cfg.get(key, MotionConfig._field_defaults[key])
    try:
      ok = math.isfinite(float(value)) and float(value) > 0
    except (TypeError, ValueError):
      ok = False
    if not ok:
      raise ValueError(f'controller.{key} = {value!r} must be a positive number')
    values[key] = float(value)
  ssm_in_teach = cfg.get('ssm_in_teach', False)
  if not isinstance(ssm_in_teach, bool):
    raise ValueError(f'controller.ssm_in_teach = {ssm_in_teach!r} must be True or False')
  return MotionConfig(**values, task_force_n=fsm_config.task_force_n,
                      task_axis=fsm_config.task_axis, ssm_in_teach=ssm_in_teach)


class _Session:
  """The session log in ``runtime.timeline``'s format.

  ``write`` snapshots the lists (cheap copies) and dumps them in a background
  thread, so the control loop does not wait for the JSON. With ``window_s``
  > 0 only the last ``window_s`` seconds of control periods and detections
  are kept (a long-running cell); 0 keeps the whole session.
  """

  def __init__(self, path: str, t0: float, window_s: float = 0.0):
    self.path, self.t0, self.window_s = path, t0, float(window_s)
    self.control = {
        k: [] for k in ('t', 'robot_t', 'speed', 'command_speed', 'limit', 'scaling', 'distance',
                       'force', 'phase')
    }
    self.detections, self.activations, self.transitions = [], [], []
    self.actions, self.faults = [], []
    self._written = time.monotonic()
    self._writer: threading.Thread | None = None

  def rel(self, t: float) -> float:
    return float(t - self.t0)

  def as_dict(self) -> dict:
    control = {k: list(v) for k, v in self.control.items()}
    control['distance'] = [None if not math.isfinite(d) else d for d in control['distance']]
    return {
        'version': 1, 't0': self.t0, 'control': control, 'detections': list(self.detections),
        'activations': list(self.activations), 'transitions': list(self.transitions),
        'actions': list(self.actions), 'faults': [dict(f) for f in self.faults]
    }

  def _trim(self) -> None:
    if self.window_s <= 0 or not self.control['t']:
      return
    since = self.control['t'][-1] - self.window_s
    cut = next((i for i, t in enumerate(self.control['t']) if t >= since), 0)
    if cut:
      for column in self.control.values():
        del column[:cut]
    self.detections[:] = [d for d in self.detections if d['t'] >= since]

  def write(self, force: bool = False) -> None:
    if not force and time.monotonic() - self._written < LOG_EVERY_S:
      return
    if self._writer is not None:
      if not force and self._writer.is_alive():
        return
      self._writer.join()
    self._trim()
    snapshot = self.as_dict()
    self._written = time.monotonic()
    self._writer = threading.Thread(target=files.write_json, args=(self.path, snapshot),
                                    kwargs={'indent': None}, daemon=True)
    self._writer.start()
    if force:
      self._writer.join()


def _action_record(t: float, action) -> dict:
  record = {'t': t, 'action': type(action).__name__}
  for key in ('index', 'pose', 'reason', 'on'):
    if hasattr(action, key):
      record[key] = getattr(action, key)
  return record


def run(ctx) -> int:  # pylint: disable=too-many-locals,too-many-branches,too-many-statements
  """The controller loop; returns 0 when the session ends (END) or is shut down."""
  cfg = ctx.config['controller']
  fsm_config = fsm.make_config(cfg['gestures'])
  motion_cfg = motion_config(cfg, fsm_config)
  safety_config = safety.check_config(safety.SafetyConfig(**cfg['safety']))
  arm = make_robot(cfg)
  scenario_mode = cfg['robot'] == 'scenario'
  if scenario_mode:
    from gesture_jax.runtime import scenario  # pylint: disable=import-outside-toplevel
    script = scenario.check_script(ctx.config['scene']['script'])
    person = scenario.init_person(script[0].distance_m if script else 2.0)
  camera = cfg['camera']
  height, width = int(camera['height']), int(camera['width'])

  @jax.jit
  def monitor(keypoints, joint_depth, box, robot_z, velocity, config):
    robot_depth = safety.robot_depth_from_box(box, robot_z, height, width)
    return safety.separation_monitor(keypoints, joint_depth, robot_depth, velocity, config)

  period = arm.period_s
  timeouts = {
      'skeleton': float(cfg['skeleton_timeout_s']), 'gesture': float(cfg['gesture_timeout_s'])
  }
  step_args = {
      'fsm_config': fsm_config, 'motion_cfg': motion_cfg, 'period_s': period,
      'tolerance_m': float(cfg['arrive_tolerance_m']),
      'threshold_n': float(cfg['contact_threshold_n'])
  }

  t0 = time.time()
  session = _Session(os.path.join(ctx.run_dir, 'session.json'), t0, cfg['log_window_s'])
  state = fsm.FsmState()
  keypoints = np.zeros((messages.BODY_JOINTS, 3), np.float32)
  joint_depth = np.full((messages.BODY_JOINTS,), np.nan, np.float32)
  last = {'skeleton': None, 'gesture': None}
  faulted = set()
  contact = False
  motion = Motion()
  end_at = None
  counts = {'ticks': 0, 'late_ticks': 0, 'events': 0, 'ignored': 0}
  status_seq, status_at = 0, 0.0
  reason = ''
  changed = False  # the phase changed since the last status

  def record(before, event, after, actions, now):
    """Counts and logs one transition, ``before`` -> ``after``."""
    nonlocal end_at, reason, changed
    counts['events'] += 1
    if len(actions) == 1 and isinstance(actions[0], fsm.Ignored):
      counts['ignored'] += 1
      if isinstance(event, fsm.Gesture):
        session.actions.append(
            {'t': session.rel(now), 'action': 'Ignored', 'reason': actions[0].reason})
      return
    for action in actions:
      session.actions.append(_action_record(session.rel(now), action))
      if isinstance(action, (fsm.SoftStop, fsm.MonitoredStop)):
        reason = getattr(action, 'reason', 'soft stop (Stop gesture)')
      elif isinstance(action, fsm.Resume):
        reason = ''
      elif isinstance(action, fsm.End):
        end_at = now + float(cfg['end_linger_s'])
    if after.phase is not before.phase:
      changed = True
      name = type(event).__name__ + (f' {event.label}' if isinstance(event, fsm.Gesture) else '')
      session.transitions.append({
          't': session.rel(now), 'from': before.phase.value, 'to': after.phase.value, 'event': name
      })
      log.info('%s -> %s (%s)', before.phase.value, after.phase.value, event)

  def apply(event, now):
    nonlocal state, motion
    before = state
    state, motion, actions = step_fsm(state, motion, event, fsm_config)
    record(before, event, state, actions, now)

  def fault(source, why, now):
    if source not in faulted:
      faulted.add(source)
      session.faults.append(
          {'t': session.rel(now), 'source': source, 'reason': why, 'cleared_t': None})
      log.warning('fault %s: %s', source, why)
    apply(fsm.Fault(source, why), now)

  def clear(source, now):
    if source in faulted:
      faulted.discard(source)
      for row in session.faults:
        if row['source'] == source and row['cleared_t'] is None:
          row['cleared_t'] = session.rel(now)
      apply(fsm.FaultCleared(source), now)

  with transport.Subscriber(ctx.addresses['skeleton'], ('skeleton',), ctx.transport) as skel_sub, \
       transport.Subscriber(ctx.addresses['gesture'], ('gesture',), ctx.transport) as gest_sub, \
       transport.Subscriber(ctx.addresses['command'], ('command',), ctx.transport) as cmd_sub, \
       transport.Publisher(ctx.addresses['status'], ctx.transport) as status_pub:
    subs = {'skeleton_sub': skel_sub, 'gesture_sub': gest_sub, 'command_sub': cmd_sub}
    ctx.snapshot = lambda: {
        'phase': state.phase.value, 'waypoints': len(state.waypoints), 'faults': sorted(faulted),
        **counts, **{name: dict(sub.stats) for name, sub in subs.items()}
    }
    next_tick = time.monotonic()
    try:
      while not ctx.stop.is_set():
        now = time.time()
        # 1. Messages.
        while (buf := skel_sub.recv(0.0)) is not None:
          skel = messages.decode(buf, 'skeleton')
          keypoints = np.asarray(skel.body, np.float32)
          joint_depth = (np.full_like(joint_depth, np.nan)
                         if skel.joint_depth is None else np.asarray(skel.joint_depth))
          last['skeleton'] = now
        pose = np.asarray(arm.read_pose(), np.float64)
        while (buf := gest_sub.recv(0.0)) is not None:
          g = messages.decode(buf, 'gesture')
          last['gesture'] = now
          session.detections.append({
              't': session.rel(g.timestamp), 'seq': g.seq, 'hand': g.hand, 'label': g.label,
              'score': g.score, 'activated': g.activated
          })
          if g.activated and g.label != debounce.NONE_LABEL:  # None: the hand relaxed
            command = fsm_config.commands.get(g.label)
            session.activations.append({
                't': session.rel(now), 'seq': g.seq, 'label': g.label, 'hand': g.hand,
                'command': command
            })
            if command is not None:
              apply(fsm.Gesture(g.label, pose=tuple(pose)), now)
        while (buf := cmd_sub.recv(0.0)) is not None:
          c = messages.decode(buf, 'command')
          if c.kind == 'halt':
            fault('supervisor', c.reason, now)
          elif c.kind == 'resume':
            clear('supervisor', now)
          elif c.kind == 'shutdown':
            ctx.stop.set()
        # 2. Fail-safe on silent streams (once perception is live).
        live = all(v is not None for v in last.values())
        for stream, seen in last.items():
          if seen is None:
            continue
          if now - seen > timeouts[stream]:
            if stream not in faulted:
              fault(stream, f'no {stream} message for {timeouts[stream]:.2f} s', now)
          else:
            clear(stream, now)
        # 3. Robot events.
        if state.phase is fsm.Phase.INIT:
          if live and np.linalg.norm(pose - np.asarray(cfg['start'])) < cfg['arrive_tolerance_m']:
            apply(fsm.Initialized(), now)
        force = np.asarray(arm.read_external_force(), np.float64)
        force_n = float(np.linalg.norm(force))
        state, motion, contact, steps = robot_step(state, motion, contact, pose, force, **step_args)
        for before, event, after, actions in steps:
          record(before, event, after, actions, now)
        # 4. Motion.
        velocity = motion_velocity(motion, state.phase, pose, force, motion_cfg)
        # 5. Safety.
        box, robot_z = robot_box(pose, camera)
        out = jax.device_get(
            monitor(keypoints, joint_depth, np.asarray(box, np.float32), np.float32(robot_z),
                    velocity.astype(np.float32), safety_config))
        scaling = applied_scaling(float(out.scaling), motion, state.phase, motion_cfg)
        command = velocity * scaling
        # 6. Robot.
        arm.send_velocity(command)
        if scenario_mode:
          person, act = scenario.person_step(person, now, state.phase.value, script)
          arm.set_contact(scenario.operator_force(act, arm.read_pose()))
        measured = (arm.read_velocity() if hasattr(arm, 'read_velocity') else velocity * scaling)
        speed = float(np.linalg.norm(measured))
        c = session.control
        c['t'].append(session.rel(now))
        c['robot_t'].append(counts['ticks'] * period)
        c['speed'].append(speed)
        c['command_speed'].append(float(np.linalg.norm(command)))
        c['limit'].append(float(out.limit))
        c['scaling'].append(scaling)
        c['distance'].append(float(out.distance))
        c['force'].append(force_n)
        c['phase'].append(state.phase.value)
        counts['ticks'] += 1
        if now - status_at >= STATUS_EVERY_S or changed:
          status_at, changed = now, False
          status_pub.send(
              'status',
              messages.encode(
                  messages.StatusMessage(
                      status_seq, now, 'controller', healthy=not faulted, state=state.phase.value,
                      reason='; '.join(r for _, r in state.holds) or reason,
                      rejected=sum(s.rejected for s in (skel_sub, gest_sub, cmd_sub)),
                      dropped=counts['late_ticks'], distance=float(out.distance),
                      velocity_limit=float(out.limit), scaling=scaling, speed=speed,
                      force=force_n)))
          status_seq += 1
        ctx.write_stats()
        session.write()
        if end_at is not None and now >= end_at:
          break
        if now - t0 > float(cfg['duration_s']):
          log.warning('the session ran past controller.duration_s = %s s; stopping',
                      cfg['duration_s'])
          break
        next_tick += period
        delay = next_tick - time.monotonic()
        if delay > 0:
          time.sleep(delay)
        else:
          counts['late_ticks'] += 1
          next_tick = time.monotonic()
    finally:
      for _ in range(int(round(0.5 / period))):  # bring the arm to rest before leaving
        arm.send_velocity(np.zeros(3))
      session.write(force=True)
      ctx.write_stats(force=True)
  return 0
