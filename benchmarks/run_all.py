"""Runs every benchmark and joins their figures into one performance table.

    PYTHONPATH=. python benchmarks/run_all.py --out perf                # the full run
    PYTHONPATH=. python benchmarks/run_all.py --quick --out /tmp/perf   # smoke run, small sizes
    PYTHONPATH=. python benchmarks/run_all.py --only pose_features,train_loop --out /tmp/perf

Each benchmark runs in its own process, one after the other
(``sys.executable benchmarks/<script>.py <args> --json DIR/runs/<name>.json``,
from the repository root, with it on PYTHONPATH); each writes its rows
(``benchmarks/table.py``: figure, ours, baseline, ratio, machine) and
details there, and its stdout and stderr go to ``DIR/runs/<name>.log``.
This script then writes

  * ``DIR/perf_table.md``: the rows of all benchmarks, in the order below,
    as one markdown table (also printed at the end);
  * ``DIR/perf_table.json``: ``{'machine', 'date', 'quick', 'rows',
    'benchmarks': {name: {'script', 'args', 'seconds', 'returncode',
    'error'}}}``, ``error`` being None, or the last lines of the
    benchmark's stderr where it failed (a non-zero exit status, no table
    written, or ``--timeout`` exceeded).

A failed benchmark does not stop the others: it is recorded, printed, and
this script exits with status 1 at the end. ``--only`` takes benchmark names
(or script names, for all the benchmarks of a script), comma-separated.

The benchmarks and their baselines (measured in the same run, or fixed
figures of the thesis and of the goals):

===========================  ===========================================================
name                         baselines
===========================  ===========================================================
augment                      a per-image NumPy/OpenCV loop
cnn_lstm_train               the same train step in the other dtype; batch 1
dynamic_inference            a NumPy float32 forward (batch 1); batch 1 (for the batched
                             figure); one whole-video call (for 40 streaming steps); the
                             thesis's 57.17 ms per video; the goal's 2 ms
input_pipeline               one prefetch thread (``train.input_workers=0``)
pose3d_fit                   SciPy L-BFGS-B (finite-difference gradient); fit_sequence
                             with the fixed and with the true bones
pose_features                a per-frame NumPy loop
pose_features_mixed_lengths  one filter_sequence call per distinct length
prepare_throughput           pose only; the whole pass with the CNN
runtime_throughput           the thesis's 20 fps and 50 ms frame budget; raw pynng
                             req/rep of the same bytes; a NumPy copy of the frame
static_train_step            Keras 3's InceptionV3 (jax backend; tensorflow, in a
                             subprocess, where installed)
static_train_step_small_cnn  the former convolutions (im2col); bfloat16
train_loop                   the loop reading measurements back every step
train_loop_small_cnn         the same, with the demo's SmallCNN
===========================  ===========================================================

The full run gives each script its defaults, except ``--mixed-lengths 96``
(pose_features_mixed_lengths), ``--model small_cnn`` (the two *_small_cnn),
``--batch 16`` (cnn_lstm_train: the thesis's batch of 100 takes ~10 min here)
and ``--modes upper --multi-start 0 --sections frames scipy`` (pose3d_fit:
its defaults, all three modes and the sequence and scaled-bone sections,
took over 15 minutes on the 2-core machine, and so did upper + full with
every section; run it alone for those).
``--quick`` gives each its own smoke settings, or small sizes where it has
none (quick figures show that everything runs; they are not to be quoted).
Seconds: one quick run on the 2-core development machine (AMD EPYC) while
another job kept it busy (load average 6-8):

===========================  ===========================================================  ===
name                         ``--quick`` arguments                                        s
===========================  ===========================================================  ===
augment                      --batch 16 --sizes 64 --repeats 1                            9
cnn_lstm_train               --batch 4 --baseline-batch 1 --frames 8 (small widths)       26
dynamic_inference            --quick                                                      35
input_pipeline               --quick                                                      30
pose3d_fit                   --num 64 --scipy-num 8 --bfgs-num 16 --modes upper           130
                             --multi-start 0 --sections frames scipy
pose_features                --videos 32 --ref-videos 1 --repeats 2                       4
pose_features_mixed_lengths  --mixed-lengths 16                                           9
prepare_throughput           --quick                                                      17
runtime_throughput           --quick                                                      70
static_train_step            --size 75 --batch 2 --steps 1 --rounds 1                     120
static_train_step_small_cnn  --model small_cnn --batch 8 --steps 1 --rounds 1             42
train_loop                   --steps-per-epoch 16 --epochs 2 --rounds 1                   17
train_loop_small_cnn         --model small_cnn --steps-per-epoch 8 --epochs 2             50
                             --log-every 4 --rounds 1
===========================  ===========================================================  ===

The quick pose3d_fit leaves out the sections 'sequences' (which prints no
ratios) and 'bones' (the scaled-bone rows; some 150 s more here);
``--only pose3d_fit`` without ``--quick`` runs them.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import os
import signal
import subprocess
import sys
import time

import table

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ERROR_LINES = 20  # of stderr, kept for a failed benchmark


@dataclasses.dataclass(frozen=True)
class Benchmark:
  name: str
  script: str  # in benchmarks/, without .py
  args: tuple[str, ...]  # the full run
  quick: tuple[str, ...]  # --quick


BENCHMARKS = (
    Benchmark('augment', 'augment', (), ('--batch', '16', '--sizes', '64', '--repeats', '1')),
    Benchmark('cnn_lstm_train', 'cnn_lstm_train', ('--batch', '16'),
              ('--batch', '4', '--baseline-batch', '1', '--frames', '8', '--pose-widths', '32',
               '--hand-widths', '64', '--lstm-widths', '64,64', '--head-width', '64', '--classes',
               '10', '--steps', '1', '--rounds', '1')),
    Benchmark('dynamic_inference', 'dynamic_inference', (), ('--quick',)),
    Benchmark('input_pipeline', 'input_pipeline', (), ('--quick',)),
    Benchmark('pose3d_fit', 'pose3d_fit',
              ('--modes', 'upper', '--multi-start', '0', '--sections', 'frames', 'scipy'),
              ('--num', '64', '--scipy-num', '8', '--bfgs-num', '16', '--modes', 'upper',
               '--multi-start', '0', '--sections', 'frames', 'scipy')),
    Benchmark('pose_features', 'pose_features', (),
              ('--videos', '32', '--ref-videos', '1', '--repeats', '2')),
    Benchmark('pose_features_mixed_lengths', 'pose_features', ('--mixed-lengths', '96'),
              ('--mixed-lengths', '16')),
    Benchmark('prepare_throughput', 'prepare_throughput', (), ('--quick',)),
    Benchmark('runtime_throughput', 'runtime_throughput', (), ('--quick',)),
    Benchmark('static_train_step', 'static_train_step', (),
              ('--size', '75', '--batch', '2', '--steps', '1', '--rounds', '1')),
    Benchmark('static_train_step_small_cnn', 'static_train_step', ('--model', 'small_cnn'),
              ('--model', 'small_cnn', '--batch', '8', '--steps', '1', '--rounds', '1')),
    Benchmark('train_loop', 'train_loop', (),
              ('--steps-per-epoch', '16', '--epochs', '2', '--rounds', '1')),
    Benchmark('train_loop_small_cnn', 'train_loop', ('--model', 'small_cnn'),
              ('--model', 'small_cnn', '--steps-per-epoch', '8', '--epochs', '2', '--log-every',
               '4', '--rounds', '1')),
)


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  p.add_argument('--out', required=True, help='folder for perf_table.md, perf_table.json, runs/')
  p.add_argument('--quick', action='store_true', help="each benchmark's smoke settings")
  p.add_argument('--only', default='',
                 help='comma-separated benchmark (or script) names; default: all')
  p.add_argument('--timeout', type=float, default=0,
                 help='seconds per benchmark before it is killed and failed (0: none)')
  args = p.parse_args(argv)
  args.benchmarks = select(args.only)
  return args


def select(only: str) -> list[Benchmark]:
  """The benchmarks named (by name or by script) in ``only``, in BENCHMARKS' order."""
  if not only:
    return list(BENCHMARKS)
  wanted = {name.strip() for name in only.split(',') if name.strip()}
  known = {b.name for b in BENCHMARKS} | {b.script for b in BENCHMARKS}
  if wanted - known:
    raise SystemExit(f'--only: unknown {sorted(wanted - known)}; known: {sorted(known)}')
  return [b for b in BENCHMARKS if b.name in wanted or b.script in wanted]


