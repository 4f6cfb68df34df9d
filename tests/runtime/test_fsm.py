"""Tests for gesture_jax.runtime.fsm: every (state, event) pair against a hand-written table."""

import pytest

from gesture_jax.runtime import fsm
from gesture_jax.runtime.fsm import (ApplyForce, End, FsmState, GoTo, HandGuiding, Ignored,
                                     MonitoredStop, Phase, RecordWaypoint, Resume, SoftStop, Step)

CONFIG = fsm.make_config()
P = (0.3, 0.1, 0.2)  # the pose at a Record gesture
W = ((0.5, 0.0, 0.1), (0.5, 0.2, 0.1))  # two recorded waypoints
CONTACT = ('contact', 'external force')
FAULT = ('fault:skeleton', 'no skeleton for 0.5 s')
FAULT2 = ('fault:gesture', 'gesture node died')
DOWN_30N_2S = (ApplyForce(30.0, 2.0, (0.0, 0.0, -1.0)),)

EVENTS = {
    'L': fsm.Gesture('L', pose=P),
    'L without pose': fsm.Gesture('L'),
    'A': fsm.Gesture('A'),
    '5': fsm.Gesture('5'),
    'Y': fsm.Gesture('Y'),
    '7': fsm.Gesture('7'),
    'F': fsm.Gesture('F'),
    '2': fsm.Gesture('2'),
    'unknown label': fsm.Gesture('W'),
    'initialized': fsm.Initialized(),
    'reached 0': fsm.WaypointReached(0),
    'reached 1': fsm.WaypointReached(1),
    'task done 0': fsm.TaskDone(0),
    'task done 1': fsm.TaskDone(1),
    'contact': fsm.ContactStart(),
    'contact end': fsm.ContactEnd(),
    'fault': fsm.Fault('skeleton', FAULT[1]),
    'fault 2': fsm.Fault('gesture', FAULT2[1]),
    'fault cleared': fsm.FaultCleared('skeleton'),
}


def S(phase, waypoints=W, target=0, step=Step.GO_TO, resume_to=None, holds=(), stopped_in=None):
  return FsmState(phase, waypoints, target, step, resume_to, holds, stopped_in or Phase.REPLAY)


T = Phase.TEACH

MS = Phase.MONITORED_STOP
STATES = {
    'init': S(Phase.INIT, ()),
    'teach, none': S(Phase.TEACH, ()),
    'teach, 2': S(Phase.TEACH),
    'go to 0': S(Phase.REPLAY),
    'task at 0': S(Phase.REPLAY, step=Step.TASK),
    'task at 1 (last)': S(Phase.REPLAY, target=1, step=Step.TASK),
    'returning to 0': S(Phase.REPLAY, step=Step.RETURN),
    'returning to 1 (last)': S(Phase.REPLAY, target=1, step=Step.RETURN),
    'soft-stopped going to 1': S(Phase.STOPPED, target=1),
    'contact stop going to 1': S(MS, target=1, resume_to=Phase.REPLAY, holds=(CONTACT,)),
    'fault stop in task 0': S(MS, step=Step.TASK, resume_to=Phase.STOPPED, holds=(FAULT,)),
    'fault stop in teach': S(MS, resume_to=Phase.STOPPED, holds=(FAULT,), stopped_in=T),
    'soft-stopped in teach': S(Phase.STOPPED, stopped_in=T),
    'contact + fault stop': S(MS, target=1, resume_to=Phase.STOPPED, holds=(CONTACT, FAULT)),
    'done': S(Phase.DONE),
    'end': S(Phase.END),
}

