"""`gesture-jax demo | train | eval`: the static hand-gesture pipeline (thesis ch. 3).

    gesture-jax demo [--out DIR]
    gesture-jax train --config static_synthetic:quick \\
        --config.data.manual_dir=data/static --workdir checkpoints/static
    gesture-jax eval --workdir checkpoints/static

Each command validates its config, overrides and output folder before any
long work (data generation, TFDS preparation, compilation) starts.
"""

from __future__ import annotations

import json
import os
import time

from gesture_jax import files

DEMO_DESCRIPTION = """\
Runs the static hand-gesture pipeline end to end on built-in synthetic data:
generates OpenSign-format RGB-D frames + OpenPose JSON for N synthetic subjects,
prepares the hand-crop TFDS data set (subject-independent 3:1:1 split), trains
the SmallCNN with the thesis's augmentation, evaluates on unseen subjects, and
writes summary.json, curves.png and confusion-matrix PNGs to the run directory.
"""
# The demo's experiment: gesture_jax/configs/static_synthetic.py (ships with the package).
DEMO_CONFIG = 'static_synthetic:quick'


def add_parser(sub) -> None:
  """Adds `demo`, `train` and `eval` to an argparse subparsers object."""
  p = sub.add_parser('demo', help='end-to-end run on built-in synthetic data (minutes on CPU)',
                     description=DEMO_DESCRIPTION)
  p.add_argument('--out', default=None,
                 help='run directory (default: checkpoints/demo-<timestamp>)')
  p.add_argument('--subjects', type=int, default=40,
                 help='synthetic subjects (split 3:1:1: 24 train, 8 validation, 8 test)')
  p.add_argument('--frames-per-class', type=int, default=12, help='frames per subject and class')
  p.add_argument('--seed', type=int, default=0, help='data and training seed')
  p.add_argument('--epochs', type=int, default=None, help='override the training epochs')
  p.set_defaults(func=run_demo)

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
  config = config_lib.load_config(args.config, overrides)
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


def run_demo(args, overrides=()) -> dict:
  from gesture_jax import config as config_lib
  from gesture_jax.data.synthetic import static_hands
  from gesture_jax.tasks import static_gestures
  for name in ('subjects', 'frames_per_class'):
    if getattr(args, name) < 1:
      raise ValueError(f'--{name.replace("_", "-")} must be >= 1, got {getattr(args, name)}')
  if args.subjects < 5:
    raise ValueError(f'--subjects must be >= 5 (split 3:1:1 by subject), got {args.subjects}')
  if args.epochs is not None and args.epochs < 1:
    raise ValueError(f'--epochs must be >= 1, got {args.epochs}')
  out = args.out or os.path.join('checkpoints', 'demo-' + time.strftime('%Y%m%d-%H%M%S'))
  raw = os.path.join(out, 'data', 'static')
  overrides = [
      f'--config.data.manual_dir={raw}', f'--config.data.data_dir={os.path.join(out, "tfds")}',
      f'--config.seed={args.seed}', *overrides
  ]
  if args.epochs is not None:
    overrides.append(f'--config.phases.all.epochs={args.epochs}')
  # Config, overrides and the output folder are checked before any data is written.
  config = config_lib.load_config(DEMO_CONFIG, overrides)
  run = os.path.join(out, 'static')
  static_gestures.validate(config, run, check_data=False)
  t0 = time.perf_counter()
  if not os.path.exists(os.path.join(raw, 'ground_truth.jsonl')):  # Re-running resumes.
    # overwrite=True only replaces a partial set the generator itself left.
    static_hands.generate_static_dataset(raw, subjects=args.subjects,
                                         frames_per_class=args.frames_per_class, seed=args.seed,
                                         num_workers=min(2,
                                                         os.cpu_count() or 1), overwrite=True)
  t_gen = time.perf_counter() - t0
  result = static_gestures.train_static(config, run)
  summary = {
      'static': {
          'test_accuracy': result['test']['accuracy'], 'num_test': result['test']['num_examples'],
          'validation_accuracy': result['validation']['accuracy'], 'per_class_test_accuracy': {
              k: v['accuracy'] for k, v in result['test']['per_class'].items()
          }, 'classes': result['classes'], 'run_dir': os.path.abspath(run),
          'bad_samples': result.get('bad_samples', 0)
      },
      'seconds': {'generate': round(t_gen, 1), 'total': round(time.perf_counter() - t0, 1)},
  }
  files.write_json(os.path.join(out, 'summary.json'), summary)
  print(f"static gestures: test accuracy {summary['static']['test_accuracy']:.4f} on "
        f"{summary['static']['num_test']} crops of unseen synthetic subjects")
  print(f'run directory: {os.path.abspath(out)}')
  return summary
