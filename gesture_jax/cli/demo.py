"""`gesture-jax demo`: the whole chain on built-in synthetic data (thesis ch. 3 and 4).

    gesture-jax demo [--out DIR] [--static-only]

Stages, each resumable (re-running the same command skips what is done):

1. static: OpenSign-format RGB-D frames of synthetic subjects -> hand-crop
   TFDS set -> the SmallCNN (``static_synthetic:quick``; ``--config.*``
   overrides apply to this config) -> ``<out>/static``;
2. world: synthetic upper-body gesture videos in the IsoGD layout (12 classes
   by default, split 3:1:1 by subject) -> ``<out>/data/dynamic``;
3. depth: the estimators f_n, f_l, f_r trained on the world's training
   subjects (``depth_estimators:demo``) -> ``<out>/depth``;
4. prepare: per video the tracked person, filtering, f_n neck depth, scale
   normalization, 129-d pose vectors, hand boxes from f_l / f_r, rotated
   crops and the static CNN's embeddings -> ``<out>/prepared``;
5. dynamic: the CNN-LSTM with the top-K curriculum
   (``dynamic_synthetic:quick``) -> ``<out>/dynamic``.

Stages 2 and 3 need nothing from stage 1, so they run in a background
process (``--no-overlap``: one after the other) at a lower CPU priority
(``nice`` 10) beside it, their output in ``<out>/world_depth.log``; so
does stage 4's work up to the hand boxes (``dynamic_prepare.prepare_poses``:
tracking, filtering, depths, pose vectors), leaving only the crops and the
CNN for after stage 1. On 2 CPU cores one training process leaves a core
partly idle (XLA's CPU convolutions do not use both cores fully): the
background work fills it, and the static training, the longest stage, keeps
most of the CPU.

``<out>/summary.json`` collects each stage's figures (``static.*``,
``depth.neck_rel_error``, ``dynamic.test_accuracy``, ``dynamic.num_classes``,
``dynamic.num_test``, seconds per stage; with the overlap, ``dynamic_data``,
``depth`` and ``poses`` are the background process's own times and
``wait_for_depth`` the time the main process waited for it); every run
folder holds its PNGs.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import sys
import time

from gesture_jax import files

DESCRIPTION = """\
Runs the framework end to end on built-in synthetic data: the static hand-gesture
CNN on OpenSign-format RGB-D crops, the depth estimators on synthetic IsoGD-style
gesture videos, the preparation of those videos (pose vectors + the CNN's hand
embeddings) and the CNN-LSTM with its curriculum, each evaluated on unseen
synthetic subjects. Writes summary.json and each run's PNGs under --out.
--config.* overrides apply to the static stage's config (static_synthetic:quick).
"""
# The stages' experiments (they ship with the package).
STATIC_CONFIG = 'static_synthetic:quick'
DEPTH_CONFIG = 'depth_estimators:demo'
DYNAMIC_CONFIG = 'dynamic_synthetic:quick'


def add_parser(sub) -> None:
  """Adds `demo` to an argparse subparsers object."""
  p = sub.add_parser('demo', help='end-to-end run on built-in synthetic data (minutes on CPU)',
                     description=DESCRIPTION)
  p.add_argument('--out', default=None,
                 help='run directory (default: checkpoints/demo-<timestamp>)')
  p.add_argument('--subjects', type=int, default=40,
                 help='static: synthetic subjects (split 3:1:1: 24 train, 8 validation, 8 test)')
  p.add_argument('--frames-per-class', type=int, default=12,
                 help='static: frames per subject and class')
  p.add_argument('--epochs', type=int, default=None, help='static: override the training epochs')
  p.add_argument('--dynamic-subjects', type=int, default=20,
                 help='dynamic: synthetic subjects of the gesture videos (split 3:1:1)')
  p.add_argument('--classes', type=int, default=12, help='dynamic: gesture classes')
  p.add_argument('--videos-per-class', type=int, default=2,
                 help='dynamic: videos per subject and class')
  p.add_argument('--static-only', action='store_true',
                 help='stop after the static stage (the demo of version 1)')
  p.add_argument('--seed', type=int, default=0, help='data and training seed')
  p.add_argument('--no-overlap', dest='overlap', action='store_false',
                 help='run the world and depth stages after the static stage, not beside it')
  p.set_defaults(func=run_demo)


def _check_args(args) -> None:
  for name in ('subjects', 'frames_per_class', 'dynamic_subjects', 'classes', 'videos_per_class'):
    if getattr(args, name) < 1:
      raise ValueError(f'--{name.replace("_", "-")} must be >= 1, got {getattr(args, name)}')
  for name in ('subjects', 'dynamic_subjects'):
    if getattr(args, name) < 5:
      raise ValueError(f'--{name.replace("_", "-")} must be >= 5 (split 3:1:1 by subject), got '
                       f'{getattr(args, name)}')
  if args.epochs is not None and args.epochs < 1:
    raise ValueError(f'--epochs must be >= 1, got {args.epochs}')
  if args.classes < 2:
    raise ValueError(f'--classes must be >= 2 (a classifier needs two), got {args.classes}')


def _configs(args, out: str, overrides):
  """The three stages' configs, loaded and checked before any data is written."""
  from gesture_jax import config as config_lib
  from gesture_jax.tasks import depth_estimators, dynamic_gestures, static_gestures
  raw = os.path.join(out, 'data', 'static')
  static_overrides = [
      f'--config.data.manual_dir={raw}', f'--config.data.data_dir={os.path.join(out, "tfds")}',
      f'--config.seed={args.seed}', *overrides
  ]
  if args.epochs is not None:
    static_overrides.append(f'--config.phases.all.epochs={args.epochs}')
  static = config_lib.load_config(STATIC_CONFIG, static_overrides)
  static_gestures.validate(static, os.path.join(out, 'static'), check_data=False)
  world = os.path.join(out, 'data', 'dynamic')
  depth = config_lib.load_config(DEPTH_CONFIG, [f'--config.seed={args.seed}'])
  depth_estimators.validate(depth, os.path.join(out, 'depth'))  # (the world comes later)
  depth.data.dir = world
  dynamic = config_lib.load_config(
      DYNAMIC_CONFIG,
      [f'--config.data.prepared_dir={os.path.join(out, "prepared")}', f'--config.seed={args.seed}'])
  # The curriculum pretrains on the top-K of the world's classes: with fewer
  # classes than the config's K (6 of 12), on half of them (none below 4).
  if dynamic.curriculum.top_k >= args.classes:
    half = args.classes // 2
    dynamic.curriculum.top_k = half if half >= 2 else 0
    print(f'dynamic: curriculum.top_k={dynamic.curriculum.top_k} for --classes {args.classes}')
  dynamic_gestures.validate_config(dynamic)
  _check_dynamic_batches(args, dynamic)
  return raw, static, world, depth, dynamic


