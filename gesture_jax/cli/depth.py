"""`gesture-jax train-depth`: train and evaluate the depth estimators f_n, f_l, f_r.

    gesture-jax train-depth --config depth_estimators:quick \\
        --workdir checkpoints/depth [--config.data.dir=data/upper_body]

A thin layer over ``gesture_jax.depth_estimators.train_depth_estimators``:
it loads the config (with ``--config.key=value`` overrides), trains the three
estimators (re-running the same command resumes), evaluates them on the
held-out subjects and prints the acceptance numbers.
"""

from __future__ import annotations

DESCRIPTION = """\
Trains the three 9-layer depth MLPs of thesis ch. 4.3 (97-d upper-body pose ->
neck depth; 54-d per-hand pose -> left / right wrist depth) from
<file>.py:get_config(arg) or a built-in config, on the synthetic upper-body world
(generated into the run directory when config.data.dir is empty) or on
OpenSign RGB-D frames (--config.data.source=opensign --config.data.dir=...).
Writes <workdir>/{neck,left,right}/ checkpoints, summary.json (mean relative
depth errors, hand-box IoU on unseen subjects) and scatter / error-histogram
PNGs. Any number of --config.key=value overrides may follow.
"""


def add_parser(sub) -> None:
  """Adds the ``train-depth`` subcommand to an argparse subparsers object."""
  p = sub.add_parser('train-depth', help='train the depth estimators f_n, f_l, f_r',
                     description=DESCRIPTION)
  p.add_argument('--config', default='depth_estimators:quick',
                 help='experiment file and optional arg (default: %(default)s)')
  p.add_argument('--workdir', required=True, help='run directory (checkpoints, summary, plots)')
  p.set_defaults(func=run)


def format_summary(summary: dict) -> str:
  """The acceptance lines printed at the end of a run."""
  lines = []
  if 'acceptance' in summary:
    test_subjects = ', '.join(summary['subjects']['test'])
    lines.append(f"held-out test subjects: {test_subjects} ({summary['frames']['test']} frames)")
    for name in ('neck', 'left', 'right'):
      r = summary[name]
      lines.append(f"  {name:5s} depth: mean relative error {100 * r['mean_relative_error']:.2f} % "
                   f"(predict-the-mean baseline {100 * r['baseline_mean_relative_error']:.2f} %; "
                   f"{100 * r['mean_relative_error_subject_scale_removed']:.2f} % once each "
                   f"subject's own scale is divided out; {r['num_predicted']} frames)")
    b = summary['box_iou']
    lines.append(f"  hand box IoU: median {b['median']:.3f}, mean {b['mean']:.3f} over "
                 f"{b['num_boxes']} boxes (true-depth reference {b['median_with_true_depth']:.3f})")
    for key, a in summary['acceptance'].items():
      op = '>=' if key == 'box_iou_median' else '<='
      lines.append(f"  {'PASS' if a['ok'] else 'FAIL'} {key} = {a['value']:.4f} {op} "
                   f"{a['threshold']}")
  if summary.get('skipped'):
    lines.append(f"skipped: {summary['skipped']}")
  lines.append(f"run directory: {summary['run_dir']}")
  return '\n'.join(lines)


def run(args, overrides=()) -> dict:
  from gesture_jax import config as config_lib
  from gesture_jax.tasks import depth_estimators
  config = config_lib.load_config(args.config, overrides)
  depth_estimators.validate(config, args.workdir)
  summary = depth_estimators.train_depth_estimators(config, args.workdir)
  print(format_summary(summary))
  return summary
