"""Scale normalization of the pose and focus on the hands (ch. 4.3.1-4.3.2).

Two steps of the spatial attention module (SPEC 4):

- ``normalize_scale``: 2D pose x (predicted neck depth / reference depth), so
  a person far from the camera (small in the image) and one close to it give
  comparable coordinates; the neck depth comes from f_n (97 -> depth).
- ``hand_box`` / ``hand_boxes``: where each hand is and how big its crop is.
  The centre is the mean of the present (filtered) hand keypoints (eq. 4.4);
  when OpenPose found none, the elbow -> wrist line extended by a third
  (``hands.forearm_box``, ch. 3.2.2). The side comes from the predicted wrist
  depth (f_l / f_r) through the same ``forearm_box``; the box is tilted by
  the forearm angle (fingers up in the crop), or kept upright when the elbow
  or wrist is missing.
- ``rotated_box_iou``: host-side IoU of two rotated boxes (evaluation).
- ``crop_hands``: host-side rotated crops (``hands.crop_rotated``), the left
  one optionally mirrored so that both look like right hands.

All but ``crop_hands`` and ``rotated_box_iou`` are pure ``jnp`` (jit/vmap-able). Pose arrays are
UPPER_8 [..., 8, C] or BODY_25 [..., 25, C]: both have RElbow, RWrist,
LElbow, LWrist at indices 3, 4, 6, 7. Missing joints follow
``skeleton.present_mask`` ((0, 0), NaN/inf, negative confidence).

Example::

    from gesture_jax.pose import features, filtering, focus

    pose = filtering.filter_sequence(raw_pose)                  # [T, 25, 3]
    left = filtering.filter_sequence(raw_hand_left)             # [T, 21, 3]
    right = filtering.filter_sequence(raw_hand_right)
    pose_n = focus.normalize_scale(pose, f_n(features.upper_body_97(pose)))
    depth_l = f_l(features.hand_54(pose, 'left'))               # [T]
    depth_r = f_r(features.hand_54(pose, 'right'))
    box = focus.hand_box(right, pose, 'right', depth_r, focal_px=1050.0)  # [T] boxes
    left_img, right_img, ok_l, ok_r = focus.crop_hands(
        frames[t], pose[t], left[t], right[t], depth_l[t], depth_r[t], 1050.0)
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax.pose import hands
from gesture_jax.pose import skeleton

# ch. 4.3.1 divides the predicted neck depth by "an empirical integer value"
# that the thesis does not give; 3 m is the middle of OpenSign's recording
# distances (1.5, 3, 5 m), so a user at 3 m keeps their pixel scale.
REFERENCE_NECK_DEPTH_M = 3.0

_ARM = {'right': (skeleton.RELBOW, skeleton.RWRIST), 'left': (skeleton.LELBOW, skeleton.LWRIST)}


class HandBox(NamedTuple):
  """A hand's crop box (all [...] over the leading axes).

  Attributes:
    center: [..., 2] (x, y) pixels.
    side: [...] box side in pixels (0 when the depth is invalid).
    angle: [...] forearm angle for ``hands.crop_affine`` / ``crop_rotated``
      (-pi/2, i.e. no rotation, when the forearm is unknown).
    valid: [...] bool, a centre was found and side > 0.
    from_keypoints: [...] bool, the centre is the hand-keypoint mean (eq. 4.4)
      rather than the forearm extension.
  """
  center: jnp.ndarray
  side: jnp.ndarray
  angle: jnp.ndarray
  valid: jnp.ndarray
  from_keypoints: jnp.ndarray


def normalize_scale(pose, neck_depth, reference_depth=REFERENCE_NECK_DEPTH_M):
  """Scale-normalized pose: (x, y) * neck_depth / reference_depth (ch. 4.3.1).

  Coordinates are scaled about the image origin, so missing joints stay
  (0, 0); the confidence (channel 2, if any) is unchanged. The augmented
  features are translation invariant, so the pivot does not matter to them.

  Args:
    pose: [..., J, C] keypoints.
    neck_depth: [...] predicted neck depth (f_n), same unit as
      ``reference_depth``. Invalid depth (<= 0, NaN, inf) gives an all-missing
      (zero) pose: there is no scale to apply, and zeros are what every
      consumer treats as "not detected".
    reference_depth: scalar, the depth that keeps the pixel scale.

  Returns:
    [..., J, C] float, missing joints all-zero.
  """
  pose = jnp.asarray(pose)
  if not jnp.issubdtype(pose.dtype, jnp.floating):
    pose = pose.astype(jnp.float32)
  if pose.ndim < 2 or pose.shape[-1] < 2:
    raise ValueError(f'normalize_scale: pose must be [..., J, C>=2], got {pose.shape}')
  if isinstance(reference_depth, (int, float)) and not reference_depth > 0:
    raise ValueError(f'normalize_scale: reference_depth must be > 0, got {reference_depth!r}')
  return _normalize_scale(pose, jnp.asarray(neck_depth, pose.dtype), reference_depth)


@jax.jit
def _normalize_scale(pose, neck_depth, reference_depth):
  valid = jnp.isfinite(neck_depth) & (neck_depth > 0)
  factor = jnp.where(valid, neck_depth, 0.0) / reference_depth
  present = skeleton.present_mask(pose) & valid[..., None]
  xy = pose[..., :2] * factor[..., None, None]
  out = jnp.concatenate([xy, pose[..., 2:]], axis=-1)
  return jnp.where(present[..., None], out, 0.0)


def hand_center(hand_keypoints, pose, side: str):
  """Hand centre: mean of present hand keypoints (eq. 4.4), else forearm extension.

  Args:
    hand_keypoints: [..., 21, C] (filtered) keypoints of that hand.
    pose: [..., 8 or 25, C] body keypoints (for the fallback).
    side: 'left' or 'right' (static): which elbow/wrist to fall back on.

  Returns:
    (center [..., 2], valid [...] bool, from_keypoints [...] bool); the centre
    is (0, 0) when neither the hand nor the forearm is known.
  """
  box = hand_box(hand_keypoints, pose, side, 1.0, 1.0)  # any valid depth: side > 0
  return box.center, box.valid, box.from_keypoints


def _checked(hand_keypoints, pose, side):
  if side not in _ARM:
    raise ValueError(f"side must be 'left' or 'right', got {side!r}")
  hand_keypoints = jnp.asarray(hand_keypoints, jnp.float32)
  pose = jnp.asarray(pose, jnp.float32)
  if hand_keypoints.shape[-2:-1] != (skeleton.NUM_HAND_21,) or hand_keypoints.shape[-1] < 2:
    raise ValueError(f'hand_keypoints must be [..., 21, C>=2], got {hand_keypoints.shape}')
  if pose.ndim < 2 or pose.shape[-2] not in (8, skeleton.NUM_BODY_25) or pose.shape[-1] < 2:
    raise ValueError(f'pose must be [..., 8 or 25, C>=2], got {pose.shape}')
  return hand_keypoints, pose


def hand_box(hand_keypoints, pose, side: str, wrist_depth, focal_px,
             hand_extent_m=hands.HAND_EXTENT_M) -> HandBox:
  """Crop box of one hand (ch. 4.3.2).

  Args:
    hand_keypoints: [..., 21, C] filtered hand keypoints (may be all missing).
    pose: [..., 8 or 25, C] body keypoints.
    side: 'left' or 'right' (static).
    wrist_depth: [...] predicted wrist depth (f_l / f_r), metres by default.
    focal_px: camera focal length in pixels.
    hand_extent_m: physical side of the box (``hands.HAND_EXTENT_M``).

  Returns:
    HandBox: the centre is the mean of the present hand keypoints (eq. 4.4),
    else the forearm extension (``hands.forearm_box``); side = focal_px *
    hand_extent_m / wrist_depth via ``hands.forearm_box`` (0 for an invalid
    depth, then valid is False). Leading axes broadcast.
  """
  hand_keypoints, pose = _checked(hand_keypoints, pose, side)
  return _hand_box(hand_keypoints, pose, wrist_depth, focal_px, hand_extent_m, side)


@functools.partial(jax.jit, static_argnums=5)
def _hand_box(hand_keypoints, pose, wrist_depth, focal_px, hand_extent_m, side):
  present = skeleton.present_mask(hand_keypoints)
  n = jnp.sum(present, axis=-1)
  xy = jnp.where(present[..., None], hand_keypoints[..., :2], 0.0)
  kp_center = jnp.sum(xy, axis=-2) / jnp.maximum(n, 1)[..., None]  # eq. 4.4
  elbow_i, wrist_i = _ARM[side]
  arm_ok = skeleton.present_mask(pose[..., elbow_i, :]) & skeleton.present_mask(pose[...,
                                                                                     wrist_i, :])
  elbow = jnp.where(arm_ok[..., None], pose[..., elbow_i, :2], 0.0)
  wrist = jnp.where(arm_ok[..., None], pose[..., wrist_i, :2], 0.0)
  arm_center, side_px, angle = hands.forearm_box(elbow, wrist, wrist_depth, focal_px, hand_extent_m)
  from_kp = n > 0
  lead = jnp.broadcast_shapes(kp_center.shape[:-1], arm_center.shape[:-1], side_px.shape)
  center = jnp.where(from_kp[..., None], kp_center, jnp.where(arm_ok[..., None], arm_center, 0.0))
  center = jnp.broadcast_to(center, lead + (2,))
  side_px = jnp.broadcast_to(side_px, lead)
  # No forearm: an upright box (crop_affine maps angle -pi/2 to no rotation).
  angle = jnp.broadcast_to(jnp.where(arm_ok, angle, -math.pi / 2), lead)
  found = jnp.broadcast_to(from_kp | arm_ok, lead)
  return HandBox(center=center, side=side_px, angle=angle, valid=found & (side_px > 0),
                 from_keypoints=jnp.broadcast_to(from_kp, lead))


def hand_boxes(pose, hand_left, hand_right, depth_left, depth_right, focal_px,
               hand_extent_m=hands.HAND_EXTENT_M) -> tuple[HandBox, HandBox]:
  """(left, right) ``hand_box`` for one frame or any leading axes."""
  left = hand_box(hand_left, pose, 'left', depth_left, focal_px, hand_extent_m)
  right = hand_box(hand_right, pose, 'right', depth_right, focal_px, hand_extent_m)
  return left, right


def crop_hands(image, pose, hand_left, hand_right, depth_left, depth_right, focal_px, out_size=224,
               *, mirror_left=True, interpolation='linear', hand_extent_m=hands.HAND_EXTENT_M):
  """Rotated left and right hand crops of one frame (host side, numpy).

  Args:
    image: [H, W, C] or [H, W] frame.
    pose: [8 or 25, C] filtered body keypoints of that frame.
    hand_left, hand_right: [21, C] filtered hand keypoints.
    depth_left, depth_right: predicted wrist depths (f_l, f_r).
    focal_px: focal length in pixels.
    out_size: crop side (224 in the thesis).
    mirror_left: flip the left crop horizontally so it looks like a right
      hand (one CNN for both hands).
    interpolation: as ``hands.crop_rotated``.

  Returns:
    (left [out, out, ...], right [out, out, ...], valid_left, valid_right):
    an invalid box (no hand, no forearm, or invalid depth) gives an all-zero
    crop and False.
  """
  image = np.asarray(image)
  left, right = hand_boxes(pose, hand_left, hand_right, depth_left, depth_right, focal_px,
                           hand_extent_m)
  crops, oks = [], []
  for box, mirror in ((left, mirror_left), (right, False)):
    ok = bool(box.valid)
    if ok:
      crop = hands.crop_rotated(image, np.asarray(box.center, np.float64), float(box.side),
                                float(box.angle), out_size, interpolation=interpolation)
      if mirror:
        crop = np.ascontiguousarray(crop[:, ::-1])
    else:
      crop = np.zeros((out_size, out_size) + image.shape[2:], image.dtype)
    crops.append(crop)
    oks.append(ok)
  return crops[0], crops[1], oks[0], oks[1]


def rotated_box_iou(box_a, box_b) -> np.ndarray:
  """Intersection over union of rotated square boxes (host-side, OpenCV).

  Args:
    box_a, box_b: [..., 4] (cx, cy, side_px, angle_rad), broadcast.

  Returns:
    float64 [...] in [0, 1]; 0 where either box is invalid (non-finite or
    side <= 0).
  """
  a, b = np.broadcast_arrays(np.asarray(box_a, np.float64), np.asarray(box_b, np.float64))
  if a.shape[-1:] != (4,):
    raise ValueError(f'rotated_box_iou: boxes must be [..., 4] (cx, cy, side, angle), '
                     f'got {a.shape}')
  lead = a.shape[:-1]
  a, b = a.reshape(-1, 4), b.reshape(-1, 4)
  out = np.zeros(len(a))
  ok = np.all(np.isfinite(a), -1) & np.all(np.isfinite(b), -1) & (a[:, 2] > 0) & (b[:, 2] > 0)
  for i in np.flatnonzero(ok):
    ra = ((a[i, 0], a[i, 1]), (a[i, 2], a[i, 2]), math.degrees(a[i, 3]))
    rb = ((b[i, 0], b[i, 1]), (b[i, 2], b[i, 2]), math.degrees(b[i, 3]))
    _, points = cv2.rotatedRectangleIntersection(ra, rb)
    inter = 0.0 if points is None else float(cv2.contourArea(cv2.convexHull(points)))
    union = a[i, 2]**2 + b[i, 2]**2 - inter
    out[i] = min(max(inter / union, 0.0), 1.0) if union > 0 else 0.0
  return out.reshape(lead)
