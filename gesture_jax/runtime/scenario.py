"""The scripted session of thesis ch. 3.5 (Fig. 3.15): a simulated person, scene and operator.

``gesture-jax runtime scenario`` plays this session through every process of
the runtime. Three pieces live here, each small and deterministic:

  * **The person** (``person_step``): a pure state machine over a script of
    ``Beat``s. Each beat waits until the robot's FSM is in a given phase (the
    person watches the robot, as the operator of ch. 3.5 did), then walks to
    a distance, optionally hand-guides the arm to a position or touches it,
    and shows a gesture for ``hold_s`` seconds. The thesis's session is
    ``SESSION``: L, L, A, 5, Y, (a touch), 7, L, F, 2. One reflex makes the
    script robust to faults: a person who finds the robot soft-stopped when
    no beat expects it (a fault stop clears into STOPPED, ``fsm``) shows Y
    after ``REFLEX_AFTER_S``.
  * **The scene** (``SyntheticScene``): renders what the camera sees, with
    the synthetic OpenSign renderer (``data.synthetic.render_static``): the
    person at the scripted distance showing the scripted sign with the right
    hand, the ``None`` hand pose between signs. It adds realistic
    misdetections, drawn per frame from the seed: single frames that show
    another sign (``false_positive_rate`` while idle, ``flip_rate`` during a
    sign; never two in a row) and frames where the skeleton is lost
    (``lost_rate``). It returns the frame and its ground truth (the
    keypoints the renderer placed, the sign shown), which the source node
    publishes on the ``truth`` stream for the synthetic skeleton backend and
    the replay classifier.
  * **The operator's hands on the robot** (``operator_force``): the force the
    person's hand exerts on the end effector: a spring towards the guide
    target while hand guiding, the scripted push of a touch.

The controller and the source both run ``person_step`` on the FSM phases
they see (the controller directly, the source from the status stream), so
the person's hands and the camera agree up to the status latency (ms).

``check_session`` checks a finished session's log against the issue's
acceptance list (phases in order, waypoints recorded, no activation from a
single-frame false positive, speed within the limit, stop time, END).

Example::

    from gesture_jax.runtime import scenario

    state = scenario.init_person(distance_m=2.0)
    state, act = scenario.person_step(state, 3.0, 'teach', scenario.SESSION)
    act.label, act.distance_m, act.guide_to   # 'None', 1.8..., (0.55, 0.15, 0.35)
    scene = scenario.SyntheticScene(seed=0)
    rgb, depth_m, truth = scene.render(seq=0, act=act)
"""

from __future__ import annotations

import math
from typing import Mapping, NamedTuple, Sequence

import numpy as np

from gesture_jax.data.synthetic import canvas as canvas_lib
from gesture_jax.data.synthetic import render_static
from gesture_jax.data.synthetic import subjects as subjects_lib
from gesture_jax.data import opensign_io
from gesture_jax.runtime import robot as robot_lib

IDLE = 'None'  # the relaxed hand between signs (an OpenSign class)
PHASES = ('init', 'teach', 'replay', 'stopped', 'monitored_stop', 'done', 'end')
# The person shows Y this long after finding the robot soft-stopped when no
# beat expects it (after a fault stop), for this long.
REFLEX_AFTER_S = 1.0
REFLEX_HOLD_S = 1.0
ROBOT_START = (0.45, 0.0, 0.40)  # m, base frame
# The operator's hand on the arm: a spring towards the guide target, its
# force clipped (a person pulls with a few tens of newtons).
GUIDE_STIFFNESS = 200.0  # N/m
GUIDE_MAX_FORCE = 25.0  # N

SPEED_TOLERANCE = 1e-6  # m/s: the speed check's rounding allowance (ours).


class Beat(NamedTuple):
  """One step of the person's script.

  Attributes:
    label: the sign shown after the delay, or None for no sign (a touch).
    wait: the FSM phase (``PHASES``) the beat waits for before it starts.
    delay_s: seconds from the start of the beat to the sign (or the touch);
      the person walks to ``distance_m`` meanwhile.
    hold_s: how long the sign (or the touch) lasts.
    distance_m: where the person's hand is, metres from the camera.
    guide_to: hand-guide the arm to this position [3] (m) during the delay.
    touch_n: push the end effector with this force [3] (N) during the hold.
  """
  label: str | None
  wait: str
  delay_s: float
  hold_s: float
  distance_m: float
  guide_to: tuple[float, float, float] | None = None
  touch_n: tuple[float, float, float] | None = None


