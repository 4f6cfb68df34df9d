"""The `gesture-jax` command line.

    gesture-jax demo                                   # synthetic data -> trained model
    gesture-jax generate static --out data/static --subjects 10 --frames-per-class 24
    gesture-jax train --config static_synthetic:quick \\
        --config.data.manual_dir=data/static --workdir checkpoints/static
    gesture-jax eval --workdir checkpoints/static
    gesture-jax train-depth --config depth_estimators:quick --workdir checkpoints/depth
    gesture-jax prepare synthetic --manual-dir data/dynamic --out prepared/dynamic
    gesture-jax train-dynamic --config dynamic_synthetic:quick \\
        --config.data.prepared_dir=prepared/dynamic --workdir checkpoints/dynamic
    gesture-jax eval-dynamic --workdir checkpoints/dynamic
    gesture-jax pose3d --keypoints clip_json/ --out pose3d/
    gesture-jax export checkpoints/static --out gestures.gjx [--dynamic-run DIR]
    gesture-jax runtime scenario --out runs/scenario

A thin layer: one module per command group (``demo``, ``static``, ``generate``,
``depth``, ``prepare``, ``dynamic``, ``pose3d``, ``export``), each with
``add_parser(subparsers)`` and
functions ``(args, overrides) -> summary`` that call the library. This
module parses the command line, sets up logging and turns the errors a user
can fix (bad config keys, missing files, bad values) into one line on stderr
and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys

from gesture_jax.cli import (demo, depth, dynamic, export, generate, pose3d, prepare, runtime,
                             static, sweep)
from gesture_jax.config import ConfigError

# Commands that take --config.key=value overrides.
CONFIG_COMMANDS = ('train', 'demo', 'train-depth', 'train-dynamic', 'runtime')
# The errors a user can act on: reported in one line, exit status 2.
USER_ERRORS = (ConfigError, FileNotFoundError, NotADirectoryError, PermissionError, FileExistsError,
               ValueError)

# What Ctrl-C left behind, by command (the jobs resume; a robot session does not).
RESUME = 're-run the same command to resume'
INTERRUPTED = {
    'runtime': ('every node was stopped and the session log written; a new run starts a new '
                'session (the robot does not resume by itself)'),
}


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
      prog='gesture-jax', description='Vision-based gesture recognition for HRI (JAX/Flax).',
      formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
  parser.add_argument('-v', '--verbose', action='store_true', help='debug logging')
  sub = parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
  for module in (demo, static, generate, depth, dynamic, prepare, pose3d, export, sweep, runtime):
    module.add_parser(sub)
  return parser


def main(argv=None) -> int:
  argv = list(sys.argv[1:] if argv is None else argv)
  parser = build_parser()
  args, rest = parser.parse_known_args(argv)
  overrides = [a for a in rest if a.startswith('--config.')]
  unknown = [a for a in rest if not a.startswith('--config.')]
  if unknown:
    parser.error(f'unrecognized arguments: {" ".join(unknown)}')
  if overrides and args.command not in CONFIG_COMMANDS:
    parser.error(f'--config.* overrides only apply to {", ".join(CONFIG_COMMANDS)}, '
                 f'got {overrides}')
  logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                      format='%(asctime)s %(levelname)s %(name)s: %(message)s')
  for noisy in ('absl', 'jax._src', 'orbax', 'tensorflow_datasets'):
    logging.getLogger(noisy).setLevel(logging.WARNING)
  try:
    args.func(args, overrides)
  except USER_ERRORS as e:
    if args.verbose:
      raise
    print(f'gesture-jax {args.command}: error: {e}', file=sys.stderr)
    return 2
  except OSError as e:  # a full disk, a file size limit, an I/O error: the path and the cause
    if args.verbose:
      raise
    out = getattr(args, 'out', None) or getattr(args, 'workdir', None)
    where = e.filename or (f'writing under {out}' if out else '')
    print(f'gesture-jax {args.command}: error: {where}{": " if where else ""}{e.strerror or e}',
          file=sys.stderr)
    return 1
  except KeyboardInterrupt:
    print(f'gesture-jax {args.command}: interrupted; {INTERRUPTED.get(args.command, RESUME)}',
          file=sys.stderr)
    return 130
  return 0


if __name__ == '__main__':
  sys.exit(main())
