"""The controller's control period (runtime.controller) closed on the simulated arm (ch. 3.5).

Each test runs the controller loop's own pieces period by period, as
``controller.run`` calls them (``robot_step``, ``step_fsm``,
``motion_velocity``, ``safety.separation_monitor``, ``applied_scaling``),
against ``robot.SimulatedArm`` with a work surface, without the sockets.
"""

import numpy as np
import pytest

from gesture_jax.runtime import controller, fsm, robot, safety

PERIOD = robot.PERIOD_S
TOLERANCE = 0.005  # controller.arrive_tolerance_m
THRESHOLD = 8.0  # controller.contact_threshold_n
SURFACE = (0.28, 3000.0)  # z (m), N/m: 30 N at 1 cm deep
WAYPOINTS = ((0.60, 0.15, 0.31), (0.45, -0.20, 0.30))
START = (0.45, 0.0, 0.40)
FSM_CONFIG = fsm.make_config()
H, W = 24, 32


def _person_at(distance_m):
  """One confidently seen joint at ``distance_m``, nothing of the robot in view."""
  keypoints = np.zeros((25, 3), np.float32)
  keypoints[4] = (10.0, 10.0, 0.9)
  depth = np.full(25, np.nan, np.float32)
  depth[4] = distance_m
  return keypoints, depth, np.full((H, W), np.inf, np.float32)


def _session(state, motion, seconds, *, distance_m=2.0, config=controller.MotionConfig(), push=None,
             arm=None):
  """Runs the loop; returns the arm and one row per period (t, state, pose, force, command...)."""
  arm = arm or robot.SimulatedArm(position=START, surface=SURFACE)
  keypoints, depth, robot_depth = _person_at(distance_m)
  monitor = safety.separation_monitor
  contact, rows = False, []
  for i in range(int(round(seconds / PERIOD))):
    pose = arm.read_pose().astype(np.float64)
    force = arm.read_external_force() + (push(i * PERIOD) if push else 0.0)
    state, motion, contact, steps = controller.robot_step(state, motion, contact, pose, force,
                                                          fsm_config=FSM_CONFIG, motion_cfg=config,
                                                          period_s=PERIOD, tolerance_m=TOLERANCE,
                                                          threshold_n=THRESHOLD)
    velocity = controller.motion_velocity(motion, state.phase, pose, force, config)
    out = monitor(keypoints, depth, robot_depth, velocity.astype(np.float32), safety.SafetyConfig())
    scaling = controller.applied_scaling(float(out.scaling), motion, state.phase, config)
    arm.send_velocity(velocity * scaling)
    rows.append({
        't': i * PERIOD, 'state': state, 'steps': steps, 'pose': pose, 'force': force,
        'touch': controller.contact_force(force, motion, config), 'command': velocity * scaling,
        'limit': float(out.limit), 'speed': float(np.linalg.norm(arm.read_velocity()))
    })
    if state.phase is fsm.Phase.DONE:
      break
  return arm, rows


def _replay_started():
  """TEACH with the two waypoints, then Replay (A): the state and motion the loop starts from."""
  state = fsm.FsmState(fsm.Phase.TEACH, WAYPOINTS)
  motion = controller.Motion(guiding=True)
  return controller.step_fsm(state, motion, fsm.Gesture('A'), FSM_CONFIG)[:2]


def _events(rows):
  return [(row['t'], event, after) for row in rows for _, event, after, _ in row['steps']]


def test_after_the_force_task_the_arm_returns_to_its_waypoint_then_visits_the_next():
  """ch. 3.5: at each waypoint, 30 N for 2 s downwards; "once the task has been executed, the
  robot goes back to its waypoint and moves to the next ones"."""
  state, motion = _replay_started()
  _, rows = _session(state, motion, 30.0)
  events = _events(rows)
  kinds = [(type(e).__name__, getattr(e, 'index', None), a.step.value) for _, e, a in events]
  assert kinds == [
      ('WaypointReached', 0, 'task'),
      ('TaskDone', 0, 'return'),
      ('WaypointReached', 0, 'go_to'),  # back at waypoint 0: on to waypoint 1
      ('WaypointReached', 1, 'task'),
      ('TaskDone', 1, 'return'),
      ('WaypointReached', 1, 'go_to'),
  ]
  assert rows[-1]['state'].phase is fsm.Phase.DONE
  t = np.array([row['t'] for row in rows])
  pose = np.array([row['pose'] for row in rows])
  for k, index in ((0, 0), (3, 1)):
    (t_task, _, _), (t_done, _, _), (t_back, _, _) = events[k:k + 3]
    # The task lasts its 2 s (to the period).
    assert t_done - t_task == pytest.approx(FSM_CONFIG.task_duration_s, abs=1.5 * PERIOD)
    during = (t >= t_task) & (t <= t_done)
    # It pressed down onto the surface, 1 cm deep at 30 N, off the waypoint.
    lowest = pose[during, 2].min()
    assert WAYPOINTS[index][2] - lowest > 0.025
    assert lowest == pytest.approx(SURFACE[0] - 0.01, abs=0.002)
    end_force = rows[int(np.flatnonzero(t <= t_done)[-1])]['force']
    assert end_force[2] == pytest.approx(FSM_CONFIG.task_force_n, abs=1.0)
    # The task's own reaction is no contact, nor is it on the way back up
    # (a monitored stop would follow, and hold while the arm presses).
    after = (t >= t_task) & (t <= t_back)
    assert max(row['touch'] for row, d in zip(rows, after) if d) < THRESHOLD / 2
    # Back at the waypoint within the tolerance, before moving on.
    at_back = int(np.flatnonzero(t <= t_back)[-1])
    assert np.linalg.norm(pose[at_back] - WAYPOINTS[index]) < TOLERANCE
  # Between the first return and the second waypoint the arm leaves waypoint 0
  # for waypoint 1 (it visits the next one, not the same one again).
  t_back0, t_at1 = events[2][0], events[3][0]
  assert t_at1 - t_back0 > 0.2
  assert np.linalg.norm(pose[np.flatnonzero(t <= t_at1)[-1]] - WAYPOINTS[1]) < TOLERANCE


