"""Hand localization from the elbow and wrist joints (SPEC 3; thesis ch. 3.2.2, 3.2.3, 3.3).

The static hand-gesture detector does not run a hand detector: it extends the
forearm (elbow -> wrist line) by a third of its length beyond the wrist to get
the hand centre, tilts a square box by the forearm angle, sizes it from the
depth at the wrist (a hand spans roughly ``hand_extent_m`` metres) and crops it
upright. This module holds that geometry:

- ``forearm_box``: centre, side and angle of the hand box (pure ``jnp``).
- ``hand_is_low``: the thesis's ``None`` rule (forearm in the lower quadrants).
- ``wrist_depth`` / ``wrist_depth_jax``: mean valid depth in the 6x6 wrist patch.
- ``crop_affine`` / ``transform_points``: the 2x3 image -> crop map (pure).
- ``crop_rotated``: host-side crop with one ``cv2.warpAffine``.
- ``update_joint_depth``: keep a joint's previous depth unless the detection
  is confident (ch. 3.2.3).

Coordinates are image pixels, ``x`` to the right and ``y`` DOWN, with pixel
centres at integer coordinates (the OpenPose and OpenCV convention). Angles
are ``atan2(dy, dx)`` in that frame, so a forearm pointing straight up in the
image has angle ``-pi/2`` and one pointing to the right has angle ``0``.

Example::

    import numpy as np
    from gesture_jax.pose import hands

    elbow, wrist = np.array([100., 200.]), np.array([100., 140.])
    d = hands.wrist_depth(depth_m, wrist)              # metres, NaN if no valid pixel
    if not hands.hand_is_low(elbow, wrist):
        center, side, angle = hands.forearm_box(elbow, wrist, d, focal_px=336.0)
        if side > 0:
            crop = hands.crop_rotated(rgb, center, side, angle, out_size=224)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import jax.numpy as jnp
import numpy as np

# ch. 3.2.2 / SPEC 3: the hand centre is the elbow->wrist line extended by 1/3
# of its length beyond the wrist.
FOREARM_EXTENSION = 1.0 / 3.0
# SPEC 3: physical extent of the hand box; side_px = focal_px * extent / depth.
HAND_EXTENT_M = 0.25
# ch. 3.2.2: depth is averaged over a 6x6 patch centred at the wrist.
WRIST_PATCH = 6
# ch. 3.2.3: a joint's depth is only updated when its confidence exceeds 0.5.
DEPTH_CONFIDENCE_THRESHOLD = 0.5
# The static training crops are cut only from an elbow and a wrist above this
# confidence (ch. 3.2.3's 0.5, `data.opensign`). At run time the thesis still
# localizes weaker arms and keeps their last confident depth (ch. 3.2.3), so
# the frame predictor's `arm_min_confidence` defaults to 0 (any detected arm);
# pass this to classify only arms as confident as the training crops'.
ARM_CONFIDENCE_THRESHOLD = DEPTH_CONFIDENCE_THRESHOLD

_INTERPOLATION = {
    "nearest": cv2.INTER_NEAREST,
    "linear": cv2.INTER_LINEAR,
    "cubic": cv2.INTER_CUBIC,
}

# ---------------------------------------------------------------------------
# Box geometry (pure jnp)
# ---------------------------------------------------------------------------


def forearm_box(elbow_xy, wrist_xy, depth_m, focal_px, hand_extent_m=HAND_EXTENT_M):
  """Hand box from the forearm: centre, side length and tilt.

    Args:
      elbow_xy: ``[..., 2]`` elbow pixel coordinates ``(x, y)``.
      wrist_xy: ``[..., 2]`` wrist pixel coordinates ``(x, y)``.
      depth_m: ``[...]`` depth of the wrist (same unit as ``hand_extent_m``;
        metres by default). Non-finite or ``<= 0`` means "unknown".
      focal_px: scalar or ``[...]`` camera focal length in pixels.
      hand_extent_m: physical side of the box (default 0.25 m, SPEC 3).

    Returns:
      ``(center_xy [..., 2], side_px [...], angle_rad [...])`` broadcast over
      the leading axes of the inputs, where

      - ``center = wrist + (wrist - elbow) / 3`` (ch. 3.2.2),
      - ``angle = atan2(dy, dx)`` of ``wrist - elbow`` in image coordinates
        (``y`` down): ``0`` = forearm pointing right, ``-pi/2`` = pointing up
        in the image, ``+pi/2`` = pointing down; ``0`` when elbow == wrist,
      - ``side = focal_px * hand_extent_m / depth_m``, and ``0`` when the depth
        is invalid (``<= 0``, NaN or inf) so callers can test ``side > 0``
        instead of meeting inf/NaN.

    Pure ``jnp``; works under ``jit`` and ``vmap``.
    """
  elbow_xy = jnp.asarray(elbow_xy, dtype=jnp.float32)
  wrist_xy = jnp.asarray(wrist_xy, dtype=jnp.float32)
  depth_m = jnp.asarray(depth_m, dtype=jnp.float32)
  focal_px = jnp.asarray(focal_px, dtype=jnp.float32)
  forearm = wrist_xy - elbow_xy
  center = wrist_xy + FOREARM_EXTENSION * forearm
  angle = jnp.arctan2(forearm[..., 1], forearm[..., 0])
  valid = jnp.isfinite(depth_m) & (depth_m > 0)
  safe_depth = jnp.where(valid, depth_m, 1.0)
  side = jnp.where(valid, focal_px * hand_extent_m / safe_depth, 0.0)
  lead = jnp.broadcast_shapes(center.shape[:-1], angle.shape, side.shape)
  return (
      jnp.broadcast_to(center, lead + (2,)),
      jnp.broadcast_to(side, lead),
      jnp.broadcast_to(angle, lead),
  )


def hand_is_low(elbow_xy, wrist_xy):
  """Whether the forearm points into the lower two quadrants (report ``None``).

    ch. 3.3: the detector answers ``None`` without classifying when the line
    elbow -> wrist lies in the lower two quadrants of axes centred at the
    elbow. With image ``y`` growing downward this is ``wrist_y > elbow_y``.

    Boundary: a horizontal forearm (``wrist_y == elbow_y``), and a degenerate
    one (wrist == elbow), are NOT low, i.e. the gesture is still classified; the
    hand only counts as low once the wrist is strictly below the elbow. Missing
    joints (OpenPose's ``(0, 0, 0)``) are the caller's business: check the
    confidences first.

    Args:
      elbow_xy: ``[..., 2]`` ``(x, y)``.
      wrist_xy: ``[..., 2]`` ``(x, y)``.

    Returns:
      ``bool[...]``. Pure ``jnp``; works under ``jit`` and ``vmap``.
    """
  elbow_xy = jnp.asarray(elbow_xy, dtype=jnp.float32)
  wrist_xy = jnp.asarray(wrist_xy, dtype=jnp.float32)
  return wrist_xy[..., 1] > elbow_xy[..., 1]


def update_joint_depth(prev_depth, new_depth, confidence, threshold=DEPTH_CONFIDENCE_THRESHOLD):
  """Confidence-gated update of joint depths (ch. 3.2.3).

    A joint may be occluded (by the robot or the body), in which case the depth
    map reports the occluder. The thesis therefore only takes a new depth when
    the OpenPose confidence is ``> threshold`` (0.5, an empirical value) and
    keeps the previous one otherwise. We also keep the previous value when the
    new one is NaN/inf (``wrist_depth`` returns NaN for a patch without valid
    pixels), so a bad patch never overwrites a good estimate.

    Args:
      prev_depth: ``[...]`` previous depths.
      new_depth: ``[...]`` freshly measured depths.
      confidence: ``[...]`` OpenPose confidences of the joints.
      threshold: strict lower bound on the confidence for an update.

    Returns:
      ``[...]`` updated depths (broadcast of the inputs). Pure ``jnp``.
    """
  prev_depth = jnp.asarray(prev_depth)
  new_depth = jnp.asarray(new_depth)
  confidence = jnp.asarray(confidence)
  take = (confidence > threshold) & jnp.isfinite(new_depth)
  return jnp.where(take, new_depth, prev_depth)


# ---------------------------------------------------------------------------
# Wrist depth (6x6 patch mean)
# ---------------------------------------------------------------------------


def _patch_indices(xp, wrist_xy, patch):
  """Row/column indices ``[..., patch]`` of the patch around ``wrist_xy``.

    The patch starts at ``round(c) - patch // 2``: for patch 6 and a wrist on
    pixel (x, y) it covers columns ``x-3 .. x+2`` and rows ``y-3 .. y+2``;
    an odd patch is symmetric around the wrist pixel.
    """
  offsets = xp.arange(patch) - patch // 2
  centre = xp.floor(wrist_xy + 0.5)  # round half up, [..., 2]
  finite = xp.all(xp.isfinite(centre), axis=-1)
  centre = xp.where(finite[..., None], centre, 0.0).astype(xp.int32)
  cols = centre[..., 0, None] + offsets
  rows = centre[..., 1, None] + offsets
  return rows, cols, finite


def _patch_mean(xp, depth, wrist_xy, patch, valid_min, valid_max):
  height, width = depth.shape
  rows, cols, finite = _patch_indices(xp, wrist_xy, patch)
  inside = ((rows >= 0) & (rows < height))[..., :, None] & ((cols >= 0) &
                                                            (cols < width))[..., None, :]
  values = depth[xp.clip(rows, 0, height - 1)[..., :, None],
                 xp.clip(cols, 0, width - 1)[..., None, :]]
  valid = inside & xp.isfinite(values) & (values > valid_min) & (values <= valid_max)
  valid = valid & finite[..., None, None]
  total = xp.sum(xp.where(valid, values, 0.0), axis=(-2, -1))
  count = xp.sum(valid, axis=(-2, -1))
  return xp.where(count > 0, total / xp.maximum(count, 1), xp.nan)


def wrist_depth(depth, wrist_xy, patch=WRIST_PATCH, valid_min=0.0, valid_max=math.inf):
  """Mean of the valid depth values in the ``patch x patch`` window at the wrist.

    Host-side numpy version (used when reading data sets); see
    ``wrist_depth_jax`` for the jit-able one (same numbers).

    A depth value is valid when it is finite and ``valid_min < d <= valid_max``.
    The defaults (``0`` exclusive, ``inf``) are unit-agnostic: they only drop
    zeros, negatives, NaN and inf, which is what both metre and millimetre depth
    maps use for "no measurement". Pass e.g. ``valid_min=0.5, valid_max=8.0``
    (metres) or ``valid_min=500, valid_max=8000`` (mm) to also drop the
    sensor's unreliable range. Pixels of the window outside the image are
    ignored (the window is clipped, not shifted).

    Args:
      depth: ``[H, W]`` float depth map.
      wrist_xy: ``[..., 2]`` wrist pixel coordinates ``(x, y)``; the window starts
        at ``round(x) - patch // 2`` (6x6: columns ``x-3 .. x+2``).
      patch: window side (ch. 3.2.2: 6).
      valid_min, valid_max: valid range, see above.

    Returns:
      ``float64[...]`` (a numpy float64 scalar for one wrist): the mean,
      or NaN when the window holds no valid value or the wrist is non-finite;
      callers skip such samples (``forearm_box`` turns NaN into side 0).
    """
  depth = np.asarray(depth, dtype=np.float64)
  if depth.ndim != 2:
    raise ValueError(f"wrist_depth: depth must be [H, W], got shape {depth.shape}")
  wrist_xy = np.asarray(wrist_xy, dtype=np.float64)
  if wrist_xy.shape[-1:] != (2,):
    raise ValueError(f"wrist_depth: wrist_xy must be [..., 2], got shape {wrist_xy.shape}")
  if patch < 1:
    raise ValueError(f"wrist_depth: patch must be >= 1, got {patch}")
  with np.errstate(invalid="ignore"):
    return _patch_mean(np, depth, wrist_xy, int(patch), valid_min, valid_max)[()]


def wrist_depth_jax(depth, wrist_xy, patch=WRIST_PATCH, valid_min=0.0, valid_max=math.inf):
  """``jnp`` version of ``wrist_depth`` (float32; jit/vmap-able, ``patch`` static).

    Args:
      depth: ``[H, W]`` depth map.
      wrist_xy: ``[..., 2]`` ``(x, y)``.

    Returns:
      ``float32[...]`` mean of the valid values, NaN where there is none.
    """
  depth = jnp.asarray(depth, dtype=jnp.float32)
  wrist_xy = jnp.asarray(wrist_xy, dtype=jnp.float32)
  return _patch_mean(jnp, depth, wrist_xy, int(patch), valid_min, valid_max)


# ---------------------------------------------------------------------------
# Rotated crop
# ---------------------------------------------------------------------------


def _crop_affine(xp, center_xy, side_px, angle_rad, out_size, dtype):
  center_xy = xp.asarray(center_xy, dtype=dtype)
  side_px = xp.asarray(side_px, dtype=dtype)
  angle_rad = xp.asarray(angle_rad, dtype=dtype)
  scale = out_size / side_px
  sin, cos = xp.sin(angle_rad), xp.cos(angle_rad)
  # Rotation by (-pi/2 - angle) maps the forearm direction (cos a, sin a)
  # onto (0, -1), i.e. "up" in an image whose y grows downward.
  r00, r01 = -sin, cos
  r10, r11 = -cos, -sin
  half = (out_size - 1) / 2.0  # centre of the output in pixel-centre coordinates
  cx, cy = center_xy[..., 0], center_xy[..., 1]
  tx = half - scale * (r00 * cx + r01 * cy)
  ty = half - scale * (r10 * cx + r11 * cy)
  row0 = xp.stack(xp.broadcast_arrays(scale * r00, scale * r01, tx), axis=-1)
  row1 = xp.stack(xp.broadcast_arrays(scale * r10, scale * r11, ty), axis=-1)
  return xp.stack([row0, row1], axis=-2)


def crop_affine(center_xy, side_px, angle_rad, out_size):
  """2x3 affine map from image pixels to crop pixels (pure ``jnp``).

    ``crop_xy = M[..., :, :2] @ image_xy + M[..., :, 2]``. The map rotates by
    ``-pi/2 - angle_rad`` about ``center_xy`` (so the forearm direction,
    elbow -> wrist, points UP in the crop: fingers up), scales by
    ``out_size / side_px`` and puts ``center_xy`` at the crop centre
    ``((out_size - 1) / 2, (out_size - 1) / 2)``. It is a proper rotation (no
    mirroring): for a forearm pointing right (angle 0) the image's upper side
    of the hand ends up on the crop's left.

    Args:
      center_xy: ``[..., 2]`` box centre.
      side_px: ``[...]`` box side in image pixels; must be ``> 0`` (side 0
        from ``forearm_box`` gives a non-finite matrix).
      angle_rad: ``[...]`` forearm angle, ``atan2(dy, dx)`` as in ``forearm_box``.
      out_size: static int, side of the square crop.

    Returns:
      ``float32[..., 2, 3]``, the forward map (as ``cv2.getRotationMatrix2D``
      returns); ``cv2.warpAffine(image, M, (out_size, out_size))`` produces the
      crop, and ``transform_points`` maps keypoints into it.
    """
  return _crop_affine(jnp, center_xy, side_px, angle_rad, out_size, jnp.float32)


def transform_points(matrix, points_xy):
  """Apply a ``[..., 2, 3]`` affine map to points ``[..., P, 2]`` (pure ``jnp``).

    Returns ``[..., P, 2]``, e.g. hand keypoints in crop coordinates with
    ``matrix = crop_affine(...)``.
    """
  matrix = jnp.asarray(matrix)
  points_xy = jnp.asarray(points_xy)
  return jnp.einsum("...ij,...pj->...pi", matrix[..., :, :2], points_xy) + matrix[..., None, :, 2]


def crop_rotated(
    image,
    center_xy,
    side_px,
    angle_rad,
    out_size,
    *,
    interpolation="linear",
    border_value=0,
):
  """Crop the tilted hand box, turn it upright and resize it (host side).

    One ``cv2.warpAffine`` with ``crop_affine``'s matrix (computed in float64):
    no crop-then-rotate, so nothing is cut at the box corners and the image is
    resampled once. Output pixels that fall outside the image get
    ``border_value``.

    Args:
      image: ``[H, W, C]`` (e.g. uint8 RGB, C <= 4 in one call, more are
        split) or ``[H, W]`` (e.g. float32 depth). Any dtype ``cv2.warpAffine``
        supports (uint8, uint16, int16, float32, float64).
      center_xy: ``(x, y)`` box centre (``forearm_box``).
      side_px: box side in image pixels, finite and ``> 0``.
      angle_rad: forearm angle (``forearm_box``); the elbow -> wrist direction
        points up in the output.
      out_size: side of the square output (224 in the thesis).
      interpolation: ``'linear'`` (colour), ``'nearest'`` (depth: invalid values
        such as 0 or inf must not blend with valid ones, and every output value
        is one of the input's), or ``'cubic'``.
      border_value: fill value outside the image, a scalar (all channels) or
        one value per channel.

    Returns:
      ``[out_size, out_size, C]`` (or ``[out_size, out_size]`` for a 2-D input)
      with the input's dtype.
    """
  image = np.asarray(image)
  if image.ndim not in (2, 3):
    raise ValueError(f"crop_rotated: image must be [H, W] or [H, W, C], got shape {image.shape}")
  if interpolation not in _INTERPOLATION:
    raise ValueError(
        f"crop_rotated: interpolation must be one of {sorted(_INTERPOLATION)}, got {interpolation!r}"
    )
  if int(out_size) != out_size or out_size < 1:
    raise ValueError(f"crop_rotated: out_size must be a positive int, got {out_size!r}")
  out_size = int(out_size)
  side = float(side_px)
  if not math.isfinite(side) or side <= 0:
    raise ValueError(
        f"crop_rotated: side_px must be finite and > 0, got {side_px!r} (invalid wrist depth?)")
  center = np.asarray(center_xy, dtype=np.float64)
  if center.shape != (2,) or not np.all(np.isfinite(center)):
    raise ValueError(f"crop_rotated: center_xy must be 2 finite numbers, got {center_xy!r}")
  angle = float(angle_rad)
  if not math.isfinite(angle):
    raise ValueError(f"crop_rotated: angle_rad must be finite, got {angle_rad!r}")

  forward = _crop_affine(np, center, side, angle, out_size, np.float64)
  flags = _INTERPOLATION[interpolation]
  channels = 1 if image.ndim == 2 else image.shape[2]
  if isinstance(border_value, Sequence) or np.ndim(border_value) > 0:
    fill = [float(v) for v in np.ravel(border_value)]
    if len(fill) != channels:
      raise ValueError(f"crop_rotated: border_value has {len(fill)} values for {channels} channels")
  else:
    fill = [float(border_value)] * channels

  def warp(img, values):
    # cv2 reads a scalar border as (v, 0, 0, 0): always pass all four.
    border = tuple(values) + (0.0,) * (4 - len(values))
    return cv2.warpAffine(
        np.ascontiguousarray(img),
        forward,
        (out_size, out_size),
        flags=flags,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=border,
    )

  if image.ndim == 2:
    return warp(image, fill)
  # cv2 handles at most 4 channels per call and drops a singleton channel axis.
  pieces = [
      warp(image[:, :, start:start + 4], fill[start:start + 4]).reshape(out_size, out_size, -1)
      for start in range(0, channels, 4)
  ]
  return np.concatenate(pieces, axis=2)