# The expected (state, actions) of every pair that does something; every pair
# not listed must be ignored (state unchanged, one Ignored action).
EXPECTED = {
    'init': {
        'initialized': (S(Phase.TEACH, ()), (HandGuiding(True),)),
        'contact': (S(MS, (), resume_to=Phase.INIT,
                      holds=(CONTACT,)), (MonitoredStop('external force'),)),
        'fault': (S(MS, (), resume_to=Phase.INIT, holds=(FAULT,)), (MonitoredStop(FAULT[1]),)),
        'fault 2': (S(MS, (), resume_to=Phase.INIT, holds=(FAULT2,)), (MonitoredStop(FAULT2[1]),)),
    },
    'teach, none': {
        'L': (S(Phase.TEACH, (P,)), (RecordWaypoint(0, P),)),
        # A fault during teach comes back soft-stopped (Resume continues the hand guiding).
        'fault': (S(MS, (), resume_to=Phase.STOPPED, holds=(FAULT,),
                    stopped_in=T), (MonitoredStop(FAULT[1]),)),
        'fault 2': (S(MS, (), resume_to=Phase.STOPPED, holds=(FAULT2,),
                      stopped_in=T), (MonitoredStop(FAULT2[1]),)),
    },
    'teach, 2': {
        'L': (S(Phase.TEACH, W + (P,)), (RecordWaypoint(2, P),)),
        'A': (S(Phase.REPLAY), (HandGuiding(False), GoTo(0, W[0]))),
        'F': (S(Phase.REPLAY), (HandGuiding(False), GoTo(0, W[0]))),
        'fault': (S(MS, resume_to=Phase.STOPPED, holds=(FAULT,),
                    stopped_in=T), (MonitoredStop(FAULT[1]),)),
        'fault 2': (S(MS, resume_to=Phase.STOPPED, holds=(FAULT2,),
                      stopped_in=T), (MonitoredStop(FAULT2[1]),)),
    },
    'go to 0': {
        '5': (S(Phase.STOPPED), (SoftStop(),)),
        'reached 0': (S(Phase.REPLAY, step=Step.TASK), DOWN_30N_2S),
        'contact': (S(MS, resume_to=Phase.REPLAY,
                      holds=(CONTACT,)), (MonitoredStop('external force'),)),
        'fault': (S(MS, resume_to=Phase.STOPPED, holds=(FAULT,)), (MonitoredStop(FAULT[1]),)),
        'fault 2': (S(MS, resume_to=Phase.STOPPED, holds=(FAULT2,)), (MonitoredStop(FAULT2[1]),)),
    },
    'task at 0': {
        '5': (S(Phase.STOPPED, step=Step.TASK), (SoftStop(),)),
        # ch. 3.5: after the task, back to the waypoint first.
        'task done 0': (S(Phase.REPLAY, step=Step.RETURN), (GoTo(0, W[0]),)),
        'contact': (S(MS, step=Step.TASK, resume_to=Phase.REPLAY,
                      holds=(CONTACT,)), (MonitoredStop('external force'),)),
        'fault': (S(MS, step=Step.TASK, resume_to=Phase.STOPPED,
                    holds=(FAULT,)), (MonitoredStop(FAULT[1]),)),
        'fault 2': (S(MS, step=Step.TASK, resume_to=Phase.STOPPED,
                      holds=(FAULT2,)), (MonitoredStop(FAULT2[1]),)),
    },
    'task at 1 (last)': {
        '5': (S(Phase.STOPPED, target=1, step=Step.TASK), (SoftStop(),)),
        'task done 1': (S(Phase.REPLAY, target=1, step=Step.RETURN), (GoTo(1, W[1]),)),
        'contact': (S(MS, target=1, step=Step.TASK, resume_to=Phase.REPLAY,
                      holds=(CONTACT,)), (MonitoredStop('external force'),)),
        'fault': (S(MS, target=1, step=Step.TASK, resume_to=Phase.STOPPED,
                    holds=(FAULT,)), (MonitoredStop(FAULT[1]),)),
        'fault 2': (S(MS, target=1, step=Step.TASK, resume_to=Phase.STOPPED,
                      holds=(FAULT2,)), (MonitoredStop(FAULT2[1]),)),
    },
    'returning to 0': {
        'reached 0': (S(Phase.REPLAY, target=1), (GoTo(1, W[1]),)),  # then the next one
        '5': (S(Phase.STOPPED, step=Step.RETURN), (SoftStop(),)),
        'contact': (S(MS, step=Step.RETURN, resume_to=Phase.REPLAY,
                      holds=(CONTACT,)), (MonitoredStop('external force'),)),
        'fault': (S(MS, step=Step.RETURN, resume_to=Phase.STOPPED,
                    holds=(FAULT,)), (MonitoredStop(FAULT[1]),)),
        'fault 2': (S(MS, step=Step.RETURN, resume_to=Phase.STOPPED,
                      holds=(FAULT2,)), (MonitoredStop(FAULT2[1]),)),
    },
    'returning to 1 (last)': {
        'reached 1': (S(Phase.DONE), ()),
        '5': (S(Phase.STOPPED, target=1, step=Step.RETURN), (SoftStop(),)),
        'contact': (S(MS, target=1, step=Step.RETURN, resume_to=Phase.REPLAY,
                      holds=(CONTACT,)), (MonitoredStop('external force'),)),
        'fault': (S(MS, target=1, step=Step.RETURN, resume_to=Phase.STOPPED,
                    holds=(FAULT,)), (MonitoredStop(FAULT[1]),)),
        'fault 2': (S(MS, target=1, step=Step.RETURN, resume_to=Phase.STOPPED,
                      holds=(FAULT2,)), (MonitoredStop(FAULT2[1]),)),
    },
    'soft-stopped going to 1': {
        'Y': (S(Phase.REPLAY, target=1), (Resume(),)),
        'contact': (S(MS, target=1, resume_to=Phase.STOPPED,
                      holds=(CONTACT,)), (MonitoredStop('external force'),)),
        'fault': (S(MS, target=1, resume_to=Phase.STOPPED,
                    holds=(FAULT,)), (MonitoredStop(FAULT[1]),)),
        'fault 2': (S(MS, target=1, resume_to=Phase.STOPPED,
                      holds=(FAULT2,)), (MonitoredStop(FAULT2[1]),)),
    },
    'contact stop going to 1': {
        'contact end': (S(Phase.REPLAY, target=1), (Resume(),)),
        '5': (S(MS, target=1, resume_to=Phase.STOPPED, holds=(CONTACT,)), ()),
        'fault': (S(MS, target=1, resume_to=Phase.STOPPED, holds=(CONTACT, FAULT)),
                  (MonitoredStop('external force; no skeleton for 0.5 s'),)),
        'fault 2': (S(MS, target=1, resume_to=Phase.STOPPED, holds=(CONTACT, FAULT2)),
                    (MonitoredStop('external force; gesture node died'),)),
    },
    'fault stop in task 0': {
        'fault cleared': (S(Phase.STOPPED, step=Step.TASK), (SoftStop(),)),
        'contact': (S(MS, step=Step.TASK, resume_to=Phase.STOPPED, holds=(FAULT, CONTACT)),
                    (MonitoredStop('no skeleton for 0.5 s; external force'),)),
        'fault 2': (S(MS, step=Step.TASK, resume_to=Phase.STOPPED, holds=(FAULT, FAULT2)),
                    (MonitoredStop('no skeleton for 0.5 s; gesture node died'),)),
    },
    'fault stop in teach': {
        'fault cleared': (S(Phase.STOPPED, stopped_in=T), (SoftStop(),)),
        'contact': (S(MS, resume_to=Phase.STOPPED, holds=(FAULT, CONTACT),
                      stopped_in=T), (MonitoredStop('no skeleton for 0.5 s; external force'),)),
        'fault 2': (S(MS, resume_to=Phase.STOPPED, holds=(FAULT, FAULT2),
                      stopped_in=T), (MonitoredStop('no skeleton for 0.5 s; gesture node died'),)),
    },
    'soft-stopped in teach': {
        'Y': (S(Phase.TEACH), (Resume(),)),  # the hand guiding again, waypoints kept
        'contact': (S(MS, resume_to=Phase.STOPPED, holds=(CONTACT,),
                      stopped_in=T), (MonitoredStop('external force'),)),
        'fault': (S(MS, resume_to=Phase.STOPPED, holds=(FAULT,),
                    stopped_in=T), (MonitoredStop(FAULT[1]),)),
        'fault 2': (S(MS, resume_to=Phase.STOPPED, holds=(FAULT2,),
                      stopped_in=T), (MonitoredStop(FAULT2[1]),)),
    },
    'contact + fault stop': {
        'contact end': (S(MS, target=1, resume_to=Phase.STOPPED,
                          holds=(FAULT,)), (MonitoredStop(FAULT[1]),)),
        'fault cleared': (S(MS, target=1, resume_to=Phase.STOPPED,
                            holds=(CONTACT,)), (MonitoredStop('external force'),)),
        'fault 2': (S(MS, target=1, resume_to=Phase.STOPPED, holds=(CONTACT, FAULT, FAULT2)),
                    (MonitoredStop('external force; no skeleton for 0.5 s; gesture node died'),)),
    },
    'done': {
        '7': (S(Phase.TEACH, ()), (HandGuiding(True),)),
        'F': (S(Phase.REPLAY), (GoTo(0, W[0]),)),
        '2': (S(Phase.END), (End(),)),
        'fault': (S(MS, resume_to=Phase.DONE, holds=(FAULT,)), (MonitoredStop(FAULT[1]),)),
        'fault 2': (S(MS, resume_to=Phase.DONE, holds=(FAULT2,)), (MonitoredStop(FAULT2[1]),)),
    },
    'end': {},
}


