"""The synthetic dynamic-gesture chain, resumable: world -> prepared records (stage 1).

    >>> from gesture_jax.tasks import dynamic_pipeline as dpl
    >>> world = dpl.synthetic_world('runs/x/world', subjects=20, classes=12)
    >>> summary = dpl.prepare_synthetic(world, 'runs/x/prepared', static_run='checkpoints/demo',
    ...                                 depth_run='checkpoints/depth')
    >>> summary['out_dir']                    # -> config.data.prepared_dir of train_dynamic

What ``gesture-jax demo`` and ``gesture-jax sweep`` run before training the
CNN-LSTM: the synthetic IsoGD-style world (``data.synthetic.upper_body``)
is generated once (a folder with its ``info.json`` is reused; one without it
is a partial set the generator replaces), then prepared by
``data.dynamic_prepare`` (its done markers make a re-run skip finished
shards; a folder prepared with other settings is an error, so a sweep gives
each preparation variant its own folder). Without a depth run the world's
ground-truth depths stand in for the estimators.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping

from gesture_jax.data import dynamic_prepare

# The demo-sized world: 12 classes x 20 subjects (12 train / 4 validation /
# 4 test) x 2 videos, 40-80 frames at 10 fps, 320 x 240.
WORLD_DEFAULTS = dict(subjects=20, classes=12, videos_per_class=2, seed=0)


def synthetic_world(out_dir: str, *, num_workers: int = 2, progress: bool = True, **world) -> str:
  """The synthetic world in `out_dir`, generated unless a finished one is there.

  Args:
    out_dir: the world's folder.
    num_workers: rendering processes.
    progress: tqdm bar.
    **world: ``upper_body.generate_dynamic_dataset`` arguments (subjects,
      classes, videos_per_class, seed, frames, ...), over `WORLD_DEFAULTS`.

  Returns:
    out_dir. A finished world made with other arguments is an error (its
    ``info.json`` records them).
  """
  from gesture_jax.data.synthetic import upper_body
  kwargs = {**WORLD_DEFAULTS, **world}
  info_path = os.path.join(out_dir, 'info.json')
  if os.path.isfile(info_path):
    with open(info_path) as f:
      info = json.load(f)
    made = {
        'subjects': info.get('num_subjects'), 'videos_per_class': info.get('videos_per_class'),
        'seed': info.get('seed')
    }
    want = {k: kwargs[k] for k in made}
    classes = kwargs['classes']
    names_ok = (len(info.get('classes', ())) == classes if isinstance(classes, int) else list(
        info.get('classes', ())) == list(classes))
    if made != want or not names_ok:
      raise FileExistsError(f'{out_dir} holds a synthetic world made with {made} and classes '
                            f'{info.get("classes")}, not {want} and {classes}; remove it or '
                            'choose another folder')
    return out_dir
  upper_body.generate_dynamic_dataset(out_dir, num_workers=num_workers, progress=progress,
                                      overwrite=True, **kwargs)
  return out_dir


def prepare_synthetic(world_dir: str, out_dir: str, *, static_run: str | None,
                      depth_run: str | None = None, options: Mapping | None = None,
                      workers: int = 2, num_shards: int = 4, progress: bool = True) -> dict:
  """Prepares a synthetic world (``dynamic_prepare.prepare``; resumable).

  Args:
    world_dir: a `synthetic_world` folder.
    out_dir: the prepared folder.
    static_run: the static-gesture run whose CNN embeds the hands; None:
      pose only.
    depth_run: the depth estimators' run; None: the world's ground-truth
      depths.
    options: ``dynamic_prepare.PrepareConfig`` fields (e.g. filter_window,
      scale_normalization) over the world's camera.
    workers: preparation processes.
    num_shards: shards per split.
    progress: tqdm bar.

  Returns:
    ``dynamic_prepare.prepare``'s summary.
  """
  info, config, jobs, bad_lines = _synthetic_jobs(world_dir, depth_run, options)
  return dynamic_prepare.prepare(jobs, out_dir, config, static_run=static_run, depth_run=depth_run,
                                 bad_lines=bad_lines, workers=workers, num_shards=num_shards,
                                 progress=progress, dataset='synthetic',
                                 class_names=info['classes'])


def prepare_synthetic_poses(world_dir: str, out_dir: str, *, depth_run: str | None = None,
                            options: Mapping | None = None, workers: int = 2, num_shards: int = 4,
                            progress: bool = True) -> dict:
  """``dynamic_prepare.prepare_poses`` of a synthetic world: `prepare_synthetic`'s work
  but the CNN, done ahead (same arguments but ``static_run``)."""
  _, config, jobs, _ = _synthetic_jobs(world_dir, depth_run, options)
  return dynamic_prepare.prepare_poses(jobs, out_dir, config, depth_run=depth_run, workers=workers,
                                       num_shards=num_shards, progress=progress)


def _synthetic_jobs(world_dir: str, depth_run: str | None, options: Mapping | None):
  """(world info, PrepareConfig, jobs, bad list lines) of a synthetic world."""
  with open(os.path.join(world_dir, 'info.json')) as f:
    info = json.load(f)
  config = dynamic_prepare.PrepareConfig(
      **{
          'focal_px': float(info['focal_px']), 'fps_fallback': float(info['fps']),
          'depth_source': 'estimators' if depth_run else 'ground_truth', **dict(options or {})
      })
  jobs, bad_lines = dynamic_prepare.read_jobs(world_dir, with_ground_truth=True)
  return info, config, jobs, bad_lines
