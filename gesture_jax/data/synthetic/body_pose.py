"""Joint angles of the body model for the synthetic gestures: mirroring and arm IK.

The upper-body generator (`motion`) describes a gesture by where the wrist
goes; these pieces turn that into the 19 joint angles of
`gesture_jax.kinematics` (Table 5.1):

- `two_bone_ik`: shoulder->elbow and elbow->wrist directions that reach a
  wrist target with the elbow bent towards a pole (within the 90 deg elbow
  limit).
- `arm_angles`: the 4 arm angles (shoulder X, Y, Z, elbow X) that point an
  arm along those directions, continuous from frame to frame.
- `mirror_angles`: the mirror-image pose (left-handed videos are mirrors of
  right-handed ones).

    >>> upper, fore = body_pose.two_bone_ik(wrist_targets, pole, bones.upper_arm, bones.forearm)
    >>> arm = body_pose.arm_angles(upper, fore, side=-1.0)     # [T, 4], right arm
    >>> angles[:, list(body_pose.ARM_ANGLES[-1.0])] = arm
"""

from __future__ import annotations

import math

import numpy as np

from gesture_jax.kinematics import body

_TWO_PI = 2.0 * np.pi

# Left/right angle pairs (body.ANGLE_NAMES): mirroring swaps them.
_MIRROR_SWAP = ((body.LSHOULDER_X, body.RSHOULDER_X), (body.LSHOULDER_Y, body.RSHOULDER_Y),
                (body.LSHOULDER_Z, body.RSHOULDER_Z), (body.LELBOW_X, body.RELBOW_X),
                (body.LHIP_X, body.RHIP_X), (body.LHIP_Y, body.RHIP_Y), (body.LKNEE_Y,
                                                                         body.RKNEE_Y))
# Rotations about the forward (X) or vertical (Z) axis change sign in a
# mirror (y -> -y); the shoulder X angles already carry the side in fk.
_MIRROR_NEGATE = (body.TRUNK_X, body.TRUNK_Z, body.NECK_X, body.LSHOULDER_Z, body.RSHOULDER_Z)


def mirror_angles(angles):
  """The pose mirrored left-right (body frame y -> -y).

  `fk(mirror_angles(m))` equals `fk(m)` with y negated and left/right
  keypoints swapped. Left-handed videos are mirrors of right-handed ones.

  Args:
    angles: [..., 19] joint angles (numpy).

  Returns:
    [..., 19] mirrored angles.
  """
  angles = np.asarray(angles)
  out = angles.copy()
  for left, right in _MIRROR_SWAP:
    out[..., left], out[..., right] = angles[..., right], angles[..., left]
  out[..., list(_MIRROR_NEGATE)] *= -1
  return out


# Keypoint permutation of a mirror image (model keypoint order).
MIRROR_KEYPOINTS = tuple(
    body.KEYPOINT_NAMES.index(
        n.replace('L', '#').replace('R', 'L').replace('#', 'R') if n[0] in 'LR' else n)
    for n in body.KEYPOINT_NAMES)

# The 4 angle slots (shoulder X, Y, Z, elbow X) of each arm; side +1 left, -1 right (as in fk).
ARM_ANGLES = {
    1.0: (body.LSHOULDER_X, body.LSHOULDER_Y, body.LSHOULDER_Z, body.LELBOW_X),
    -1.0: (body.RSHOULDER_X, body.RSHOULDER_Y, body.RSHOULDER_Z, body.RELBOW_X)
}