def test_the_table_names_only_known_states_and_events():
  assert set(EXPECTED) == set(STATES)
  for row in EXPECTED.values():
    assert set(row) <= set(EVENTS)


@pytest.mark.parametrize('state_name', list(STATES))
@pytest.mark.parametrize('event_name', list(EVENTS))
def test_transition_table(state_name, event_name):
  state, event = STATES[state_name], EVENTS[event_name]
  new, actions = fsm.transition(state, event, CONFIG)
  expected = EXPECTED[state_name].get(event_name)
  if expected is None:
    assert new == state
    assert len(actions) == 1 and isinstance(actions[0], Ignored), actions
    assert actions[0].event == event
    assert isinstance(actions[0].reason, str) and actions[0].reason
  else:
    assert (new, actions) == expected


def test_ignored_reasons_say_why():
  _, (ignored,) = fsm.transition(STATES['teach, none'], EVENTS['A'], CONFIG)
  assert 'waypoint' in ignored.reason
  _, (ignored,) = fsm.transition(STATES['go to 0'], EVENTS['unknown label'], CONFIG)
  assert "'W'" in ignored.reason and 'unknown' in ignored.reason
  _, (ignored,) = fsm.transition(STATES['go to 0'], EVENTS['reached 1'], CONFIG)
  assert 'stale' in ignored.reason
  _, (ignored,) = fsm.transition(STATES['teach, 2'], EVENTS['L without pose'], CONFIG)
  assert 'pose' in ignored.reason
  _, (ignored,) = fsm.transition(STATES['contact + fault stop'], EVENTS['Y'], CONFIG)
  assert 'external force' in ignored.reason and 'no skeleton' in ignored.reason


