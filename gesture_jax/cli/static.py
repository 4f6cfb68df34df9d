"""`gesture-jax train | eval`: the static hand-gesture pipeline (thesis ch. 3).

    gesture-jax train --config static_synthetic:quick \\
        --config.data.manual_dir=data/static --workdir checkpoints/static
    gesture-jax eval --workdir checkpoints/static

Each command validates its config, overrides and output folder before any
long work (data generation, TFDS preparation, compilation) starts.
"""

from __future__ import annotations

import json
import os

from gesture_jax import files


def add_parser(sub) -> None:
  """Adds `train` and `eval` to an argparse subparsers object."""
  p = sub.add_parser(
      'train', help='train from an experiment config',
      description='Trains from <file>.py:get_config(arg) or a built-in config name '
      '(static_synthetic). Any number of --config.key=value overrides may follow (unknown '
      'keys are an error). Re-running the same command resumes from the last checkpoint.')
  p.add_argument(
      '--config', required=True, help='experiment file or built-in name and optional arg, e.g. '
      'experiments/static_opensign.py or static_synthetic:quick')
  p.add_argument('--workdir', required=True, help='run directory (checkpoints, metrics, plots)')
  p.set_defaults(func=run_train)

  p = sub.add_parser(
      'eval', help='evaluate a static-gesture run directory',
      description='Restores the best (or latest) checkpoint of a run and writes '
      'accuracy, per-class accuracy and confusion matrices for the chosen splits.')
  p.add_argument('--workdir', required=True)
  p.add_argument('--which', choices=('best', 'latest'), default='best')
  p.add_argument('--split', action='append', default=None,
                 help='split to evaluate (repeatable; default: validation and test)')
  p.set_defaults(func=run_eval)


def print_result(summary: dict) -> None:
  for split in ('validation', 'test'):
    if split in summary:
      print(f"{split}: accuracy {summary[split]['accuracy']:.4f} "
            f"({summary[split]['num_examples']} examples)")
  if summary.get('bad_samples'):
    print(f"skipped {summary['bad_samples']} bad frames while preparing the data set")
  print(f"run directory: {summary['workdir']}")


def run_train(args, overrides=()) -> dict:
  from gesture_jax import config as config_lib
  from gesture_jax.tasks import static_gestures
  from gesture_jax.train import distributed
  config = config_lib.load_config(args.config, overrides)
  distributed.initialize(config)  # several processes: before any device is touched
  static_gestures.validate(config, args.workdir)
  summary = static_gestures.train_static(config, args.workdir)
  print_result(summary)
  return summary


def read_run_config(workdir: str):
  """The ConfigDict a run saved (``config.json``); errors name the folder."""
  import ml_collections
  path = os.path.join(workdir, 'config.json')
  if not os.path.isdir(workdir):
    raise FileNotFoundError(f'--workdir {workdir}: no such folder')
  if not os.path.exists(path):
    raise FileNotFoundError(f'{workdir} is not a run directory (no config.json)')
  try:
    with open(path) as f:
      return ml_collections.ConfigDict(json.load(f))
  except json.JSONDecodeError as e:
    raise ValueError(f'{path}: not valid JSON ({e})') from None


def run_eval(args, overrides=()) -> dict:
  from gesture_jax.tasks import depth_estimators, static_gestures
  from gesture_jax.train import loop
  config = read_run_config(args.workdir)
  if depth_estimators.is_depth_run(config):
    raise ValueError(f'{args.workdir} is a depth-estimator run: `gesture-jax eval` evaluates '
                     'static-gesture runs; re-run `gesture-jax train-depth --workdir '
                     f'{args.workdir}` with its config to evaluate it again')
  task = static_gestures.build_task(config)
  state, meta = loop.restore_for_eval(config, args.workdir, task, args.which)
  result = loop.evaluate_splits(config, args.workdir, task, state, splits=args.split or
                                ('validation', 'test'))
  result = {'checkpoint_step': int(meta['step']), 'which': args.which, **result}
  out = os.path.join(args.workdir, f'eval_{args.which}.json')
  files.write_json(out, result)
  for split, r in result.items():
    if isinstance(r, dict):
      print(f'{split}: accuracy {r["accuracy"]:.4f} on {r["num_examples"]} examples')
  print(f'wrote {out}')
  return result