@pytest.mark.parametrize('distance_m, limit', [(1.0, 0.02), (1.5, 0.16), (2.0, 0.3)])
def test_speed_and_separation_monitoring_limits_the_replay(distance_m, limit):
  """ch. 3.5: during the replay the velocity limit follows the closest body part, 0.02 m/s at the
  near distance to 0.3 m/s at the far one; the go-to moves run at the limit, the task within it."""
  state, motion = _replay_started()
  _, rows = _session(state, motion, 3.0, distance_m=distance_m)
  replay = [row for row in rows if row['state'].phase is fsm.Phase.REPLAY]
  command = np.array([np.linalg.norm(row['command']) for row in replay])
  assert all(row['limit'] == pytest.approx(limit, rel=1e-5) for row in replay)
  assert command.max() <= limit + 1e-6
  # The far waypoint is 0.2 m away: the command sits at the limit until near it.
  assert command.max() == pytest.approx(limit, rel=1e-3)
  speed = np.array([row['speed'] for row in replay])
  assert speed.max() <= limit + 1e-6


def _guided(config, distance_m=1.0, seconds=1.0):
  """Hand guiding with a person near the robot (1 m: the near limit, 0.02 m/s), pulling 20 N."""
  state = fsm.FsmState(fsm.Phase.TEACH)
  motion = controller.Motion(guiding=True)
  arm = robot.SimulatedArm(position=START, forces=[(0.0, 100.0, (20.0, 0.0, 0.0))])
  return _session(state, motion, seconds, distance_m=distance_m, config=config, arm=arm)[1]


def test_in_teach_the_velocity_follows_the_force_by_default():
  """ch. 3.5, Fig. 3.15: "through the Teach phase ... the velocity simply follows the force"."""
  rows = _guided(controller.MotionConfig())
  assert all(row['limit'] == pytest.approx(0.02) for row in rows)
  # admittance 0.01 m/s/N x 20 N = 0.2 m/s, ten times the near limit.
  np.testing.assert_allclose([row['command'] for row in rows], [[0.2, 0.0, 0.0]] * len(rows),
                             atol=1e-7)
  assert rows[-1]['speed'] == pytest.approx(0.2, rel=1e-3)


def test_after_a_fault_in_teach_hand_guiding_waits_for_resume():
  """The README's rule for every fault: soft-stopped once it clears, until Resume (Y)."""
  state, motion = fsm.FsmState(fsm.Phase.TEACH), controller.Motion(guiding=True)
  for event in (fsm.Fault('skeleton', 'no skeleton for 0.5 s'), fsm.FaultCleared('skeleton')):
    state, motion = controller.step_fsm(state, motion, event, FSM_CONFIG)[:2]
  assert state.phase is fsm.Phase.STOPPED
  pull = [(0.0, 100.0, (20.0, 0.0, 0.0))]
  arm = robot.SimulatedArm(position=START, forces=pull)
  _, rows = _session(state, motion, 0.5, config=controller.MotionConfig(), arm=arm)
  assert all(not row['command'].any() for row in rows) and rows[-1]['speed'] == 0.0
  state, motion = controller.step_fsm(state, motion, fsm.Gesture('Y'), FSM_CONFIG)[:2]
  assert state.phase is fsm.Phase.TEACH
  _, rows = _session(state, motion, 0.5, config=controller.MotionConfig(), arm=arm)
  np.testing.assert_allclose(rows[-1]['command'], [0.2, 0.0, 0.0], atol=1e-7)


def test_the_strict_option_scales_hand_guiding_by_separation_monitoring():
  rows = _guided(controller.MotionConfig(ssm_in_teach=True))
  np.testing.assert_allclose([np.linalg.norm(row['command']) for row in rows], 0.02, rtol=1e-5)
  assert rows[-1]['speed'] == pytest.approx(0.02, rel=1e-3)
  # Far away the limit (0.3 m/s) is above the guided 0.2 m/s: nothing to scale.
  far = _guided(controller.MotionConfig(ssm_in_teach=True), distance_m=2.0)
  assert far[-1]['speed'] == pytest.approx(0.2, rel=1e-3)


