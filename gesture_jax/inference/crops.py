"""Rotated hand crops inside jitted code: bilinear sampling through ``hands.crop_affine``.

    >>> from gesture_jax.inference import crops
    >>> patches = crops.rotated_crops(rgb, center, side, angle, out_size=64)
    >>> # rgb [N, H, W, 3] uint8; center [N, K, 2]; side, angle [N, K] -> float32 [N, K, 64, 64, 3]

The jnp twin of ``pose.hands.crop_rotated`` (one ``cv2.warpAffine`` on the
host): the same forward map ``hands.crop_affine`` (box centre to the crop
centre, forearm direction up, ``out_size / side`` scale), inverted in closed
form, and each output pixel sampled bilinearly from the four input pixels
around its pre-image, with pixel centres at integer coordinates as in
OpenCV. Neighbours outside the image count as 0, like OpenCV's constant
border, so a crop reaching past the frame edge fades to black there exactly
as the training crops do. OpenCV quantizes the sampling position to 1/32
pixel; this does not, so the two differ by at most about 1/32 of the local
intensity step (about one grey level on natural images).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from gesture_jax.pose import hands


def inverse_affine(matrix):
  """The inverse of 2x3 affine maps [..., 2, 3] (closed form: no linalg kernels)."""
  a, b, tx = matrix[..., 0, 0], matrix[..., 0, 1], matrix[..., 0, 2]
  c, d, ty = matrix[..., 1, 0], matrix[..., 1, 1], matrix[..., 1, 2]
  det = a * d - b * c
  ia, ib, ic, id_ = d / det, -b / det, -c / det, a / det
  itx, ity = -(ia * tx + ib * ty), -(ic * tx + id_ * ty)
  row0 = jnp.stack([ia, ib, itx], axis=-1)
  row1 = jnp.stack([ic, id_, ity], axis=-1)
  return jnp.stack([row0, row1], axis=-2)


def sample_bilinear(image, xy):
  """Bilinear samples of ``image`` [H, W, C] at points ``xy`` [..., 2] (x, y) -> float32 [..., C].

  Outside the image the samples blend with 0 (constant border).
  """
  height, width, channels = image.shape
  flat = image.reshape(height * width, channels)
  x, y = xy[..., 0], xy[..., 1]
  x0, y0 = jnp.floor(x), jnp.floor(y)
  wx, wy = x - x0, y - y0
  x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
  out = 0.0
  for dy, dx, weight in ((0, 0, (1 - wx) * (1 - wy)), (0, 1, wx * (1 - wy)), (1, 0, (1 - wx) * wy),
                         (1, 1, wx * wy)):
    xi, yi = x0 + dx, y0 + dy
    inside = (xi >= 0) & (xi < width) & (yi >= 0) & (yi < height)
    index = jnp.clip(yi, 0, height - 1) * width + jnp.clip(xi, 0, width - 1)
    value = jnp.take(flat, index, axis=0).astype(jnp.float32)
    out = out + jnp.where(inside, weight, 0.0)[..., None] * value
  return out


def rotated_crop(image, center, side, angle, out_size: int):
  """One upright crop: image [H, W, C], center [2], side [], angle [] -> float32 [S, S, C].

  ``side`` <= 0 or non-finite (no valid depth) gives an all-zero crop.
  """
  ok = jnp.isfinite(side) & (side > 0) & jnp.all(jnp.isfinite(center)) & jnp.isfinite(angle)
  matrix = hands.crop_affine(jnp.where(ok, center, 0.0), jnp.where(ok, side, 1.0),
                             jnp.where(ok, angle, 0.0), out_size)
  inverse = inverse_affine(matrix)
  grid = jnp.arange(out_size, dtype=jnp.float32)
  u, v = jnp.meshgrid(grid, grid)  # u: column (x), v: row (y), both [S, S].
  x = inverse[0, 0] * u + inverse[0, 1] * v + inverse[0, 2]
  y = inverse[1, 0] * u + inverse[1, 1] * v + inverse[1, 2]
  crop = sample_bilinear(image, jnp.stack([x, y], axis=-1))
  return jnp.where(ok, crop, 0.0)


def rotated_crops(images, center, side, angle, out_size: int):
  """K upright crops per image, pure ``jnp`` (jit-able; ``out_size`` static).

  Args:
    images: [N, H, W, C] (uint8 or float).
    center: [N, K, 2] box centres (x, y) pixels (``hands.forearm_box``).
    side: [N, K] box sides in pixels; <= 0 gives an all-zero crop.
    angle: [N, K] forearm angles (``hands.forearm_box``): the elbow -> wrist
      direction points up in the crop.
    out_size: crop side S.

  Returns:
    float32 [N, K, S, S, C], values on the input's scale (not rounded).
  """
  one = functools.partial(rotated_crop, out_size=out_size)
  per_box = jax.vmap(one, in_axes=(None, 0, 0, 0))
  return jax.vmap(per_box)(images, center, side, angle)
