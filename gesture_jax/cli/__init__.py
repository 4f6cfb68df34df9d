"""The `gesture-jax` command line: demo, train, eval, generate.

    gesture-jax demo                                   # synthetic data -> trained model
    gesture-jax generate static --out data/static --subjects 10 --frames-per-class 24
    gesture-jax train --config experiments/static_synthetic.py:quick \\
        --config.data.manual_dir=data/static --workdir checkpoints/static
    gesture-jax eval --workdir checkpoints/static

A thin layer: each subcommand parses flags and calls one library function.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time

DEMO_DESCRIPTION = """\
Runs the static hand-gesture pipeline end to end on built-in synthetic data:
generates OpenSign-format RGB-D frames + OpenPose JSON for N synthetic subjects,
prepares the hand-crop TFDS data set (subject-independent 3:1:1 split), trains
the SmallCNN with the thesis's augmentation, evaluates on unseen subjects, and
writes summary.json, curves.png and confusion-matrix PNGs to the run directory.
"""


def _add_demo(sub):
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


def _add_train(sub):
  p = sub.add_parser(
      'train', help='train from an experiment config',
      description='Trains from experiments/<name>.py:get_config(arg). Any number of '
      '--config.key=value overrides may follow (unknown keys are an error). Re-running '
      'the same command resumes from the last checkpoint in --workdir.')
  p.add_argument('--config', required=True,
                 help='experiment file and optional arg, e.g. experiments/static_synthetic.py:quick')
  p.add_argument('--workdir', required=True, help='run directory (checkpoints, metrics, plots)')
  p.set_defaults(func=run_train)


def _add_eval(sub):
  p = sub.add_parser('eval', help='evaluate a run directory',
                     description='Restores the best (or latest) checkpoint of a run and writes '
                     'accuracy, per-class accuracy and confusion matrices for the chosen splits.')
  p.add_argument('--workdir', required=True)
  p.add_argument('--which', choices=('best', 'latest'), default='best')
  p.add_argument('--split', action='append', default=None,
                 help='split to evaluate (repeatable; default: validation and test)')
  p.set_defaults(func=run_eval)


def _add_generate(sub):
  p = sub.add_parser('generate', help='write synthetic data sets in the real on-disk formats',
                     description='Writes synthetic data in the formats of the real data sets.')
  kinds = p.add_subparsers(dest='kind', required=True, metavar='KIND')
  s = kinds.add_parser('static', help='OpenSign-format RGB-D .bin frames + OpenPose JSON',
                       description='Synthetic static hand gestures (10 OpenSign classes) as '
                       '<out>/<subject>/<label>/*.bin with OpenPose keypoint JSON per frame.')
  s.add_argument('--out', required=True)
  s.add_argument('--subjects', type=int, default=10)
  s.add_argument('--frames-per-class', type=int, default=24)
  s.add_argument('--seed', type=int, default=0)
  s.add_argument('--width', type=int, default=320)
  s.add_argument('--height', type=int, default=240)
  s.add_argument('--focal-px', type=float, default=336.0)
  s.set_defaults(func=run_generate_static)
  d = kinds.add_parser('dynamic', help='IsoGD-style RGB + depth .avi, OpenPose JSON, 3D ground truth',
                       description='Synthetic upper-body dynamic gestures in the ChaLearn IsoGD '
                       'layout: <out>/{train,valid,test}/NNN/{M,K}_xxxxx.avi, *_list.txt, '
                       'openpose/ JSON per frame and ground_truth/ .npz (3D joints, neck and '
                       'wrist depths, hand boxes).')
  d.add_argument('--out', required=True)
  d.add_argument('--subjects', type=int, default=10, help='synthetic subjects (split 3:1:1)')
  d.add_argument('--classes', type=int, default=12, help='gesture classes (at most 15)')
  d.add_argument('--videos-per-class', type=int, default=2, help='videos per subject and class')
  d.add_argument('--seed', type=int, default=0)
  d.add_argument('--num-workers', type=int, default=min(2, os.cpu_count() or 1),
                 help='rendering processes')
  d.add_argument('--overwrite', action='store_true',
                 help='replace a set this generator wrote before')
  d.set_defaults(func=run_generate_dynamic)


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
      prog='gesture-jax', description='Vision-based gesture recognition for HRI (JAX/Flax).',
      formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
  parser.add_argument('-v', '--verbose', action='store_true', help='debug logging')
  sub = parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
  _add_demo(sub)
  _add_train(sub)
  _add_eval(sub)
  _add_generate(sub)
  from gesture_jax import depth_cli
  depth_cli.add_parser(sub)
  from gesture_jax import pose3d_cli
  pose3d_cli.add_parser(sub)
  return parser


# ------------------------------------------------------------------ actions --


def run_generate_dynamic(args, overrides=()) -> dict:
  from gesture_jax.data.synthetic import upper_body
  return upper_body.run_generate_dynamic(args, overrides)


def run_generate_static(args, overrides=()) -> dict:
  from gesture_jax.data.synthetic import static_hands
  summary = static_hands.generate_static_dataset(
      args.out, subjects=args.subjects, frames_per_class=args.frames_per_class, seed=args.seed,
      width=args.width, height=args.height, focal_px=args.focal_px)
  print(f'wrote synthetic static data to {os.path.abspath(args.out)}')
  return summary


def run_train(args, overrides=()) -> dict:
  from gesture_jax import config as config_lib
  from gesture_jax import static_gestures
  config = config_lib.load_config(args.config, overrides)
  summary = static_gestures.train_static(config, args.workdir)
  _print_result(summary)
  return summary


def run_eval(args, overrides=()) -> dict:
  import ml_collections
  from gesture_jax import static_gestures
  from gesture_jax.train import loop
  path = os.path.join(args.workdir, 'config.json')
  if not os.path.exists(path):
    raise FileNotFoundError(f'{args.workdir} is not a run directory (no config.json)')
  with open(path) as f:
    config = ml_collections.ConfigDict(json.load(f))
  task = static_gestures.build_task(config)
  state, meta = loop.restore_for_eval(config, args.workdir, task, args.which)
  result = loop.evaluate_splits(config, args.workdir, task, state,
                                splits=args.split or ('validation', 'test'))
  result = {'checkpoint_step': int(meta['step']), 'which': args.which, **result}
  out = os.path.join(args.workdir, f'eval_{args.which}.json')
  with open(out, 'w') as f:
    json.dump(result, f, indent=2)
  for split, r in result.items():
    if isinstance(r, dict):
      print(f'{split}: accuracy {r["accuracy"]:.4f} on {r["num_examples"]} examples')
  print(f'wrote {out}')
  return result


def run_demo(args, overrides=()) -> dict:
  from gesture_jax import config as config_lib
  from gesture_jax import static_gestures
  from gesture_jax.data.synthetic import static_hands
  out = args.out or os.path.join('checkpoints', 'demo-' + time.strftime('%Y%m%d-%H%M%S'))
  os.makedirs(out, exist_ok=True)
  raw = os.path.join(out, 'data', 'static')
  t0 = time.perf_counter()
  if not os.path.exists(os.path.join(raw, 'ground_truth.jsonl')):  # Re-running resumes.
    # overwrite=True only replaces a partial set the generator itself left.
    static_hands.generate_static_dataset(raw, subjects=args.subjects,
                                         frames_per_class=args.frames_per_class, seed=args.seed,
                                         num_workers=min(2, os.cpu_count() or 1), overwrite=True)
  t_gen = time.perf_counter() - t0
  spec = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                      'experiments', 'static_synthetic.py')
  overrides = [f'--config.data.manual_dir={raw}', f'--config.data.data_dir={os.path.join(out, "tfds")}',
               f'--config.seed={args.seed}', *overrides]
  if args.epochs is not None:
    overrides.append(f'--config.phases.all.epochs={args.epochs}')
  config = config_lib.load_config((spec if os.path.exists(spec) else 'static_synthetic') + ':quick',
                                  overrides)
  run = os.path.join(out, 'static')
  result = static_gestures.train_static(config, run)
  summary = {
      'static': {'test_accuracy': result['test']['accuracy'],
                 'num_test': result['test']['num_examples'],
                 'validation_accuracy': result['validation']['accuracy'],
                 'per_class_test_accuracy': {k: v['accuracy'] for k, v in
                                             result['test']['per_class'].items()},
                 'classes': result['classes'], 'run_dir': os.path.abspath(run),
                 'bad_samples': result.get('bad_samples', 0)},
      'seconds': {'generate': round(t_gen, 1), 'total': round(time.perf_counter() - t0, 1)},
  }
  with open(os.path.join(out, 'summary.json'), 'w') as f:
    json.dump(summary, f, indent=2)
  print(f"static gestures: test accuracy {summary['static']['test_accuracy']:.4f} on "
        f"{summary['static']['num_test']} crops of unseen synthetic subjects")
  print(f'run directory: {os.path.abspath(out)}')
  return summary


def _print_result(summary: dict) -> None:
  for split in ('validation', 'test'):
    if split in summary:
      print(f"{split}: accuracy {summary[split]['accuracy']:.4f} "
            f"({summary[split]['num_examples']} examples)")
  print(f"run directory: {summary['workdir']}")


def main(argv=None) -> int:
  argv = list(sys.argv[1:] if argv is None else argv)
  parser = build_parser()
  args, rest = parser.parse_known_args(argv)
  overrides = [a for a in rest if a.startswith('--config.')]
  unknown = [a for a in rest if not a.startswith('--config.')]
  if unknown:
    parser.error(f'unrecognized arguments: {" ".join(unknown)}')
  if overrides and args.command not in ('train', 'demo', 'train-depth'):
    parser.error(f'--config.* overrides only apply to train and demo, got {overrides}')
  logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                      format='%(asctime)s %(levelname)s %(name)s: %(message)s')
  for noisy in ('absl', 'jax._src', 'orbax', 'tensorflow_datasets'):
    logging.getLogger(noisy).setLevel(logging.WARNING)
  from gesture_jax.config import ConfigError
  try:
    args.func(args, overrides)
  except (ConfigError, FileNotFoundError, ValueError) as e:
    print(f'gesture-jax {args.command}: error: {e}', file=sys.stderr)
    return 2
  return 0


if __name__ == '__main__':
  sys.exit(main())
