"""Position and scale normalization of the observed 2D skeleton (thesis ch. 5.4).

The fit compares the model's projection in the virtual camera with the
OpenPose skeleton moved and scaled onto it:

    p_n = (p - hip_obs) * trunk_model / trunk_obs + hip_model

where `hip` is the hip centre (mid-point of the two hips) and `trunk` the
2D distance hip centre -> neck, of the observation and of the model
projection. The model terms change with the pose, so `fit` re-normalizes at
every evaluation of the objective (as ch. 5.4 anchors the observation at the
projection's hip centre).

    >>> from gesture_jax.kinematics import normalize
    >>> obs = normalize.observe(body25)          # [..., 25, 3] -> Observation
    >>> obs.fittable                             # [...] bool
    >>> targets = normalize.normalize(obs, model_hip, model_trunk)   # [..., 14, 2]

Targets. SPEC 6 names "15 BODY_25 joints minus face/feet": BODY_25 0-14,
i.e. the 14 model keypoints (`body.KEYPOINT_NAMES`) plus MidHip. The 14 are
the targets; MidHip is not a model keypoint (ch. 5.4: the model's hip centre
is the mid-point of its hips) and serves only as the observed hip centre when
one of the two hips is missing.

Missing keypoints. A keypoint counts as detected when its confidence is
finite and > 0, its coordinates are finite, not (0, 0) (OpenPose's
"undetected"), and within +-MAX_COORD_PX. Everything else gets weight 0 and
coordinates (0, 0), so NaN never reaches the objective. A frame is
*fittable* when the neck and the hip centre (both hips, or MidHip) are
detected and the observed trunk is at least MIN_TRUNK_PX long.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from gesture_jax.kinematics import body
from gesture_jax.pose import skeleton

# Coordinates beyond this (pixels) are not a real detection (no camera has
# such images) and would overflow float32 when squared.
MAX_COORD_PX = 1e6
# A shorter observed trunk cannot be scaled reliably (the person is a dot).
MIN_TRUNK_PX = 1.0


class Observation(NamedTuple):
  """One observed 2D skeleton per leading index, cleaned for the fit.

  Attributes:
    xy: [..., 14, 2] pixel coordinates of the model keypoints (0 if missing).
    weight: [..., 14] confidence weights (0 if missing).
    hip: [..., 2] observed hip centre (0 if missing).
    trunk: [..., ] observed trunk length in pixels (1 if not fittable, so
      dividing by it is safe).
    fittable: [...] bool, see the module docstring.
  """
  xy: jnp.ndarray
  weight: jnp.ndarray
  hip: jnp.ndarray
  trunk: jnp.ndarray
  fittable: jnp.ndarray


def detected(keypoints):
  """[..., J] bool: which (x, y, confidence) keypoints count as detected."""
  xy, conf = keypoints[..., :2], keypoints[..., 2]
  finite = jnp.all(jnp.isfinite(xy), axis=-1) & jnp.isfinite(conf)
  in_range = jnp.all(jnp.abs(jnp.where(jnp.isfinite(xy), xy, 0.0)) <= MAX_COORD_PX, axis=-1)
  nonzero = jnp.any(xy != 0, axis=-1)
  return finite & in_range & nonzero & (jnp.where(jnp.isfinite(conf), conf, 0.0) > 0)


def observe(keypoints) -> Observation:
  """Cleans BODY_25 keypoints and measures the observed hip centre and trunk.

  Args:
    keypoints: [..., 25, 3] (x, y, confidence) in pixels, BODY_25 order.

  Returns:
    Observation (see its attributes).
  """
  keypoints = jnp.asarray(keypoints)
  if keypoints.shape[-2:] != (skeleton.NUM_BODY_25, 3):
    raise ValueError(f'keypoints must be BODY_25 [..., 25, 3], got {keypoints.shape}')
  if not jnp.issubdtype(keypoints.dtype, jnp.floating):
    keypoints = keypoints.astype(jnp.float32)
  ok = detected(keypoints)
  xy_all = jnp.where(ok[..., None], keypoints[..., :2], 0.0)
  conf_all = jnp.where(ok, keypoints[..., 2], 0.0)
  index = jnp.asarray(body.BODY25_INDEX)
  xy = xy_all[..., index, :]
  weight = conf_all[..., index]

  both_hips = ok[..., skeleton.RHIP] & ok[..., skeleton.LHIP]
  hip = jnp.where(both_hips[..., None],
                  0.5 * (xy_all[..., skeleton.RHIP, :] + xy_all[..., skeleton.LHIP, :]),
                  xy_all[..., skeleton.MIDHIP, :])
  has_hip = both_hips | ok[..., skeleton.MIDHIP]
  neck = xy_all[..., skeleton.NECK, :]
  trunk = jnp.hypot(neck[..., 0] - hip[..., 0], neck[..., 1] - hip[..., 1])
  fittable = has_hip & ok[..., skeleton.NECK] & (trunk >= MIN_TRUNK_PX)
  hip = jnp.where(fittable[..., None], hip, 0.0)
  trunk = jnp.where(fittable, trunk, 1.0)
  weight = jnp.where(fittable[..., None], weight, 0.0)
  return Observation(xy=xy, weight=weight, hip=hip, trunk=trunk, fittable=fittable)


def model_frame(points2d):
  """Hip centre [..., 2] and trunk length [...] of a projected model skeleton.

  Args:
    points2d: [..., 14, 2] model keypoints in pixels (`body.KEYPOINT_NAMES`).
  """
  hip = 0.5 * (points2d[..., body.Keypoint.RHIP, :] + points2d[..., body.Keypoint.LHIP, :])
  d = points2d[..., body.Keypoint.NECK, :] - hip
  return hip, jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-12)


def normalize(obs: Observation, model_hip, model_trunk):
  """The ch. 5.4 normalized observation p_n, [..., 14, 2] (model pixels).

  Missing keypoints and unfittable frames map onto `model_hip` (their weight
  is 0 anyway).
  """
  scale = model_trunk / obs.trunk
  p = (obs.xy - obs.hip[..., None, :]) * scale[..., None, None] + model_hip[..., None, :]
  return jnp.where(obs.weight[..., None] > 0, p, model_hip[..., None, :])


def denormalize(points2d, obs: Observation, model_hip, model_trunk):
  """Inverse of `normalize`: model-camera pixels -> the observed image's pixels.

  Unfittable frames give zeros (their observed frame is unknown).
  """
  scale = obs.trunk / model_trunk
  p = (points2d - model_hip[..., None, :]) * scale[..., None, None] + obs.hip[..., None, :]
  return jnp.where(obs.fittable[..., None, None], p, 0.0)
