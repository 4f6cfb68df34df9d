"""The scripted person, scene, operator and session checks (runtime.scenario), and debouncing."""

import math

import numpy as np
import pytest

from gesture_jax.runtime import controller, debounce, robot, scenario

SCRIPT = (
    scenario.Beat('L', 'teach', 2.0, 1.0, 1.5, guide_to=(0.5, 0.0, 0.3)),
    scenario.Beat('A', 'teach', 0.5, 1.0, 2.0),
    scenario.Beat(None, 'replay', 1.0, 0.5, 2.0, touch_n=(0.0, 0.0, -20.0)),
    scenario.Beat('2', 'done', 0.0, 1.0, 2.0),
)


def _run(times_phases, script=SCRIPT, start=2.0):
  state, acts = scenario.init_person(start), []
  for t, phase in times_phases:
    state, act = scenario.person_step(state, t, phase, script)
    acts.append(act)
  return state, acts


def test_person_waits_for_the_phase_then_walks_guides_and_signs():
  _, acts = _run([(0.0, 'init'), (5.0, 'init'), (10.0, 'teach'), (11.0, 'teach'), (11.6, 'teach'),
                  (12.0, 'teach'), (12.99, 'teach'), (13.0, 'teach')])
  # Waiting in INIT: idle at the start distance, no guiding.
  assert acts[0] == scenario.Act('None', 2.0, 0)
  assert acts[1] == scenario.Act('None', 2.0, 0)
  # The beat starts at t = 10 (teach seen): walking 2.0 -> 1.5 over the 2 s delay
  # (smoothstep: halfway at u = 0.5), guiding until 0.5 s before the sign.
  assert acts[2].distance_m == pytest.approx(2.0) and acts[2].guide_to == (0.5, 0.0, 0.3)
  assert acts[3].distance_m == pytest.approx(1.75) and acts[3].guide_to == (0.5, 0.0, 0.3)
  assert acts[4].guide_to is None and acts[4].label == 'None'
  assert acts[5] == scenario.Act('L', 1.5, 0)
  assert acts[6].label == 'L'
  # At 13.0 beat 0 is over; beat 1 (wait teach) starts at once: idle during its delay.
  assert acts[7].beat == 1 and acts[7].label == 'None'


def test_person_touch_and_script_end():
  seq = [(0.0, 'teach'), (3.0, 'teach'), (3.5, 'teach'), (4.0, 'teach'), (4.5, 'replay'),
         (5.6, 'replay'), (6.2, 'replay'), (7.0, 'done'), (8.5, 'done'), (20.0, 'end')]
  state, acts = _run(seq)
  assert [a.beat for a in acts] == [0, 1, 1, 1, 2, 2, 3, 3, 4, 4]
  assert acts[3].label == 'A'  # 3.0 + 0.5 delay
  assert acts[4].touch_n is None  # replay seen at 4.5: the touch comes 1 s later
  assert acts[5].touch_n == (0.0, 0.0, -20.0) and acts[5].label == 'None'
  assert acts[6].touch_n is None  # 0.5 s touch over at 6.0
  assert acts[7].label == '2'  # no delay
  assert state.beat == len(SCRIPT) and acts[-1].label == 'None'


def test_person_reflex_resumes_an_unexpected_soft_stop():
  script = (scenario.Beat('2', 'done', 0.0, 1.0, 2.0),)
  _, acts = _run([(0.0, 'stopped'), (0.9, 'stopped'), (1.0, 'stopped'), (1.5, 'stopped'),
                  (2.0, 'stopped'), (2.1, 'replay')], script)
  assert [a.label for a in acts] == ['None', 'None', 'Y', 'Y', 'None', 'None']
  assert acts[2].reflex and not acts[0].reflex
  # A beat that expects STOPPED shows its own sign, not the reflex.
  script = (scenario.Beat('Y', 'stopped', 1.5, 1.0, 2.0),)
  _, acts = _run([(0.0, 'stopped'), (1.2, 'stopped'), (1.6, 'stopped')], script)
  assert [a.label for a in acts] == ['None', 'None', 'Y'] and not acts[2].reflex


def test_session_script_is_valid_and_check_script_names_errors():
  assert scenario.check_script(scenario.SESSION) == scenario.SESSION
  labels = [b.label for b in scenario.SESSION if b.label]
  assert labels == ['L', 'L', 'A', '5', 'Y', '7', 'L', 'F', '2']
  with pytest.raises(ValueError, match='beat 0: label'):
    scenario.check_script([scenario.Beat('Q', 'teach', 0, 1, 1.5)])
  with pytest.raises(ValueError, match='beat 0: wait'):
    scenario.check_script([scenario.Beat('L', 'running', 0, 1, 1.5)])
  with pytest.raises(ValueError, match='distance_m'):
    scenario.check_script([dict(label='L', wait='teach', delay_s=0, hold_s=1, distance_m=5.0)])
  with pytest.raises(ValueError, match='hold_s'):
    scenario.check_script([scenario.Beat('L', 'teach', 0, math.nan, 1.5)])
  with pytest.raises(ValueError, match='a label, a touch'):
    scenario.check_script([scenario.Beat(None, 'teach', 0, 1, 1.5)])


