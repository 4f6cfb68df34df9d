"""The teach-by-demonstration state machine (thesis ch. 3.5, Fig. 3.13; SPEC 7).

A pure transition function: ``transition(state, event, config)`` returns the
next state and the actions the controller must carry out. States, events and
actions are frozen dataclasses, so a run is a fold over its events and the
whole machine can be tested pair by pair.

The experiment (ch. 3.5):
  * INIT: the robot goes to its initial configuration; ``Initialized``
    starts the Teach phase.
  * TEACH: hand guiding. Record (L) stores the current end-effector pose as
    a waypoint; Replay (A) ends teaching and goes to the first waypoint.
  * REPLAY: for each waypoint in turn, move there (``Step.GO_TO``), run the
    task, 30 N for 2 s along the vertical (``Step.TASK``), go back to the
    waypoint (``Step.RETURN``: "the robot goes back to its waypoint and
    moves to the next ones"), then move on.
    Stop (5) soft-stops the robot (STOPPED) until Resume (Y). An external
    force gives a monitored stop that lasts until the contact ends, after
    which the motion resumes by itself (ch. 3.5, Fig. 3.15 at t = 162 s).
  * DONE: all waypoints done; Reteach (7) clears the waypoints and returns
    to TEACH, Repeat (F) replays them again, End (2) ends the session (END).

Additions for an unattended runtime (SPEC 7 fail-safe, not in the thesis):
  * ``Fault(source, reason)`` (a message timeout, a dead node) gives a
    monitored stop in every phase but END. The stop lasts while any of its
    causes (faults by source, the contact) is active. When the last one
    clears, the machine returns where it was, except that a replay or a
    teach interrupted by a fault comes back soft-stopped: after a protective
    stop the operator restarts the motion deliberately (Resume continues the
    replay, or the hand guiding), while a contact stop resumes by itself as
    in the thesis.
  * Stop (5) during a monitored stop of a replay turns the eventual return
    into STOPPED.
  * Repeat (F) in TEACH replays like Replay (A): the runtime's scripted
    session (L, L, A, 5, Y, 7, L, F, 2) teaches again after Reteach and
    replays the new waypoint with F.
  * Contacts are ignored during TEACH (hand guiding is contact) and while
    the robot idles (DONE); they stop INIT's and REPLAY's autonomous motion
    and a soft-stopped robot (so that Resume cannot start it while touched).

The controller keeps one stop mode, set by the latest ``SoftStop``,
``MonitoredStop`` or ``Resume`` action, and keeps its current goal (the
waypoint, or the force task) across stops: ``Resume`` continues it. Robot
events carry the waypoint index they refer to, and events that arrive late
(an index that is not the current target) or in a phase where they mean
nothing are ignored; the controller reports arrival and task completion
every cycle while they hold, so nothing is lost while the robot is stopped.

Nothing here raises on events: an event that is invalid in the current
state, or a gesture label that maps to no command, leaves the state as it is
and returns a single ``Ignored`` action that says why. A bad config raises
``ValueError`` naming the offending key.

Example::

    from gesture_jax.runtime import fsm

    config = fsm.make_config()                      # thesis labels: L, A, 5, Y, 7, F, 2
    state = fsm.FsmState()                          # INIT
    for event in (fsm.Initialized(), fsm.Gesture('L', pose=(0.4, 0.1, 0.3)),
                  fsm.Gesture('A')):
      state, actions = fsm.transition(state, event, config)
    state.phase                                     # Phase.REPLAY
    actions                                         # (HandGuiding(on=False), GoTo(index=0, pose=(0.4, 0.1, 0.3)))
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
from typing import Any, Mapping

Pose = tuple[float, ...]

# ch. 3.5: the gestures of the experiment, by command.
COMMANDS = ('record', 'replay', 'stop', 'resume', 'reteach', 'repeat', 'end')
THESIS_GESTURES = types.MappingProxyType({
    'record': 'L',
    'replay': 'A',
    'stop': '5',
    'resume': 'Y',
    'reteach': '7',
    'repeat': 'F',
    'end': '2',
})
# ch. 3.5: "the task is to apply a 30N force for 2s along the vertical axis".
TASK_FORCE_N = 30.0
TASK_DURATION_S = 2.0
TASK_AXIS = (0.0, 0.0, -1.0)  # downwards, onto the work surface
CONTACT_REASON = 'external force'


class Phase(enum.Enum):
  INIT = 'init'
  TEACH = 'teach'
  REPLAY = 'replay'
  STOPPED = 'stopped'  # soft stop during a replay (Stop gesture)
  MONITORED_STOP = 'monitored_stop'  # contact or fault; see ``FsmState.holds``
  DONE = 'done'  # every waypoint done; waiting for Reteach / Repeat / End
  END = 'end'


class Step(enum.Enum):
  GO_TO = 'go_to'  # moving to waypoint ``target``
  TASK = 'task'  # applying the force task at it
  RETURN = 'return'  # back to waypoint ``target`` after the task (ch. 3.5)


# ----------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FsmConfig:
  """What ``make_config`` checked: gesture labels and the replay task.

  Attributes:
    commands: gesture label -> command name (one of ``COMMANDS``).
    task_force_n: force of the task at each waypoint, newtons.
    task_duration_s: how long the task applies it, seconds.
    task_axis: unit 3-vector along which it pushes.
  """
  commands: Mapping[str, str]
  task_force_n: float = TASK_FORCE_N
  task_duration_s: float = TASK_DURATION_S
  task_axis: tuple[float, float, float] = TASK_AXIS


def make_config(gestures: Mapping[str, str] | None = None, *, task_force_n: float = TASK_FORCE_N,
                task_duration_s: float = TASK_DURATION_S, task_axis=TASK_AXIS) -> FsmConfig:
  """Checks a config and returns it as an ``FsmConfig``.

  Args:
    gestures: command name -> gesture label, for every name in ``COMMANDS``
      (default ``THESIS_GESTURES``). Any mapping with ``items()`` works (a
      dict, an ``ml_collections.ConfigDict``).
    task_force_n: the task's force, newtons (> 0).
    task_duration_s: the task's duration, seconds (> 0).
    task_axis: the task's direction, a non-zero 3-vector (normalized here).

  Returns:
    The config, with the label -> command table the transition function uses.

  Raises:
    ValueError: naming the key: an unknown command, a missing one, a label
      that is not a non-empty string or that two commands share, or a bad
      task value.
  """
  gestures = dict((THESIS_GESTURES if gestures is None else gestures).items())
  unknown = sorted(set(gestures) - set(COMMANDS), key=str)
  if unknown:
    raise ValueError(f'fsm config: unknown command {unknown[0]!r} in gestures '
                     f'(commands: {", ".join(COMMANDS)})')
  missing = [c for c in COMMANDS if c not in gestures]
  if missing:
    raise ValueError(f'fsm config: gestures has no label for command {missing[0]!r}')
  commands = {}
  for command in COMMANDS:
    label = gestures[command]
    if not isinstance(label, str) or not label:
      raise ValueError(f'fsm config: gestures[{command!r}] = {label!r} is not a gesture label '
                       '(a non-empty string)')
    if label in commands:
      raise ValueError(f'fsm config: label {label!r} is given to both {commands[label]!r} and '
                       f'{command!r}')
    commands[label] = command
  for key, value in (('task_force_n', task_force_n), ('task_duration_s', task_duration_s)):
    try:
      ok = math.isfinite(float(value)) and float(value) > 0
    except (TypeError, ValueError):
      ok = False
    if not ok:
      raise ValueError(f'fsm config: {key} = {value!r} must be a positive number')
  try:
    axis = tuple(float(a) for a in task_axis)
  except (TypeError, ValueError):
    axis = ()
  norm = math.sqrt(sum(a * a for a in axis)) if len(axis) == 3 else 0.0
  if not (math.isfinite(norm) and norm > 0):
    raise ValueError(f'fsm config: task_axis = {task_axis!r} must be a non-zero 3-vector')
  return FsmConfig(commands=types.MappingProxyType(commands), task_force_n=float(task_force_n),
                   task_duration_s=float(task_duration_s), task_axis=tuple(a / norm for a in axis))


# ----------------------------------------------------------------------------
# State, events, actions
# ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FsmState:
  """Where the session is.

  Attributes:
    phase: the current phase.
    waypoints: recorded end-effector poses, in recording order.
    target: REPLAY / STOPPED: the index of the waypoint being visited (also
      kept through a monitored stop of a replay).
    step: REPLAY / STOPPED: moving to the target, doing the task there, or
      going back to it after the task.
    resume_to: MONITORED_STOP: the phase to return to when it ends.
    holds: MONITORED_STOP: its active causes, ``(cause, reason)`` pairs; the
      cause is ``'contact'`` or ``'fault:<source>'``.
    stopped_in: STOPPED (and a monitored stop returning to it): the phase
      Resume continues, REPLAY, or TEACH after a fault during teach.
  """
  phase: Phase = Phase.INIT
  waypoints: tuple[Pose, ...] = ()
  target: int = 0
  step: Step = Step.GO_TO
  resume_to: Phase | None = None
  holds: tuple[tuple[str, str], ...] = ()
  stopped_in: Phase = Phase.REPLAY


# Events.
@dataclasses.dataclass(frozen=True)
class Initialized:
  """The robot reached its initial configuration."""


@dataclasses.dataclass(frozen=True)
class Gesture:
  """An activated gesture label; ``pose`` is the end-effector pose at that time.

  Record needs the pose (it is the waypoint); other commands ignore it.
  """
  label: str
  pose: Pose | None = None


@dataclasses.dataclass(frozen=True)
class WaypointReached:
  index: int


@dataclasses.dataclass(frozen=True)
class TaskDone:
  index: int


@dataclasses.dataclass(frozen=True)
class ContactStart:
  """The external force at the end effector exceeds the controller's threshold."""


