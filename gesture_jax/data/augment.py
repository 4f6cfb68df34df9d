"""Training-image augmentation for static hand crops (SPEC 3; thesis ch. 3.3.1, 3.3.2).

The thesis trains Inception V3 on hand crops that go through, in order:

1. background substitution: the pixels within +-18 % of the wrist depth are
   the hand; the rest is replaced by a crop of a random pattern/indoor image;
2. exactly one of histogram equalization (30 %), Gaussian noise (30 %),
   salt-and-pepper noise (30 %) or nothing (10 %);
3. Keras ``ImageDataGenerator``-style random channel shift, zoom, shear,
   rotation, flip and shift.

The operations live in ``data.image_ops``; here every step is a pure JAX function of arrays and an explicit
``jax.random`` key, jit-able with static shapes; ``augment_batch`` runs the
whole chain over a batch (``lax.map`` on CPU, where conditionals then skip the
work of the branches not taken; ``vmap`` on accelerators), and the geometric
part is ONE bilinear resampling per image (rotation, shift, shear, zoom and
flips are composed into a single 3x3 matrix first). Validation images only get
``eval_preprocess``.

Value conventions: images are ``[H, W, C]`` (``[N, H, W, C]`` for batches),
uint8 or float in ``[0, 255]`` on input; every function returns float32 in
``[0, 255]`` (intensities are not rescaled here; the model's input
normalization, e.g. ``/ 255``, comes later and is the same for training and
validation). Depth maps are ``[H, W]`` float in any unit, matched by
``wrist_depth``. Geometry uses pixel coordinates ``(x, y)`` = (column, row),
``y`` down, pixel centres at integers.

Example::

    import jax
    from gesture_jax.data import augment

    config = augment.AugmentConfig()          # thesis pipeline, documented defaults
    key = jax.random.key(0)
    x = augment.augment_batch(key, crops_u8, depth, wrist_depth, backgrounds_u8, config)
    # x: float32 [N, H, W, 3] in [0, 255]
    v = augment.eval_preprocess(val_crops_u8)  # float32, no random processing
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from gesture_jax.data import image_ops


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
  """Training augmentation settings; frozen and hashable (a static jit argument).

    The thesis names the operations (ch. 3.3.2) but gives only the background
    tolerance and the pre-processing mix; the other defaults are ours (modest
    ranges for upright 224x224 hand crops) and marked as such.

    Attributes:
      p_background: probability of background substitution per image
        (12304 / 20950: the synthetic share of OpenSign, ch. 3.3.1).
      mask_tolerance: relative depth band of the hand mask (ch. 3.3.2: 0.18).
      mask_dilation_px: square dilation of the mask (thesis: dilated, size not
        given; ours: 2).
      background_flip: also mirror the background crop at random.
      preprocess_probs: (equalize, gaussian, salt-and-pepper, none)
        (ch. 3.3.2: 0.3, 0.3, 0.3, 0.1).
      noise_sigma, salt_pepper_amount: noise strengths (see ``image_ops.NOISE_SIGMA``).
      rotation_range: degrees, uniform in ``[-r, r]`` (ours: 15).
      width_shift_range, height_shift_range: fraction of the width/height if
        ``< 1``, else pixels, uniform in ``[-r, r]`` (Keras rule; ours: 0.1).
      shear_range: degrees, uniform in ``[-r, r]`` (ours: 10).
      zoom_range: ``z`` for ``[1 - z, 1 + z]`` or a ``(lo, hi)`` pair, drawn
        independently for x and y (ours: 0.1).
      channel_shift_range: intensity units, uniform in ``[-r, r]`` (ours: 20).
      horizontal_flip, vertical_flip: flip with probability 0.5 (ours: horizontal
        only: the crops are upright, fingers up, and both hands are recorded).
      fill_mode: ``'nearest'`` (Keras default) or ``'constant'`` with ``cval``.
    """

  p_background: float = image_ops.P_BACKGROUND
  mask_tolerance: float = image_ops.BACKGROUND_TOLERANCE
  mask_dilation_px: int = 2
  background_flip: bool = True
  preprocess_probs: tuple[float, float, float, float] = image_ops.PREPROCESS_PROBS
  noise_sigma: float = image_ops.NOISE_SIGMA
  salt_pepper_amount: float = image_ops.SALT_PEPPER_AMOUNT
  rotation_range: float = 15.0
  width_shift_range: float = 0.1
  height_shift_range: float = 0.1
  shear_range: float = 10.0
  zoom_range: float | tuple[float, float] = 0.1
  channel_shift_range: float = 20.0
  horizontal_flip: bool = True
  vertical_flip: bool = False
  fill_mode: str = "nearest"
  cval: float = 0.0

  def __post_init__(self):
    probs = tuple(float(p) for p in self.preprocess_probs)
    if len(probs) != 4 or min(probs) < 0 or not math.isclose(sum(probs), 1.0, abs_tol=1e-6):
      raise ValueError(
          "AugmentConfig: preprocess_probs must be 4 non-negative numbers summing to 1, "
          f"got {self.preprocess_probs!r}")
    object.__setattr__(self, "preprocess_probs", probs)
    if isinstance(self.zoom_range, (tuple, list)):
      zoom = tuple(float(z) for z in self.zoom_range)
      if len(zoom) != 2 or not 0 < zoom[0] <= zoom[1]:
        raise ValueError(
            f"AugmentConfig: zoom_range pair must be 0 < lo <= hi, got {self.zoom_range!r}")
      object.__setattr__(self, "zoom_range", zoom)
    elif not 0 <= self.zoom_range < 1:
      raise ValueError(
          f"AugmentConfig: zoom_range must be in [0, 1) or a (lo, hi) pair, got {self.zoom_range!r}"
      )
    if not 0 <= self.p_background <= 1:
      raise ValueError(f"AugmentConfig: p_background must be in [0, 1], got {self.p_background!r}")
    if not 0 <= self.salt_pepper_amount <= 1:
      raise ValueError(
          f"AugmentConfig: salt_pepper_amount must be in [0, 1], got {self.salt_pepper_amount!r}")
    if int(self.mask_dilation_px) != self.mask_dilation_px or self.mask_dilation_px < 0:
      raise ValueError(
          f"AugmentConfig: mask_dilation_px must be an int >= 0, got {self.mask_dilation_px!r}")
    for name in ("mask_tolerance", "noise_sigma", "rotation_range", "width_shift_range",
                 "height_shift_range", "shear_range", "channel_shift_range"):
      value = getattr(self, name)
      if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"AugmentConfig: {name} must be finite and >= 0, got {value!r}")
    if self.fill_mode not in image_ops.FILL_MODES:
      raise ValueError(
          f"AugmentConfig: fill_mode must be one of {image_ops.FILL_MODES}, got {self.fill_mode!r}")

  @property
  def zoom_bounds(self):
    """``(lo, hi)`` of the zoom factors."""
    if isinstance(self.zoom_range, tuple):
      return self.zoom_range
    return (1.0 - self.zoom_range, 1.0 + self.zoom_range)


class AffineParams(NamedTuple):
  """One image's random geometric/photometric parameters (scalars)."""

  rotation_deg: jax.Array
  shift_x: jax.Array
  shift_y: jax.Array
  shear_deg: jax.Array
  zoom_x: jax.Array
  zoom_y: jax.Array
  flip_horizontal: jax.Array
  flip_vertical: jax.Array
  channel_shift: jax.Array


