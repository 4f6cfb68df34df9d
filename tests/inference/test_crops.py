"""The jnp rotated crop: hand-computed boxes and agreement with OpenCV's warpAffine."""

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.inference import crops
from gesture_jax.pose import hands

_rotated_crops = jax.jit(crops.rotated_crops, static_argnums=4)


def _crop(image, center, side, angle, size):
  return np.asarray(
      _rotated_crops(image[None],
                     jnp.asarray(center, jnp.float32)[None, None],
                     jnp.full((1, 1), side, jnp.float32), jnp.full((1, 1), angle, jnp.float32),
                     size))[0, 0]


def _ramp(height=40, width=50):
  y, x = np.mgrid[:height, :width]
  return np.stack([x * 3, y * 5, (x + y) % 7 * 30], -1).astype(np.uint8)


def test_upright_box_at_scale_one_is_the_image_patch():
  image = _ramp()
  # angle -pi/2 (forearm up) = no rotation; side = size: scale 1; odd size: exact pixels.
  got = _crop(image, (20.0, 15.0), 5.0, -math.pi / 2, 5)
  np.testing.assert_allclose(got, image[13:18, 18:23], atol=1e-3)


def test_forearm_pointing_right_turns_the_patch_counterclockwise():
  image = _ramp()
  # The forearm direction (+x in the image) becomes "up" in the crop.
  got = _crop(image, (20.0, 15.0), 5.0, 0.0, 5)
  np.testing.assert_allclose(got, np.rot90(image[13:18, 18:23]), atol=1e-3)


def test_half_pixel_offsets_are_bilinear_and_outside_pixels_are_black():
  image = _ramp().astype(np.float32)
  got = _crop(image, (20.5, 15.0), 5.0, -math.pi / 2, 5)
  np.testing.assert_allclose(got, 0.5 * (image[13:18, 18:23] + image[13:18, 19:24]), atol=1e-3)
  corner = _crop(image, (0.0, 0.0), 5.0, -math.pi / 2, 5)
  np.testing.assert_allclose(corner[:2], 0.0, atol=1e-3)  # above the image
  np.testing.assert_allclose(corner[:, :2], 0.0, atol=1e-3)  # left of it
  np.testing.assert_allclose(corner[2:, 2:], image[:3, :3], atol=1e-3)
  assert not _crop(image, (20.0, 15.0), 0.0, 0.0, 5).any()  # side 0: no box


@pytest.mark.parametrize('seed', range(3))
def test_agrees_with_opencv_on_random_boxes(seed):
  rng = np.random.default_rng(seed)
  # A smooth image: OpenCV samples at 1/32 pixel, so the two differ by ~1/32 of the
  # local intensity step; on smooth content that is below one grey level.
  coarse = rng.uniform(0, 255, (12, 16, 3)).astype(np.float32)
  image = np.clip(cv2.resize(coarse, (160, 120), interpolation=cv2.INTER_CUBIC), 0, 255)
  image = image.astype(np.uint8)
  for _ in range(8):
    center = rng.uniform((-10, -10), (170, 130))
    side, angle, size = rng.uniform(5, 90), rng.uniform(-math.pi, math.pi), int(rng.choice([16,
                                                                                            31]))
    want = hands.crop_rotated(image, center, side, angle, size).astype(np.float32)
    got = _crop(image, center, side, angle, size)
    assert np.abs(got - want).max() <= 1.0, (center, side, angle)
    assert np.abs(got - want).mean() < 0.35


def test_inverse_affine_inverts():
  m = hands.crop_affine(jnp.asarray([30.0, 40.0]), 20.0, 0.7, 64)
  inv = crops.inverse_affine(m)
  p = jnp.asarray([[3.0, 4.0], [50.0, -7.0]])
  np.testing.assert_allclose(hands.transform_points(inv, hands.transform_points(m, p)), p,
                             atol=1e-4)