# ch. 3.5: teach two waypoints (L, L) a few cm above the simulated work
# surface (the config's controller.surface, z = 0.28 m), replay (A), stop (5) and resume (Y),
# an external contact (a monitored stop that ends with the contact), reteach
# (7) one waypoint (L), replay it (F) and end (2). The person comes closer
# during the replay (the robot slows down) and steps back before it ends.
SESSION = (
    Beat('L', 'teach', 2.5, 1.0, 1.8, guide_to=(0.60, 0.15, 0.31)),
    Beat('L', 'teach', 2.5, 1.0, 1.8, guide_to=(0.45, -0.20, 0.30)),
    Beat('A', 'teach', 0.5, 1.0, 2.0),
    Beat('5', 'replay', 1.0, 1.0, 1.3),
    Beat('Y', 'stopped', 1.0, 1.0, 1.4),
    Beat(None, 'replay', 0.5, 1.0, 1.9, touch_n=(0.0, 0.0, -20.0)),
    Beat('7', 'done', 0.5, 1.0, 1.6),
    Beat('L', 'teach', 2.5, 1.0, 1.6, guide_to=(0.55, 0.05, 0.30)),
    Beat('F', 'teach', 0.5, 1.0, 2.0),
    Beat('2', 'done', 0.5, 1.0, 1.8),
)
SESSION_PHASES = ('init', 'teach', 'replay', 'stopped', 'replay', 'monitored_stop', 'replay',
                  'done', 'teach', 'replay', 'done', 'end')
SESSION_WAYPOINTS = (2, 1)


def check_script(script: Sequence[Beat], labels: Sequence[str] = opensign_io.CLASSES) -> tuple:
  """Returns the script as a tuple of ``Beat``s; ValueError naming the bad beat and field."""
  beats = []
  for i, beat in enumerate(script):
    beat = Beat(**beat) if isinstance(beat, Mapping) else Beat(*beat)
    where = f'scenario script beat {i}'
    if beat.label is not None and beat.label not in labels:
      raise ValueError(f'{where}: label {beat.label!r} is not one of {tuple(labels)}')
    if beat.wait not in PHASES:
      raise ValueError(f'{where}: wait {beat.wait!r} is not one of {PHASES}')
    for name in ('delay_s', 'hold_s'):
      value = getattr(beat, name)
      if not (math.isfinite(value) and value >= 0):
        raise ValueError(f'{where}: {name} = {value!r} must be a finite number of seconds >= 0')
    if not 0.3 <= beat.distance_m <= 2.1:
      raise ValueError(f'{where}: distance_m = {beat.distance_m!r} must be in [0.3, 2.1] m '
                       '(what the synthetic camera can render)')
    for name in ('guide_to', 'touch_n'):
      value = getattr(beat, name)
      if value is not None:
        value = tuple(float(v) for v in value)
        if len(value) != 3 or not all(map(math.isfinite, value)):
          raise ValueError(f'{where}: {name} = {value!r} must be 3 finite numbers')
        beat = beat._replace(**{name: value})
    if beat.label is None and beat.touch_n is None:
      raise ValueError(f'{where}: a beat needs a label, a touch, or both')
    beats.append(beat)
  return tuple(beats)


# ----------------------------------------------------------------------------
# The person
# ----------------------------------------------------------------------------


class PersonState(NamedTuple):
  beat: int = 0  # the beat in progress (len(script): the script is over)
  started_at: float | None = None  # when the current beat's wait was met
  from_distance: float = 2.0  # where the person stood when the beat started
  stopped_since: float | None = None  # robot seen soft-stopped unexpectedly since
  reflex_until: float | None = None  # showing the Y reflex until


class Act(NamedTuple):
  """What the person does at one instant."""
  label: str  # the sign the right hand shows (IDLE between signs)
  distance_m: float
  beat: int
  guide_to: tuple[float, float, float] | None = None
  touch_n: tuple[float, float, float] | None = None
  reflex: bool = False


def init_person(distance_m: float = 2.0) -> PersonState:
  return PersonState(from_distance=float(distance_m))


def _walk(a: float, b: float, u: float) -> float:
  """From a to b as u goes 0 -> 1, smoothstep (walking starts and ends at rest)."""
  u = min(max(u, 0.0), 1.0)
  return a + (b - a) * u * u * (3.0 - 2.0 * u)


