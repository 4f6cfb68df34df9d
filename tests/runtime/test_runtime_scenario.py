"""The scripted session through every process, and a skeleton node killed mid-session (issue 14).

Each test runs the four nodes as separate processes (about 40 s of real time
for the session of ch. 3.5) and checks the session log the controller wrote.
"""

import json
import os
import signal
import time

import numpy as np
import pytest

from gesture_jax import config as config_lib
from gesture_jax.cli import runtime as runtime_cli
from gesture_jax.runtime import robot, scenario, supervisor

pytestmark = pytest.mark.slow


def _config(run_dir, *overrides):
  cfg = config_lib.load_config('runtime:scenario', list(overrides))
  cfg.run_dir = str(run_dir)
  return cfg.to_dict()


def _controller_phase(run_dir):
  try:
    with open(os.path.join(run_dir, 'nodes', 'controller.json')) as f:
      return json.load(f).get('phase')
  except (OSError, ValueError):
    return None


def test_scenario_end_to_end(tmp_path):
  config = _config(tmp_path / 'run')
  result = supervisor.up(config)
  assert result['controller_exit'] == 0 and result['stopped_by'] == 'controller'
  assert result['restarts'] == {'source': 0, 'skeleton': 0, 'gesture': 0, 'controller': 0}
  report = runtime_cli.finish_scenario(config)
  checks = report['checks']
  # The acceptance list, each from the controller's own log.
  assert checks['phases'][0], checks['phases']
  assert checks['phases'][1] == list(scenario.SESSION_PHASES)
  assert checks['waypoints'] == (True, [2, 1])
  assert checks['no_single_frame_activation'][0], checks['no_single_frame_activation']
  assert checks['speed_within_limit'][0], checks['speed_within_limit']
  assert checks['stop_time'][0], checks['stop_time']
  assert checks['ends_in_end'][0], checks['ends_in_end']
  log = json.load(open(report['log']))
  # Misdetections were really injected and some really activated nothing:
  # more single-frame signs than the activations they could have caused.
  false_positives = [r for r in log['truth'] if r['false_positive']]
  assert len(false_positives) >= 5
  activated = [a['label'] for a in log['activations'] if a['command'] is not None]
  assert activated == ['L', 'L', 'A', '5', 'Y', '7', 'L', 'F', '2']
  # The separate processes: four pids, none of them this one.
  pids = [n['pids'][0] for n in result['nodes'].values()]
  assert len(set(pids)) == 4 and os.getpid() not in pids
  # The contact stop of the script, and the speed never above the limit
  # of the distance measured at that period, but in hand guiding, where the
  # velocity follows the force (ch. 3.5).
  control = log['control']
  speed, limit = np.asarray(control['command_speed']), np.asarray(control['limit'])
  phase = np.asarray(control['phase'])
  assert np.all(speed[phase != 'teach'] <= limit[phase != 'teach'] + 1e-6)
  assert 'monitored_stop' in control['phase']
  # Each waypoint's task pressed on the simulated surface, and the arm went
  # back to the waypoint after it (ch. 3.5): two GoTo actions per waypoint.
  gotos = [(a['index'], tuple(a['pose'])) for a in log['actions'] if a['action'] == 'GoTo']
  assert len(gotos) == 2 * sum(checks['waypoints'][1])
  assert gotos[0::2] == gotos[1::2]
  force = np.asarray(control['force'])
  assert 25.0 < force[phase == 'replay'].max() < 40.0
  assert os.path.getsize(report['timeline']) > 10_000


def test_killed_skeleton_node_stops_the_robot_and_the_session_resumes(tmp_path):
  run_dir = tmp_path / 'run'
  config = _config(run_dir)
  # A shorter session: one waypoint, replay (the kill), Resume after the
  # fault stop, End.
  config['scene']['script'] = [
      scenario.Beat('L', 'teach', 2.5, 1.0, 1.8, guide_to=(0.60, 0.15, 0.35))._asdict(),
      scenario.Beat('A', 'teach', 0.5, 1.0, 2.0)._asdict(),
      scenario.Beat('Y', 'stopped', 1.0, 1.0, 2.0)._asdict(),
      scenario.Beat('2', 'done', 0.5, 1.0, 2.0)._asdict(),
  ]
  killed = {}

  def on_tick(pids):
    if 'at' not in killed and _controller_phase(run_dir) == 'replay' and pids['skeleton']:
      os.kill(pids['skeleton'], signal.SIGKILL)
      killed['at'], killed['pid'] = time.time(), pids['skeleton']

  result = supervisor.up(config, on_tick=on_tick)
  assert 'at' in killed
  assert result['controller_exit'] == 0
  assert result['restarts']['skeleton'] == 1
  assert result['nodes']['skeleton']['exits'][0] == -signal.SIGKILL
  log = json.load(open(run_dir / 'session.json'))
  kill_t = killed['at'] - log['t0']
  # The monitored stop: the first transition after the kill, within the
  # skeleton timeout (0.5 s) plus the supervisor's poll and CI slack.
  after = [tr for tr in log['transitions'] if tr['t'] >= kill_t]
  print(f'kill at {kill_t:.2f} s; then ' +
        ', '.join(f"{tr['to']} at +{tr['t'] - kill_t:.2f} s" for tr in after))
  assert after[0]['to'] == 'monitored_stop'
  assert after[0]['t'] - kill_t <= config['controller']['skeleton_timeout_s'] + 0.5
  faults = [f for f in log['faults'] if f['t'] >= kill_t]
  reasons = ' / '.join(f['reason'] for f in faults)
  assert 'skeleton died' in reasons or 'no skeleton message' in reasons
  assert all(f['cleared_t'] is not None for f in log['faults'])
  # The arm is at rest within its stopping time of the monitored stop.
  t = np.asarray(log['control']['t'])
  speed = np.asarray(log['control']['speed'])
  start = int(np.searchsorted(t, after[0]['t']))
  stopped = np.flatnonzero(speed[start:] < robot.STOPPED_SPEED)
  arm = robot.ArmConfig(**config['controller']['arm'])
  robot_t = np.asarray(log['control']['robot_t'])
  assert len(stopped)
  assert robot_t[start + stopped[0]] - robot_t[start] <= robot.stopping_time(0.3, arm) + 0.01
  # Restarted, the fault clears into a soft stop (the operator restarts the
  # motion: the person's Y), and the session goes on to END with its waypoints.
  assert after[1]['from'] == 'monitored_stop' and after[1]['to'] == 'stopped'
  phases = scenario.collapse([tr['to'] for tr in log['transitions']])
  assert phases[-3:] == ['replay', 'done', 'end']
  assert scenario.waypoint_runs(log['actions']) == [1]
