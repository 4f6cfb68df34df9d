"""Image operations of the static-gesture augmentation (thesis ch. 3.3.1, 3.3.2), pure JAX.

    >>> from gesture_jax.data import image_ops
    >>> mask = image_ops.background_mask(depth, wrist_depth)          # |d - d_w| <= 18 %
    >>> img = image_ops.substitute_background(rgb, background, mask)
    >>> img = image_ops.equalize_histogram(img)                      # or gaussian_noise, ...
    >>> m = image_ops.affine_matrix(height, width, theta=10.0, zoom=(0.9, 1.1))
    >>> img = image_ops.affine_resample(img, m)

Each operation is a pure function of arrays (and an explicit ``jax.random``
key where it is random), jit-able with static shapes; ``data.augment``
composes them into the training pipeline with random parameters. Value
conventions: images are ``[H, W, C]`` uint8 or float in ``[0, 255]`` on
input; every function returns float32 in ``[0, 255]``. Depth maps are
``[H, W]`` float in any unit, matched by ``wrist_depth``. Geometry uses pixel
coordinates ``(x, y)`` = (column, row), ``y`` down, pixel centres at integers.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

# ch. 3.3.2: hand pixels lie within +-18 % of the wrist depth (empirical value).
BACKGROUND_TOLERANCE = 0.18
# ch. 3.3.2: histogram equalization, Gaussian noise, salt-and-pepper noise, none.
PREPROCESS_PROBS = (0.3, 0.3, 0.3, 0.1)
PREPROCESS_OPS = ("equalize_histogram", "gaussian_noise", "salt_and_pepper", "none")
# ch. 3.3.1: 12,304 of the 20,950 OpenSign images have substituted backgrounds.
P_BACKGROUND = 12304 / 20950
# The thesis does not give noise strengths. These are scikit-image's
# ``random_noise`` defaults (var 0.01 on [0, 1] -> sigma 0.1 * 255; amount 0.05),
# the usual tool for such figures (Fig. 3.8).
NOISE_SIGMA = 25.5
SALT_PEPPER_AMOUNT = 0.05

_MAX = 255.0
FILL_MODES = ("nearest", "constant")


def as_float(img):
  """float32 array of ``img`` (values unchanged)."""
  return jnp.asarray(img).astype(jnp.float32)


# ---------------------------------------------------------------------------
# Background substitution (ch. 3.3.2)
# ---------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("dilation_px",))
def dilate_mask(mask, dilation_px):
  """Binary dilation with a ``(2 r + 1) x (2 r + 1)`` square (r = ``dilation_px``).

    The square (Chebyshev ball) is what ``cv2.dilate`` with an all-ones kernel
    does; a pixel joins the mask when any pixel within ``r`` rows AND ``r``
    columns is set. ``dilation_px`` is a static int.

    Args:
      mask: ``bool[H, W]`` (or ``[..., H, W]``).

    Returns:
      ``bool`` of the same shape.
    """
  dilation_px = int(dilation_px)
  if dilation_px < 0:
    raise ValueError(f"dilate_mask: dilation_px must be >= 0, got {dilation_px}")
  mask = jnp.asarray(mask, dtype=bool)
  # The square is separable: OR of shifted copies along x, then along y
  # (4 r shifted ORs; ~25x faster on CPU than a 2-D reduce_window for r = 2).
  for axis in (-1, -2):
    grown = mask
    size = mask.shape[axis]
    for d in range(1, min(dilation_px, size - 1) + 1):
      zeros = jnp.zeros_like(jax.lax.slice_in_dim(mask, 0, d, axis=axis))
      forward = jnp.concatenate([jax.lax.slice_in_dim(mask, d, size, axis=axis), zeros], axis=axis)
      backward = jnp.concatenate([zeros, jax.lax.slice_in_dim(mask, 0, size - d, axis=axis)],
                                 axis=axis)
      grown = grown | forward | backward
    mask = grown
  return mask


@functools.partial(jax.jit, static_argnames=("dilation_px",))
def background_mask(depth, wrist_depth, tolerance=BACKGROUND_TOLERANCE, dilation_px=0):
  """Hand mask: pixels whose depth is within ``tolerance`` of the wrist depth.

    ``mask = |depth - wrist_depth| <= tolerance * wrist_depth`` (ch. 3.3.2,
    +-18 %), evaluated in float32 and inclusive at the boundary; then dilated by
    ``dilation_px`` with a square (``dilate_mask``; the thesis dilates, Fig.
    3.7, without giving a size). Invalid depth pixels (``<= 0``, NaN, inf) are
    background; an invalid ``wrist_depth`` gives an empty mask.

    Args:
      depth: ``[H, W]`` depth map.
      wrist_depth: scalar, same unit as ``depth``.
      tolerance: relative half-width of the depth band.
      dilation_px: static int >= 0.

    Returns:
      ``bool[H, W]``, True on the hand.
    """
  depth = as_float(depth)
  wrist_depth = as_float(wrist_depth)
  valid = jnp.isfinite(depth) & (depth > 0) & jnp.isfinite(wrist_depth) & (wrist_depth > 0)
  band = jnp.float32(tolerance) * wrist_depth
  mask = valid & (jnp.abs(depth - wrist_depth) <= band)
  return dilate_mask(mask, dilation_px)


@functools.partial(jax.jit, static_argnames=("dilation_px",))
def substitute_background(rgb, depth, wrist_depth, background, tolerance=BACKGROUND_TOLERANCE,
                          dilation_px=0):
  """``hand x mask + background x (1 - mask)`` (ch. 3.3.2, Fig. 3.6).

    Args:
      rgb: ``[H, W, C]`` uint8 or float in [0, 255].
      depth: ``[H, W]`` depth registered to ``rgb``.
      wrist_depth: scalar (see ``background_mask``).
      background: ``[H, W, C]`` uint8 or float in [0, 255].
      tolerance, dilation_px: see ``background_mask``.

    Returns:
      float32 ``[H, W, C]`` in [0, 255].
    """
  mask = background_mask(depth, wrist_depth, tolerance, dilation_px)
  return jnp.where(mask[..., None], as_float(rgb), as_float(background))


# ---------------------------------------------------------------------------
# Pre-processing mix (ch. 3.3.2)
# ---------------------------------------------------------------------------


def _equalize_channel(levels):
  # Same LUT as cv2.equalizeHist: first occupied level -> 0, the rest spread
  # by the cumulative histogram over [0, 255].
  hist = jnp.zeros(256, jnp.int32).at[levels.reshape(-1)].add(1)
  cdf = jnp.cumsum(hist)
  cdf_min = cdf[jnp.argmax(hist > 0)]
  denom = levels.size - cdf_min
  scale = jnp.float32(_MAX) / jnp.maximum(denom, 1).astype(jnp.float32)
  lut = jnp.clip(jnp.round((cdf - cdf_min).astype(jnp.float32) * scale), 0.0, _MAX)
  # A constant channel has nothing to spread: keep it as it is (as OpenCV does).
  lut = jnp.where(denom > 0, lut, jnp.arange(256, dtype=jnp.float32))
  return lut[levels]


@jax.jit
def equalize_histogram(img):
  """Per-channel histogram equalization on the 256 uint8 levels.

    Float input is first rounded and clipped to the integer levels. Each
    channel maps level ``v`` to ``round(255 * (cdf(v) - cdf_min) / (N - cdf_min))``
    (``cdf_min`` = count of the darkest occupied level, ``N`` = pixels), the
    rule of ``cv2.equalizeHist``: the output is monotonic in the input and
    spans exactly [0, 255] for every non-constant channel. A constant channel
    is returned unchanged.

    Args:
      img: ``[H, W, C]`` uint8 or float in [0, 255].

    Returns:
      float32 ``[H, W, C]`` with integer values in [0, 255].
    """
  img = jnp.asarray(img)
  if img.ndim != 3:
    raise ValueError(f"equalize_histogram: img must be [H, W, C], got shape {img.shape}")
  levels = jnp.clip(jnp.round(as_float(img)), 0, _MAX).astype(jnp.int32)
  return jax.vmap(_equalize_channel, in_axes=2, out_axes=2)(levels)


def _add_gaussian(img, normal, sigma):
  return jnp.clip(img + jnp.float32(sigma) * normal, 0.0, _MAX)


def _pixel_uniform(key, shape):
  return jax.random.uniform(key, (*shape[:-1], 1), jnp.float32)


def _salt_and_pepper(img, uniform, amount):
  half = jnp.float32(amount) / 2
  out = jnp.where(uniform < half, _MAX, img)
  return jnp.where((uniform >= half) & (uniform < 2 * half), 0.0, out)


@jax.jit
def gaussian_noise(key, img, sigma=NOISE_SIGMA):
  """Add i.i.d. ``N(0, sigma^2)`` noise to every pixel and channel, clip to [0, 255].

    Args:
      key: ``jax.random`` key.
      img: ``[H, W, C]`` uint8 or float in [0, 255].
      sigma: standard deviation in intensity units (default 25.5, see
        ``NOISE_SIGMA``).

    Returns:
      float32 ``[H, W, C]`` in [0, 255].
    """
  img = as_float(img)
  return _add_gaussian(img, jax.random.normal(key, img.shape, jnp.float32), sigma)


@jax.jit
def salt_and_pepper(key, img, amount=SALT_PEPPER_AMOUNT):
  """Set a random fraction ``amount`` of the pixels to white or black.

    Each pixel (all its channels together) independently becomes 255 with
    probability ``amount / 2`` and 0 with probability ``amount / 2``; so the
    expected affected fraction is ``amount``, half salt and half pepper.

    Args:
      key: ``jax.random`` key.
      img: ``[H, W, C]`` uint8 or float in [0, 255].
      amount: fraction in [0, 1] (default 0.05, see ``SALT_PEPPER_AMOUNT``).

    Returns:
      float32 ``[H, W, C]``.
    """
  img = as_float(img)
  return _salt_and_pepper(img, _pixel_uniform(key, img.shape), amount)


@jax.jit
def preprocess_choice(key, probs=PREPROCESS_PROBS):
  """Index into ``PREPROCESS_OPS`` drawn with probabilities ``probs``.

    Returns int32 scalar: 0 = histogram equalization, 1 = Gaussian noise,
    2 = salt and pepper, 3 = none.
    """
  return _choice_from_uniform(jax.random.uniform(key), probs)


def _choice_from_uniform(u, probs):
  probs = jnp.asarray(probs, jnp.float32)
  edges = jnp.cumsum(probs / jnp.sum(probs))[:-1]
  return jnp.sum(u >= edges).astype(jnp.int32)


def preprocess_mix_from_uniform(img, u_choice, k_noise, probs, noise_sigma, salt_pepper_amount):
  """``preprocess_mix`` with the choice drawn from the uniform ``u_choice`` in [0, 1)."""
  # Each branch draws its own noise, so run as a real conditional (lax.map
  # on CPU) only the chosen op pays for random numbers. The two noise ops
  # exclude each other, so they may share ``k_noise``.
  branches = [
      lambda x: equalize_histogram(x),
      lambda x: _add_gaussian(x, jax.random.normal(k_noise, x.shape, jnp.float32), noise_sigma),
      lambda x: _salt_and_pepper(x, _pixel_uniform(k_noise, x.shape), salt_pepper_amount),
      lambda x: x,
  ]
  return jax.lax.switch(_choice_from_uniform(u_choice, probs), branches, img)


@jax.jit
def preprocess_mix(
    key,
    img,
    probs=PREPROCESS_PROBS,
    *,
    noise_sigma=NOISE_SIGMA,
    salt_pepper_amount=SALT_PEPPER_AMOUNT,
):
  """Apply exactly one of the four pre-processing operations (ch. 3.3.2).

    The operation is ``preprocess_choice(k_choice, probs)`` with
    ``k_choice, k_op = jax.random.split(key)``; ``k_op`` drives the noise, so
    the result equals ``gaussian_noise(k_op, img, noise_sigma)`` etc.
    Defaults: 30 % histogram equalization, 30 % Gaussian noise, 30 %
    salt-and-pepper, 10 % none.

    Args:
      key: ``jax.random`` key.
      img: ``[H, W, C]`` uint8 or float in [0, 255].
      probs: 4 probabilities in ``PREPROCESS_OPS`` order.

    Returns:
      float32 ``[H, W, C]`` in [0, 255].
    """
  k_choice, k_op = jax.random.split(key)
  u_choice = jax.random.uniform(k_choice)
  return preprocess_mix_from_uniform(as_float(img), u_choice, k_op, probs, noise_sigma,
                                     salt_pepper_amount)


# ---------------------------------------------------------------------------
# Random affine transform (Keras ImageDataGenerator semantics)
# ---------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("height", "width"))
def affine_matrix(
    height,
    width,
    *,
    rotation_deg=0.0,
    shift_x=0.0,
    shift_y=0.0,
    shear_deg=0.0,
    zoom_x=1.0,
    zoom_y=1.0,
    flip_horizontal=False,
    flip_vertical=False,
):
  """3x3 homogeneous map from OUTPUT pixel ``(x, y, 1)`` to INPUT pixel.

    The parameters are those of Keras' ``apply_affine_transform`` (``theta,
    tx, ty, shear, zx, zy``; Keras 3 / keras-preprocessing >= 1.1 axis order)
    followed by ``ImageDataGenerator``'s flips, composed as
    ``C @ R @ T @ S @ Z @ C^-1 @ F`` about the image centre
    ``C = ((W - 1) / 2, (H - 1) / 2)`` (Keras uses ``(H - 1) / 2`` for x too,
    which only differs on non-square images). In words:

    - ``rotation_deg``: positive turns the content counter-clockwise on screen.
    - ``shift_x``, ``shift_y``: pixels; output ``(x, y)`` samples the input at
      ``(x + shift_x, y + shift_y)``, i.e. the content moves left/up.
    - ``shear_deg``: Keras' shear: ``x_in = x - sin(s) y``, ``y_in = cos(s) y``.
    - ``zoom_x``, ``zoom_y``: input distances from the centre are ``zoom`` times
      the output ones (``> 1`` zooms out, as in Keras).
    - ``flip_horizontal`` / ``flip_vertical``: mirror the result (``x -> W-1-x``
      / ``y -> H-1-y``), applied last like ``ImageDataGenerator``.

    All parameters may be traced scalars; ``height``/``width`` are static.

    Returns:
      float32 ``[3, 3]``.
    """
  f32 = jnp.float32
  theta = jnp.deg2rad(jnp.asarray(rotation_deg, f32))
  shear = jnp.deg2rad(jnp.asarray(shear_deg, f32))
  one, zero = jnp.ones((), f32), jnp.zeros((), f32)

  def mat(rows):
    return jnp.stack([jnp.stack([jnp.asarray(v, f32) for v in row]) for row in rows])

  c, s = jnp.cos(theta), jnp.sin(theta)
  rotation = mat([[c, -s, zero], [s, c, zero], [zero, zero, one]])
  shift = mat([[one, zero, shift_x], [zero, one, shift_y], [zero, zero, one]])
  shear_m = mat([[one, -jnp.sin(shear), zero], [zero, jnp.cos(shear), zero], [zero, zero, one]])
  zoom = mat([[zoom_x, zero, zero], [zero, zoom_y, zero], [zero, zero, one]])
  cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
  to_centre = mat([[one, zero, cx], [zero, one, cy], [zero, zero, one]])
  from_centre = mat([[one, zero, -cx], [zero, one, -cy], [zero, zero, one]])
  fh = jnp.asarray(flip_horizontal, bool)
  fv = jnp.asarray(flip_vertical, bool)
  flip = mat([
      [jnp.where(fh, -1.0, 1.0), zero,
       jnp.where(fh, width - 1.0, 0.0)],
      [zero, jnp.where(fv, -1.0, 1.0),
       jnp.where(fv, height - 1.0, 0.0)],
      [zero, zero, one],
  ])
  return to_centre @ rotation @ shift @ shear_m @ zoom @ from_centre @ flip


@functools.partial(jax.jit, static_argnames=("fill_mode",))
def affine_resample(img, matrix, *, fill_mode="nearest", cval=0.0):
  """Bilinear resampling of ``img`` through an output->input affine map.

    ``out[y, x] = bilinear(img, matrix @ (x, y, 1))``, one gather of the four
    neighbours per output pixel. Outside the input:

    - ``fill_mode='nearest'``: the edge pixels are extended (Keras' default,
      scipy ``mode='nearest'``);
    - ``fill_mode='constant'``: samples outside ``[0, W-1] x [0, H-1]`` are
      ``cval`` (scipy ``mode='constant'``, no blending across the edge).

    Args:
      img: ``[H, W, C]`` uint8 or float.
      matrix: ``[3, 3]`` (or ``[2, 3]``) from ``affine_matrix``.
      fill_mode: static, ``'nearest'`` or ``'constant'``.
      cval: fill value for ``'constant'``.

    Returns:
      float32 ``[H, W, C]``.
    """
  if fill_mode not in FILL_MODES:
    raise ValueError(f"affine_resample: fill_mode must be one of {FILL_MODES}, got {fill_mode!r}")
  img = as_float(img)
  height, width = img.shape[0], img.shape[1]
  m = jnp.asarray(matrix, jnp.float32)
  ys, xs = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32),
                        indexing="ij")
  x_in = m[0, 0] * xs + m[0, 1] * ys + m[0, 2]
  y_in = m[1, 0] * xs + m[1, 1] * ys + m[1, 2]
  # Clip before the integer cast so wild matrices cannot overflow int32.
  x0 = jnp.floor(jnp.clip(x_in, -2.0, width + 1.0))
  y0 = jnp.floor(jnp.clip(y_in, -2.0, height + 1.0))
  fx = (jnp.clip(x_in, -2.0, width + 1.0) - x0)[..., None]
  fy = (jnp.clip(y_in, -2.0, height + 1.0) - y0)[..., None]
  x0i, y0i = x0.astype(jnp.int32), y0.astype(jnp.int32)
  xa, xb = jnp.clip(x0i, 0, width - 1), jnp.clip(x0i + 1, 0, width - 1)
  ya, yb = jnp.clip(y0i, 0, height - 1), jnp.clip(y0i + 1, 0, height - 1)
  top = (1 - fx) * img[ya, xa] + fx * img[ya, xb]
  bottom = (1 - fx) * img[yb, xa] + fx * img[yb, xb]
  out = (1 - fy) * top + fy * bottom
  if fill_mode == "constant":
    outside = (x_in < 0) | (x_in > width - 1) | (y_in < 0) | (y_in > height - 1)
    out = jnp.where(outside[..., None], jnp.float32(cval), out)
  return out


@jax.jit
def channel_shift(img, intensity):
  """Keras' channel shift: add ``intensity`` to every channel, clip to the image's range.

    As ``keras...apply_channel_shift``: one offset for all channels, clipped to
    ``[img.min(), img.max()]`` of the image itself (so it shifts the level of
    everything but the extremes, and never leaves [0, 255]).

    Args:
      img: ``[H, W, C]`` float.
      intensity: scalar, intensity units.

    Returns:
      float32 ``[H, W, C]``.
    """
  img = as_float(img)
  lo, hi = min_max(img)
  return jnp.clip(img + jnp.float32(intensity), lo, hi)


def min_max(x):
  """(min, max) of all elements of ``x``."""
  # One variadic reduction for both bounds: one pass over the image, and on
  # XLA:CPU ~2x faster than jnp.min + jnp.max after a gather-heavy producer.
  return jax.lax.reduce(
      (x, x),
      (jnp.float32(jnp.inf), jnp.float32(-jnp.inf)),
      lambda a, b: (jnp.minimum(a[0], b[0]), jnp.maximum(a[1], b[1])),
      tuple(range(x.ndim)),
  )
