"""The fit's modes and the angle vector they act on: free angles, neutral pose, limits.

    >>> from gesture_jax.kinematics import modes
    >>> spec = modes.MODES['upper']          # Mode(keypoints=(Keypoint.NOSE, ...), angles=(0, ...))
    >>> m = modes.with_free(modes.NEUTRAL_ANGLES, spec.angles, values)   # [..., 19]
    >>> modes.clip_to_limits(m)              # within Table 5.1 (NaN -> neutral)

Modes (ch. 5.7: "3 individual modes of operation ... with individual
objective functions"). The thesis names the modes only; the split here:

  upper: keypoints Nose, Neck, shoulders, elbows, wrists and both hips (the
         hips anchor the trunk); angles Trunk XYZ, Neck XY, both arms (13).
         The hips are optional (`Mode.hips_optional`): a frame whose hips
         are missing or detected below `normalize.MIN_HIP_CONFIDENCE` is
         framed by its neck, shoulders and nose instead (`normalize`), the
         weak hips weighted 0: sign-language recordings and a person close
         to the camera show no hips.
  lower: keypoints Neck, shoulders (the trunk's orientation), hips, knees,
         ankles; angles Trunk XYZ and both legs (9). Needs the hips.
  full:  all 14 keypoints, all 19 angles. Needs the hips.

Angles a mode does not fit keep their start value (default: the neutral
pose `NEUTRAL_ANGLES`). BFGS, which has no bounds, works on u with
m = mid + half * sin(u) (the bounded-parameter transform of MINUIT, James &
Roos 1975: `from_unbounded`, `to_unbounded`), which maps every u onto
[lo, hi] and reaches the limits at finite u.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from gesture_jax.kinematics import body


class Mode(NamedTuple):
  """Which model keypoints (`body.Keypoint`) enter the objective and which angles are free.

  `hips_optional`: frames without usable hips are fitted with the
  upper-body reference (`normalize.observe(hips_optional=True)`); False:
  they are not fittable.
  """
  keypoints: tuple[int, ...]
  angles: tuple[int, ...]
  hips_optional: bool = False


_K = body.Keypoint
_UPPER_KEYPOINTS = (_K.NOSE, _K.NECK, _K.RSHOULDER, _K.RELBOW, _K.RWRIST, _K.LSHOULDER, _K.LELBOW,
                    _K.LWRIST, _K.RHIP, _K.LHIP)
_LOWER_KEYPOINTS = (_K.NECK, _K.RSHOULDER, _K.LSHOULDER, _K.RHIP, _K.RKNEE, _K.RANKLE, _K.LHIP,
                    _K.LKNEE, _K.LANKLE)
MODES = {
    'upper':
        Mode(_UPPER_KEYPOINTS, body.TRUNK_ANGLES + body.NECK_ANGLES + body.ARM_ANGLES,
             hips_optional=True),
    'lower':
        Mode(_LOWER_KEYPOINTS, body.TRUNK_ANGLES + body.LEG_ANGLES),
    'full':
        Mode(tuple(body.Keypoint), tuple(range(body.NUM_ANGLES))),
}

# A relaxed standing pose: the default start and the value of angles a mode
# does not fit. Arms slightly out and forward, elbows and knees slightly
# bent, so that no angle sits on a limit (where the sine transform's
# gradient vanishes).
NEUTRAL_ANGLES = np.zeros(body.NUM_ANGLES, np.float32)
for _i, _v in ((body.LSHOULDER_X, 0.2), (body.RSHOULDER_X, 0.2), (body.LSHOULDER_Y, 0.2),
               (body.RSHOULDER_Y, 0.2), (body.LELBOW_X, 0.3), (body.RELBOW_X, 0.3),
               (body.LHIP_Y, 0.1), (body.RHIP_Y, 0.1), (body.LKNEE_Y, 0.1), (body.RKNEE_Y, 0.1)):
  NEUTRAL_ANGLES[_i] = _v
NEUTRAL_ANGLES.setflags(write=False)

# Table 5.1 as float32 device arrays [19] (`body.JOINT_LIMITS_F32`).
LOWER_LIMITS = jnp.asarray(body.JOINT_LIMITS_F32[:, 0])
UPPER_LIMITS = jnp.asarray(body.JOINT_LIMITS_F32[:, 1])

# Starts are moved this far (fraction of the half-range) inside the limits,
# where the sine transform has a usable gradient.
INTERIOR = 0.95


def with_free(init, free, values):
  """init [..., 19] with the `free` angles (static indices) replaced by values [..., P].

  Built by stacking columns (no scatter); the leading shapes broadcast.
  """
  pos = {k: n for n, k in enumerate(free)}
  lead = jnp.broadcast_shapes(init.shape[:-1], values.shape[:-1])
  init = jnp.broadcast_to(init, lead + init.shape[-1:])
  values = jnp.broadcast_to(values, lead + values.shape[-1:])
  return jnp.stack(
      [values[..., pos[k]] if k in pos else init[..., k] for k in range(body.NUM_ANGLES)], axis=-1)


def mid_and_half(free):
  """Centres and half-widths [P] of the Table 5.1 ranges of the `free` angles."""
  return (0.5 * (UPPER_LIMITS[free] + LOWER_LIMITS[free]),
          0.5 * (UPPER_LIMITS[free] - LOWER_LIMITS[free]))


def to_unbounded(angles, free):
  """u [..., P] of the `free` angles of angles [..., 19], moved `INTERIOR` inside the
  limits first."""
  mid, half = mid_and_half(free)
  return jnp.arcsin(jnp.clip((angles[..., free] - mid) / half, -INTERIOR, INTERIOR))


def from_unbounded(u, free):
  """Angles [..., P] in [lo, hi] of the free angles from u [..., P] (any real)."""
  mid, half = mid_and_half(free)
  return mid + half * jnp.sin(u)


def clip_to_limits(angles):
  """[..., 19] angles clipped to Table 5.1 (NaN -> the neutral pose)."""
  angles = jnp.where(jnp.isfinite(angles), angles, jnp.asarray(NEUTRAL_ANGLES))
  return jnp.clip(angles, LOWER_LIMITS, UPPER_LIMITS)