def _check_dynamic_batches(args, dynamic) -> None:
  """The world's training videos (and its top-K share) must fill one batch of the dynamic stage."""
  from gesture_jax.data import splits
  per_class = args.videos_per_class * splits.split_sizes(args.dynamic_subjects)['train']
  top_k = dynamic.curriculum.top_k
  # The pretraining sees the top-K classes only (equal counts here: K of them).
  smallest = per_class * (top_k or args.classes)
  batch = int(dynamic.train.batch_size)
  if smallest < batch:
    share = f' ({smallest} in the top-{top_k} pretraining)' if top_k else ''
    raise ValueError(
        f'--classes {args.classes} --videos-per-class {args.videos_per_class} '
        f'--dynamic-subjects {args.dynamic_subjects} give {per_class * args.classes} training '
        f'videos{share}, fewer than the dynamic stage\'s batch of {batch}: use '
        f'--videos-per-class {-(-batch * args.videos_per_class // smallest)} or more')


def _static_summary(result: dict, run: str) -> dict:
  return {
      'test_accuracy': result['test']['accuracy'], 'num_test': result['test']['num_examples'],
      'validation_accuracy': result['validation']['accuracy'],
      'per_class_test_accuracy': {k: v['accuracy'] for k, v in result['test']['per_class'].items()},
      'classes': result['classes'], 'run_dir': os.path.abspath(run),
      'bad_samples': result.get('bad_samples', 0)
  }


BACKGROUND_NICE = 10  # The background stages' CPU priority, relative to the main process.
WORLD_DEPTH_LOG = 'world_depth.log'
WORLD_DEPTH_RESULT = 'world_depth.json'