@functools.partial(jax.jit, static_argnames=("config", "height", "width"))
def random_affine_params(key, config, height, width):
  """Draw ``AffineParams`` like ``ImageDataGenerator.get_random_transform``.

    Uniform ranges as documented on ``AugmentConfig``; width shifts are scaled
    by the width and height shifts by the height (Keras 3 scales its ``tx`` by
    the height but applies it along x; the same on square images). A zero
    range gives exactly the neutral value.
    """
  # One draw for all nine parameters (each random call site costs compile time).
  return _affine_params_from_uniform(jax.random.uniform(key, (9,), jnp.float32), config, height,
                                     width)


def _affine_params_from_uniform(u, config, height, width):

  def between(i, lo, hi):
    return lo + (hi - lo) * u[i]

  def sym(i, r):
    return between(i, -r, r)

  def shift(i, r, size):
    return sym(i, r) * (size if r < 1 else 1.0)

  lo, hi = config.zoom_bounds
  return AffineParams(
      rotation_deg=sym(0, config.rotation_range),
      shift_x=shift(1, config.width_shift_range, width),
      shift_y=shift(2, config.height_shift_range, height),
      shear_deg=sym(3, config.shear_range),
      zoom_x=between(4, lo, hi),
      zoom_y=between(5, lo, hi),
      flip_horizontal=config.horizontal_flip & (u[6] < 0.5),
      flip_vertical=config.vertical_flip & (u[7] < 0.5),
      channel_shift=sym(8, config.channel_shift_range),
  )


