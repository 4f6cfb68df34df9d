"""A tiny static run and a tiny depth run, trained once per test session.

The static run is ``static_synthetic:tiny`` for one epoch on 3 synthetic
subjects; the depth run is ``depth_estimators:tiny`` for one epoch on frame
tables drawn from a weak-perspective arm model (a pose seen at depth d is the
template scaled by focal / d), seeded into the run's frame cache so the job
skips the world generator. Both go through the real training jobs, so the
loaders read what those write.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from gesture_jax.pose import hands

FOCAL_PX = 168.0  # The static run's synthetic camera (160 x 120).
DEPTH_FOCAL_PX = 500.0

# UPPER_8 template in metres, image axes (x right, y down), neck at the origin.
_TEMPLATE = np.array([[0.0, -0.25], [0.0, 0.0], [-0.18, 0.0], [-0.25, 0.25], [-0.22, 0.0],
                      [0.18, 0.0], [0.25, 0.25], [0.3, 0.45]], np.float32)


def _frame_table(rng, frames: int, subjects: list[str]) -> dict:
  depth = rng.uniform(1.5, 5.0, frames).astype(np.float32)
  stature = rng.uniform(0.9, 1.1, frames).astype(np.float32)
  centre = rng.uniform([200, 150], [440, 330], (frames, 2)).astype(np.float32)
  offsets = _TEMPLATE[None] + rng.normal(0, 0.02, (frames, 8, 2)).astype(np.float32)
  xy = centre[:, None] + DEPTH_FOCAL_PX * stature[:, None, None] * offsets / depth[:, None, None]
  pose = np.zeros((frames, 25, 3), np.float32)
  pose[:, :8, :2], pose[:, :8, 2] = xy, 0.9
  wrist_depth = (depth[:, None] + rng.normal(0, 0.05, (frames, 2))).astype(np.float32)
  boxes = []
  for k, (e, w) in enumerate(((6, 7), (3, 4))):
    c, s, a = hands.forearm_box(xy[:, e], xy[:, w], wrist_depth[:, k], DEPTH_FOCAL_PX)
    boxes.append(np.concatenate(
        [np.asarray(c), np.asarray(s)[:, None],
         np.asarray(a)[:, None]], -1))
  return {
      'pose': pose, 'hand_left': np.zeros((frames, 21, 3), np.float32), 'hand_right': np.zeros(
          (frames, 21, 3), np.float32), 'neck_depth': depth, 'wrist_depth': wrist_depth,
      'hand_boxes': np.stack(boxes, 1).astype(np.float32),
      'focal_px': np.full(frames, DEPTH_FOCAL_PX, np.float32),
      'subject': np.asarray([subjects[i % len(subjects)] for i in range(frames)]),
      'video': np.asarray([f'v{i // 8:03d}' for i in range(frames)])
  }


@pytest.fixture(scope='session')
def static_run(tmp_path_factory) -> str:
  from gesture_jax import config as config_lib
  from gesture_jax.data.synthetic import static_hands
  from gesture_jax.tasks import static_gestures
  root = tmp_path_factory.mktemp('static_run')
  raw = str(root / 'raw')
  static_hands.generate_static_dataset(raw, subjects=3, frames_per_class=2, seed=0, width=160,
                                       height=120, focal_px=FOCAL_PX, progress=False)
  config = config_lib.load_config(
      'static_synthetic:tiny',
      [
          f'--config.data.manual_dir={raw}',
          f'--config.data.data_dir={root / "tfds"}',
          '--config.phases.all.epochs=1',
          # float32 on every CPU: 'auto' is bfloat16 where the CPU has bf16 units, and the tests
          # comparing one frame's embedding with a batch's (batch-dependent bf16 rounding, ~0.2 %)
          # are about the pipelines, not the dtype (tests/test_precision.py covers that).
          '--config.model.dtype=float32'
      ])
  static_gestures.train_static(config, str(root / 'run'))
  return str(root / 'run')


@pytest.fixture(scope='session')
def depth_run(tmp_path_factory) -> str:
  from gesture_jax import config as config_lib
  from gesture_jax import files
  from gesture_jax.tasks import depth_estimators
  run = tmp_path_factory.mktemp('depth_run') / 'run'
  rng = np.random.default_rng(0)
  cache = run / 'frames'
  cache.mkdir(parents=True)
  for split, frames, subjects in (('train', 96, ['s0', 's1']), ('validation', 32, ['s2']),
                                  ('test', 32, ['s3'])):
    np.savez(cache / f'{split}.npz', **_frame_table(rng, frames, subjects))
  files.write_json(os.fspath(cache / 'skips.json'), {})
  config = config_lib.load_config('depth_estimators:tiny',
                                  ['--config.phases.all.epochs=1', '--config.train.batch_size=32'])
  depth_estimators.train_depth_estimators(config, str(run))
  return str(run)