def person_step(state: PersonState, t: float, phase: str,
                script: Sequence[Beat]) -> tuple[PersonState, Act]:
  """The person at time ``t`` (s) seeing the robot in ``phase``; pure.

  Returns the new state and the ``Act``. Call it with non-decreasing ``t``.
  """
  distance = state.from_distance
  if state.reflex_until is not None:
    if t < state.reflex_until:
      return state, Act('Y', distance, state.beat, reflex=True)
    state = state._replace(reflex_until=None, stopped_since=None)
  for _ in range(len(script) + 1):  # at most every beat ends at this instant
    if state.beat >= len(script):
      return state, Act(IDLE, distance, state.beat)
    beat = script[state.beat]
    if state.started_at is None:
      if phase != beat.wait:
        if phase == 'stopped':  # soft-stopped, and this beat does not expect it
          since = t if state.stopped_since is None else state.stopped_since
          if t - since >= REFLEX_AFTER_S:
            state = state._replace(reflex_until=t + REFLEX_HOLD_S, stopped_since=None)
            return state, Act('Y', distance, state.beat, reflex=True)
          state = state._replace(stopped_since=since)
        else:
          state = state._replace(stopped_since=None)
        return state, Act(IDLE, distance, state.beat)
      state = state._replace(started_at=t, stopped_since=None)
    u = t - state.started_at
    distance = _walk(state.from_distance, beat.distance_m,
                     u / beat.delay_s if beat.delay_s > 0 else 1.0)
    if u < beat.delay_s:
      guiding = beat.guide_to is not None and u < beat.delay_s - 0.5
      return state, Act(IDLE, distance, state.beat, guide_to=beat.guide_to if guiding else None)
    if u < beat.delay_s + beat.hold_s:
      return state, Act(beat.label or IDLE, distance, state.beat, touch_n=beat.touch_n)
    state = PersonState(beat=state.beat + 1, from_distance=beat.distance_m)
  raise AssertionError('unreachable: every beat ended at one instant')


def operator_force(act: Act, position) -> np.ndarray:
  """The force [3] (N) the person's hand exerts on the end effector at ``position`` [3] m."""
  force = np.zeros(3)
  if act.guide_to is not None:
    force = GUIDE_STIFFNESS * (np.asarray(act.guide_to) - np.asarray(position, np.float64))
    norm = np.linalg.norm(force)
    if norm > GUIDE_MAX_FORCE:
      force *= GUIDE_MAX_FORCE / norm
  if act.touch_n is not None:
    force = force + np.asarray(act.touch_n, np.float64)
  return force


class ScenarioArm(robot_lib.SimulatedArm):
  """The simulated arm plus the person's hand on it (``set_contact``)."""

  def __init__(self, config: robot_lib.ArmConfig = robot_lib.ArmConfig(), position=ROBOT_START,
               surface=None):
    super().__init__(config, position=position, surface=surface)
    self.contact = np.zeros(3)

  def set_contact(self, force) -> None:
    self.contact = np.asarray(force, np.float64)

  def read_external_force(self) -> np.ndarray:
    return super().read_external_force() + self.contact


# ----------------------------------------------------------------------------
# The scene
# ----------------------------------------------------------------------------


class Truth(NamedTuple):
  """The ground truth of one rendered frame."""
  label: str  # the sign the frame shows
  intended: str  # the sign the person meant (differs on misdetection frames)
  false_positive: bool  # a single-frame sign the person did not mean
  lost: bool  # the skeleton is lost in this frame (body all zeros)
  body: np.ndarray  # [25, 3] float32 BODY_25 (zeros when lost)
  left_hand: np.ndarray  # [21, 3]
  right_hand: np.ndarray  # [21, 3]
  side: str = 'right'


