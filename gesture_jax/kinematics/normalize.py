"""Position and scale normalization of the observed 2D skeleton (thesis ch. 5.4).

The fit compares the model's projection in the virtual camera with the
OpenPose skeleton moved and scaled onto it:

    p_n = (p - anchor_obs) * scale_model / scale_obs + anchor_model

where (anchor, scale) is the frame's *reference*, measured the same way on
the observation and on the model projection. The model terms change with
the pose, so `fit` re-normalizes at every evaluation of the objective (as
ch. 5.4 anchors the observation at the projection's hip centre).

    >>> from gesture_jax.kinematics import normalize
    >>> obs = normalize.observe(body25)                      # [..., 25, 3] -> Observation
    >>> obs = normalize.observe(body25, hips_optional=True)  # 'upper' mode
    >>> obs.fittable, obs.upper_reference                    # [...] bool
    >>> anchor, scale = normalize.model_frame(model2d, obs)  # the same reference
    >>> targets = normalize.normalize(obs, anchor, scale)    # [..., 14, 2]

References. Each frame uses one of two, chosen per frame from the
observation (`Observation.upper_reference`, no Python branching):

  hip reference (ch. 5.4): anchor = hip centre (mid-point of the two hips),
      scale = the 2D distance hip centre -> neck (the trunk).
  upper-body reference, for frames without usable hips (sign language, a
      person close to the camera): anchor = neck, scale = the RMS 2D distance
      from the neck of the detected ones of RShoulder, LShoulder and Nose
      (`UPPER_SCALE_KEYPOINTS`): sqrt(sum_k |p_k - neck|^2 / n). The model
      has no eyes or ears, so they cannot enter a reference that its
      projection must reproduce.

The model side is always measured by `model_frame(points2d, obs)`, which
reads the choice and the set of detected scale keypoints from `obs`: the
observed and the model reference of a frame are always of the same kind and
over the same keypoints. (`model_frame(points2d)` without `obs` is the hip
reference, valid only for an observation made with `hips_optional=False`.)
The virtual camera's 'observed' distance needs the metric size of the
scale (`reference_size_m`): the trunk, or for the upper-body reference its
size at the trunk turn the shoulders' width shows (`upper_turn_and_size`;
the frontal size would put a turned subject up to twice too far).

What the hips carry. Without them the trunk's forward bend is a null
direction of the objective (the head's nod and the shoulders make up for it
exactly), and the trunk's turn trades off against the head's tilt and nod
(the nose's offset) up to perspective: fitted from the true poses, the fit
drifts along it with the noise to the error it has from the closed-form
start, and it often settles on the turn's mirror image (on the synthetic
poses of tests/kinematics/test_upper_hipless.py, 2 px noise: 50 of 256
frames turned the wrong way, against 13 with hips). The objective's weak
rest prior on hip-less frames (`objective.UPPER_REST_PRIOR_PX`) takes the
upper-body PA-MPJPE from 1.45x that of the same frames with hips to 1.32x
(a second seed: 1.45x to 1.41x) at a median reprojection RMSE of 1.45 px;
the image alone does not determine more (the issue's 1.2x is not met).
Measured on those frames (seed 40, 20 LM iterations from the true pose): the
fit drifts to 28.1 mm without hips against 13.4 mm with them (2.1x; the
objective at the drifted pose is below the truth's in 81 % of the hip-less
frames), but with the three angles of that family (Trunk Z, Neck X, Neck Y)
held at the truth to 12.0 mm against 10.1 mm (1.19x), and with only the
turn held to 16.2 against 11.4 mm (1.42x): the gap is that family, which
2D body keypoints without the hips leave open, not the search. On the
model itself (no fit involved; tests/kinematics/test_upper_hipless.py::
test_without_hips_the_image_leaves_a_direction_open): at the true poses, the
hip-less Jacobian's second-smallest singular value is ~0.6 px/rad, and a
0.3 rad step along its direction moves the image 0.85 px RMS, under the
noise, and the upper joints 12 mm in 3D; with hips the same step moves the
image 4.4 px.

Which reference. `observe(keypoints)` (modes 'lower' and 'full', which need
the hips) uses the hip reference; any detected hip counts. With
`hips_optional=True` ('upper' mode, `modes.Mode.hips_optional`) a hip
keypoint (RHip, LHip, MidHip) whose confidence is below `min_hip_confidence`
(default MIN_HIP_CONFIDENCE = 0.3: hips detected at 0.1-0.17 lie tens of
pixels off and pull the arms wrong) counts as missing (weight 0); a frame
whose hip centre is then missing uses the upper-body reference.

Targets. SPEC 6 names "15 BODY_25 joints minus face/feet": BODY_25 0-14,
i.e. the 14 model keypoints (`body.KEYPOINT_NAMES`) plus MidHip. The 14 are
the targets; MidHip is not a model keypoint (ch. 5.4: the model's hip centre
is the mid-point of its hips) and serves only as the observed hip centre when
one of the two hips is missing.

Missing keypoints. A keypoint counts as detected when its confidence is
finite and > 0, its coordinates are finite, not (0, 0) (OpenPose's
"undetected"), and within +-MAX_COORD_PX. Everything else gets weight 0 and
coordinates (0, 0), so NaN never reaches the objective. A frame is
*fittable* when the neck is detected and either the hip centre (both hips,
or MidHip) is detected and the observed trunk is at least MIN_TRUNK_PX long,
or (`hips_optional` only) at least two of the upper-body scale keypoints are
detected and their scale is at least MIN_TRUNK_PX.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from gesture_jax.kinematics import body
from gesture_jax.pose import skeleton

# Coordinates beyond this (pixels) are not a real detection (no camera has
# such images) and would overflow float32 when squared.
MAX_COORD_PX = 1e6
# A shorter observed reference scale (trunk, or the upper-body scale) cannot
# be scaled reliably (the person is a dot).
MIN_TRUNK_PX = 1.0
# With `hips_optional`, hips detected below this confidence count as missing.
MIN_HIP_CONFIDENCE = 0.3
# The upper-body reference's scale: RMS distance of these from the neck.
UPPER_SCALE_KEYPOINTS = (body.Keypoint.RSHOULDER, body.Keypoint.LSHOULDER, body.Keypoint.NOSE)
# ... over at least this many of them (one distance alone is too fragile).
MIN_UPPER_SCALE_KEYPOINTS = 2
# [25] bool: the BODY_25 hip keypoints that `min_hip_confidence` applies to.
_IS_HIP = np.isin(np.arange(skeleton.NUM_BODY_25), [skeleton.RHIP, skeleton.LHIP, skeleton.MIDHIP])


class Observation(NamedTuple):
  """One observed 2D skeleton per leading index, cleaned for the fit.

  Attributes:
    xy: [..., 14, 2] pixel coordinates of the model keypoints (0 if missing).
    weight: [..., 14] confidence weights (0 if missing or not fittable).
    hip: [..., 2] observed hip centre (0 unless the frame uses the hip
      reference).
    trunk: [...] observed trunk length in pixels (1 unless the frame uses
      the hip reference).
    fittable: [...] bool, see the module docstring.
    anchor: [..., 2] the reference's anchor: `hip`, or the neck where
      `upper_reference` (0 if not fittable).
    scale: [...] the reference's scale in pixels: `trunk`, or the upper-body
      scale where `upper_reference` (1 if not fittable, so dividing by it
      is safe).
    upper_reference: [...] bool: the frame uses the upper-body reference;
      None for an observation made without `hips_optional` (statically no
      frame does, so the fit's programs carry no upper-body branch;
      `uses_upper_reference` gives the array either way).
  """
  xy: jnp.ndarray
  weight: jnp.ndarray
  hip: jnp.ndarray
  trunk: jnp.ndarray
  fittable: jnp.ndarray
  anchor: jnp.ndarray
  scale: jnp.ndarray
  upper_reference: jnp.ndarray | None


def uses_upper_reference(obs: Observation):
  """[...] bool `obs.upper_reference`, all False where it is None."""
  if obs.upper_reference is None:
    return jnp.zeros(obs.scale.shape, bool)
  return obs.upper_reference


def where_upper(obs: Observation, upper_value, hip_value):
  """`jnp.where(obs.upper_reference, upper_value, hip_value)`; just `hip_value`
  (nothing of the upper-body branch traced) for an observation without it.

  `upper_value` may be a callable of no arguments, called only when needed.
  """
  if obs.upper_reference is None:
    return hip_value
  if callable(upper_value):
    upper_value = upper_value()
  return jnp.where(obs.upper_reference, upper_value, hip_value)


def detected(keypoints):
  """[..., J] bool: which (x, y, confidence) keypoints count as detected."""
  xy, conf = keypoints[..., :2], keypoints[..., 2]
  finite = jnp.all(jnp.isfinite(xy), axis=-1) & jnp.isfinite(conf)
  in_range = jnp.all(jnp.abs(jnp.where(jnp.isfinite(xy), xy, 0.0)) <= MAX_COORD_PX, axis=-1)
  nonzero = jnp.any(xy != 0, axis=-1)
  return finite & in_range & nonzero & (jnp.where(jnp.isfinite(conf), conf, 0.0) > 0)


def upper_scale(points2d, seen):
  """[...] RMS 2D distance from the neck of the seen `UPPER_SCALE_KEYPOINTS`.

  Args:
    points2d: [..., 14, 2] model keypoints in pixels.
    seen: [..., 3] bool, which of `UPPER_SCALE_KEYPOINTS` enter (0 where none).
  """
  # Written out per keypoint (no gather: this runs inside the solver loop).
  neck = points2d[..., body.Keypoint.NECK, :]
  total, n = 0.0, 0.0
  for i, k in enumerate(UPPER_SCALE_KEYPOINTS):
    e = points2d[..., k, :] - neck
    c = seen[..., i].astype(points2d.dtype)
    total = total + c * (e[..., 0] * e[..., 0] + e[..., 1] * e[..., 1])
    n = n + c
  return jnp.sqrt(total / jnp.maximum(n, 1.0) + 1e-12)


def upper_scale_seen(obs: Observation):
  """[..., 3] bool: which `UPPER_SCALE_KEYPOINTS` enter the upper-body scale of `obs`."""
  return jnp.stack([obs.weight[..., k] > 0 for k in UPPER_SCALE_KEYPOINTS], axis=-1)


def observe(keypoints, hips_optional: bool = False,
            min_hip_confidence: float = MIN_HIP_CONFIDENCE) -> Observation:
  """Cleans BODY_25 keypoints and measures the frame's reference.

  Args:
    keypoints: [..., 25, 3] (x, y, confidence) in pixels, BODY_25 order.
    hips_optional: (static) frames without a usable hip centre may use the
      upper-body reference, and hips below `min_hip_confidence` count as
      missing (module docstring). False: the hip reference only.
    min_hip_confidence: see `hips_optional` (unused without it).

  Returns:
    Observation (see its attributes).
  """
  keypoints = jnp.asarray(keypoints)
  if keypoints.shape[-2:] != (skeleton.NUM_BODY_25, 3):
    raise ValueError(f'keypoints must be BODY_25 [..., 25, 3], got {keypoints.shape}')
  if not jnp.issubdtype(keypoints.dtype, jnp.floating):
    keypoints = keypoints.astype(jnp.float32)
  ok = detected(keypoints)
  if hips_optional:
    ok = ok & ~(_IS_HIP & (keypoints[..., 2] < min_hip_confidence))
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
  by_hips = has_hip & ok[..., skeleton.NECK] & (trunk >= MIN_TRUNK_PX)
  hip = jnp.where(by_hips[..., None], hip, 0.0)
  trunk = jnp.where(by_hips, trunk, 1.0)
  if hips_optional:
    seen = jnp.stack([weight[..., k] > 0 for k in UPPER_SCALE_KEYPOINTS], axis=-1)
    scale_up = upper_scale(xy, seen)
    upper = (~by_hips & ok[..., skeleton.NECK] &
             (jnp.sum(seen, axis=-1) >= MIN_UPPER_SCALE_KEYPOINTS) & (scale_up >= MIN_TRUNK_PX))
    fittable = by_hips | upper
    anchor = jnp.where(upper[..., None], neck, hip)
    scale = jnp.where(upper, scale_up, trunk)
  else:
    fittable, anchor, scale, upper = by_hips, hip, trunk, None
  weight = jnp.where(fittable[..., None], weight, 0.0)
  return Observation(xy=xy, weight=weight, hip=hip, trunk=trunk, fittable=fittable, anchor=anchor,
                     scale=scale, upper_reference=upper)


def model_frame(points2d, obs: Observation | None = None):
  """The reference (anchor [..., 2], scale [...]) of a projected model skeleton.

  Args:
    points2d: [..., 14, 2] model keypoints in pixels (`body.KEYPOINT_NAMES`).
    obs: the observation it is compared with (leading shapes broadcast):
      per frame the same reference as `obs`, over the same scale keypoints.
      None: the hip reference (hip centre, trunk length), which matches
      only observations made without `hips_optional`.
  """
  hip = 0.5 * (points2d[..., body.Keypoint.RHIP, :] + points2d[..., body.Keypoint.LHIP, :])
  d = points2d[..., body.Keypoint.NECK, :] - hip
  trunk = jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-12)
  if obs is None or obs.upper_reference is None:
    return hip, trunk
  upper = obs.upper_reference
  anchor = jnp.where(upper[..., None], points2d[..., body.Keypoint.NECK, :], hip)
  return anchor, jnp.where(upper, upper_scale(points2d, upper_scale_seen(obs)), trunk)


def upper_turn_and_size(obs: Observation, bones: body.Bones):
  """(cos^2 of the trunk's turn [...], metric size [...] of the upper-body scale).

  Estimated from the observation alone, for an upright trunk with the head
  at rest seen from the front (orthographic). Turned by psi, the trunk shows
  each shoulder shw cos psi from the neck and the nose sqrt(hh^2 + hd^2
  sin^2 psi) (`bones`: shoulder half width, head height and depth), so with
  c = cos^2 psi, n_s seen shoulders and n_n noses among the n scale
  keypoints, the scale is s = sqrt((n_s shw^2 c + n_n (hh^2 + hd^2 (1 - c)))
  / n) metres (the size returned). The shoulders' width w = 2 shw cos psi
  gives rho = w^2 / s^2 (pixels), solved for c:
  c = rho n_n (hh^2 + hd^2) / (4 shw^2 n - rho n_s shw^2 + rho n_n hd^2).
  Without the nose or a shoulder the turn is not determined: c = 1.

  Args:
    obs: Observation (only its upper-body scale keypoints matter).
    bones: `body.Bones`.
  """
  b = bones
  dt = obs.xy.dtype
  seen = upper_scale_seen(obs).astype(dt)  # [..., 3]: RShoulder, LShoulder, Nose
  n_s, n_n = seen[..., 0] + seen[..., 1], seen[..., 2]
  n = jnp.maximum(n_s + n_n, 1.0)
  shw2, hh2, hd2 = b.shoulder_half_width**2, b.head_height**2, b.head_depth**2
  w = obs.xy[..., body.Keypoint.LSHOULDER, :] - obs.xy[..., body.Keypoint.RSHOULDER, :]
  rho = (w[..., 0] * w[..., 0] + w[..., 1] * w[..., 1]) / obs.scale**2
  den = 4 * shw2 * n - rho * n_s * shw2 + rho * n_n * hd2
  ok = (seen[..., 0] > 0) & (seen[..., 1] > 0) & (n_n > 0) & (den > 0)
  c = jnp.clip(jnp.where(ok, rho * n_n * (hh2 + hd2) / jnp.where(ok, den, 1.0), 1.0), 0.0, 1.0)
  return c, jnp.sqrt((n_s * shw2 * c + n_n * (hh2 + hd2 * (1.0 - c))) / n)


def reference_size_m(obs: Observation, bones: body.Bones):
  """[...] the metric size that `obs.scale` measures (for the observed distance).

  The hip reference: `bones.trunk` (the upright trunk). The upper-body
  reference: the size of its scale for the trunk turn that the shoulders'
  width shows (`upper_turn_and_size`).
  """
  trunk = jnp.broadcast_to(jnp.asarray(bones.trunk, obs.scale.dtype), obs.scale.shape)
  return where_upper(obs, lambda: upper_turn_and_size(obs, bones)[1], trunk)


def normalize(obs: Observation, model_hip, model_trunk):
  """The ch. 5.4 normalized observation p_n, [..., 14, 2] (model pixels).

  Args:
    obs: Observation.
    model_hip: [..., 2] the model reference's anchor (`model_frame(p, obs)`).
    model_trunk: [...] the model reference's scale.

  Missing keypoints and unfittable frames map onto the model anchor (their
  weight is 0 anyway).
  """
  scale = model_trunk / obs.scale
  p = (obs.xy - obs.anchor[..., None, :]) * scale[..., None, None] + model_hip[..., None, :]
  return jnp.where(obs.weight[..., None] > 0, p, model_hip[..., None, :])


def denormalize(points2d, obs: Observation, model_hip, model_trunk):
  """Inverse of `normalize`: model-camera pixels -> the observed image's pixels.

  Unfittable frames give zeros (their observed frame is unknown).
  """
  scale = obs.scale / model_trunk
  p = (points2d - model_hip[..., None, :]) * scale[..., None, None] + obs.anchor[..., None, :]
  return jnp.where(obs.fittable[..., None, None], p, 0.0)