def test_operator_force_spring_clip_and_touch():
  act = scenario.Act('None', 2.0, 0, guide_to=(0.5, 0.0, 0.3))
  np.testing.assert_allclose(scenario.operator_force(act, (0.45, 0.0, 0.3)), [10.0, 0, 0])
  far = scenario.operator_force(act, (0.0, 0.0, 0.3))  # 100 N spring, clipped
  np.testing.assert_allclose(far, [scenario.GUIDE_MAX_FORCE, 0, 0])
  touch = scenario.Act('None', 2.0, 0, touch_n=(0.0, 0.0, -20.0))
  np.testing.assert_allclose(scenario.operator_force(touch, (0, 0, 0)), [0, 0, -20.0])
  np.testing.assert_allclose(scenario.operator_force(scenario.Act('L', 2.0, 0), (0, 0, 0)), 0)


def test_scenario_arm_adds_the_contact():
  arm = scenario.ScenarioArm()
  np.testing.assert_allclose(arm.read_pose(), scenario.ROBOT_START, atol=1e-7)
  arm.set_contact((1.0, 2.0, 3.0))
  np.testing.assert_allclose(arm.read_external_force(), [1.0, 2.0, 3.0])


def test_scene_renders_the_distance_and_the_misdetections():
  clean = scenario.SyntheticScene(seed=3, false_positive_rate=0.0, flip_rate=0.0, lost_rate=0.0)
  rgb, depth, truth = clean.render(0, scenario.Act('L', 1.3, 0))
  assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8
  assert depth.shape == (240, 320) and depth.dtype == np.float32
  assert np.isnan(depth).any() and np.nanmax(depth) < 4.5  # metres, invalid = NaN
  assert truth.label == 'L' and not truth.lost and not truth.false_positive
  wrist = truth.body[4, :2].round().astype(int)  # RWrist: the signing hand's
  patch = depth[wrist[1] - 2:wrist[1] + 3, wrist[0] - 2:wrist[0] + 3]
  assert np.nanmedian(patch) == pytest.approx(1.3, abs=0.1)
  # Misdetections: a pure function of (seed, seq) over a sequence; never two in a row.
  labels = []
  scene = scenario.SyntheticScene(seed=3, false_positive_rate=0.3, flip_rate=0.3, lost_rate=0.2)
  again = scenario.SyntheticScene(seed=3, false_positive_rate=0.3, flip_rate=0.3, lost_rate=0.2)
  for seq in range(60):
    act = scenario.Act('None' if seq < 30 else 'L', 1.5, 0)
    a, b = scene._misdetection(seq, act.label), again._misdetection(seq, act.label)
    assert a == b
    labels.append(a)
  flagged = [i for i, (_, fp, _) in enumerate(labels) if fp]
  assert flagged and all(j - i > 1 for i, j in zip(flagged, flagged[1:]))
  for i, (label, fp, _) in enumerate(labels):
    intended = 'None' if i < 30 else 'L'
    assert (label != intended) == fp
  assert 0 < sum(lost for _, _, lost in labels) < 60
  # A lost frame has an all-zero skeleton.
  for seq in range(60):
    if labels[seq][2]:
      scene._previous_misdetected = -1
      _, _, truth = scene.render(seq, scenario.Act('None', 1.5, 0))
      assert truth.lost and not truth.body.any()
      break


def test_scene_rejects_bad_rates():
  with pytest.raises(ValueError, match='lost_rate'):
    scenario.SyntheticScene(lost_rate=0.7)


def _log(speed, limit, command=None, phases=('init', 'teach'), actions=(), truth=(),
         activations=()):
  n = len(speed)
  return {
      'control': {
          't': [0.005 * i for i in range(n)], 'robot_t': [0.005 * i for i in range(n)],
          'speed': list(speed), 'command_speed': list(command if command is not None else speed),
          'limit': list(limit), 'phase': [phases[-1]] * n
      }, 'transitions': [{'t': 0.0, 'from': a, 'to': b} for a, b in zip(phases, phases[1:])],
      'actions': list(actions), 'truth': list(truth), 'activations': list(activations)
  }


