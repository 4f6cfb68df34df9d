"""Two processes on JAX's distributed runtime train as one process with all the devices (SPEC 8).

Each test starts ``tests/train/multihost_check.py`` in subprocesses: one
process with 8 forced CPU devices, or two with 4 each and a localhost
coordinator (gloo collectives).
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
pytestmark = pytest.mark.slow
TIMEOUT_S = 300


def _env(**extra):
  env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
  for key in ('JAX_COORDINATOR_ADDRESS', 'JAX_NUM_PROCESSES', 'JAX_PROCESS_ID'):
    env.pop(key, None)
  # The suite's XLA flags (tests/conftest.py) are kept; the device count is the script's.
  env['XLA_FLAGS'] = ' '.join(f for f in env.get('XLA_FLAGS', '').split()
                              if 'xla_force_host_platform_device_count' not in f)
  env.update(extra)
  return env


def _port():
  with socket.socket() as s:
    s.bind(('127.0.0.1', 0))
    return s.getsockname()[1]


def _start(args, log_path, **env):
  log = open(log_path, 'w')
  return subprocess.Popen([sys.executable, '-m', 'tests.train.multihost_check', *args], cwd=ROOT,
                          env=_env(**env), stdout=log, stderr=subprocess.STDOUT)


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
  port = str(_port())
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


@pytest.fixture(scope='module')
def static_raw(tmp_path_factory):
  from gesture_jax.data.synthetic import static_hands
  raw = tmp_path_factory.mktemp('static_raw')
  static_hands.generate_static_dataset(str(raw), subjects=5, frames_per_class=2, seed=0, width=160,
                                       height=120, focal_px=168.0, progress=False)
  return raw


def _train_static(raw, tfds, workdir, log_path, **env):
  """`gesture-jax train` of the tiny static experiment (SGD: see the test)."""
  args = [
      sys.executable, '-c', 'import sys; from gesture_jax.cli import main; sys.exit(main())',
      'train', '--config', 'static_synthetic:tiny', f'--config.data.manual_dir={raw}',
      f'--config.data.data_dir={tfds}', '--config.model.dtype=float32', '--config.optim.name=sgd',
      '--config.optim.learning_rate=0.01', '--config.optim.warmup_steps=0', '--workdir',
      str(workdir)
  ]
  log = open(log_path, 'w')
  return subprocess.Popen(args, cwd=ROOT, env=_env(**env), stdout=log, stderr=subprocess.STDOUT)


def test_the_static_experiment_on_two_processes_matches_one(tmp_path, static_raw):
  """`gesture-jax train` as two processes of 4 devices vs one of 8: the same run.

  With SGD. Under Adam the two agree to 1e-6 for the first steps and then
  drift apart by ~1e-3 in the loss over 20 steps (measured): the
  processes' gradient all-reduce (gloo) adds in another order than the
  in-process one, and Adam's normalized update turns last-bit differences of
  near-zero gradients into whole steps. SGD keeps them at rounding size.
  """
  log = tmp_path / 'single.log'
  proc = _train_static(static_raw, tmp_path / 'tfds_single', tmp_path / 'single', log,
                       XLA_FLAGS=_env()['XLA_FLAGS'] + ' --xla_force_host_platform_device_count=8')
  assert proc.wait(TIMEOUT_S) == 0, log.read_text()[-3000:]
  port = str(_port())
  procs, logs = [], []
  for i in range(2):  # a fresh TFDS folder: process 0 builds it, process 1 waits, then opens it
    logs.append(tmp_path / f'pair{i}.log')
    procs.append(
        _train_static(static_raw, tmp_path / 'tfds_pair', tmp_path / 'pair', logs[i],
                      XLA_FLAGS=_env()['XLA_FLAGS'] + ' --xla_force_host_platform_device_count=4',
                      JAX_COORDINATOR_ADDRESS=f'localhost:{port}', JAX_NUM_PROCESSES='2',
                      JAX_PROCESS_ID=str(i)))
  for proc, log in zip(procs, logs):
    assert proc.wait(TIMEOUT_S) == 0, log.read_text()[-3000:]

  def read(run):
    with open(tmp_path / run / 'summary.json') as f:
      summary = json.load(f)
    with open(tmp_path / run / 'metrics.jsonl') as f:
      return summary, [json.loads(line) for line in f]

  (want, want_metrics), (got, got_metrics) = read('single'), read('pair')
  assert want['num_devices'] == got['num_devices'] == 8
  assert [r['step'] for r in got_metrics] == [r['step'] for r in want_metrics]
  for a, b in zip(got_metrics, want_metrics):
    for key in a:
      assert a[key] == pytest.approx(b[key], rel=1e-4, abs=1e-6), (a['step'], key)
  for split in ('validation', 'test'):
    assert got[split]['accuracy'] == want[split]['accuracy']
    assert got[split]['loss'] == pytest.approx(want[split]['loss'], rel=1e-4)
    assert got[split]['confusion_matrix'] == want[split]['confusion_matrix']


@pytest.fixture(scope='module')
def prepared(tmp_path_factory):
  """A prepared dynamic folder in the real format (ArrayRecord shards, manifest, stats)."""
  from tests.tasks.test_dynamic_gestures import COUNTS, write_prepared
  return write_prepared(tmp_path_factory.mktemp('prepared'), COUNTS)


def _train_dynamic(folder, workdir, log_path, devices, **env):
  """`gesture-jax train-dynamic` of the tiny experiment: top-K pretraining, head swap, 4 phases."""
  args = [
      sys.executable, '-c', 'import sys; from gesture_jax.cli import main; sys.exit(main())',
      'train-dynamic', '--config', 'dynamic_synthetic:tiny', f'--config.data.prepared_dir={folder}',
      '--config.model.dtype=float32', '--config.optim.name=sgd',
      '--config.optim.learning_rate=0.05', '--config.curriculum.pretrain.learning_rate=0.05',
      '--workdir',
      str(workdir)
  ]
  env['XLA_FLAGS'] = _env()['XLA_FLAGS'] + f' --xla_force_host_platform_device_count={devices}'
  log = open(log_path, 'w')
  return subprocess.Popen(args, cwd=ROOT, env=_env(**env), stdout=log, stderr=subprocess.STDOUT)


def test_the_dynamic_experiment_on_two_processes_matches_one(tmp_path, prepared):
  """The CNN-LSTM curriculum as two processes of 4 devices vs one of 8 (SGD, as above)."""
  log = tmp_path / 'single.log'
  proc = _train_dynamic(prepared, tmp_path / 'single', log, 8)
  assert proc.wait(TIMEOUT_S) == 0, log.read_text()[-3000:]
  port = str(_port())
  procs, logs = [], []
  for i in range(2):
    logs.append(tmp_path / f'pair{i}.log')
    procs.append(
        _train_dynamic(prepared, tmp_path / 'pair', logs[i], 4,
                       JAX_COORDINATOR_ADDRESS=f'localhost:{port}', JAX_NUM_PROCESSES='2',
                       JAX_PROCESS_ID=str(i)))
  for proc, log in zip(procs, logs):
    assert proc.wait(TIMEOUT_S) == 0, log.read_text()[-3000:]

  def read(folder):
    with open(folder / 'summary.json') as f:
      summary = json.load(f)
    with open(folder / 'metrics.jsonl') as f:
      return summary, [json.loads(line) for line in f]

  for run in ('pretrain_top2', ''):  # the top-K pretraining (a sub-folder), then the main run
    want_dir, got_dir = tmp_path / 'single' / run, tmp_path / 'pair' / run
    (want, want_metrics), (got, got_metrics) = read(want_dir), read(got_dir)
    assert want['num_devices'] == got['num_devices'] == 8
    assert [r['step'] for r in got_metrics] == [r['step'] for r in want_metrics] != []
    for a, b in zip(got_metrics, want_metrics):
      assert a.keys() == b.keys()
      for key in a:
        assert a[key] == pytest.approx(b[key], rel=1e-4, abs=1e-6), (run, a['step'], key)
    for split in ('validation', 'test'):
      assert got[split]['accuracy'] == want[split]['accuracy'], (run, split)
      assert got[split]['loss'] == pytest.approx(want[split]['loss'], rel=1e-4), (run, split)
  assert got['test']['top5_accuracy'] == want['test']['top5_accuracy']
