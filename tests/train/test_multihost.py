"""Two processes on JAX's distributed runtime train as one process with all the devices (SPEC 8).

The test starts ``tests/train/multihost_check.py`` in subprocesses: one
process with 8 forced CPU devices, or two with 4 each and a localhost
coordinator (gloo collectives). The static and dynamic experiments:
test_multihost_static.py and test_multihost_dynamic.py.
"""

import json
import signal
import subprocess
import time

import pytest

from tests.train import multihost

pytestmark = pytest.mark.slow
TIMEOUT_S = multihost.TIMEOUT_S


def _start(args, log_path, **env):
  return multihost.start(['-m', 'tests.train.multihost_check', *args], log_path, **env)


def _result(log_path):
  with open(log_path) as f:
    text = f.read()
  lines = [line for line in text.splitlines() if 'RESULT ' in line]
  assert lines, text[-3000:]
  line = lines[-1]
  return json.loads(line[line.index('RESULT ') + len('RESULT '):])


def _single(tmp_path):
  log = tmp_path / 'single.log'
  proc = _start(['single', str(tmp_path / 'single')], log)
  assert proc.wait(TIMEOUT_S) == 0, log.read_text()[-3000:]
  return _result(log)


def _pair(tmp_path, name, **env):
  port = str(multihost.port())
  logs = [tmp_path / f'{name}{i}.log' for i in range(2)]
  procs = [_start(['worker', str(i), port, str(tmp_path / name)], logs[i], **env) for i in range(2)]
  return procs, logs


def _assert_same_run(got, want):
  assert (got['final_step'], got['best_step']) == (want['final_step'], want['best_step'])
  for split in ('validation', 'test'):
    assert got['splits'][split]['accuracy'] == want['splits'][split]['accuracy'], split
    assert abs(got['splits'][split]['loss'] - want['splits'][split]['loss']) < 1e-5, split
  assert [r['step'] for r in got['metrics']] == [r['step'] for r in want['metrics']]
  for a, b in zip(got['metrics'], want['metrics']):
    assert a.keys() == b.keys()
    for key in a:  # the same batches in the same order: float tolerance only
      assert abs(a[key] - b[key]) < 1e-4, (a['step'], key, a[key], b[key])


def test_a_killed_process_resumes_from_the_last_checkpoint(tmp_path):
  """The toy task (Adam, BatchNorm, two phases) as 2 processes of 4 devices, one killed mid-run.

  Started again, the job resumes from the last checkpoint and ends as one
  uninterrupted process with the 8 devices does.
  """
  want = _single(tmp_path)
  procs, logs = _pair(tmp_path, 'run')
  checkpoints = tmp_path / 'run' / 'checkpoints'
  deadline = time.monotonic() + TIMEOUT_S
  while not (checkpoints.is_dir() and any(p.name.isdigit() for p in checkpoints.iterdir())):
    assert time.monotonic() < deadline and all(p.poll() is None for p in procs), \
        logs[0].read_text()[-3000:]
    time.sleep(0.1)
  procs[1].send_signal(signal.SIGKILL)  # mid-run, after the first checkpoint
  procs[1].wait()
  try:  # its partner fails on the next collective, or is stopped as a scheduler would
    procs[0].wait(20)
  except subprocess.TimeoutExpired:
    procs[0].kill()
    procs[0].wait()
  saved = sorted(int(p.name) for p in checkpoints.iterdir() if p.name.isdigit())
  assert saved and saved[-1] < want['final_step']
  procs, logs = _pair(tmp_path, 'run')  # the same job again, same folder
  for proc, log in zip(procs, logs):
    assert proc.wait(TIMEOUT_S) == 0, log.read_text()[-3000:]
  assert f'resumed from step {saved[-1]}' in logs[0].read_text()
  got = _result(logs[0])
  assert got['processes'] == 2 and want['processes'] == 1
  _assert_same_run(got, want)  # (the same run as one process with the 8 devices)
  assert 'RESULT ' not in logs[1].read_text()  # one writer: process 0
