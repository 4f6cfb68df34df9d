"""Data-parallel training over 8 CPU devices matches 1 device (SPEC 8)."""

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_eight_devices_match_one_device():
  env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
  proc = subprocess.run([sys.executable, '-m', 'tests.train.sharding_check'], cwd=ROOT, env=env,
                        capture_output=True, text=True, timeout=600)
  assert proc.returncode == 0, proc.stderr[-3000:]
  line = [out for out in proc.stdout.splitlines() if out.startswith('RESULT ')][-1]
  r = json.loads(line[len('RESULT '):])
  assert r['devices'] == 8 and r['state_devices'] == 8 and r['loop_devices'] == 8
  # Same math, different reduction order across shards: float tolerance only.
  assert r['step_params'] < 1e-5, r
  assert r['step_stats'] < 1e-5, r
  assert r['step_loss'] < 1e-5, r
  assert r['loop_test_loss'] < 1e-3, r
  assert r['loop_test_acc'] <= 1 / 32 + 1e-9, r