def test_check_session_passes_a_good_log_and_names_each_failure():
  arm = robot.ArmConfig()
  truth = [{'seq': s, 'label': 'L' if 10 <= s < 20 else 'None', 'false_positive': s == 5}
           for s in range(30)]
  actions = [{'t': 0.0, 'action': 'RecordWaypoint',
              'index': 0}, {'t': 0.0, 'action': 'RecordWaypoint', 'index': 1},
             {'t': 0.01, 'action': 'RecordWaypoint', 'index': 0}, {'t': 0.02, 'action': 'SoftStop'}]
  speed = [0.1, 0.1, 0.1, 0.1, 0.05, 0.0005, 0.0, 0.0]
  limit = [0.3] * 8
  good = _log(speed, limit, phases=('init', 'teach', 'end'), actions=actions, truth=truth,
              activations=[{'seq': 14, 'label': 'L'}])
  checks = scenario.check_session(good, stop_time_s=0.05, arm=arm,
                                  expected_phases=('init', 'teach', 'end'))
  assert all(ok for ok, _ in checks.values()), checks
  # SoftStop at t = 0.02 (period 4, speed 0.05); below 1e-3 m/s at period 5.
  assert checks['stop_time'][1].startswith('stopped [0.005')
  # A single-frame activation (seq 5 is a one-frame false positive).
  bad = dict(good, activations=[{'seq': 5, 'label': 'A'}])
  assert not scenario.check_session(bad, stop_time_s=0.05, arm=arm)['no_single_frame_activation'][0]
  # Commanded above the limit in the replay.
  replay = ('init', 'replay')
  over = _log(speed, limit, command=[0.31] + speed[1:], phases=replay, actions=actions, truth=truth)
  assert not scenario.check_session(over, stop_time_s=0.05, arm=arm)['speed_within_limit'][0]
  # In hand guiding the velocity follows the force (ch. 3.5): exempt, unless
  # the controller scaled hand guiding too (ssm_in_teach).
  guided = _log(speed, limit, command=[0.31] + speed[1:], actions=actions, truth=truth)
  assert scenario.check_session(guided, stop_time_s=0.05, arm=arm)['speed_within_limit'][0]
  assert not scenario.check_session(guided, stop_time_s=0.05, arm=arm,
                                    ssm_in_teach=True)['speed_within_limit'][0]
  # Measured above the limit long after it dropped.
  slow_limit = [0.3, 0.3] + [0.02] * 200
  slow = _log([0.1] * 202, slow_limit, command=[0.0] * 202, phases=replay, actions=actions,
              truth=truth)
  assert not scenario.check_session(slow, stop_time_s=0.05, arm=arm)['speed_within_limit'][0]
  # The simulated arm slowing down to a dropped limit, at its own lag: within the allowance all
  # the way down to the check's tolerance (its excess decays for longer than the stop to 1e-3).
  commands = np.zeros((300, 3), np.float32)
  commands[:100, 0], commands[100:, 0] = 0.3, 0.02
  states = robot.simulate(robot.init_arm(), commands, arm)
  lagging = np.linalg.norm(np.asarray(states.velocity, np.float64), axis=-1)
  assert lagging[100 + round(robot.stopping_time(0.3, arm) / arm.period_s)] - 0.02 > 1e-5
  decel = _log(lagging, [0.3] * 100 + [0.02] * 200, command=np.linalg.norm(commands, axis=-1),
               phases=replay, actions=actions, truth=truth)
  assert scenario.check_session(decel, stop_time_s=0.05, arm=arm)['speed_within_limit'][0]
  # Too slow a stop, wrong phases, wrong waypoints, not ended.
  late = scenario.check_session(good, stop_time_s=0.004, arm=arm)
  assert not late['stop_time'][0] and not late['phases'][0] and late['waypoints'][0]
  assert not scenario.check_session(dict(good, actions=actions[:1]), stop_time_s=0.05,
                                    arm=arm)['waypoints'][0]
  ended = _log(speed, limit, phases=('init', 'teach'), actions=actions, truth=truth)
  assert not scenario.check_session(ended, stop_time_s=0.05, arm=arm)['ends_in_end'][0]


def test_debounce_rules():
  s = debounce.init()
  s, ok = debounce.debounce(s, 'L', 1.0)
  assert ok
  s, ok = debounce.debounce(s, 'L', 1.5)  # the same hold, split by one bad frame
  assert not ok
  s, ok = debounce.debounce(s, 'A', 1.6)  # another label: accepted
  assert ok
  s, ok = debounce.debounce(s, 'A', 1.7)
  assert not ok
  s, ok = debounce.debounce(s, 'None', 1.8)  # the hand relaxed: re-armed
  assert ok
  s, ok = debounce.debounce(s, 'A', 1.9)
  assert ok
  s, ok = debounce.debounce(s, 'A', 1.9 + debounce.REARM_S)  # or after rearm_s
  assert ok


def test_robot_box_projection_by_hand():
  camera = {
      'width': 320, 'height': 240, 'focal_px': 336.0, 'base_in_camera': [-0.3, 0.5, 0.9],
      'robot_size_m': 0.15
  }
  box, z = controller.robot_box((0.45, 0.0, 0.4), camera)
  # Camera frame: (-y - 0.3, -z + 0.5, x + 0.9) = (-0.3, 0.1, 1.35).
  assert z == pytest.approx(1.35)
  u, v, half = 160 + 336 * -0.3 / 1.35, 120 + 336 * 0.1 / 1.35, 0.5 * 336 * 0.15 / 1.35
  np.testing.assert_allclose(box, (u - half, v - half, u + half, v + half))
  _, z = controller.robot_box((-1.0, 0.0, 0.0), camera)  # behind the camera
  assert z == math.inf