def two_bone_ik(wrist, pole, upper_arm, forearm):
  """Elbow of an arm reaching `wrist`, bent towards `pole` (elbow limit 90 deg).

  The target distance is clamped to [1.01 sqrt(ua^2 + fa^2), 0.995 (ua + fa)],
  the range the Table 5.1 elbow limit (0-90 deg) can reach.

  Args:
    wrist: [T, 3] wrist targets relative to the shoulder, metres.
    pole: [T, 3] or [3] direction the elbow should bend towards.
    upper_arm, forearm: bone lengths (metres).

  Returns:
    (upper_dir [T, 3], forearm_dir [T, 3]) unit vectors shoulder->elbow and
    elbow->wrist.
  """
  wrist = np.asarray(wrist, np.float64)
  pole = np.broadcast_to(np.asarray(pole, np.float64), wrist.shape)
  d = np.linalg.norm(wrist, axis=-1, keepdims=True)
  n = wrist / np.maximum(d, 1e-9)
  d = np.clip(d, 1.01 * math.hypot(upper_arm, forearm), 0.995 * (upper_arm + forearm))
  m = pole - np.sum(pole * n, -1, keepdims=True) * n
  # A pole along the target line says nothing: bend the elbow backwards/down.
  fallback = np.array([-0.3, 0.0, -1.0])
  fallback = fallback - np.sum(fallback * n, -1, keepdims=True) * n
  m = np.where(np.linalg.norm(m, axis=-1, keepdims=True) < 1e-6, fallback, m)
  m = m / np.linalg.norm(m, axis=-1, keepdims=True)
  a = (upper_arm**2 - forearm**2 + d**2) / (2.0 * d)
  h = np.sqrt(np.maximum(upper_arm**2 - a**2, 0.0))
  elbow = a * n + h * m
  upper_dir = elbow / upper_arm
  fore = d * n - elbow
  return upper_dir, fore / np.linalg.norm(fore, axis=-1, keepdims=True)


def _rx(a):
  c, s = math.cos(a), math.sin(a)
  return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
  c, s = math.cos(a), math.sin(a)
  return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def arm_angles(upper_dir, forearm_dir, side: float, previous=None) -> np.ndarray:
  """Shoulder X, Y, Z and elbow X angles that point an arm along two directions.

  Inverts `fk`'s arm chain Rx(side X) Ry(-Y) Rz(Z), elbow Rx(side E), in
  the chest (spine) frame: the upper arm points along
  (sin Y, side cos Y sin X, -cos Y cos X). Of the two (X, Y) solutions and
  the 2 pi copies of Z, each frame takes the one within Table 5.1 limits
  closest to the previous frame, so smooth directions give smooth angles.

  Args:
    upper_dir: [T, 3] unit shoulder->elbow directions (chest frame).
    forearm_dir: [T, 3] unit elbow->wrist directions.
    side: +1 left arm, -1 right arm (as in `fk`).
    previous: [4] angles before the first frame (default: the rest pose).

  Returns:
    [T, 4] (shoulder X, shoulder Y, shoulder Z, elbow X), clipped to limits.
  """
  slots = ARM_ANGLES[float(side)]
  limits = body.JOINT_LIMITS[list(slots)].astype(np.float64)
  prev = np.zeros(4) if previous is None else np.asarray(previous, np.float64).copy()

  def excess(value, k):
    return max(limits[k, 0] - value, 0.0, value - limits[k, 1])

  out = np.empty((len(upper_dir), 4))
  for i, (u, w) in enumerate(
      zip(np.asarray(upper_dir, np.float64), np.asarray(forearm_dir, np.float64))):
    fwd, outward, up = u[0], side * u[1], u[2]
    y1 = math.asin(min(max(fwd, -1.0), 1.0))
    if math.hypot(outward, up) < 1e-6:
      # Straight forward: X is free (gimbal); keep the previous one.
      shoulder = [(prev[0], y1), (prev[0], math.pi - y1)]
    else:
      shoulder = [(math.atan2(outward, -up), y1), (math.atan2(-outward, up), math.pi - y1)]
    best = None
    for x, y in shoulder:
      violation = excess(x, 0) + excess(y, 1)
      x, y = float(np.clip(x, *limits[0])), float(np.clip(y, *limits[1]))
      local = (_rx(side * x) @ _ry(-y)).T @ w
      e = math.acos(min(max(-local[2], -1.0), 1.0))
      violation += excess(e, 3)
      if math.sin(e) > 0.05:
        z0 = math.atan2(-side * local[0], side * local[1])
        z = min((z0 + k * _TWO_PI for k in (-1, 0, 1)),
                key=lambda c: 100.0 * excess(c, 2) + abs(c - prev[2]))
        # Near a straight elbow, Z hardly moves the wrist: its limit matters less.
        violation += excess(z, 2) * math.sin(e)
      else:
        z = prev[2]  # straight elbow: the rotation about the arm moves nothing
      cost = 100.0 * violation + abs(x - prev[0]) + abs(y - prev[1]) + 0.5 * abs(z - prev[2])
      if best is None or cost < best[0]:
        best = (cost, x, y, z, e)
    _, x, y, z, e = best
    prev = np.array([x, y, float(np.clip(z, *limits[2])), float(np.clip(e, *limits[3]))])
    out[i] = prev
  return out