def test_a_push_during_the_task_is_a_contact_the_task_reaction_is_not():
  force_n, axis = 30.0, np.array(fsm.TASK_AXIS)
  config = controller.MotionConfig()
  task = controller.Motion(goal=('task', 0), pressing=True)
  goto = controller.Motion(goal=('goto', 0, np.zeros(3)))
  reaction = np.array([0.0, 0.0, 30.0])  # the surface pushing back at the task's force
  assert controller.contact_force(reaction, task, config) == pytest.approx(0.0)
  assert controller.contact_force(reaction, goto, config) == pytest.approx(30.0)
  # A lateral push of 10 N during the task; a reaction 10 N beyond the task's force; a pull.
  assert controller.contact_force(reaction + [10.0, 0, 0], task, config) == pytest.approx(10.0)
  assert controller.contact_force([0, 0, 40.0], task, config) == pytest.approx(10.0)
  assert controller.contact_force([0, 0, -12.0], task, config) == pytest.approx(12.0)
  assert controller.task_reaction(reaction, axis) == pytest.approx(force_n)
  # The regulation: no reaction yet -> task_admittance x 30 N downwards; at 30 N -> still.
  np.testing.assert_allclose(
      controller.motion_velocity(task, fsm.Phase.REPLAY, np.zeros(3), np.zeros(3), config),
      [0.0, 0.0, -0.06])
  np.testing.assert_allclose(
      controller.motion_velocity(task, fsm.Phase.REPLAY, np.zeros(3), reaction, config), 0.0)
  # Stopped, nothing moves.
  stopped = task._replace(stopped=True)
  np.testing.assert_allclose(
      controller.motion_velocity(stopped, fsm.Phase.REPLAY, np.zeros(3), np.zeros(3), config), 0.0)


def test_a_lateral_push_during_the_task_gives_a_monitored_stop():
  state, motion = _replay_started()
  push = lambda t: np.array([15.0, 0.0, 0.0]) if 3.0 <= t < 3.5 else 0.0
  # At 2 m the first waypoint is reached after ~1.2 s; the push comes during its task.
  _, rows = _session(state, motion, 6.0, push=push)
  events = [(t, type(e).__name__, a.phase.value) for t, e, a in _events(rows)]
  names = [name for _, name, _ in events]
  assert names[:3] == ['WaypointReached', 'ContactStart', 'ContactEnd']
  assert events[1][2] == 'monitored_stop' and events[2][2] == 'replay'
  assert events[1][0] == pytest.approx(3.0, abs=2 * PERIOD)


def test_motion_config_names_a_bad_key():
  with pytest.raises(ValueError, match='controller.task_admittance'):
    controller.motion_config({'task_admittance': -1.0}, FSM_CONFIG)
  with pytest.raises(ValueError, match='controller.ssm_in_teach'):
    controller.motion_config({'ssm_in_teach': 'yes'}, FSM_CONFIG)
  config = controller.motion_config({'admittance': 0.02, 'ssm_in_teach': True}, FSM_CONFIG)
  assert config.admittance == 0.02 and config.ssm_in_teach and config.task_force_n == 30.0


def test_a_push_along_the_task_axis_released_mid_task_ends_its_monitored_stop():
  """A hand pressing the tool down during the task hides in the task's force: the regulation
  presses deeper to keep 30 N on the sensor. When the hand lets go, the surface pushes back
  beyond the task's force, a contact, and the monitored stop must not clamp there for good: the
  arm eases off along the axis until the excess is gone, then the task goes on."""
  state, motion = _replay_started()
  push = lambda t: np.array([0.0, 0.0, -20.0]) if 3.5 <= t < 3.9 else 0.0
  _, rows = _session(state, motion, 12.0, push=push)
  events = [(t, type(e).__name__, a.phase.value) for t, e, a in _events(rows)]
  names = [name for _, name, _ in events]
  assert names[:4] == ['WaypointReached', 'ContactStart', 'ContactEnd', 'TaskDone'], events
  (_, _, _), (t_start, _, held), (t_end, _, back), _ = events[:4]
  assert held == 'monitored_stop' and back == 'replay'
  assert t_start == pytest.approx(3.9, abs=2 * PERIOD)  # when the hand let go
  assert t_end - t_start < 1.0
  t = np.array([row['t'] for row in rows])
  during = (t >= t_start) & (t < t_end)
  # The hold only eases the press: along the axis, upwards, within the limit.
  command = np.array([row['command'] for row in rows])[during]
  assert np.all(command[:, :2] == 0.0) and np.all(command[:, 2] >= 0.0) and command[:, 2].max() > 0
  assert all(row['speed'] <= row['limit'] + 1e-6 for row, d in zip(rows, during) if d)
  # The excess went: at the contact's end the reaction is back near the task's force.
  force = np.array([row['force'] for row in rows])
  assert force[np.flatnonzero(t <= t_end)[-1], 2] < FSM_CONFIG.task_force_n + THRESHOLD / 2
  assert rows[-1]['state'].phase is fsm.Phase.DONE