def _world_and_depth(world: str, depth_config, depth_run: str, world_kwargs: dict, workers: int,
                     progress: bool = True, poses_dir: str | None = None) -> dict:
  """Stages 2 and 3: the synthetic world, then the depth estimators on it.

  With ``poses_dir``, also stage 4's work but the CNN (``prepare_synthetic_poses``
  into the prepared folder ``poses_dir``), which needs only the world and the
  depth estimators.
  """
  from gesture_jax.tasks import depth_estimators, dynamic_pipeline
  t0 = time.perf_counter()
  dynamic_pipeline.synthetic_world(world, num_workers=workers, progress=progress, **world_kwargs)
  t1 = time.perf_counter()
  depth = depth_estimators.train_depth_estimators(depth_config, depth_run)
  t2 = time.perf_counter()
  seconds = {'dynamic_data': round(t1 - t0, 1), 'depth': round(t2 - t1, 1)}
  if poses_dir is not None:
    dynamic_pipeline.prepare_synthetic_poses(world, poses_dir, depth_run=depth_run, workers=workers,
                                             progress=progress)
    seconds['poses'] = round(time.perf_counter() - t2, 1)
  return {
      'depth': {
          'neck_rel_error': depth['neck']['mean_relative_error'],
          'wrist_rel_error': depth['wrist_mean_relative_error'], 'box_iou_median': depth['box_iou']
                                                                                   ['median'],
          'num_test_frames': depth['frames']['test'], 'run_dir': os.path.abspath(depth_run)
      }, 'seconds': seconds
  }


def _background_main(out: str, world: str, depth_config, depth_run: str, world_kwargs: dict,
                     poses_dir: str | None = None) -> None:
  """The background process: stages 2 and 3 at a lower priority, output to the log file."""
  log_path = os.path.join(out, WORLD_DEPTH_LOG)
  with open(log_path, 'a', buffering=1) as log_file:
    os.dup2(log_file.fileno(), 1)
    os.dup2(log_file.fileno(), 2)
    sys.stdout = sys.stderr = log_file
    try:
      os.nice(BACKGROUND_NICE)
    except OSError:  # (not permitted: same priority)
      pass
    result = _world_and_depth(world, depth_config, depth_run, world_kwargs, workers=1,
                              poses_dir=poses_dir)
    files.write_json(os.path.join(out, WORLD_DEPTH_RESULT), result)


class _Background:
  """Stages 2, 3 (and the pose pass) in a spawned process; `result()` waits and reads its figures."""

  def __init__(self, out: str, world: str, depth_config, depth_run: str, world_kwargs: dict,
               poses_dir: str | None = None):
    self.log = os.path.join(out, WORLD_DEPTH_LOG)
    self.result_path = os.path.join(out, WORLD_DEPTH_RESULT)
    if os.path.exists(self.result_path):  # A finished re-run resumes (the stages skip work).
      os.remove(self.result_path)
    os.makedirs(out, exist_ok=True)
    ctx = multiprocessing.get_context('spawn')  # (JAX is not fork-safe.)
    self.process = ctx.Process(target=_background_main, name='gesture-jax-demo-world-depth',
                               args=(out, world, depth_config, depth_run, world_kwargs, poses_dir))
    self.process.start()

  def result(self) -> dict:
    self.process.join()
    if self.process.exitcode != 0 or not os.path.exists(self.result_path):
      tail = ''
      if os.path.exists(self.log):
        with open(self.log, errors='replace') as f:
          tail = ''.join(f.readlines()[-15:])
      raise RuntimeError(f'demo: the world / depth stage failed (exit code {self.process.exitcode}'
                         f'); its log is {self.log}:\n{tail}')
    with open(self.result_path) as f:
      return json.load(f)

  def stop(self) -> None:
    if self.process.is_alive():
      self.process.terminate()
      self.process.join(10)