@functools.partial(jax.jit, static_argnames=("config",))
def random_transform(key, img, config):
  """Random affine (one bilinear resample) then channel shift, as Keras does.

    Args:
      key: ``jax.random`` key.
      img: ``[H, W, C]`` uint8 or float in [0, 255].
      config: ``AugmentConfig``.

    Returns:
      float32 ``[H, W, C]`` in [0, 255].
    """
  height, width = img.shape[0], img.shape[1]
  return _transform(img, random_affine_params(key, config, height, width), config)


def _transform(img, p, config):
  height, width = img.shape[0], img.shape[1]
  matrix = image_ops.affine_matrix(
      height,
      width,
      rotation_deg=p.rotation_deg,
      shift_x=p.shift_x,
      shift_y=p.shift_y,
      shear_deg=p.shear_deg,
      zoom_x=p.zoom_x,
      zoom_y=p.zoom_y,
      flip_horizontal=p.flip_horizontal,
      flip_vertical=p.flip_vertical,
  )
  out = image_ops.affine_resample(img, matrix, fill_mode=config.fill_mode, cval=config.cval)
  # Keras shifts after the affine and before the flips; flips do not change
  # the min/max the shift clips to, so folding them into the matrix is exact.
  return image_ops.channel_shift(out, p.channel_shift)


# ---------------------------------------------------------------------------
# Whole pipeline
# ---------------------------------------------------------------------------


def random_background(key, backgrounds, height, width, flip=True):
  """A random ``height x width`` crop of a random pool image, maybe mirrored.

    Args:
      backgrounds: ``[B, Hb, Wb, C]`` with ``Hb >= height``, ``Wb >= width``.

    Returns:
      float32 ``[height, width, C]``.
    """
  return _background_from_uniform(jax.random.uniform(key, (4,), jnp.float32), backgrounds, height,
                                  width, flip)


def _background_from_uniform(u, backgrounds, height, width, flip):
  count, hb, wb, channels = backgrounds.shape

  def pick(v, n):  # uniform integer in [0, n)
    return jnp.minimum(jnp.floor(v * n), n - 1).astype(jnp.int32)

  idx, top, left = pick(u[0], count), pick(u[1], hb - height + 1), pick(u[2], wb - width + 1)
  crop = jax.lax.dynamic_slice(backgrounds, (idx, top, left, 0), (1, height, width, channels))[0]
  crop = image_ops.as_float(crop)
  if flip:
    crop = jnp.where(u[3] < 0.5, crop[:, ::-1], crop)
  return crop


@functools.partial(jax.jit, static_argnames=("config",))
def augment_image(key, image, depth, wrist_depth, backgrounds, config):
  """``augment_batch`` for one image.

    Background substitution happens with probability ``config.p_background``
    and only where ``wrist_depth`` is valid (finite, > 0): with no usable depth
    the mask would be empty and the "hand" all background.

    Args:
      key: ``jax.random`` key.
      image: ``[H, W, 3]`` uint8 or float in [0, 255].
      depth: ``[H, W]`` or None (no substitution).
      wrist_depth: scalar or None.
      backgrounds: ``[B, Hb, Wb, 3]`` pool or None (no substitution).
      config: ``AugmentConfig`` (static).

    Returns:
      float32 ``[H, W, 3]`` in [0, 255].
    """
  # XLA compile time grows with every jax.random call site (the threefry
  # hash is unrolled), so the 15 scalars (1 use + 4 background + 1 choice +
  # 9 affine) come from one uniform vector.
  # Conditionals (cond/switch) really skip work inside lax.map; under vmap
  # they become selects over all branches.
  k_scalars, k_noise = jax.random.split(key)
  u = jax.random.uniform(k_scalars, (15,), jnp.float32)
  img = image_ops.as_float(image)
  height, width = img.shape[0], img.shape[1]
  if depth is not None and backgrounds is not None and config.p_background > 0:

    def substitute(x):
      background = _background_from_uniform(u[1:5], backgrounds, height, width,
                                            config.background_flip)
      return image_ops.substitute_background(x, depth, wrist_depth, background,
                                             config.mask_tolerance, config.mask_dilation_px)

    wd = image_ops.as_float(wrist_depth)
    use = (u[0] < config.p_background) & jnp.isfinite(wd) & (wd > 0)
    img = jax.lax.cond(use, substitute, lambda x: x, img)
  img = image_ops.preprocess_mix_from_uniform(img, u[5], k_noise, config.preprocess_probs,
                                              config.noise_sigma, config.salt_pepper_amount)
  return _transform(img, _affine_params_from_uniform(u[6:15], config, height, width), config)