@dataclasses.dataclass(frozen=True)
class ContactEnd:
  pass


@dataclasses.dataclass(frozen=True)
class Fault:
  """A fail-safe trigger: ``source`` (e.g. 'skeleton') failed for ``reason``."""
  source: str
  reason: str


@dataclasses.dataclass(frozen=True)
class FaultCleared:
  source: str


Event = Initialized | Gesture | WaypointReached | TaskDone | ContactStart | ContactEnd | Fault | FaultCleared


# Actions.
@dataclasses.dataclass(frozen=True)
class RecordWaypoint:
  index: int
  pose: Pose


@dataclasses.dataclass(frozen=True)
class GoTo:
  index: int
  pose: Pose


@dataclasses.dataclass(frozen=True)
class ApplyForce:
  force_n: float
  duration_s: float
  axis: tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class SoftStop:
  """Slow down to a full stop and hold (the Stop gesture, ch. 3.5)."""


@dataclasses.dataclass(frozen=True)
class MonitoredStop:
  """Stop now and hold; ``reason`` lists every active cause."""
  reason: str


@dataclasses.dataclass(frozen=True)
class Resume:
  """Release the stop and continue the current goal."""


@dataclasses.dataclass(frozen=True)
class HandGuiding:
  on: bool


@dataclasses.dataclass(frozen=True)
class End:
  pass