class SyntheticScene:
  """Renders the person's ``Act`` as an RGB-D camera frame with its ground truth.

  Args:
    seed: the scene's seed (person, room, misdetections).
    width, height, focal_px: the camera.
    false_positive_rate: per idle frame, the chance that it shows a random
      sign (of ``signs``) instead.
    flip_rate: per sign frame, the chance that it shows another sign.
    lost_rate: per frame, the chance that the skeleton is lost.
    signs: the signs a misdetection may show.
  """

  def __init__(self, seed: int = 0, *, width: int = render_static.WIDTH,
               height: int = render_static.HEIGHT, focal_px: float = render_static.FOCAL_PX,
               false_positive_rate: float = 0.04, flip_rate: float = 0.03, lost_rate: float = 0.01,
               signs: Sequence[str] = ('L', 'A', '5', 'Y', '7', 'F', '2')):
    render_static.check_camera(width, height, focal_px)
    for name, rate in (('false_positive_rate', false_positive_rate), ('flip_rate', flip_rate),
                       ('lost_rate', lost_rate)):
      if not 0.0 <= rate < 0.5:
        raise ValueError(f'scene: {name} = {rate!r} must be in [0, 0.5)')
    self.seed = int(seed)
    self.width, self.height, self.focal_px = int(width), int(height), float(focal_px)
    self.rates = (float(false_positive_rate), float(flip_rate), float(lost_rate))
    self.signs = tuple(signs)
    self.subject = subjects_lib.static_subject(self.seed, 0)
    self.room = canvas_lib.room_background(self.subject, self.height, self.width)
    self._previous_misdetected = -1  # seq of the last misdetection frame

  def _misdetection(self, seq: int, label: str) -> tuple[str, bool, bool]:
    """(label shown, false positive, lost) of frame ``seq``: drawn from (seed, seq); a frame
    right after a misdetection is never one (the only state: frames come in seq order)."""
    rng = np.random.default_rng([self.seed, 1, seq])
    fp_rate, flip_rate, lost_rate = self.rates
    draw, pick, lost_draw = rng.random(3)
    lost = bool(lost_draw < lost_rate)
    if seq - 1 == self._previous_misdetected:  # never two in a row
      return label, False, lost
    rate = fp_rate if label == IDLE else flip_rate
    if draw < rate:
      others = [s for s in self.signs if s != label]
      self._previous_misdetected = seq
      return others[int(pick * len(others))], True, lost
    return label, False, lost

  def render(self, seq: int, act: Act) -> tuple[np.ndarray, np.ndarray, Truth]:
    """Frame ``seq`` of the person doing ``act``.

    Returns:
      rgb uint8 [H, W, 3]; depth float32 [H, W] metres (NaN invalid); Truth.
    """
    shown, false_positive, lost = self._misdetection(seq, act.label)
    # One layout per beat: the person stays where they are while the beat lasts.
    rng = np.random.default_rng([self.seed, 0, act.beat])
    frame = render_static.render_frame(rng, self.subject, shown, 'right', width=self.width,
                                       height=self.height, focal_px=self.focal_px, room=self.room,
                                       hand_depth_m=act.distance_m)
    depth = frame['depth'].astype(np.float32) / np.float32(canvas_lib.MM_PER_M)
    depth[~opensign_io.valid_depth_mask(frame['depth'])] = np.nan
    body, left, right = frame['pose'], frame['hand_left'], frame['hand_right']
    if lost:
      body, left, right = np.zeros_like(body), np.zeros_like(left), np.zeros_like(right)
    truth = Truth(label=shown, intended=act.label, false_positive=false_positive, lost=lost,
                  body=body.astype(np.float32), left_hand=left.astype(np.float32),
                  right_hand=right.astype(np.float32))
    return frame['rgb'], depth, truth


# ----------------------------------------------------------------------------
# Checking a session
# ----------------------------------------------------------------------------


def collapse(values: Sequence[str]) -> list[str]:
  """``values`` with runs of equal neighbours collapsed to one."""
  out = []
  for v in values:
    if not out or out[-1] != v:
      out.append(v)
  return out


def waypoint_runs(actions: Sequence[Mapping]) -> list[int]:
  """Waypoints recorded per teach phase, from the log's RecordWaypoint actions (index resets)."""
  runs = []
  for action in actions:
    if action['action'] != 'RecordWaypoint':
      continue
    if action['index'] == 0:
      runs.append(0)
    runs[-1] += 1
  return runs


