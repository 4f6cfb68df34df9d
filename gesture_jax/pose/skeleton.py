"""Keypoint layouts: BODY_25, COCO-18 and the 21-point OpenPose hand.

Index constants name the joints so that code reads `pose[..., RWRIST, :]`
instead of `pose[..., 4, :]`. Keypoint arrays are `[..., J, 3]` with
`(x, y, confidence)` in pixels; an undetected joint is `(0, 0, 0)` as in
OpenPose output.

    >>> from gesture_jax.pose import skeleton
    >>> skeleton.BODY_25[skeleton.RWRIST]
    'RWrist'
    >>> body25 = skeleton.coco18_to_body25(coco_pose)   # [..., 18, 3] -> [..., 25, 3]
    >>> ok = skeleton.present_mask(body25)               # [..., 25] bool
    >>> flipped = skeleton.mirror_keypoints(body25, 640, skeleton.BODY_25_MIRROR)
"""

from __future__ import annotations

import numpy as np

# OpenPose BODY_25 order (openpose/doc/output.md, "Pose Output Format (BODY_25)").
BODY_25 = (
    'Nose',
    'Neck',
    'RShoulder',
    'RElbow',
    'RWrist',
    'LShoulder',
    'LElbow',
    'LWrist',
    'MidHip',
    'RHip',
    'RKnee',
    'RAnkle',
    'LHip',
    'LKnee',
    'LAnkle',
    'REye',
    'LEye',
    'REar',
    'LEar',
    'LBigToe',
    'LSmallToe',
    'LHeel',
    'RBigToe',
    'RSmallToe',
    'RHeel',
)
NUM_BODY_25 = len(BODY_25)

NOSE = 0
NECK = 1
RSHOULDER = 2
RELBOW = 3
RWRIST = 4
LSHOULDER = 5
LELBOW = 6
LWRIST = 7
MIDHIP = 8
RHIP = 9
RKNEE = 10
RANKLE = 11
LHIP = 12
LKNEE = 13
LANKLE = 14
REYE = 15
LEYE = 16
REAR = 17
LEAR = 18
LBIGTOE = 19
LSMALLTOE = 20
LHEEL = 21
RBIGTOE = 22
RSMALLTOE = 23
RHEEL = 24

# SPEC 4: the upper body used by the pose features, Neck is the root.
UPPER_8 = (NOSE, NECK, RSHOULDER, RELBOW, RWRIST, LSHOULDER, LELBOW, LWRIST)

# OpenPose COCO order (18 joints, no MidHip and no feet).
COCO_18 = tuple(name for name in BODY_25[:19] if name != 'MidHip')
NUM_COCO_18 = len(COCO_18)

# COCO18_TO_BODY25[i] is the BODY_25 index of COCO joint i.
COCO18_TO_BODY25 = tuple(BODY_25.index(name) for name in COCO_18)

# OpenPose hand order: wrist, then 4 joints per finger from the base to the tip.
HAND_21 = (
    'Wrist',
    'ThumbCMC',
    'ThumbMCP',
    'ThumbIP',
    'ThumbTip',
    'IndexMCP',
    'IndexPIP',
    'IndexDIP',
    'IndexTip',
    'MiddleMCP',
    'MiddlePIP',
    'MiddleDIP',
    'MiddleTip',
    'RingMCP',
    'RingPIP',
    'RingDIP',
    'RingTip',
    'PinkyMCP',
    'PinkyPIP',
    'PinkyDIP',
    'PinkyTip',
)
NUM_HAND_21 = len(HAND_21)
HAND_WRIST = 0
HAND_THUMB = (1, 2, 3, 4)
HAND_INDEX = (5, 6, 7, 8)
HAND_MIDDLE = (9, 10, 11, 12)
HAND_RING = (13, 14, 15, 16)
HAND_PINKY = (17, 18, 19, 20)
HAND_FINGERS = (HAND_THUMB, HAND_INDEX, HAND_MIDDLE, HAND_RING, HAND_PINKY)