def tail(text: str, lines: int = ERROR_LINES) -> str:
  """The last ``lines`` non-empty lines of ``text`` (progress bars' carriage returns split)."""
  kept = [line for line in text.replace('\r', '\n').splitlines() if line.strip()]
  return '\n'.join(kept[-lines:])


def kill_session(proc: subprocess.Popen) -> None:
  """Kills the benchmark ``proc`` and whatever it started (its session's process group)."""
  with contextlib.suppress(ProcessLookupError):
    os.killpg(proc.pid, signal.SIGKILL)


def run_one(bench: Benchmark, args: list[str], runs_dir: str, timeout: float) -> dict:
  """Runs one benchmark; returns its record and rows (``{'record': ..., 'rows': [...]}``)."""
  json_path = os.path.join(runs_dir, f'{bench.name}.json')
  if os.path.exists(json_path):
    os.remove(json_path)  # (a stale table must not pass for this run's)
  script = os.path.join('benchmarks', f'{bench.script}.py')
  cmd = [sys.executable, script, *args, '--json', json_path]
  env = dict(os.environ)
  env['PYTHONPATH'] = os.pathsep.join(p for p in (ROOT, env.get('PYTHONPATH', '')) if p)
  start = time.perf_counter()
  # A session of its own: on a timeout the benchmark's children are killed with it.
  proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True, start_new_session=True)
  timed_out = False
  try:
    stdout, stderr = proc.communicate(timeout=timeout or None)
  except subprocess.TimeoutExpired:
    timed_out = True
    kill_session(proc)
    stdout, stderr = proc.communicate()
  except BaseException:  # Ctrl-C does not reach a session of its own.
    kill_session(proc)
    raise
  seconds = time.perf_counter() - start
  with open(os.path.join(runs_dir, f'{bench.name}.log'), 'w') as f:
    f.write(f"$ {' '.join(cmd)}\n{stdout}\n--- stderr ---\n{stderr}")
  returncode = 124 if timed_out else proc.returncode
  rows, error = [], None
  if timed_out:
    error = '\n'.join(filter(None, (f'timed out after {timeout:g} s', tail(stderr))))
  elif returncode:
    error = tail(stderr) or f'exit status {returncode}, nothing on stderr'
  else:
    try:
      with open(json_path) as f:
        rows = json.load(f)['rows']
    except (OSError, ValueError, KeyError) as e:
      error = '\n'.join(
          filter(None, (f'no table in {json_path} ({type(e).__name__}: {e})', tail(stderr))))
  record = {
      'script': script, 'args': list(args), 'seconds': round(seconds, 1), 'returncode': returncode,
      'error': error
  }
  return {'record': record, 'rows': rows}