@dataclasses.dataclass(frozen=True)
class Ignored:
  """The event changed nothing; ``reason`` says why."""
  event: Any
  reason: str


Action = RecordWaypoint | GoTo | ApplyForce | SoftStop | MonitoredStop | Resume | HandGuiding | End | Ignored

# ----------------------------------------------------------------------------
# Transitions
# ----------------------------------------------------------------------------


def transition(state: FsmState, event, config: FsmConfig) -> tuple[FsmState, tuple]:
  """One step of the machine.

  Args:
    state: the current state.
    event: one of the event classes above.
    config: from ``make_config``.

  Returns:
    ``(next_state, actions)``. Actions are to be carried out in order. An
    event that changes nothing returns ``state`` itself and
    ``(Ignored(event, reason),)``.
  """
  if isinstance(event, Gesture):
    command = config.commands.get(event.label)
    if command is None:
      known = ', '.join(f'{label}={c}' for label, c in config.commands.items())
      return _ignore(state, event, f'unknown gesture label {event.label!r} ({known})')
  else:
    command = None
  if state.phase is Phase.END:
    return _ignore(state, event, 'the session has ended')
  if isinstance(event, Fault):
    return _add_hold(state, event, f'fault:{event.source}', event.reason)
  if state.phase is Phase.MONITORED_STOP:
    return _monitored_stop(state, event, command)
  if isinstance(event, ContactStart) and state.phase in (Phase.INIT, Phase.REPLAY, Phase.STOPPED):
    return _add_hold(state, event, 'contact', CONTACT_REASON)
  handler = _PHASE_HANDLERS[state.phase]
  return handler(state, event, command, config)


def _ignore(state, event, reason):
  return state, (Ignored(event, reason),)


def _init(state, event, command, config):
  del command, config
  if isinstance(event, Initialized):
    return dataclasses.replace(state, phase=Phase.TEACH), (HandGuiding(True),)
  return _ignore(state, event, 'waiting for the robot to reach its initial configuration')


def _teach(state, event, command, config):
  del config
  if command == 'record':
    if event.pose is None:
      return _ignore(state, event, 'record needs the end-effector pose')
    pose = tuple(float(p) for p in event.pose)
    index = len(state.waypoints)
    return (dataclasses.replace(state,
                                waypoints=state.waypoints + (pose,)), (RecordWaypoint(index,
                                                                                      pose),))
  if command in ('replay', 'repeat'):
    if not state.waypoints:
      return _ignore(state, event, 'replay needs at least one recorded waypoint')
    return (dataclasses.replace(state, phase=Phase.REPLAY, target=0,
                                step=Step.GO_TO), (HandGuiding(False), GoTo(0, state.waypoints[0])))
  return _ignore(state, event, f'{_describe(event, command)} does nothing while teaching')


