"""`gesture-jax train-dynamic | eval-dynamic`: the CNN-LSTM on prepared dynamic-gesture data.

    gesture-jax train-dynamic --config experiments/dynamic_chalearn.py \\
        --config.data.prepared_dir=data/isogd_prepared --workdir checkpoints/isogd
    gesture-jax eval-dynamic --workdir checkpoints/isogd

A thin layer over ``gesture_jax.tasks.dynamic_gestures``: ``train-dynamic``
loads the config (with ``--config.key=value`` overrides), checks it, the
prepared folder and the run folder before any long work, then runs the
curriculum (top-K pretraining, head swap, unfreezing phases); re-running
the same command resumes. ``eval-dynamic`` evaluates a run folder's best
(or latest) checkpoint again.
"""

from __future__ import annotations

TRAIN_DESCRIPTION = """\
Trains the CNN-LSTM of thesis ch. 4.5 on a folder made by `gesture-jax prepare`
(--config.data.prepared_dir) from <file>.py:get_config(arg) or a built-in config
(dynamic_synthetic). With config.curriculum.top_k = K > 0 it first pretrains on
the K classes with the most training videos in <workdir>/pretrain_top<K>/, then
swaps the FC + softmax head and trains all classes in the config's phases.
Writes checkpoints, summary.json (top-1 / top-5 / per-class accuracy), curves
with the phase boundaries and confusion-matrix PNGs. Any number of
--config.key=value overrides may follow; re-running resumes.
"""


def add_parser(sub) -> None:
  """Adds ``train-dynamic`` and ``eval-dynamic`` to an argparse subparsers object."""
  p = sub.add_parser('train-dynamic', help='train the dynamic-gesture CNN-LSTM (curriculum)',
                     description=TRAIN_DESCRIPTION)
  p.add_argument('--config', default='dynamic_synthetic:quick',
                 help='experiment file or built-in name and optional arg (default: %(default)s)')
  p.add_argument('--workdir', required=True, help='run directory (checkpoints, summary, plots)')
  p.set_defaults(func=run_train)

  p = sub.add_parser(
      'eval-dynamic', help='evaluate a dynamic-gesture run directory',
      description='Restores the best (or latest) checkpoint of a train-dynamic run and writes '
      'top-1, top-5 and per-class accuracy and confusion matrices to eval_<which>.json.')
  p.add_argument('--workdir', required=True)
  p.add_argument('--which', choices=('best', 'latest'), default='best')
  p.add_argument('--split', action='append', default=None,
                 help='split to evaluate (repeatable; default: validation and test)')
  p.set_defaults(func=run_eval)


def format_result(summary: dict) -> str:
  """The lines printed at the end of a run or an evaluation."""
  lines = []
  for split in ('validation', 'test'):
    r = summary.get(split)
    if isinstance(r, dict) and 'accuracy' in r:
      top5 = r.get('top5_accuracy')
      extra = '' if top5 is None else f', top-5 {top5:.4f}'
      lines.append(f'{split}: accuracy {r["accuracy"]:.4f}{extra} ({r["num_examples"]} videos)')
  cur = summary.get('curriculum', {})
  if cur.get('top_k'):
    lines.append(f"top-{cur['top_k']} pretraining: validation accuracy "
                 f"{cur.get('pretrain_validation_accuracy')}; not loaded after the head swap: "
                 f"{', '.join(cur.get('not_loaded', []))}")
  bad = {k: v for k, v in summary.get('bad_records', {}).items() if v}
  if bad:
    lines.append(f'skipped bad records: {bad}')
  if 'workdir' in summary:
    lines.append(f"run directory: {summary['workdir']}")
  return '\n'.join(lines)


def run_train(args, overrides=()) -> dict:
  from gesture_jax import config as config_lib
  from gesture_jax.tasks import dynamic_gestures
  from gesture_jax.train import distributed
  config = config_lib.load_config(args.config, overrides)
  distributed.initialize(config)  # several processes: before any device is touched
  dynamic_gestures.validate(config, args.workdir)
  summary = dynamic_gestures.train_dynamic(config, args.workdir)
  print(format_result(summary))
  return summary


def run_eval(args, overrides=()) -> dict:
  import os

  from gesture_jax.tasks import dynamic_gestures
  result = dynamic_gestures.evaluate_run(args.workdir, args.which,
                                         tuple(args.split or ('validation', 'test')))
  print(format_result(result))
  print(f"wrote {os.path.join(args.workdir, f'eval_{args.which}.json')}")
  return result
