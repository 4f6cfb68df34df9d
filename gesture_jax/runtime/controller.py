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
     below half of it);
  4. FSM transitions, whose actions set the motion: hand guiding
     (admittance: velocity = ``admittance`` x external force), going to a
     waypoint (proportional, at most ``max_speed``), the task (holding
     still for its duration), stopped;
  5. safety: the velocity limit of the closest confident, unoccluded body
     part (``safety.separation_monitor``, jitted) scales the command, in
     every phase, hand guiding included;
  6. send the command to the robot adapter and log the period.

The robot is ``controller.robot``: ``'simulated'`` (``robot.SimulatedArm``),
``'scenario'`` (the simulated arm with the scripted person's hands on it,
``scenario.ScenarioArm``), or ``'<module>:<Class>'``, a ``RobotAdapter``
subclass of your own built with no arguments (see ``runtime.robot`` on
binding a real controller).

The robot's projection into the camera, for the occlusion rule of
``safety``, is a box of ``camera.robot_size_m`` around the end effector's
projection; ``camera.base_in_camera`` places the robot base in the camera
frame (x right, y down, z forward; the base's x forward, y left, z up).

The session log (``<run_dir>/session.json``, ``timeline`` format: every
control period, every detection, activations, transitions, actions,
faults) is written every few seconds and when the node stops; with
``log_window_s`` > 0 it keeps only that many recent seconds of periods and
detections, so a cell can run for days in bounded memory.
"""

from __future__ import annotations

import importlib
import logging
import math
import os
import threading
import time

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
  if kind == 'simulated':
    return robot.SimulatedArm(arm_config, position=start)
  if kind == 'scenario':
    from gesture_jax.runtime import scenario  # pylint: disable=import-outside-toplevel
    return scenario.ScenarioArm(arm_config, position=start)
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
  threshold = float(cfg['contact_threshold_n'])

  t0 = time.time()
  session = _Session(os.path.join(ctx.run_dir, 'session.json'), t0, cfg['log_window_s'])
  state = fsm.FsmState()
  keypoints = np.zeros((messages.BODY_JOINTS, 3), np.float32)
  joint_depth = np.full((messages.BODY_JOINTS,), np.nan, np.float32)
  last = {'skeleton': None, 'gesture': None}
  faulted = set()
  contact = guiding = stopped = False
  goal = None  # ('goto', index, pose) | ('task', index)
  task_elapsed = 0.0
  end_at = None
  counts = {'ticks': 0, 'late_ticks': 0, 'events': 0, 'ignored': 0}
  status_seq, status_at = 0, 0.0
  reason = ''
  changed = False  # the phase changed since the last status

  def apply(event, now):
    nonlocal state, guiding, stopped, goal, task_elapsed, end_at, reason, changed
    before = state
    state, actions = fsm.transition(state, event, fsm_config)
    counts['events'] += 1
    if len(actions) == 1 and isinstance(actions[0], fsm.Ignored):
      counts['ignored'] += 1
      if isinstance(event, fsm.Gesture):
        session.actions.append(
            {'t': session.rel(now), 'action': 'Ignored', 'reason': actions[0].reason})
      return
    for action in actions:
      session.actions.append(_action_record(session.rel(now), action))
      if isinstance(action, fsm.HandGuiding):
        guiding = action.on
      elif isinstance(action, fsm.GoTo):
        goal, stopped = ('goto', action.index, np.asarray(action.pose)), False
      elif isinstance(action, fsm.ApplyForce):
        goal, task_elapsed = ('task', state.target), 0.0
      elif isinstance(action, (fsm.SoftStop, fsm.MonitoredStop)):
        stopped = True
        reason = getattr(action, 'reason', 'soft stop (Stop gesture)')
      elif isinstance(action, fsm.Resume):
        stopped, reason = False, ''
      elif isinstance(action, fsm.End):
        goal, guiding, end_at = None, False, now + float(cfg['end_linger_s'])
    if state.phase is fsm.Phase.DONE:
      goal = None
    if state.phase is not before.phase:
      changed = True
      session.transitions.append({
          't':
              session.rel(now), 'from':
                  before.phase.value, 'to':
                      state.phase.value,
          'event':
              type(event).__name__ + (f' {event.label}' if isinstance(event, fsm.Gesture) else '')
      })
      log.info('%s -> %s (%s)', before.phase.value, state.phase.value, event)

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
    ctx.snapshot = lambda: {
        'phase': state.phase.value, 'waypoints': len(state.waypoints), 'faults': sorted(faulted),
        **counts, 'skeleton_sub': dict(skel_sub.stats), 'gesture_sub': dict(
            gest_sub.stats), 'command_sub': dict(cmd_sub.stats)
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
        if not contact and force_n > threshold:
          contact = True
          apply(fsm.ContactStart(), now)
        elif contact and force_n < threshold / 2:
          contact = False
          apply(fsm.ContactEnd(), now)
        moving = state.phase is fsm.Phase.REPLAY and not stopped
        if moving and goal is not None and goal[0] == 'goto':
          if np.linalg.norm(goal[2] - pose) < cfg['arrive_tolerance_m']:
            apply(fsm.WaypointReached(goal[1]), now)
        elif moving and goal is not None and goal[0] == 'task':
          task_elapsed += period
          if task_elapsed >= fsm_config.task_duration_s:
            apply(fsm.TaskDone(goal[1]), now)
        # 4. Motion.
        velocity = np.zeros(3)
        moving = state.phase is fsm.Phase.REPLAY and not stopped
        if state.phase is fsm.Phase.TEACH and guiding:
          velocity = float(cfg['admittance']) * force
        elif moving and goal is not None and goal[0] == 'goto':
          velocity = float(cfg['position_gain']) * (goal[2] - pose)
        speed_cap = float(cfg['max_speed'])
        norm = float(np.linalg.norm(velocity))
        if norm > speed_cap:
          velocity *= speed_cap / norm
        # 5. Safety.
        box, robot_z = robot_box(pose, camera)
        out = jax.device_get(
            monitor(keypoints, joint_depth, np.asarray(box, np.float32), np.float32(robot_z),
                    velocity.astype(np.float32), safety_config))
        scaling = float(out.scaling)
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
