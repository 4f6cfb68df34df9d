"""Synthetic crowds written as OpenPose writes them: several people per file, any order."""

import numpy as np

from gesture_jax.pose import openpose, skeleton

# A standing person in units of the trunk (neck -> mid-hip), x right, y down,
# origin at the neck; BODY_25 order.
TEMPLATE = np.array([(0.0, -0.35), (0.0, 0.0), (-0.35, 0.0), (-0.45, 0.45), (-0.5, 0.85),
                     (0.35, 0.0), (0.45, 0.45), (0.5, 0.85), (0.0, 1.0), (-0.2, 1.0), (-0.22, 1.6),
                     (-0.22, 2.2), (0.2, 1.0), (0.22, 1.6), (0.22, 2.2), (-0.07, -0.42),
                     (0.07, -0.42), (-0.15, -0.38), (0.15, -0.38), (0.28, 2.3), (0.32, 2.28),
                     (0.2, 2.25), (-0.28, 2.3), (-0.32, 2.28), (-0.2, 2.25)])


def person(neck_xy, trunk_px, conf, rng=None, jitter_px=0.0):
  """[25, 3] BODY_25 keypoints of a standing person with its neck at neck_xy."""
  xy = np.asarray(neck_xy, np.float64) + TEMPLATE * trunk_px
  if rng is not None and jitter_px:
    xy = xy + rng.normal(0.0, jitter_px, xy.shape)
  return np.concatenate([xy, np.full((skeleton.NUM_BODY_25, 1), conf)], axis=1)


def write_crowd(directory, frames, rng, video='crowd'):
  """Writes frames (T lists of [25, 3] people, None = absent) in OpenPose's naming,
  each frame's people in a random order.

  Returns:
    T lists: the written order (original person index per listed person).
  """
  orders = []
  for t, people in enumerate(frames):
    present = [i for i, p in enumerate(people) if p is not None]
    order = [present[k] for k in rng.permutation(len(present))]
    poses = np.stack([people[i] for i in order]) if order else np.zeros((0, 25, 3))
    openpose.write_people(directory / openpose.frame_filename(video, t), poses)
    orders.append(order)
  return orders