def test_a_fault_from_the_same_source_with_a_new_reason_replaces_the_old():
  state = STATES['contact + fault stop']
  new, actions = fsm.transition(state, fsm.Fault('skeleton', 'skeleton node died'), CONFIG)
  assert new.holds == (CONTACT, ('fault:skeleton', 'skeleton node died'))
  assert actions == (MonitoredStop('external force; skeleton node died'),)


def _run(events, state=FsmState(), config=CONFIG):
  """Folds events; returns the final state, the phases visited (no repeats), all actions."""
  phases, actions = [state.phase], []
  for event in events:
    state, out = fsm.transition(state, event, config)
    actions.extend(out)
    if state.phase != phases[-1]:
      phases.append(state.phase)
  return state, phases, actions


def _replay(n):
  events = []
  for i in range(n):
    events += [fsm.WaypointReached(i), fsm.TaskDone(i), fsm.WaypointReached(i)]
  return events


def test_thesis_scenario():
  """The scripted session L, L, A, 5, Y, 7, L, F, 2, with robot events between (5 / Y in replay)."""
  g = fsm.Gesture
  events = ([fsm.Initialized(), g('L', (0.1, 0, 0)),
             g('L',
               (0.2, 0, 0)), g('A')] + _replay(1) + [g('5'), g('Y')] +
            [fsm.WaypointReached(1),
             fsm.TaskDone(1), fsm.WaypointReached(1)] +
            [g('7'), g('L', (0.3, 0, 0)), g('F')] + _replay(1) + [g('2')])
  state, phases, actions = _run(events)
  assert phases == [
      Phase.INIT, Phase.TEACH, Phase.REPLAY, Phase.STOPPED, Phase.REPLAY, Phase.DONE, Phase.TEACH,
      Phase.REPLAY, Phase.DONE, Phase.END
  ]
  assert not [a for a in actions if isinstance(a, Ignored)]
  records = [a for a in actions if isinstance(a, RecordWaypoint)]
  assert records == [
      RecordWaypoint(0, (0.1, 0.0, 0.0)),
      RecordWaypoint(1, (0.2, 0.0, 0.0)),
      RecordWaypoint(0, (0.3, 0.0, 0.0))
  ]
  gotos = [a for a in actions if isinstance(a, GoTo)]
  # Each waypoint twice: going there, and back there after its task.
  assert gotos == [
      GoTo(0, (0.1, 0, 0)),
      GoTo(0, (0.1, 0, 0)),
      GoTo(1, (0.2, 0, 0)),
      GoTo(1, (0.2, 0, 0)),
      GoTo(0, (0.3, 0, 0)),
      GoTo(0, (0.3, 0, 0))
  ]
  assert sum(isinstance(a, ApplyForce) for a in actions) == 3
  assert state.phase is Phase.END and actions[-1] == End()


