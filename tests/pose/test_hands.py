"""Tests for gesture_jax.pose.hands: hand-box geometry, wrist depth, rotated crops."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.pose import hands

# ---------------------------------------------------------------------------
# forearm_box
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "elbow, wrist, depth, focal, center, side, angle",
    [
        # Forearm pointing straight up in the image (y down): angle -pi/2.
        ((100, 200), (100, 140), 1.5, 336.0, (100, 120), 56.0, -math.pi / 2),
        # 3-4-5 forearm pointing down-right: centre = wrist + (30, 40) / 3.
        ((0, 0), (30, 40), 2.0, 500.0, (40, 40 + 40 / 3), 62.5, math.atan2(40, 30)),
        # Pointing right: angle 0; pointing left: angle pi.
        ((10, 50), (40, 50), 1.0, 336.0, (50, 50), 84.0, 0.0),
        ((40, 50), (10, 50), 4.0, 336.0, (0, 50), 21.0, math.pi),
        # Pointing down-left: atan2(+6, -6) = 3 pi / 4.
        ((10, 10), (4, 16), 0.5, 100.0, (2, 18), 50.0, 3 * math.pi / 4),
    ],
)
def test_forearm_box_hand_computed(elbow, wrist, depth, focal, center, side, angle):
  c, s, a = hands.forearm_box(np.array(elbow, float), np.array(wrist, float), depth, focal)
  np.testing.assert_allclose(c, center, rtol=1e-6)
  np.testing.assert_allclose(s, side, rtol=1e-6)
  np.testing.assert_allclose(a, angle, atol=1e-6)


def test_forearm_box_custom_extent():
  _, s, _ = hands.forearm_box(np.zeros(2), np.ones(2), 2.0, 400.0, hand_extent_m=0.3)
  np.testing.assert_allclose(s, 60.0, rtol=1e-6)


def test_forearm_box_broadcasts_and_matches_elementwise():
  rng = np.random.default_rng(0)
  elbow = rng.uniform(0, 300, (3, 1, 2))
  wrist = rng.uniform(0, 300, (4, 2))
  depth = rng.uniform(1, 5, (4,))
  c, s, a = hands.forearm_box(elbow, wrist, depth, 336.0)
  assert c.shape == (3, 4, 2) and s.shape == (3, 4) and a.shape == (3, 4)
  for i in range(3):
    for j in range(4):
      ci, si, ai = hands.forearm_box(elbow[i, 0], wrist[j], depth[j], 336.0)
      np.testing.assert_allclose(c[i, j], ci, rtol=1e-6)
      np.testing.assert_allclose(s[i, j], si, rtol=1e-6)
      np.testing.assert_allclose(a[i, j], ai, rtol=1e-6)
  # Same numbers under jit(vmap(...)).
  batched = jax.jit(jax.vmap(lambda e, w, d: hands.forearm_box(e, w, d, 336.0)))
  cb, sb, ab = batched(
      np.broadcast_to(elbow[:, 0][:, None], (3, 4, 2)).reshape(12, 2), np.tile(wrist, (3, 1)),
      np.tile(depth, 3))
  np.testing.assert_allclose(cb.reshape(3, 4, 2), c, rtol=1e-6)
  np.testing.assert_allclose(sb.reshape(3, 4), s, rtol=1e-6)
  np.testing.assert_allclose(ab.reshape(3, 4), a, rtol=1e-6)


def test_forearm_box_invalid_depth_gives_side_zero():
  depth = np.array([0.0, -1.0, np.nan, np.inf, -np.inf, 2.0])
  c, s, a = hands.forearm_box(np.zeros((6, 2)), np.ones((6, 2)), depth, 336.0)
  np.testing.assert_array_equal(s, [0, 0, 0, 0, 0, 42.0])
  assert np.all(np.isfinite(c)) and np.all(np.isfinite(a))
  # Gradients stay finite through the invalid branch (no inf * 0).
  g = jax.grad(lambda d: hands.forearm_box(jnp.zeros(2), jnp.ones(2), d, 336.0)[1])(0.0)
  assert np.isfinite(g)


# ---------------------------------------------------------------------------
# hand_is_low / update_joint_depth
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "wrist, low",
    [
        ((100, 150), True),  # straight down (y grows downward)
        ((60, 101), True),  # down-left, barely below
        ((140, 100.001), True),
        ((140, 100), False),  # horizontal forearm: boundary is NOT low
        ((60, 100), False),
        ((100, 100), False),  # degenerate wrist == elbow
        ((100, 50), False),  # straight up
        ((160, 99), False),  # up-right
    ],
)
def test_hand_is_low_boundaries(wrist, low):
  elbow = np.array([100.0, 100.0])
  assert bool(hands.hand_is_low(elbow, np.array(wrist, float))) is low


def test_hand_is_low_vectorized():
  elbow = np.array([[0.0, 10.0]])
  wrist = np.array([[0.0, 11.0], [0.0, 9.0], [5.0, 10.0]])
  np.testing.assert_array_equal(jax.jit(hands.hand_is_low)(elbow, wrist), [True, False, False])


def test_update_joint_depth_confidence_gate():
  prev = np.array([1.0, 1.0, 1.0, 1.0, 1.0])
  new = np.array([2.0, 2.0, 2.0, np.nan, np.inf])
  conf = np.array([0.5, 0.5001, 0.9, 0.9, 0.9])
  # 0.5 exactly keeps (strict >), 0.5001 updates, non-finite measurements never overwrite.
  np.testing.assert_array_equal(hands.update_joint_depth(prev, new, conf), [1, 2, 2, 1, 1])
  np.testing.assert_array_equal(hands.update_joint_depth(prev, new, conf, threshold=0.95),
                                [1, 1, 1, 1, 1])


# ---------------------------------------------------------------------------
# wrist_depth
# ---------------------------------------------------------------------------


def _depth_with_patch():
  # Everything outside the expected window is huge, so any leak shows.
  depth = np.full((20, 20), 1e6)
  rng = np.random.default_rng(1)
  depth[4:10, 7:13] = rng.uniform(1.0, 2.0, (6, 6))  # window of wrist (10, 7)
  depth[4, 7] = 0.0
  depth[5, 8] = np.nan
  depth[6, 9] = np.inf
  depth[9, 12] = -3.0
  return depth


def test_wrist_depth_mean_of_valid_values():
  depth = _depth_with_patch()
  window = depth[4:10, 7:13]
  expected = window[np.isfinite(window) & (window > 0)].mean()
  assert np.sum(np.isfinite(window) & (window > 0)) == 32
  np.testing.assert_allclose(hands.wrist_depth(depth, (10.0, 7.0)), expected, rtol=1e-12)
  # Rounding: (10.4, 6.6) is still on pixel (10, 7).
  np.testing.assert_allclose(hands.wrist_depth(depth, (10.4, 6.6)), expected, rtol=1e-12)
  np.testing.assert_allclose(hands.wrist_depth_jax(depth.astype(np.float32), (10.0, 7.0)), expected,
                             rtol=1e-6)


def test_wrist_depth_valid_range_and_all_invalid():
  depth = np.full((10, 10), 2.0)
  depth[2:5, 2:5] = 0.3
  # With valid_min 0.5 the 0.3 values count as invalid.
  window = depth[0:6, 0:6]
  expected = window[window > 0.5].mean()
  np.testing.assert_allclose(hands.wrist_depth(depth, (3, 3), valid_min=0.5), expected)
  np.testing.assert_allclose(hands.wrist_depth(depth, (3, 3)), window.mean())
  np.testing.assert_allclose(hands.wrist_depth(depth, (3, 3), valid_max=1.0), 0.3)
  bad = np.zeros((10, 10))
  bad[0, 0] = np.nan
  bad[1, 1] = np.inf
  assert np.isnan(hands.wrist_depth(bad, (1, 1)))
  assert np.isnan(hands.wrist_depth_jax(bad.astype(np.float32), (1, 1)))
  assert np.isnan(hands.wrist_depth(np.ones((10, 10)), (np.nan, 3)))
  # The NaN flows into forearm_box as side 0.
  assert float(hands.forearm_box((0, 0), (1, 1), hands.wrist_depth(bad, (1, 1)), 336.0)[1]) == 0.0


def test_wrist_depth_clips_window_at_border_and_batches():
  depth = np.arange(100.0).reshape(10, 10) + 1.0
  # Wrist at (0, 0): window rows/cols -3..2 -> only 0..2 inside.
  np.testing.assert_allclose(hands.wrist_depth(depth, (0, 0)), depth[0:3, 0:3].mean())
  # Wrist at (9, 9): rows/cols 6..11 -> 6..9.
  np.testing.assert_allclose(hands.wrist_depth(depth, (9, 9)), depth[6:10, 6:10].mean())
  wrists = np.array([[0.0, 0.0], [9.0, 9.0], [5.0, 4.0], [-20.0, 3.0]])
  expected = [depth[0:3, 0:3].mean(), depth[6:10, 6:10].mean(), depth[1:7, 2:8].mean(), np.nan]
  np.testing.assert_allclose(hands.wrist_depth(depth, wrists), expected)
  np.testing.assert_allclose(jax.jit(hands.wrist_depth_jax)(depth, wrists), expected, rtol=1e-6)


def test_wrist_depth_rejects_bad_shapes():
  with pytest.raises(ValueError, match="depth"):
    hands.wrist_depth(np.zeros((4, 4, 1)), (1, 1))
  with pytest.raises(ValueError, match="wrist_xy"):
    hands.wrist_depth(np.zeros((4, 4)), (1, 1, 1))


# ---------------------------------------------------------------------------
# crop_affine / crop_rotated
# ---------------------------------------------------------------------------


def _marker_image(points, size=101):
  img = np.zeros((size, size, 3), np.uint8)
  for value, (x, y) in enumerate(points, start=1):
    img[y, x] = (50 * value, 255, 10 * value)
  return img


def _find(out, value):
  ys, xs = np.nonzero(out[..., 0] == value)
  return list(zip(xs.tolist(), ys.tolist()))


@pytest.mark.parametrize(
    "elbow, wrist, along, side_of_hand, expected_side",
    [
        # Forearm pointing right (angle 0), centre (60, 50). "along" is 10 px
        # further towards the fingers, "side_of_hand" 5 px above the centre in
        # the image; after turning the fingers up the image's top goes left.
        ((20, 50), (50, 50), (70, 50), (60, 45), (15, 20)),
        # Pointing down (angle pi/2), centre (50, 60): a half turn.
        ((50, 20), (50, 50), (50, 70), (55, 60), (15, 20)),
        # Pointing left (angle pi), centre (40, 50): image top goes right.
        ((80, 50), (50, 50), (30, 50), (40, 45), (25, 20)),
        # Already pointing up (angle -pi/2), centre (50, 40): no rotation.
        ((50, 80), (50, 50), (50, 30), (55, 40), (25, 20)),
    ],
)
def test_crop_rotated_turns_fingers_up(elbow, wrist, along, side_of_hand, expected_side):
  center, _, angle = hands.forearm_box(np.array(elbow, float), np.array(wrist, float), 1.0, 1.0)
  img = _marker_image([along, side_of_hand])
  out = hands.crop_rotated(img, np.asarray(center), 41.0, float(angle), 41, interpolation="nearest")
  assert out.shape == (41, 41, 3) and out.dtype == np.uint8
  # Crop centre is (20, 20); the fingertip direction is up: 10 px above it.
  assert _find(out, 50) == [(20, 10)]
  assert _find(out, 100) == [expected_side]
  # transform_points agrees with where the markers landed.
  m = hands.crop_affine(center, 41.0, angle, 41)
  np.testing.assert_allclose(hands.transform_points(m, np.array([along, side_of_hand], float)),
                             [(20, 10), expected_side], atol=1e-4)


def test_crop_rotated_scales_by_side():
  img = _marker_image([(80, 50)])
  # Side 82 -> 41: half scale; the marker 20 px along the forearm lands 10 px up.
  out = hands.crop_rotated(img, (60.0, 50.0), 82.0, 0.0, 41, interpolation="nearest")
  assert _find(out, 50) == [(20, 10)]


def _reference_crop(image, center, side, angle, out_size, border):
  """Slow reference: per output pixel, invert the map and sample bilinearly."""
  m = np.asarray(hands.crop_affine(center, side, angle, out_size), np.float64)
  # Rebuild the inverse from first principles rather than inverting m:
  # output (u, v) -> image = center + R^T (u - half, v - half) / scale.
  scale = out_size / side
  sin, cos = math.sin(angle), math.cos(angle)
  rot = np.array([[-sin, cos], [-cos, -sin]])
  np.testing.assert_allclose(m[:, :2], scale * rot, atol=1e-5)
  half = (out_size - 1) / 2
  h, w = image.shape
  out = np.zeros((out_size, out_size))
  for v in range(out_size):
    for u in range(out_size):
      x, y = np.asarray(center) + rot.T @ np.array([u - half, v - half]) / scale
      x0, y0 = math.floor(x), math.floor(y)
      acc = 0.0
      for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
          inside = 0 <= xx < w and 0 <= yy < h
          acc += wx * wy * (image[yy, xx] if inside else border)
      out[v, u] = acc
  return out


def test_crop_rotated_matches_slow_reference():
  ys, xs = np.mgrid[0:90, 0:120].astype(np.float64)
  image = (100 + 50 * np.sin(xs / 7.0) * np.cos(ys / 5.0) + 0.3 * xs).astype(np.float32)
  args = ((47.3, 41.8), 37.3, 0.7, 32)
  out = hands.crop_rotated(image, *args, interpolation="linear")
  ref = _reference_crop(image, *args, border=0.0)
  # cv2 quantizes sub-pixel positions to 1/32 px; the image slope is < 15/px.
  np.testing.assert_allclose(out, ref, atol=0.5)
  # A wrong rotation sense would be far off.
  wrong = _reference_crop(image, args[0], args[1], -args[2], args[3], border=0.0)
  assert np.abs(out - wrong).max() > 20


def test_crop_rotated_border_value_and_partially_outside():
  ys, xs = np.mgrid[0:60, 0:60].astype(np.float64)
  image = (xs + ys).astype(np.float32)
  args = ((3.0, 55.0), 30.0, 2.1, 24)
  out = hands.crop_rotated(image, *args, border_value=-7.0)
  ref = _reference_crop(image, *args, border=-7.0)
  np.testing.assert_allclose(out, ref, atol=0.1)
  assert np.sum(out == -7.0) > 50
  # A scalar border fills every channel (cv2 alone would give (v, 0, 0)).
  rgb = np.zeros((20, 20, 3), np.uint8)
  out3 = hands.crop_rotated(rgb, (0.0, 0.0), 10.0, 0.0, 10, border_value=200)
  np.testing.assert_array_equal(out3[0, 0], [200, 200, 200])
  out3 = hands.crop_rotated(rgb, (0.0, 0.0), 10.0, 0.0, 10, border_value=(1, 2, 3))
  np.testing.assert_array_equal(out3[0, 0], [1, 2, 3])


def test_crop_rotated_depth_nearest_keeps_original_values():
  rng = np.random.default_rng(3)
  values = np.array([0.0, 1.25, 1.5, 1.75, np.inf], np.float32)
  depth = values[rng.integers(0, len(values), (70, 80))]
  out = hands.crop_rotated(depth, (40.2, 33.1), 45.5, 0.93, 40, interpolation="nearest")
  assert out.shape == (40, 40) and out.dtype == np.float32
  assert set(np.unique(out).tolist()) <= set(values.tolist())
  # Same picks as the nearest neighbour of the exact inverse map, up to
  # cv2's fixed-point rounding right at pixel boundaries.
  m = np.asarray(hands.crop_affine((40.2, 33.1), 45.5, 0.93, 40), np.float64)
  inv = np.linalg.inv(np.vstack([m, [0, 0, 1]]))[:2]
  v, u = np.mgrid[0:40, 0:40]
  x, y = inv @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
  ref = depth[np.floor(y + 0.5).astype(int), np.floor(x + 0.5).astype(int)].reshape(40, 40)
  same = (out == ref) | (np.isinf(out) & np.isinf(ref))
  assert same.mean() > 0.99
  # Linear interpolation would blend 0 with 1.25 etc.
  lin = hands.crop_rotated(np.where(np.isinf(depth), 0, depth), (40.2, 33.1), 45.5, 0.93, 40)
  assert not set(np.unique(lin).tolist()) <= set(values.tolist())


def test_crop_rotated_channel_layouts():
  rng = np.random.default_rng(4)
  img6 = rng.integers(0, 255, (30, 30, 6), dtype=np.uint8)
  args = ((15.0, 14.0), 20.0, 0.4, 16)
  # Nearest: cv2's linear kernels round differently per channel count.
  out6 = hands.crop_rotated(img6, *args, interpolation="nearest")
  assert out6.shape == (16, 16, 6)
  for c in range(6):
    np.testing.assert_array_equal(out6[..., c],
                                  hands.crop_rotated(img6[..., c], *args, interpolation="nearest"))
  assert hands.crop_rotated(img6[..., :1], *args).shape == (16, 16, 1)


def test_crop_affine_broadcasts():
  centers = np.array([[10.0, 20.0], [30.0, 40.0], [5.0, 6.0]])
  sides = np.array([20.0, 40.0, 10.0])
  angles = np.array([0.3, -1.0, 2.5])
  m = hands.crop_affine(centers, sides, angles, 16)
  assert m.shape == (3, 2, 3)
  for i in range(3):
    np.testing.assert_allclose(m[i], hands.crop_affine(centers[i], sides[i], angles[i], 16),
                               rtol=1e-6)
    # The box centre goes to the crop centre.
    np.testing.assert_allclose(hands.transform_points(m[i], centers[i][None]), [[7.5, 7.5]],
                               atol=1e-4)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(side_px=0.0), "side_px"),
        (dict(side_px=float("nan")), "side_px"),
        (dict(interpolation="area"), "interpolation"),
        (dict(out_size=0), "out_size"),
        (dict(center_xy=(np.nan, 1.0)), "center_xy"),
    ],
)
def test_crop_rotated_rejects_bad_arguments(kwargs, match):
  args = dict(center_xy=(5.0, 5.0), side_px=4.0, angle_rad=0.0, out_size=8)
  args.update(kwargs)
  with pytest.raises(ValueError, match=match):
    hands.crop_rotated(np.zeros((10, 10), np.float32), **args)