def run_demo(args, overrides=()) -> dict:
  from gesture_jax.data.synthetic import static_hands
  from gesture_jax.tasks import dynamic_gestures, dynamic_pipeline, static_gestures
  _check_args(args)
  out = args.out or os.path.join('checkpoints', 'demo-' + time.strftime('%Y%m%d-%H%M%S'))
  # Every config, override and output folder is checked before any data is written.
  raw, static_config, world, depth_config, dynamic_config = _configs(args, out, overrides)
  seconds, summary = {}, {}
  start = t0 = time.perf_counter()

  def lap(stage):
    nonlocal t0
    now = time.perf_counter()
    seconds[stage] = round(now - t0, 1)
    t0 = now

  def save():
    files.write_json(
        os.path.join(out, 'summary.json'),
        {**summary, 'seconds': {**seconds, 'total': round(time.perf_counter() - start, 1)}})

  world_kwargs = dict(subjects=args.dynamic_subjects, classes=args.classes,
                      videos_per_class=args.videos_per_class, seed=args.seed)
  depth_run = os.path.join(out, 'depth')
  overlap = getattr(args, 'overlap', True) and not args.static_only
  prepared_dir = os.path.join(out, 'prepared')
  background = _Background(out, world, depth_config, depth_run, world_kwargs,
                           poses_dir=prepared_dir) if overlap else None
  try:
    # 1. Static hand gestures.
    if not os.path.exists(os.path.join(raw, 'ground_truth.jsonl')):  # Re-running resumes.
      # overwrite=True only replaces a partial set the generator itself left.
      static_hands.generate_static_dataset(raw, subjects=args.subjects,
                                           frames_per_class=args.frames_per_class, seed=args.seed,
                                           num_workers=min(2,
                                                           os.cpu_count() or 1), overwrite=True)
    lap('static_data')
    static_run = os.path.join(out, 'static')
    result = static_gestures.train_static(static_config, static_run)
    summary['static'] = _static_summary(result, static_run)
    lap('static')
    save()
    print(f"static gestures: test accuracy {summary['static']['test_accuracy']:.4f} on "
          f"{summary['static']['num_test']} crops of unseen synthetic subjects")
    if args.static_only:
      print(f'run directory: {os.path.abspath(out)}')
      return {**summary, 'seconds': seconds}

    # 2. The gesture videos; 3. the depth estimators on their training subjects.
    if background is not None:
      print(f'waiting for the world / depth stages (log: {background.log})')
      done = background.result()
      lap('wait_for_depth')
      seconds.update(done['seconds'])
    else:
      done = _world_and_depth(world, depth_config, depth_run, world_kwargs,
                              workers=min(2,
                                          os.cpu_count() or 1))
      seconds.update(done['seconds'])
      t0 = time.perf_counter()
  finally:
    if background is not None:
      background.stop()
  summary['depth'] = done['depth']
  save()
  print(f"depth estimators: neck depth mean relative error "
        f"{100 * summary['depth']['neck_rel_error']:.2f} %, wrists "
        f"{100 * summary['depth']['wrist_rel_error']:.2f} % on unseen subjects")

  # 4. Stage 1 of the multi-stage training; 5. the CNN-LSTM.
  prepared = dynamic_pipeline.prepare_synthetic(world, prepared_dir, static_run=static_run,
                                                depth_run=depth_run,
                                                workers=min(2,
                                                            os.cpu_count() or 1))
  summary['prepare'] = {
      'splits': prepared['splits'], 'report': prepared['report'], 'out_dir': prepared['out_dir']
  }
  lap('prepare')
  dynamic_run = os.path.join(out, 'dynamic')
  result = dynamic_gestures.train_dynamic(dynamic_config, dynamic_run)
  summary['dynamic'] = {
      'test_accuracy': result['test']
                       ['accuracy'], 'test_top5_accuracy': result['test'].get('top5_accuracy'),
      'validation_accuracy': result['validation']['accuracy'], 'num_classes': result['num_classes'],
      'num_test': result['num_test'], 'classes': result['classes'],
      'run_dir': os.path.abspath(dynamic_run)
  }
  lap('dynamic')
  save()
  print(f"dynamic gestures: test accuracy {summary['dynamic']['test_accuracy']:.4f} on "
        f"{summary['dynamic']['num_test']} videos of unseen synthetic subjects "
        f"({summary['dynamic']['num_classes']} classes)")
  print(f"{round(time.perf_counter() - start)} s; run directory: {os.path.abspath(out)}")
  return {**summary, 'seconds': seconds}