def test_after_the_task_the_robot_returns_to_its_waypoint_then_visits_the_next():
  """ch. 3.5: "Once the task has been executed, the robot goes back to its waypoint and moves to
  the next ones"; reaching the waypoint on the way back does not start its task again."""
  state, steps = STATES['go to 0'], []
  for event in _replay(2):
    state, actions = fsm.transition(state, event, CONFIG)
    steps.append((state.phase, state.target, state.step, actions))
  assert steps == [
      (Phase.REPLAY, 0, Step.TASK, DOWN_30N_2S),
      (Phase.REPLAY, 0, Step.RETURN, (GoTo(0, W[0]),)),
      (Phase.REPLAY, 1, Step.GO_TO, (GoTo(1, W[1]),)),
      (Phase.REPLAY, 1, Step.TASK, DOWN_30N_2S),
      (Phase.REPLAY, 1, Step.RETURN, (GoTo(1, W[1]),)),
      (Phase.DONE, 0, Step.GO_TO, ()),
  ]
  # The task is not done twice: a second TaskDone on the way back is ignored.
  _, (ignored,) = fsm.transition(S(Phase.REPLAY, step=Step.RETURN), fsm.TaskDone(0), CONFIG)
  assert isinstance(ignored, Ignored)


def test_contact_during_replay_resumes_by_itself_a_fault_needs_resume():
  g = fsm.Gesture
  start = [fsm.Initialized(), g('L', (0.1, 0, 0)), g('A')]
  _, phases, actions = _run(start + [fsm.ContactStart(), fsm.ContactEnd()] + _replay(1))
  assert phases[2:] == [Phase.REPLAY, Phase.MONITORED_STOP, Phase.REPLAY, Phase.DONE]
  assert [a for a in actions if isinstance(a, (MonitoredStop, Resume))
         ] == [MonitoredStop('external force'), Resume()]
  fault = [fsm.Fault('gesture', 'no gesture message for 1.0 s'), fsm.FaultCleared('gesture')]
  state, phases, _ = _run(start + fault)
  assert phases[2:] == [Phase.REPLAY, Phase.MONITORED_STOP, Phase.STOPPED]
  state, _, actions = _run([g('Y')] + _replay(1), state=state)
  assert actions[0] == Resume() and state.phase is Phase.DONE


def test_stop_during_a_contact_stop_keeps_the_robot_stopped_afterwards():
  state, phases, _ = _run(
      [fsm.ContactStart(), fsm.Gesture('5'), fsm.ContactEnd()], state=STATES['go to 0'])
  assert phases == [Phase.REPLAY, Phase.MONITORED_STOP, Phase.STOPPED]


def test_config_maps_labels_to_commands():
  swapped = dict(fsm.THESIS_GESTURES, record='A', replay='L')
  config = fsm.make_config(swapped, task_force_n=10, task_duration_s=1.5, task_axis=(0, 0, -2))
  assert config.commands['A'] == 'record' and config.commands['L'] == 'replay'
  state, actions = fsm.transition(STATES['teach, none'], fsm.Gesture('A', P), config)
  assert actions == (RecordWaypoint(0, P),)
  _, actions = fsm.transition(STATES['go to 0'], EVENTS['reached 0'], config)
  assert actions == (ApplyForce(10.0, 1.5, (0.0, 0.0, -1.0)),)
  assert dict(fsm.make_config().commands) == {
      'L': 'record', 'A': 'replay', '5': 'stop', 'Y': 'resume', '7': 'reteach', 'F': 'repeat',
      '2': 'end'
  }


@pytest.mark.parametrize('change, match', [
    (dict(halt='H'), "unknown command 'halt'"),
    (dict(stop='L'), "label 'L' is given to both 'record' and 'stop'"),
    (dict(end=''), r"gestures\['end'\]"),
    (dict(end=2), r"gestures\['end'\] = 2"),
])
def test_bad_gesture_config_names_the_key(change, match):
  with pytest.raises(ValueError, match=match):
    fsm.make_config(dict(fsm.THESIS_GESTURES, **change))


def test_missing_command_and_bad_task_values_are_named():
  gestures = dict(fsm.THESIS_GESTURES)
  del gestures['resume']
  with pytest.raises(ValueError, match="no label for command 'resume'"):
    fsm.make_config(gestures)
  with pytest.raises(ValueError, match='task_force_n'):
    fsm.make_config(task_force_n=-1)
  with pytest.raises(ValueError, match='task_duration_s'):
    fsm.make_config(task_duration_s=float('nan'))
  with pytest.raises(ValueError, match='task_axis'):
    fsm.make_config(task_axis=(0, 0, 0))
  with pytest.raises(ValueError, match='task_axis'):
    fsm.make_config(task_axis=(0, 1))