def activations_from_single_frames(log: Mapping, frames: int = 5) -> list[dict]:
  """Static activations whose ``frames`` preceding truth frames are not all their label.

  An activation is legitimate when the sign really was shown in the frames
  that activated it: the last ``frames`` truth frames up to the activating
  frame's seq all show it (by the scene's truth). Returns the others.
  """
  truth = {row['seq']: row['label'] for row in log.get('truth', [])}
  bad = []
  for act in log['activations']:
    seq = act.get('seq')
    # Dynamic gestures (hand 'unknown') come from 40-frame windows, not frames.
    if seq is None or act['label'] == IDLE or act.get('hand') == 'unknown':
      continue
    window = [truth.get(s) for s in range(seq - frames + 1, seq + 1)]
    if any(w != act['label'] for w in window):
      bad.append(dict(act, window=window))
  return bad


def check_session(log: Mapping, *, stop_time_s: float, arm: robot_lib.ArmConfig,
                  expected_phases: Sequence[str] = SESSION_PHASES,
                  expected_waypoints: Sequence[int] = SESSION_WAYPOINTS,
                  ssm_in_teach: bool = False) -> dict:
  """The acceptance checks of a finished session; ``{check: (ok, detail)}``.

  Args:
    log: the session log (``timeline`` format, with 'actions' and 'truth').
    stop_time_s: the configured time within which a Stop must stop the arm.
    arm: the arm's dynamics (for the speed allowance after a limit drops).
    expected_phases, expected_waypoints: what the script should produce.
    ssm_in_teach: the controller's setting; False: hand guiding follows the
      force (ch. 3.5), so the speed limit is checked outside TEACH only.
  """
  control = log['control']
  t = np.asarray(control['t'], np.float64)
  speed = np.asarray(control['speed'], np.float64)
  command = np.asarray(control['command_speed'], np.float64)
  limit = np.asarray(control['limit'], np.float64)
  phases = collapse([row['to'] for row in log['transitions']])
  if log['transitions']:
    phases = collapse([log['transitions'][0]['from']] + phases)
  results = {}
  results['phases'] = (phases == list(expected_phases), phases)
  runs = waypoint_runs(log.get('actions', []))
  results['waypoints'] = (runs == list(expected_waypoints), runs)
  injected = sum(1 for row in log.get('truth', []) if row['false_positive'])
  bad = activations_from_single_frames(log)
  results['no_single_frame_activation'] = (not bad and injected > 0,
                                           f'{injected} single-frame misdetections injected, '
                                           f'{len(bad)} activations not backed by 5 frames: {bad}')
  # Commanded: never above the limit. Measured: the arm cannot stop at
  # once when the limit drops, so within the stopping time of the speed it
  # had, the allowance is the highest limit of that window.
  # Hand guiding is exempt unless the controller scaled it too, and so is
  # the stopping time after it.
  exempt = np.asarray([p == 'teach' and not ssm_in_teach for p in control['phase']], bool)
  bound = np.where(exempt, np.inf, limit)
  command_excess = float(np.max(np.where(exempt, 0.0, command - limit), initial=0.0))
  # The window: until the excess over the new limit has decayed below the
  # check's tolerance (the arm's lag never quite reaches it).
  window = robot_lib.stopping_time(max(float(np.max(speed, initial=0.0)), 1e-3), arm,
                                   threshold=SPEED_TOLERANCE)
  allowed = np.array([bound[(t >= ti - window) & (t <= ti)].max() for ti in t]) if len(t) else t
  speed_excess = float(np.max(speed - allowed, initial=0.0))
  results['speed_within_limit'] = (command_excess <= SPEED_TOLERANCE and
                                   speed_excess <= SPEED_TOLERANCE,
                                   f'commanded above limit by {command_excess:.2e} m/s at most, '
                                   f'measured above the allowance by {speed_excess:.2e} m/s')
  # The stop time on the robot's clock (control periods), from the period
  # in which the Stop was acted on.
  robot_t = np.asarray(control.get('robot_t', control['t']), np.float64)
  stops = [a['t'] for a in log.get('actions', []) if a['action'] == 'SoftStop']
  stop_delays = []
  for ts in stops:
    start = int(np.searchsorted(t, ts))
    after = np.flatnonzero(speed[start:] < robot_lib.STOPPED_SPEED)
    stop_delays.append(
        float(robot_t[start + after[0]] -
              robot_t[start]) if len(after) and start < len(t) else math.inf)
  results['stop_time'] = (bool(stops) and max(stop_delays) <= stop_time_s,
                          f'stopped {stop_delays} s after each Stop (limit {stop_time_s} s)')
  final = control['phase'][-1] if control['phase'] else None
  results['ends_in_end'] = (final == 'end', f'final phase {final!r}')
  return results