def _replay(state, event, command, config):
  if command == 'stop':
    return dataclasses.replace(state, phase=Phase.STOPPED), (SoftStop(),)
  if isinstance(event, WaypointReached) and state.step in (Step.GO_TO, Step.RETURN):
    if event.index != state.target:
      return _ignore(state, event, f'stale: the target is waypoint {state.target}')
    if state.step is Step.GO_TO:
      return (dataclasses.replace(state, step=Step.TASK), (ApplyForce(config.task_force_n,
                                                                      config.task_duration_s,
                                                                      config.task_axis),))
    following = state.target + 1  # back at the waypoint after its task: the next one
    if following < len(state.waypoints):
      return (dataclasses.replace(state, target=following,
                                  step=Step.GO_TO), (GoTo(following, state.waypoints[following]),))
    return dataclasses.replace(state, phase=Phase.DONE, target=0, step=Step.GO_TO), ()
  if isinstance(event, TaskDone) and state.step is Step.TASK:
    if event.index != state.target:
      return _ignore(state, event, f'stale: the task runs at waypoint {state.target}')
    return (dataclasses.replace(state, step=Step.RETURN), (GoTo(state.target,
                                                                state.waypoints[state.target]),))
  return _ignore(
      state, event, f'{_describe(event, command)} does nothing in replay ({state.step.value} '
      f'waypoint {state.target})')


def _stopped(state, event, command, config):
  del config
  if command == 'resume':
    return dataclasses.replace(state, phase=state.stopped_in, stopped_in=Phase.REPLAY), (Resume(),)
  return _ignore(
      state, event, f'{_describe(event, command)} does nothing while soft-stopped '
      '(Resume continues)')


def _done(state, event, command, config):
  del config
  if command == 'reteach':
    return FsmState(phase=Phase.TEACH), (HandGuiding(True),)
  if command == 'repeat':
    return (dataclasses.replace(state, phase=Phase.REPLAY, target=0,
                                step=Step.GO_TO), (GoTo(0, state.waypoints[0]),))
  if command == 'end':
    return dataclasses.replace(state, phase=Phase.END), (End(),)
  return _ignore(
      state, event, f'{_describe(event, command)} does nothing after the replay '
      '(Reteach, Repeat or End)')


_PHASE_HANDLERS = {
    Phase.INIT: _init,
    Phase.TEACH: _teach,
    Phase.REPLAY: _replay,
    Phase.STOPPED: _stopped,
    Phase.DONE: _done,
}


def _add_hold(state, event, cause, reason):
  """Starts a monitored stop, or adds a cause to the one in progress."""
  if state.phase is Phase.MONITORED_STOP:
    if (cause, reason) in state.holds:
      return _ignore(state, event, f'{cause} is already holding the monitored stop')
    holds = tuple(h for h in state.holds if h[0] != cause) + ((cause, reason),)
    resume_to = state.resume_to
  else:
    holds = ((cause, reason),)
    resume_to = state.phase
  stopped_in = state.stopped_in
  if cause != 'contact' and resume_to in (Phase.REPLAY, Phase.TEACH):
    # After a fault the operator restarts the motion, hand guiding included.
    resume_to, stopped_in = Phase.STOPPED, resume_to
  new = dataclasses.replace(state, phase=Phase.MONITORED_STOP, resume_to=resume_to, holds=holds,
                            stopped_in=stopped_in)
  return new, (MonitoredStop(_reasons(holds)),)


def _monitored_stop(state, event, command):
  if isinstance(event, (ContactEnd, FaultCleared)):
    cause = 'contact' if isinstance(event, ContactEnd) else f'fault:{event.source}'
    holds = tuple(h for h in state.holds if h[0] != cause)
    if len(holds) == len(state.holds):
      return _ignore(state, event, f'{cause} is not holding the monitored stop')
    if holds:
      return dataclasses.replace(state, holds=holds), (MonitoredStop(_reasons(holds)),)
    back = dataclasses.replace(state, phase=state.resume_to, resume_to=None, holds=())
    return back, (SoftStop() if back.phase is Phase.STOPPED else Resume(),)
  if isinstance(event, ContactStart):
    return _add_hold(state, event, 'contact', CONTACT_REASON)
  if command == 'stop' and state.resume_to is Phase.REPLAY:
    return dataclasses.replace(state, resume_to=Phase.STOPPED), ()
  return _ignore(
      state, event, f'{_describe(event, command)} waits for the monitored stop to end '
      f'({_reasons(state.holds)})')


def _reasons(holds):
  return '; '.join(reason for _, reason in holds)


def _describe(event, command):
  if command is not None:
    return f'{command} ({event.label})'
  return type(event).__name__
