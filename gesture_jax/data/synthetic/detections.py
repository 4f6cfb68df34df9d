"""OpenPose-like detections of a rendered upper-body video (SPEC 2.1 corruption).

The real pipeline reads OpenPose JSON, not clean joints, so the generator
writes what OpenPose would plausibly report:

- BODY_25 keypoints: the 14 model keypoints, MidHip, eyes and ears, with
  per-video pixel jitter (sigma 1-3 px, more for fast joints), dropped
  joints (0, 0, 0) starting at random and lasting short bursts (more often
  for fast or occluded joints, always outside the image) and confidences in
  `CONFIDENCE_RANGE` (lower for fast or occluded joints).
- Hands: the 21 joints of the drawn hands, jittered, with dropped points and
  bursts where the whole hand is missed (more often for small, distant
  hands).

Values are rounded to OpenPose's precision (0.01 px, 0.001 confidence).

    >>> video = render_body.render_video(seed, subject, 'wave', 0)
    >>> kp = detections.openpose_keypoints(seed, subject, 'wave', 0, video)
    >>> kp['pose'].shape, kp['hand_left'].shape          # (T, 25, 3) (T, 21, 3)
"""

from __future__ import annotations

import numpy as np

from gesture_jax.data.synthetic import motion as motion_lib
from gesture_jax.data.synthetic import seeding
from gesture_jax.kinematics import body
from gesture_jax.pose import hands as hands_lib
from gesture_jax.pose import skeleton

_K = body.Keypoint
# BODY_25 slots of the head points (head2d rows 1..4).
_HEAD_BODY25 = (skeleton.REYE, skeleton.LEYE, skeleton.REAR, skeleton.LEAR)
CONFIDENCE_RANGE = (0.3, 0.95)


def _bursts(rng, start_prob, keep_prob=0.55, max_len=6):
  """Dropped-detection mask [T, J]: bursts start with `start_prob` [T, J]."""
  n, j = start_prob.shape
  dropped = np.zeros((n, j), bool)
  run = np.zeros(j, np.int64)
  start = rng.random((n, j)) < start_prob
  keep = rng.random((n, j)) < keep_prob
  for i in range(n):
    cont = (run > 0) & keep[i] & (run < max_len)
    new = (run == 0) & start[i]
    dropped[i] = cont | new
    run = np.where(dropped[i], run + 1, 0)
  return dropped