@functools.partial(jax.jit, static_argnames=("config", "per_image_loop"))
def augment_batch(key, images, depth=None, wrist_depth=None, backgrounds=None,
                  config=AugmentConfig(), *, per_image_loop=None):
  """The training augmentation of SPEC 3 / ch. 3.3.2 for a batch (jitted).

    Per image, with its own key (row ``i`` is ``augment_image(jax.random.split(key,
    N)[i], ...)``): background substitution (probability ``p_background``,
    random pool crop), then exactly one pre-processing op (as
    ``preprocess_mix``), then the random affine + channel shift (as
    ``random_transform``). Same key -> same output.

    Args:
      key: ``jax.random`` key.
      images: ``[N, H, W, 3]`` uint8 (or float in [0, 255]) hand crops.
      depth: ``[N, H, W]`` depth crops registered to ``images`` (nearest-
        interpolated, e.g. ``pose.hands.crop_rotated(..., interpolation='nearest')``),
        or None to skip background substitution.
      wrist_depth: ``[N]`` wrist depths (same unit); NaN/<= 0 disables the
        substitution for that image.
      backgrounds: ``[B, Hb, Wb, 3]`` uint8 pool, ``Hb >= H`` and ``Wb >= W``,
        or None.
      config: ``AugmentConfig`` (static).
      per_image_loop: static; True runs the images one after the other
        (``lax.map``), so the conditional steps (substitution, the one chosen
        pre-processing op) only do the chosen work; False vmaps, which
        evaluates every branch for every image but parallelizes on
        accelerators. None (default) picks the loop on CPU (2-3x faster there)
        and vmap elsewhere. The results are the same either way (up to float
        rounding).

    Returns:
      float32 ``[N, H, W, 3]`` in [0, 255].
    """
  if images.ndim != 4:
    raise ValueError(f"augment_batch: images must be [N, H, W, C], got shape {images.shape}")
  n, h, w, c = images.shape
  if depth is not None:
    if depth.shape != (n, h, w):
      raise ValueError(f"augment_batch: depth must be {(n, h, w)}, got shape {depth.shape}")
    if wrist_depth is None or jnp.shape(wrist_depth) != (n,):
      got = None if wrist_depth is None else jnp.shape(wrist_depth)
      raise ValueError(f"augment_batch: wrist_depth must be [{n}], got {got}")
  if backgrounds is not None:
    if backgrounds.ndim != 4 or backgrounds.shape[3] != c or backgrounds.shape[
        1] < h or backgrounds.shape[2] < w:
      raise ValueError(
          f"augment_batch: backgrounds must be [B, >={h}, >={w}, {c}], got shape {backgrounds.shape}"
      )
  keys = jax.random.split(key, n)
  if per_image_loop is None:
    per_image_loop = jax.default_backend() == "cpu"
  if per_image_loop:
    return jax.lax.map(
        lambda a: augment_image(a[0], a[1], a[2], a[3], backgrounds, config),
        (keys, images, depth, wrist_depth),
    )
  one = functools.partial(augment_image, config=config)
  in_axes = (0, 0, None if depth is None else 0, None if depth is None else 0, None)
  return jax.vmap(one, in_axes=in_axes)(keys, images, depth, wrist_depth, backgrounds)


def eval_preprocess(images):
  """Validation/test pre-processing: the "selective processing" of ch. 3.3.1.

    The thesis keeps validation images "near those obtained during recognition
    in the robotic interaction experiments", i.e. like live crops. We read that
    as: no random operation at all (no noise, equalization, affine, shift or
    background substitution; substituted-background images that are part of
    the data set stay as they are), only the dtype conversion that puts them
    in the value range ``augment_batch`` outputs, so the model's input
    normalization is the same for both.

    Args:
      images: ``[..., H, W, C]`` uint8 or float in [0, 255].

    Returns:
      float32, same shape, in [0, 255].
    """
  return image_ops.as_float(images)