def machine_of(rows: list[dict]) -> str:
  """The machine the rows name (``table.cpu()`` where there are none)."""
  machines = list(dict.fromkeys(r['machine'] for r in rows))
  return '; '.join(machines) if machines else table.cpu()


def markdown_file(result: dict, made_by: str = '`benchmarks/run_all.py`') -> str:
  lines = [
      '# Performance table', '', f"{result['machine']}, {result['date']}"
      f"{'; quick settings (smoke run: not figures to quote)' if result['quick'] else ''}. "
      f'Made by {made_by}; each benchmark\'s log and details are in `runs/`.', '',
      table.markdown(result['rows'])
  ]
  failed = {name: b for name, b in result['benchmarks'].items() if b['error']}
  if failed:
    lines += ['', 'Failed:', '']
    lines += [
        f"- {name} (exit status {b['returncode']}): {b['error'].splitlines()[-1]}"
        for name, b in failed.items()
    ]
  return '\n'.join(lines) + '\n'


def main(argv=None):
  args = parse_args(argv)
  runs_dir = os.path.join(args.out, 'runs')
  os.makedirs(runs_dir, exist_ok=True)
  date = datetime.datetime.now().astimezone().isoformat(timespec='seconds')
  rows, records = [], {}
  total = len(args.benchmarks)
  for i, bench in enumerate(args.benchmarks, 1):
    bench_args = bench.quick if args.quick else bench.args
    print(f"[{i}/{total}] {bench.name}: {bench.script}.py {' '.join(bench_args)}", flush=True)
    out = run_one(bench, list(bench_args), runs_dir, args.timeout)
    record = out['record']
    records[bench.name] = record
    rows += out['rows']
    if record['error']:
      print(
          f"[{i}/{total}] {bench.name}: FAILED after {record['seconds']:.1f} s (exit status "
          f"{record['returncode']}):\n  " + record['error'].replace('\n', '\n  '), flush=True)
    else:
      print(f"[{i}/{total}] {bench.name}: {record['seconds']:.1f} s, {len(out['rows'])} rows",
            flush=True)
  result = {
      'machine': machine_of(rows), 'date': date, 'quick': args.quick, 'rows': rows,
      'benchmarks': records
  }
  if write_tables(args.out, result):
    sys.exit(1)


def write_tables(out: str, result: dict, made_by: str = '`benchmarks/run_all.py`') -> list[str]:
  """Writes perf_table.json and perf_table.md into `out`, prints the table; returns the failed."""
  with open(os.path.join(out, 'perf_table.json'), 'w') as f:
    json.dump(result, f, indent=2)
  text = markdown_file(result, made_by)
  with open(os.path.join(out, 'perf_table.md'), 'w') as f:
    f.write(text)
  print()
  print(text, end='')
  records = result['benchmarks']
  failed = [name for name, record in records.items() if record['error']]
  print(f"\n{len(result['rows'])} rows from {len(records) - len(failed)} of {len(records)} "
        f"benchmarks; written to {os.path.join(out, 'perf_table.md')} and perf_table.json"
        f"{'; failed: ' + ', '.join(failed) if failed else ''}")
  return failed


if __name__ == '__main__':
  main()