def coco18_to_body25(keypoints):
  """Reorders COCO-18 keypoints into BODY_25 slots.

  MidHip, which COCO lacks, is the mean of RHip and LHip when both are
  present (confidence > 0), with the smaller of their confidences: a derived
  joint is no surer than its weaker source. It is (0, 0, 0) otherwise, and so
  are the six foot joints.

  Works for numpy and jax arrays (array-API namespace of the input).

  Args:
    keypoints: [..., 18, 3] (x, y, confidence) in COCO-18 order.

  Returns:
    [..., 25, 3] (x, y, confidence) in BODY_25 order.
  """
  xp = _namespace(keypoints)
  if keypoints.shape[-2:] != (NUM_COCO_18, 3):
    raise ValueError(f'expected COCO-18 keypoints [..., 18, 3], got {tuple(keypoints.shape)}')
  # Source COCO index for every BODY_25 slot; -1 marks slots COCO lacks.
  source = [-1] * NUM_BODY_25
  for coco_index, body_index in enumerate(COCO18_TO_BODY25):
    source[body_index] = coco_index
  zero = xp.zeros_like(keypoints[..., 0, :])
  rhip = keypoints[..., COCO_18.index('RHip'), :]
  lhip = keypoints[..., COCO_18.index('LHip'), :]
  both = (rhip[..., 2] > 0) & (lhip[..., 2] > 0)
  mid_xy = 0.5 * (rhip[..., :2] + lhip[..., :2])
  mid_c = xp.minimum(rhip[..., 2], lhip[..., 2])
  mid = xp.concat([mid_xy, mid_c[..., None]], axis=-1)
  mid = xp.where(both[..., None], mid, zero)
  slots = []
  for body_index, coco_index in enumerate(source):
    if body_index == MIDHIP:
      slots.append(mid)
    elif coco_index < 0:
      slots.append(zero)
    else:
      slots.append(keypoints[..., coco_index, :])
  return xp.stack(slots, axis=-2)


def _namespace(x):
  if hasattr(x, '__array_namespace__'):
    return x.__array_namespace__()
  return np


# ---------------------------------------------------------------------------
# Missing joints and left/right mirroring
# ---------------------------------------------------------------------------


def _mirror_map(names):

  def partner(name):
    if name[0] == 'R' and 'L' + name[1:] in names:
      return 'L' + name[1:]
    if name[0] == 'L' and 'R' + name[1:] in names:
      return 'R' + name[1:]
    return name

  return tuple(names.index(partner(name)) for name in names)


# BODY_25_MIRROR[i] is the joint that i becomes in a horizontally mirrored
# image (RShoulder <-> LShoulder, ...); centre joints map to themselves.
BODY_25_MIRROR = _mirror_map(BODY_25)
COCO_18_MIRROR = _mirror_map(COCO_18)
# UPPER_8 positions (Nose, Neck, RSh, REl, RWr, LSh, LEl, LWr) mirrored.
UPPER_8_MIRROR = tuple(UPPER_8.index(BODY_25_MIRROR[j]) for j in UPPER_8)


def present_mask(keypoints):
  """Which joints are detected: ``bool[..., J]`` for keypoints ``[..., J, C]``.

  A joint is missing when (x, y) = (0, 0) (OpenPose's "not detected"), when
  any of its values is NaN or inf, or, with a confidence channel (C >= 3),
  when the confidence is negative. Everything else is present (a confidence
  of exactly 0 with non-zero coordinates counts as present: OpenPose never
  writes that, and dropping it would hide a real coordinate).

  Works for numpy and jax arrays (jit/vmap-able).
  """
  xp = _namespace(keypoints)
  xy = keypoints[..., :2]
  finite = xp.all(xp.isfinite(keypoints), axis=-1)
  nonzero = xp.any(xy != 0, axis=-1)
  present = finite & nonzero
  if keypoints.shape[-1] >= 3:
    present = present & (keypoints[..., 2] >= 0)
  return present


def clean_keypoints(keypoints):
  """Keypoints with every missing joint (``present_mask``) set to all zeros.

  NaN/inf values and negative confidences thus become OpenPose's (0, 0, 0),
  so downstream arithmetic never sees them. Same shape and dtype.
  """
  xp = _namespace(keypoints)
  present = present_mask(keypoints)
  return xp.where(present[..., None], keypoints, xp.zeros_like(keypoints))


def mirror_keypoints(keypoints, width, mirror_map=None):
  """Keypoints of the horizontally mirrored image.

  ``x -> (width - 1) - x`` (pixel centres at integer coordinates, so a
  ``width``-pixel image maps onto itself), joints reordered by ``mirror_map``
  (e.g. ``BODY_25_MIRROR``, ``UPPER_8_MIRROR``; None keeps the order, as for
  a hand's 21 points, whose left/right swap is the choice of the hand array).
  Missing joints stay all-zero (``clean_keypoints``). Mirroring twice is the
  identity on present joints.

  Args:
    keypoints: [..., J, C] (x, y[, confidence, ...]).
    width: image width in pixels.
    mirror_map: length-J permutation or None.

  Returns:
    [..., J, C] in the same array namespace.
  """
  xp = _namespace(keypoints)
  keypoints = clean_keypoints(keypoints)
  present = present_mask(keypoints)
  x = xp.where(present, (width - 1) - keypoints[..., 0], xp.zeros_like(keypoints[..., 0]))
  out = xp.concat([x[..., None], keypoints[..., 1:]], axis=-1)
  if mirror_map is not None:
    if len(mirror_map) != keypoints.shape[-2]:
      raise ValueError(f'mirror_map has {len(mirror_map)} entries for '
                       f'{keypoints.shape[-2]} joints')
    out = xp.take(out, xp.asarray(mirror_map), axis=-2)
  return out
