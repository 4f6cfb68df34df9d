"""The 3D human body model of thesis ch. 5.2: 14 keypoints, 19 joint angles.

Ten rigid parts (trunk, head, two upper arms, two forearms, two thighs, two
shanks) carry the 14 OpenPose keypoints; 19 joint angles `m` pose them
(Table 5.1). Bone lengths are parameters; the defaults are anthropometric
proportions of body height.

    >>> from gesture_jax.kinematics import body
    >>> body.ANGLE_NAMES[body.LELBOW_X]
    'LElbow X'
    >>> body.JOINT_LIMITS.shape                  # (19, 2): (lo, hi) radians
    (19, 2)
    >>> bones = body.bone_lengths(height_m=1.62)  # a shorter subject
    >>> keypoints14 = body25[..., body.BODY25_INDEX, :]   # [..., 25, 3] -> [..., 14, 3]
    >>> keypoints14[..., body.Keypoint.RHIP, :]            # model index 8

Two keypoint index spaces meet here, and the same joint has different
numbers in them:

  model (`Keypoint`, 14 points: `KEYPOINT_NAMES`): the body model's
      keypoints, BODY_25 order without MidHip (which the model does not
      have): `Keypoint.RHIP == 8`. Indexes FK output (`fk`), the fit's
      `joints3d`, `projected`, `model2d`, and every [..., 14, ...] array.
  BODY_25 (`gesture_jax.pose.skeleton`, 25 points): OpenPose's output, the
      fit's input: `skeleton.RHIP == 9`.

`BODY25_INDEX[k]` is the BODY_25 index of model keypoint k, so
`body25[..., BODY25_INDEX, :]` maps BODY_25 arrays into the model space.
The model indices live only in the `Keypoint` enum (no bare `body.RHIP`),
so that code that indexes a BODY_25 array with a model index reads wrong.

Axis conventions, rotation directions and the rest pose are documented in
`gesture_jax.kinematics.fk`.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import numpy as np

from gesture_jax.pose import skeleton

# ------------------------------------------------------------------ angles --

# The 19 entries of the pose vector m, in this order (SPEC 6, Table 5.1).
ANGLE_NAMES = (
    'Trunk X',
    'Trunk Y',
    'Trunk Z',
    'Neck X',
    'Neck Y',
    'LShoulder X',
    'LShoulder Y',
    'LShoulder Z',
    'LElbow X',
    'RShoulder X',
    'RShoulder Y',
    'RShoulder Z',
    'RElbow X',
    'LHip X',
    'LHip Y',
    'LKnee Y',
    'RHip X',
    'RHip Y',
    'RKnee Y',
)
NUM_ANGLES = len(ANGLE_NAMES)

TRUNK_X, TRUNK_Y, TRUNK_Z = 0, 1, 2
NECK_X, NECK_Y = 3, 4
LSHOULDER_X, LSHOULDER_Y, LSHOULDER_Z = 5, 6, 7
LELBOW_X = 8
RSHOULDER_X, RSHOULDER_Y, RSHOULDER_Z = 9, 10, 11
RELBOW_X = 12
LHIP_X, LHIP_Y = 13, 14
LKNEE_Y = 15
RHIP_X, RHIP_Y = 16, 17
RKNEE_Y = 18

# Thesis Table 5.1, "Joint limits in radians along X, Y and Z axes", copied
# literally (row order of ANGLE_NAMES). Note the asymmetric hip flexion
# (LHip Y up to 2.7925 = 160 deg, RHip Y up to 1.5708 = 90 deg): that is what
# the table says, and it is kept.
JOINT_LIMITS = np.array(
    [
        [-0.3491, 0.3491],  # Trunk X
        [-0.1745, 0.3491],  # Trunk Y
        [-1.5708, 1.5708],  # Trunk Z
        [-1.0472, 1.0472],  # Neck X
        [-0.1745, 0.7854],  # Neck Y
        [-2.3562, 2.3562],  # LShoulder X
        [0.0, 2.3562],  # LShoulder Y
        [-2.3562, 0.7854],  # LShoulder Z
        [0.0, 1.5708],  # LElbow X
        [-2.3562, 2.3562],  # RShoulder X
        [0.0, 2.3562],  # RShoulder Y
        [-0.7854, 2.3562],  # RShoulder Z
        [0.0, 1.5708],  # RElbow X
        [-1.0472, 1.0472],  # LHip X
        [0.0, 2.7925],  # LHip Y
        [0.0, 2.3562],  # LKnee Y
        [-1.0472, 1.0472],  # RHip X
        [0.0, 1.5708],  # RHip Y
        [0.0, 2.3562],  # RKnee Y
    ],
    np.float64)
JOINT_LIMITS.setflags(write=False)


def _inward_float32(limits):
  """float32 limits rounded towards the inside of each range, so that an
  angle clipped to them in float32 satisfies the decimal Table 5.1 values
  (float32(0.1745) is below 0.1745, for example)."""
  lo = limits[:, 0].astype(np.float32)
  hi = limits[:, 1].astype(np.float32)
  lo = np.where(lo < limits[:, 0], np.nextafter(lo, np.float32(np.inf)), lo)
  hi = np.where(hi > limits[:, 1], np.nextafter(hi, np.float32(-np.inf)), hi)
  return np.stack([lo, hi], axis=-1).astype(np.float32)


# The limits the fit clips float32 angles to (within one float32 ulp of
# JOINT_LIMITS, never outside).
JOINT_LIMITS_F32 = _inward_float32(JOINT_LIMITS)
JOINT_LIMITS_F32.setflags(write=False)

# Angle groups per joint, for the fitting modes.
TRUNK_ANGLES = (TRUNK_X, TRUNK_Y, TRUNK_Z)
NECK_ANGLES = (NECK_X, NECK_Y)
ARM_ANGLES = (LSHOULDER_X, LSHOULDER_Y, LSHOULDER_Z, LELBOW_X, RSHOULDER_X, RSHOULDER_Y,
              RSHOULDER_Z, RELBOW_X)
LEG_ANGLES = (LHIP_X, LHIP_Y, LKNEE_Y, RHIP_X, RHIP_Y, RKNEE_Y)

# --------------------------------------------------------------- keypoints --

# The 14 model keypoints (ch. 5.2): BODY_25's first 15 without MidHip, in that order.
KEYPOINT_NAMES = tuple(n for n in skeleton.BODY_25[:15] if n != 'MidHip')
NUM_KEYPOINTS = len(KEYPOINT_NAMES)


class Keypoint(enum.IntEnum):
  """Model keypoint indices (not BODY_25's: see the module docstring)."""
  NOSE = 0
  NECK = 1
  RSHOULDER = 2
  RELBOW = 3
  RWRIST = 4
  LSHOULDER = 5
  LELBOW = 6
  LWRIST = 7
  RHIP = 8
  RKNEE = 9
  RANKLE = 10
  LHIP = 11
  LKNEE = 12
  LANKLE = 13


# BODY25_INDEX[k] is the BODY_25 index of model keypoint k:
# body25[..., BODY25_INDEX, :] gives the 14 model keypoints.
BODY25_INDEX = tuple(skeleton.BODY_25.index(name) for name in KEYPOINT_NAMES)

# Bones drawn between keypoints (plots): (parent, child) model indices.
_K = Keypoint
SKELETON_EDGES = (
    (_K.NECK, _K.NOSE),
    (_K.NECK, _K.RSHOULDER),
    (_K.RSHOULDER, _K.RELBOW),
    (_K.RELBOW, _K.RWRIST),
    (_K.NECK, _K.LSHOULDER),
    (_K.LSHOULDER, _K.LELBOW),
    (_K.LELBOW, _K.LWRIST),
    (_K.RHIP, _K.LHIP),
    (_K.RHIP, _K.RKNEE),
    (_K.RKNEE, _K.RANKLE),
    (_K.LHIP, _K.LKNEE),
    (_K.LKNEE, _K.LANKLE),
)

# ---------------------------------------------------------------- bones --


class Bones(NamedTuple):
  """Segment lengths of the body model in metres (a pytree: jit/grad-able).

  Attributes:
    trunk: hip centre to neck (the OpenPose neck is the mid-point of the
      shoulders).
    shoulder_half_width: neck to each shoulder.
    upper_arm: shoulder to elbow.
    forearm: elbow to wrist.
    hip_half_width: hip centre to each hip.
    thigh: hip to knee.
    shank: knee to ankle.
    head_height: nose above the neck (rest pose).
    head_depth: nose in front of the neck (rest pose).
  """
  trunk: float
  shoulder_half_width: float
  upper_arm: float
  forearm: float
  hip_half_width: float
  thigh: float
  shank: float
  head_height: float
  head_depth: float


# Segment lengths as fractions of body height H. Winter, "Biomechanics and
# Motor Control of Human Movement", 4th ed. (Wiley 2009), Fig. 4.1 (after
# Drillis & Contini 1966): heights above the floor shoulder 0.818 H, hip
# (greater trochanter) 0.530 H, knee 0.285 H, ankle 0.039 H, chin 0.870 H,
# eyes 0.936 H; shoulder width 0.259 H, hip width 0.191 H, upper arm 0.186 H,
# forearm 0.146 H.
HEIGHT_FRACTIONS = Bones(
    trunk=0.818 - 0.530,  # shoulder height - hip height = 0.288
    shoulder_half_width=0.259 / 2,
    upper_arm=0.186,
    forearm=0.146,
    hip_half_width=0.191 / 2,
    thigh=0.530 - 0.285,  # 0.245
    shank=0.285 - 0.039,  # 0.246
    # Winter has no nose landmark: the nose tip is taken midway between chin
    # (0.870 H) and eyes (0.936 H), i.e. 0.903 H - 0.818 H above the neck, and
    # 0.05 H (about 9 cm at 1.75 m) in front of it: our estimate, not Winter's.
    # Against BODY_25 (issue 12.5): OpenPose's nose is the nose tip, ~4 cm
    # below the eyes (0.936 H), i.e. ~0.913 H: this model's nose sits ~0.01 H
    # (1.7 cm, ~5 px for a 1.75 m person 3.5 m from a 1080p Kinect V2 camera,
    # whose trunk spans ~156 px) lower; the ears (BODY_25 17/18, not in the
    # model) ~0.108 H above the neck and 0.043 H to each side, as the
    # synthetic generator (data/synthetic/motion.py) puts them. Offsets of
    # 35-75 px (0.22-0.48 trunk, 11-24 cm) seen on projected motion capture
    # put the observed "nose" between eye level (0.118 H above the neck) and
    # the top of the head (0.182 H): a keypoint-definition mismatch of that
    # data's nose (a head marker?), not a body proportion; estimated bones
    # (`bones`, head_height within +-25 %) absorb at most ~0.02 H (~11 px).
    head_height=0.903 - 0.818,
    head_depth=0.05,
)
DEFAULT_HEIGHT_M = 1.75


def bone_lengths(height_m: float = DEFAULT_HEIGHT_M, scale=None) -> Bones:
  """Anthropometric bone lengths for a subject of the given height.

  Args:
    height_m: body height in metres (> 0).
    scale: optional per-subject adjustment: a number that multiplies every
      length, or a mapping {bone name: factor} for single bones, e.g.
      `{'upper_arm': 1.1}`.

  Returns:
    Bones in metres (Python floats).

  Raises:
    ValueError: non-positive or non-finite height or factor, unknown name.
  """
  if not np.isfinite(height_m) or height_m <= 0:
    raise ValueError(f'height_m must be a positive number of metres, got {height_m}')
  factors = {name: 1.0 for name in Bones._fields}
  if scale is not None:
    if isinstance(scale, dict):
      unknown = sorted(set(scale) - set(Bones._fields))
      if unknown:
        raise ValueError(f'unknown bone names {unknown}; known: {list(Bones._fields)}')
      factors.update(scale)
    else:
      factors = {name: scale for name in Bones._fields}
  for name, factor in factors.items():
    if not np.isfinite(factor) or factor <= 0:
      raise ValueError(f'scale for {name} must be a positive number, got {factor}')
  return Bones(
      *(float(height_m * f * factors[name]) for name, f in zip(Bones._fields, HEIGHT_FRACTIONS)))


DEFAULT_BONES = bone_lengths()


def max_reach(bones: Bones = DEFAULT_BONES) -> float:
  """Radius around the hip centre that holds every keypoint in every pose.

  Each keypoint is reached from the hip centre through a chain of bones, so
  its distance is at most the chain's summed lengths.
  """
  b = bones
  head = float(np.hypot(b.head_height, b.head_depth))
  upper = b.trunk + max(b.shoulder_half_width + b.upper_arm + b.forearm, head)
  lower = b.hip_half_width + b.thigh + b.shank
  return float(max(upper, lower))
