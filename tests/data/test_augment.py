"""Tests for gesture_jax.data.augment: background substitution, noise mix, Keras-style affine."""

import dataclasses
import os

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.data import augment as A
from gesture_jax.data import image_ops

# Everything off: the pipeline must then be the identity.
NEUTRAL = A.AugmentConfig(
    p_background=0.0,
    preprocess_probs=(0.0, 0.0, 0.0, 1.0),
    rotation_range=0.0,
    width_shift_range=0.0,
    height_shift_range=0.0,
    shear_range=0.0,
    zoom_range=0.0,
    channel_shift_range=0.0,
    horizontal_flip=False,
    vertical_flip=False,
)

# Background substitution only (same config and shapes in two tests: one compile).
SUBSTITUTE_ONLY = dataclasses.replace(NEUTRAL, p_background=1.0, mask_dilation_px=1,
                                      background_flip=False)


def _random_image(seed, shape=(32, 32, 3)):
  return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


# ---------------------------------------------------------------------------
# Background mask / substitution
# ---------------------------------------------------------------------------


def test_background_mask_at_the_18_percent_boundary():
  above = np.nextafter(np.float32(1180), np.float32(np.inf))  # 1180.0001220703125
  below = np.nextafter(np.float32(820), np.float32(0))
  depth = np.array([[1180, 1181, 820, 819], [above, below, 1000, 0], [np.nan, np.inf, -5, 1100]],
                   np.float32)
  mask = image_ops.background_mask(depth, 1000.0)
  np.testing.assert_array_equal(mask, [[1, 0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
  # Tolerance is a parameter: 10 % excludes 1180 and 1100 is the boundary.
  np.testing.assert_array_equal(
      image_ops.background_mask(depth, 1000.0, tolerance=0.1)[2], [0, 0, 0, 1])
  np.testing.assert_array_equal(
      image_ops.background_mask(depth, 1000.0, tolerance=0.1)[0], [0, 0, 0, 0])


@pytest.mark.parametrize("wrist", [0.0, -1.0, np.nan, np.inf])
def test_background_mask_invalid_wrist_is_empty(wrist):
  assert not np.any(image_ops.background_mask(np.full((4, 4), 1000.0, np.float32), wrist))


@pytest.mark.parametrize("radius", [1, 2, 3])
def test_dilation_grows_square_and_matches_cv2(radius):
  depth = np.full((21, 21), 5000.0, np.float32)
  depth[10, 10] = 1000.0
  mask = np.asarray(image_ops.background_mask(depth, 1000.0, dilation_px=radius))
  expected = np.zeros((21, 21), bool)
  expected[10 - radius:11 + radius, 10 - radius:11 + radius] = True
  np.testing.assert_array_equal(mask, expected)
  # Random mask (touching the borders) vs cv2.dilate with a square kernel.
  rnd = np.random.default_rng(radius).random((30, 40)) < 0.05
  kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
  np.testing.assert_array_equal(image_ops.dilate_mask(rnd, radius),
                                cv2.dilate(rnd.astype(np.uint8), kernel) > 0)


def test_substitute_background_takes_hand_from_rgb_rest_from_background():
  rgb = _random_image(0, (16, 16, 3))
  background = _random_image(1, (16, 16, 3))
  depth = np.full((16, 16), 3000.0, np.float32)
  depth[4:9, 5:12] = 1100.0
  out = np.asarray(image_ops.substitute_background(rgb, depth, 1000.0, background))
  assert out.dtype == np.float32
  hand = np.zeros((16, 16), bool)
  hand[4:9, 5:12] = True
  np.testing.assert_array_equal(out[hand], rgb[hand])
  np.testing.assert_array_equal(out[~hand], background[~hand])
  out = np.asarray(image_ops.substitute_background(rgb, depth, 1000.0, background, dilation_px=1))
  grown = np.zeros((16, 16), bool)
  grown[3:10, 4:13] = True
  np.testing.assert_array_equal(out[grown], rgb[grown])
  np.testing.assert_array_equal(out[~grown], background[~grown])


# ---------------------------------------------------------------------------
# Pre-processing ops
# ---------------------------------------------------------------------------


def test_equalize_histogram_matches_cv2_and_spans_full_range():
  rng = np.random.default_rng(0)
  img = np.stack(
      [
          rng.integers(0, 256, (48, 40)),
          rng.integers(60, 120, (48, 40)),  # low contrast
          np.clip(rng.normal(200, 10, (48, 40)), 0, 255).round(),
      ],
      axis=-1,
  ).astype(np.uint8)
  out = np.asarray(image_ops.equalize_histogram(img))
  ref = np.stack([cv2.equalizeHist(np.ascontiguousarray(img[..., c])) for c in range(3)], axis=-1)
  np.testing.assert_array_equal(out, ref)
  for c in range(3):
    assert out[..., c].min() == 0 and out[..., c].max() == 255
    order = np.argsort(img[..., c].ravel(), kind="stable")
    assert np.all(np.diff(out[..., c].ravel()[order]) >= 0)  # monotonic
  # Float input in [0, 255] is quantized to the same levels.
  np.testing.assert_array_equal(image_ops.equalize_histogram(img.astype(np.float32) + 0.2), ref)


def test_equalize_histogram_constant_and_two_level_images():
  const = np.full((8, 8, 3), 77, np.uint8)
  np.testing.assert_array_equal(image_ops.equalize_histogram(const), const)
  two = np.zeros((8, 8, 1), np.uint8)
  two[:2] = 30
  two[2:] = 90
  out = np.asarray(image_ops.equalize_histogram(two))
  np.testing.assert_array_equal(np.unique(out), [0, 255])
  np.testing.assert_array_equal(out[:2], 0)


def test_salt_and_pepper_fraction_and_balance():
  img = np.full((512, 512, 3), 128, np.uint8)
  amount = 0.1
  out = np.asarray(image_ops.salt_and_pepper(jax.random.key(0), img, amount))
  # Whole pixels change: all channels equal to 0 or 255 together.
  salt = np.all(out == 255, axis=-1)
  pepper = np.all(out == 0, axis=-1)
  kept = np.all(out == 128, axis=-1)
  assert np.all(salt | pepper | kept)
  n = 512 * 512
  sd = np.sqrt(amount * (1 - amount) / n)
  assert abs((salt | pepper).mean() - amount) < 5 * sd
  assert abs(salt.mean() - amount / 2) < 5 * np.sqrt(amount / 2 / n)
  assert abs(pepper.mean() - amount / 2) < 5 * np.sqrt(amount / 2 / n)
  np.testing.assert_array_equal(image_ops.salt_and_pepper(jax.random.key(0), img, 0.0), img)


def test_gaussian_noise_statistics():
  img = np.full((256, 256, 3), 128.0, np.float32)
  out = np.asarray(image_ops.gaussian_noise(jax.random.key(1), img, 10.0))
  diff = out - 128.0
  assert abs(diff.std() - 10.0) < 0.1
  assert abs(diff.mean()) < 0.1
  # Channels get independent noise.
  assert abs(np.corrcoef(diff[..., 0].ravel(), diff[..., 1].ravel())[0, 1]) < 0.02
  # Clipped to [0, 255].
  loud = np.asarray(image_ops.gaussian_noise(jax.random.key(2), img, 500.0))
  assert loud.min() == 0.0 and loud.max() == 255.0


def test_preprocess_choice_frequencies():
  keys = jax.random.split(jax.random.key(3), 20000)
  choice = np.asarray(jax.vmap(image_ops.preprocess_choice)(keys))
  freq = np.bincount(choice, minlength=4) / choice.size
  sd = np.sqrt(0.3 * 0.7 / choice.size)
  np.testing.assert_allclose(freq, [0.3, 0.3, 0.3, 0.1], atol=5 * sd)
  # Zero-probability ops never happen.
  only = np.asarray(
      jax.vmap(lambda k: image_ops.preprocess_choice(k, (0.0, 0.5, 0.0, 0.5)))(keys[:2000]))
  assert set(np.unique(only).tolist()) == {1, 3}


def test_preprocess_mix_applies_exactly_the_chosen_op():
  img = _random_image(5, (24, 24, 3))
  img[..., 2] //= 4
  seen = set()
  mix = jax.jit(image_ops.preprocess_mix)
  for i in range(24):
    key = jax.random.key(100 + i)
    k_choice, k_op = jax.random.split(key)
    op = int(image_ops.preprocess_choice(k_choice))
    seen.add(op)
    expected = [
        image_ops.equalize_histogram(img),
        image_ops.gaussian_noise(k_op, img),
        image_ops.salt_and_pepper(k_op, img),
        img.astype(np.float32),
    ][op]
    np.testing.assert_allclose(mix(key, img), expected, atol=1e-4)
  assert seen == {0, 1, 2, 3}


# ---------------------------------------------------------------------------
# Affine transform
# ---------------------------------------------------------------------------


def test_flip_twice_is_identity_and_flip_mirrors():
  img = _random_image(6, (17, 23, 3)).astype(np.float32)
  h, w = img.shape[:2]
  for kw, ref in ((dict(flip_horizontal=True), img[:, ::-1]), (dict(flip_vertical=True),
                                                               img[::-1])):
    m = image_ops.affine_matrix(h, w, **kw)
    once = image_ops.affine_resample(img, m)
    np.testing.assert_array_equal(once, ref)
    np.testing.assert_array_equal(image_ops.affine_resample(once, m), img)


def test_rotation_moves_marker_counter_clockwise():
  img = np.zeros((33, 33, 1), np.float32)
  img[16, 26] = 1.0  # 10 px right of the centre (16, 16)
  out = np.asarray(
      image_ops.affine_resample(img, image_ops.affine_matrix(33, 33, rotation_deg=90.0)))[..., 0]
  assert out[6, 16] == pytest.approx(1.0, abs=1e-5)  # now 10 px above
  assert out.sum() == pytest.approx(1.0, abs=1e-4)
  out = np.asarray(
      image_ops.affine_resample(img, image_ops.affine_matrix(33, 33, rotation_deg=-90.0)))[..., 0]
  assert out[26, 16] == pytest.approx(1.0, abs=1e-5)  # 10 px below
  # 30 degrees: marker at centre + 10 (cos 30, -sin 30), bilinear mass there.
  out = np.asarray(
      image_ops.affine_resample(img, image_ops.affine_matrix(33, 33, rotation_deg=30.0)))[..., 0]
  ys, xs = np.mgrid[0:33, 0:33]
  centroid = (np.sum(out * xs) / out.sum(), np.sum(out * ys) / out.sum())
  np.testing.assert_allclose(centroid, (16 + 10 * np.cos(np.pi / 6), 16 - 10 * np.sin(np.pi / 6)),
                             atol=0.3)


def test_shift_and_zoom_directions():
  img = np.zeros((21, 21, 1), np.float32)
  img[10, 10] = 1.0
  out = np.asarray(
      image_ops.affine_resample(img, image_ops.affine_matrix(21, 21, shift_x=3.0,
                                                             shift_y=-2.0)))[..., 0]
  assert out[12, 7] == 1.0 and out.sum() == 1.0  # content moves left 3, down 2
  img[10, 14] = 2.0
  out = np.asarray(
      image_ops.affine_resample(img, image_ops.affine_matrix(21, 21, zoom_x=2.0, zoom_y=2.0)))[...,
                                                                                               0]
  assert out[10, 12] == 2.0  # zoom 2 (out): 4 px from the centre -> 2 px


def test_constant_fill():
  img = np.full((10, 10, 2), 9.0, np.float32)
  out = np.asarray(
      image_ops.affine_resample(img, image_ops.affine_matrix(10, 10, shift_x=4.0),
                                fill_mode="constant", cval=-1.0))
  np.testing.assert_array_equal(out[:, :6], 9.0)
  np.testing.assert_array_equal(out[:, 6:], -1.0)
  out = np.asarray(image_ops.affine_resample(img, image_ops.affine_matrix(10, 10, shift_x=4.0)))
  np.testing.assert_array_equal(out, 9.0)  # 'nearest' extends the edge


def _keras_image_module():
  os.environ.setdefault("KERAS_BACKEND", "jax")
  pytest.importorskip("keras")
  pytest.importorskip("scipy")
  from keras.src.legacy.preprocessing import image as keras_image

  return keras_image


@pytest.mark.parametrize("fill_mode", ["nearest", "constant"])
def test_affine_matches_keras_apply_affine_transform(fill_mode):
  keras_image = _keras_image_module()
  img = _random_image(7, (40, 40, 3)).astype(np.float32)
  params = dict(theta=17.0, tx=3.5, ty=-2.25, shear=8.0, zx=0.9, zy=1.15)
  ref = keras_image.apply_affine_transform(img, **params, row_axis=0, col_axis=1, channel_axis=2,
                                           fill_mode=fill_mode, cval=11.0)
  m = image_ops.affine_matrix(40, 40, rotation_deg=17.0, shift_x=3.5, shift_y=-2.25, shear_deg=8.0,
                              zoom_x=0.9, zoom_y=1.15)
  out = np.asarray(image_ops.affine_resample(img, m, fill_mode=fill_mode, cval=11.0))
  np.testing.assert_allclose(out, ref, atol=2e-3)


def test_random_transform_matches_keras_image_data_generator():
  keras_image = _keras_image_module()
  config = A.AugmentConfig(rotation_range=25.0, shear_range=12.0, zoom_range=0.2,
                           width_shift_range=0.15, height_shift_range=0.15,
                           channel_shift_range=40.0, horizontal_flip=True, vertical_flip=True)
  gen = keras_image.ImageDataGenerator(fill_mode="nearest")
  img = _random_image(8, (36, 36, 3)).astype(np.float32)
  flips = set()
  for i in range(6):
    key = jax.random.key(20 + i)
    p = A.random_affine_params(key, config, 36, 36)
    flips.add((bool(p.flip_horizontal), bool(p.flip_vertical)))
    ref = gen.apply_transform(
        img, {
            "theta": float(p.rotation_deg),
            "tx": float(p.shift_x),
            "ty": float(p.shift_y),
            "shear": float(p.shear_deg),
            "zx": float(p.zoom_x),
            "zy": float(p.zoom_y),
            "flip_horizontal": bool(p.flip_horizontal),
            "flip_vertical": bool(p.flip_vertical),
            "channel_shift_intensity": float(p.channel_shift),
        })
    np.testing.assert_allclose(A.random_transform(key, img, config), ref, atol=2e-3)
  assert len(flips) > 1


def test_random_affine_params_ranges():
  config = A.AugmentConfig(rotation_range=10.0, width_shift_range=0.25, height_shift_range=3.0,
                           shear_range=5.0, zoom_range=(0.8, 0.9), channel_shift_range=7.0)
  keys = jax.random.split(jax.random.key(9), 2000)
  p = jax.vmap(lambda k: A.random_affine_params(k, config, 20, 40))(keys)
  np.testing.assert_allclose([
      np.abs(p.rotation_deg).max(),
      np.abs(p.shift_x).max(),
      np.abs(p.shift_y).max(),
      np.abs(p.shear_deg).max(),
      np.abs(p.channel_shift).max()
  ], [10, 10, 3, 5, 7], rtol=0.02)
  assert 0.8 <= float(p.zoom_x.min()) and float(p.zoom_y.max()) <= 0.9
  assert 0.4 < float(p.flip_horizontal.mean()) < 0.6 and not np.any(p.flip_vertical)


# ---------------------------------------------------------------------------
# Whole pipeline
# ---------------------------------------------------------------------------


def _batch(n=6, size=24, seed=0):
  rng = np.random.default_rng(seed)
  images = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
  depth = np.full((n, size, size), 3000.0, np.float32)
  depth[:, 6:18, 8:16] = 1050.0
  wrist = np.full((n,), 1000.0, np.float32)
  return images, depth, wrist


def test_zero_range_augmentation_is_identity():
  images, depth, wrist = _batch()
  backgrounds = _random_image(1, (2, 30, 30, 3))
  out = A.augment_batch(jax.random.key(0), images, depth, wrist, backgrounds, NEUTRAL)
  assert out.dtype == jnp.float32 and out.shape == images.shape
  np.testing.assert_array_equal(out, images)
  np.testing.assert_array_equal(A.augment_batch(jax.random.key(0), images, config=NEUTRAL), images)


def test_augment_batch_background_substitution():
  images, depth, wrist = _batch()
  wrist[2] = np.nan  # no usable depth: must not be replaced by background
  color = np.array([10, 200, 30], np.uint8)
  backgrounds = np.broadcast_to(color, (2, 30, 28, 3)).copy()
  config = SUBSTITUTE_ONLY
  out = np.asarray(A.augment_batch(jax.random.key(1), images, depth, wrist, backgrounds, config))
  hand = np.zeros((24, 24), bool)
  hand[5:19, 7:17] = True  # dilated by 1
  for i in range(6):
    if i == 2:
      np.testing.assert_array_equal(out[i], images[i])
      continue
    np.testing.assert_array_equal(out[i][hand], images[i][hand])
    np.testing.assert_array_equal(out[i][~hand], np.broadcast_to(color, out[i][~hand].shape))


def test_augment_batch_background_comes_from_pool_crop():
  images, depth, wrist = _batch()
  depth[:] = 3000.0  # no hand: the whole image is background
  pool = _random_image(2, (2, 30, 28, 3))
  out = np.asarray(A.augment_batch(jax.random.key(2), images, depth, wrist, pool, SUBSTITUTE_ONLY))
  for i in range(6):
    found = any(
        np.array_equal(out[i], pool[b, y:y + 24, x:x + 24])
        for b in range(2)
        for y in range(7)
        for x in range(5))
    assert found


def test_augment_batch_is_deterministic_and_in_range():
  images, depth, wrist = _batch(n=8, size=32)
  backgrounds = _random_image(3, (4, 40, 40, 3))
  config = A.AugmentConfig()
  a = np.asarray(A.augment_batch(jax.random.key(5), images, depth, wrist, backgrounds, config))
  b = np.asarray(A.augment_batch(jax.random.key(5), images, depth, wrist, backgrounds, config))
  c = np.asarray(A.augment_batch(jax.random.key(6), images, depth, wrist, backgrounds, config))
  np.testing.assert_array_equal(a, b)
  assert np.abs(a - c).mean() > 1.0
  assert a.min() >= 0.0 and a.max() <= 255.0
  # Each image gets its own randomness, from its own key.
  assert not np.allclose(a[0] - images[0], a[1] - images[1])
  k3 = jax.random.split(jax.random.key(5), 8)[3]
  one = A.augment_image(k3, images[3], depth[3], wrist[3], backgrounds, config)
  np.testing.assert_allclose(one, a[3], atol=1e-3)
  # The other execution strategy (the default is the loop on CPU, vmap
  # elsewhere) gives the same images: same draws, same ops, only float
  # rounding of fused kernels may differ.
  other = jax.default_backend() != "cpu"
  d = A.augment_batch(jax.random.key(5), images, depth, wrist, backgrounds, config,
                      per_image_loop=other)
  np.testing.assert_allclose(d, a, atol=2e-2)


def test_augment_batch_validates_shapes():
  images, depth, wrist = _batch()
  with pytest.raises(ValueError, match="depth"):
    A.augment_batch(jax.random.key(0), images, depth[:, :5], wrist, None, NEUTRAL)
  with pytest.raises(ValueError, match="wrist_depth"):
    A.augment_batch(jax.random.key(0), images, depth, wrist[:3], None, NEUTRAL)
  with pytest.raises(ValueError, match="backgrounds"):
    A.augment_batch(jax.random.key(0), images, depth, wrist, np.zeros((2, 10, 10, 3), np.uint8),
                    NEUTRAL)


def test_eval_preprocess_is_plain_conversion():
  images = _random_image(4, (3, 8, 8, 3))
  out = A.eval_preprocess(images)
  assert out.dtype == jnp.float32
  np.testing.assert_array_equal(out, images)


def test_augment_config_is_hashable_and_validated():
  assert hash(A.AugmentConfig()) == hash(A.AugmentConfig())
  assert A.AugmentConfig().preprocess_probs == (0.3, 0.3, 0.3, 0.1)
  assert A.AugmentConfig().mask_tolerance == 0.18
  assert A.AugmentConfig(zoom_range=0.2).zoom_bounds == (0.8, 1.2)
  for bad in (dict(preprocess_probs=(0.5, 0.5, 0.5, 0.0)), dict(preprocess_probs=(1.0,)),
              dict(fill_mode="reflect"), dict(zoom_range=1.5), dict(rotation_range=-1.0),
              dict(mask_dilation_px=1.5), dict(p_background=2.0)):
    with pytest.raises(ValueError):
      A.AugmentConfig(**bad)
