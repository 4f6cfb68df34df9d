"""Helpers of the multi-host tests: subprocesses on JAX's distributed runtime (SPEC 8).

One process with 8 forced CPU devices, or two with 4 each and a localhost
coordinator (gloo collectives); `gesture-jax` commands or
``tests/train/multihost_check.py`` in them. The tests are split over
several files so that the test runner's workers share them.
"""

import json
import os
import socket
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TIMEOUT_S = 300
CLI = ('-c', 'import sys; from gesture_jax.cli import main; sys.exit(main())')


def env(devices: int | None = None, **extra) -> dict:
  """This environment without JAX's distributed variables, with `devices` forced CPU devices."""
  out = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
  for key in ('JAX_COORDINATOR_ADDRESS', 'JAX_NUM_PROCESSES', 'JAX_PROCESS_ID'):
    out.pop(key, None)
  # The suite's XLA flags (tests/conftest.py) are kept; the device count is the caller's.
  flags = [f for f in out.get('XLA_FLAGS', '').split() if 'device_count' not in f]
  if devices:
    flags.append(f'--xla_force_host_platform_device_count={devices}')
  out['XLA_FLAGS'] = ' '.join(flags)
  out.update(extra)
  return out


def port() -> int:
  with socket.socket() as s:
    s.bind(('127.0.0.1', 0))
    return s.getsockname()[1]


def start(args, log_path, **environment) -> subprocess.Popen:
  """``python ARGS`` from the repository root, output into `log_path`."""
  log = open(log_path, 'w')
  return subprocess.Popen([sys.executable, *args], cwd=ROOT, env=env(**environment), stdout=log,
                          stderr=subprocess.STDOUT)


def wait(procs, logs) -> None:
  for proc, log in zip(procs, logs):
    assert proc.wait(TIMEOUT_S) == 0, log.read_text()[-3000:]


def cli_single_and_pair(args, tmp_path) -> None:
  """`gesture-jax ARGS --workdir` as 1 process x 8 devices (single/) and 2 x 4 (pair/).

  Args:
    args: the command's arguments, or ``run name -> arguments`` ('single',
      'pair') for arguments that differ between the runs.
    tmp_path: the folder of both run folders and their logs.
  """
  args_of = args if callable(args) else lambda name: args
  log = tmp_path / 'single.log'
  wait([start([*CLI, *args_of('single'), '--workdir',
               str(tmp_path / 'single')], log, devices=8)], [log])
  address = f'localhost:{port()}'
  procs, logs = [], []
  for i in range(2):
    logs.append(tmp_path / f'pair{i}.log')
    procs.append(
        start([*CLI, *args_of('pair'), '--workdir',
               str(tmp_path / 'pair')], logs[i], devices=4, JAX_COORDINATOR_ADDRESS=address,
              JAX_NUM_PROCESSES='2', JAX_PROCESS_ID=str(i)))
  wait(procs, logs)


def read_run(folder) -> tuple[dict, list[dict]]:
  """(summary.json, the metrics.jsonl records) of a run folder."""
  with open(folder / 'summary.json') as f:
    summary = json.load(f)
  with open(folder / 'metrics.jsonl') as f:
    return summary, [json.loads(line) for line in f]


def assert_same_run(got_dir, want_dir) -> tuple[dict, dict]:
  """Every metrics record and the evaluation of two runs agree to float tolerance."""
  (want, want_metrics), (got, got_metrics) = read_run(want_dir), read_run(got_dir)
  assert want['num_devices'] == got['num_devices'] == 8
  assert [r['step'] for r in got_metrics] == [r['step'] for r in want_metrics] != []
  for a, b in zip(got_metrics, want_metrics):
    assert a.keys() == b.keys()
    for key in a:
      assert a[key] == pytest.approx(b[key], rel=1e-4, abs=1e-6), (got_dir, a['step'], key)
  for split in ('validation', 'test'):
    assert got[split]['accuracy'] == want[split]['accuracy'], (got_dir, split)
    assert got[split]['loss'] == pytest.approx(want[split]['loss'], rel=1e-4), (got_dir, split)
  return got, want