def openpose_keypoints(seed: int, subject: dict, class_name: str, video_index: int,
                       render: dict) -> dict:
  """OpenPose-like detections of a rendered video (see the module docstring).

  Args:
    seed, subject, class_name, video_index: as `motion.sample_motion`.
    render: `render_body.render_video(...)` of the same video.

  Returns:
    dict: pose float32 [T, 25, 3] (x, y, confidence) BODY_25, hand_left /
    hand_right float32 [T, 21, 3], jitter_px (the video's body jitter sigma).
  """
  motion = render['motion']
  rng = seeding.rng(seed, seeding.DYNAMIC_KEYPOINTS, subject['index'],
                    motion_lib.class_index(class_name), video_index)
  width, height = motion['width'], motion['height']
  n = len(motion['angles'])
  clean = np.concatenate([motion['joints2d'], motion['head2d'][:, 1:]], axis=1).astype(np.float64)
  slots = np.array(list(body.BODY25_INDEX) + list(_HEAD_BODY25))
  occluded = np.concatenate(
      [render['occluded'][:, :body.NUM_KEYPOINTS], render['occluded'][:, body.NUM_KEYPOINTS + 1:]],
      axis=1)
  # Speed in shoulder widths per frame: fast joints blur and get lost.
  shoulder_px = np.linalg.norm(
      motion['joints2d'][:, _K.RSHOULDER] - motion['joints2d'][:, _K.LSHOULDER], axis=-1)
  speed = np.zeros(clean.shape[:2])
  speed[1:] = np.linalg.norm(np.diff(clean, axis=0), axis=-1)
  speed[0] = speed[1] if n > 1 else 0.0
  fast = np.clip(speed / np.maximum(shoulder_px, 1.0)[:, None] / 0.3, 0.0, 1.0)
  sigma = rng.uniform(1.0, 3.0)
  base = rng.uniform(0.75, 0.92)
  drop_rate = rng.uniform(0.01, 0.04)
  ears = np.zeros(clean.shape[1], bool)
  ears[-2:] = True
  xy = clean + rng.normal(0.0, 1.0, clean.shape) * (sigma * (1.0 + 0.5 * fast))[..., None]
  conf = (base - 0.2 * fast - 0.25 * occluded - 0.15 * ears + rng.normal(0.0, 0.03, fast.shape))
  dropped = _bursts(rng, drop_rate * (1.0 + 4.0 * fast + 6.0 * occluded + 2.0 * ears))
  inside = ((xy[..., 0] >= 0) & (xy[..., 0] <= width - 1) & (xy[..., 1] >= 0) &
            (xy[..., 1] <= height - 1))
  present = inside & ~dropped
  pose = np.zeros((n, skeleton.NUM_BODY_25, 3), np.float32)
  values = np.concatenate([xy, np.clip(conf, *CONFIDENCE_RANGE)[..., None]], axis=-1)
  pose[:, slots] = np.where(present[..., None], values, 0.0)
  # MidHip from the two hips (as OpenPose's BODY_25 places it).
  mid = 0.5 * (clean[:, _K.RHIP] + clean[:, _K.LHIP])
  mid = mid + rng.normal(0.0, sigma, mid.shape)
  hips_ok = present[:, _K.RHIP] & present[:, _K.LHIP]
  mid_conf = np.minimum(values[:, _K.RHIP, 2], values[:, _K.LHIP, 2])
  pose[:, skeleton.MIDHIP] = np.where(hips_ok[:, None], np.concatenate([mid, mid_conf[:, None]], 1),
                                      0.0)

  hands_out = {}
  wrist_depth = motion['joints3d'][:, [_K.LWRIST, _K.RWRIST], 2]
  for s_i, side in enumerate(('left', 'right')):
    joints = render['hand_joints2d'][:, s_i].astype(np.float64)
    side_px = motion['focal_px'] * hands_lib.HAND_EXTENT_M / wrist_depth[:, s_i]
    # Small, distant hands are missed more often (OpenPose hand detector).
    miss_rate = 0.02 + 0.1 * np.clip((25.0 - side_px) / 15.0, 0.0, 1.0)
    missed = _bursts(rng, np.broadcast_to(miss_rate[:, None], (n, 1)).copy())[:, 0]
    hand_occ = render['hand_occluded'][:, s_i]
    hand_speed = np.zeros(n)
    hand_speed[1:] = np.linalg.norm(np.diff(joints[:, 0], axis=0), axis=-1)
    hand_fast = np.clip(hand_speed / np.maximum(side_px, 1.0) / 0.5, 0.0, 1.0)
    h_xy = joints + rng.normal(0.0, 0.6 * sigma, joints.shape)
    h_conf = (rng.uniform(0.45, 0.9) - 0.25 * hand_fast[:, None] - 0.2 * hand_occ +
              rng.normal(0.0, 0.05, hand_occ.shape))
    h_drop = rng.random(hand_occ.shape) < 0.03 + 0.25 * hand_occ
    h_inside = ((h_xy[..., 0] >= 0) & (h_xy[..., 0] <= width - 1) & (h_xy[..., 1] >= 0) &
                (h_xy[..., 1] <= height - 1))
    ok = h_inside & ~h_drop & ~missed[:, None]
    kp = np.zeros((n, skeleton.NUM_HAND_21, 3), np.float32)
    kp[..., :2] = np.where(ok[..., None], h_xy, 0.0)
    kp[..., 2] = np.where(ok, np.clip(h_conf, *CONFIDENCE_RANGE), 0.0)
    hands_out[side] = kp
  return {
      'pose': _quantize_keypoints(pose), 'hand_left': _quantize_keypoints(hands_out['left']),
      'hand_right': _quantize_keypoints(hands_out['right']), 'jitter_px': float(sigma)
  }


def _quantize_keypoints(keypoints: np.ndarray) -> np.ndarray:
  """(x, y) to 0.01 px and confidence to 0.001, as float32 (OpenPose-like precision)."""
  out = np.asarray(keypoints, np.float64).copy()
  out[..., :2] = np.round(out[..., :2], 2)
  out[..., 2] = np.round(out[..., 2], 3)
  return out.astype(np.float32)
