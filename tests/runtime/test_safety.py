"""Tests for gesture_jax.runtime.safety: hand-computed limits, occlusion, a loop reference."""

import math

import jax
import numpy as np
import pytest

from gesture_jax.runtime import safety

CONFIG = safety.SafetyConfig()  # 0.02 m/s at 1 m, 0.3 m/s at 2 m
H, W = 48, 64
ROBOT = np.asarray(safety.robot_depth_from_box((20, 10, 40, 30), 1.2, H, W))
closest_distance = jax.jit(safety.closest_distance)
occluded_by_robot = jax.jit(safety.occluded_by_robot)


@pytest.mark.parametrize('distance, limit', [
    (0.5, 0.02),
    (1.0, 0.02),
    (1.25, 0.02 + 0.25 * 0.28),
    (1.5, 0.16),
    (2.0, 0.3),
    (3.0, 0.3),
    (math.inf, 0.3),
    (math.nan, 0.02),
])
def test_velocity_limit_hand_values(distance, limit):
  assert float(safety.velocity_limit(distance, CONFIG)) == pytest.approx(limit, abs=1e-7)


def test_velocity_limit_in_the_thesis_raw_units():
  """ch. 3.5: 0.02 m/s at 300, 0.3 m/s at 600 (raw Kinect units)."""
  raw = safety.SafetyConfig(near_distance_m=300.0, far_distance_m=600.0)
  limits = safety.velocity_limit(np.array([250, 300, 450, 600, 700.0]), raw)
  np.testing.assert_allclose(limits, [0.02, 0.02, 0.16, 0.3, 0.3], atol=1e-7)


def test_velocity_limit_is_monotone_and_bounded():
  distances = np.sort(np.random.default_rng(0).uniform(0, 4, 500)).astype(np.float32)
  limits = np.asarray(safety.velocity_limit(distances, CONFIG))
  assert (np.diff(limits) >= 0).all()
  assert limits.min() >= 0.02 - 1e-7 and limits.max() <= 0.3 + 1e-7


def test_scaling_factor_hand_values():
  v = np.array([[0.3, 0.4, 0.0], [0.03, 0.04, 0.0], [0, 0, 0], [0.3, 0.4, 0.0]], np.float32)
  limits = np.array([0.1, 0.1, 0.1, 0.0], np.float32)
  np.testing.assert_allclose(safety.scaling_factor(v, limits), [0.2, 1.0, 1.0, 0.0], atol=1e-6)


def test_scaled_speed_meets_the_limit_and_factor_falls_with_speed():
  rng = np.random.default_rng(1)
  v = rng.normal(size=(1000, 3)).astype(np.float32) * rng.uniform(0, 1, (1000, 1))
  limits = rng.uniform(0, 0.3, 1000).astype(np.float32)
  factor = np.asarray(safety.scaling_factor(v, limits))
  speed = np.linalg.norm(v, axis=1)
  assert ((factor >= 0) & (factor <= 1)).all()
  assert (factor * speed <= limits * (1 + 1e-5) + 1e-7).all()
  over = speed > limits
  np.testing.assert_allclose((factor * speed)[over], limits[over], rtol=1e-5)
  direction = np.array([[1.0, 2.0, 2.0]]) / 3
  speeds = np.linspace(0, 1, 200)[:, None] * direction
  assert (np.diff(np.asarray(safety.scaling_factor(speeds, 0.1))) <= 0).all()


def _keypoints(rows):
  """rows of (x, y, confidence, depth) -> keypoints [J, 3], depth [J]."""
  rows = np.array(rows, np.float32)
  return rows[:, :3], rows[:, 3]


def _distance(rows, robot=ROBOT):
  keypoints, depth = _keypoints(rows)
  return float(closest_distance(keypoints, depth, robot, CONFIG))


def test_robot_depth_from_box():
  assert ROBOT.shape == (H, W)
  assert ROBOT[10, 20] == pytest.approx(1.2) and ROBOT[29, 39] == pytest.approx(1.2)
  assert np.isinf([ROBOT[9, 20], ROBOT[10, 19], ROBOT[30, 39], ROBOT[29, 40]]).all()
  assert np.isfinite(ROBOT).sum() == 20 * 20


def test_closest_distance_hand_cases():
  visible = (5, 5, 0.9, 1.8)
  assert _distance([visible]) == pytest.approx(1.8)
  # The robot's own surface at the joint's pixel: discarded (ch. 3.5).
  assert _distance([visible, (25, 15, 0.9, 1.2)]) == pytest.approx(1.8)
  # A part behind the arm (depth from a 3D fit): discarded too.
  assert _distance([visible, (25, 15, 0.9, 1.5)]) == pytest.approx(1.8)
  # A hand between the camera and the arm: kept.
  assert _distance([visible, (30, 20, 0.9, 1.0)]) == pytest.approx(1.0)
  # Inside the margin (1.2 - 0.05 = 1.15): 1.16 is the robot's, 1.14 is not.
  assert _distance([visible, (30, 20, 0.9, 1.16)]) == pytest.approx(1.8)
  assert _distance([visible, (30, 20, 0.9, 1.14)]) == pytest.approx(1.14)
  # Unconfident (0.5 is not > 0.5), unmeasured, non-positive: not readings.
  for bad in [(5, 6, 0.5, 0.5), (5, 6, 0.4, 0.5), (5, 6, 0.9, np.nan), (5, 6, 0.9, np.inf),
              (5, 6, 0.9, 0.0), (5, 6, 0.9, -1.0), (0, 0, 0, 0)]:
    assert _distance([visible, bad]) == pytest.approx(1.8), bad
  # Off the image: no robot there, kept.
  assert _distance([visible, (-10, 5, 0.9, 1.4)]) == pytest.approx(1.4)
  assert _distance([visible, (np.nan, 5, 0.9, 1.3)]) == pytest.approx(1.3)
  # Pixel rounding at the box edge x0 = 20.
  assert _distance([visible, (19.6, 15, 0.9, 1.3)]) == pytest.approx(1.8)
  assert _distance([visible, (19.4, 15, 0.9, 1.3)]) == pytest.approx(1.3)


def test_no_valid_reading_means_unknown_distance_and_the_slowest_limit():
  rows = [(25, 15, 0.9, 1.2), (5, 5, 0.1, 0.8), (0, 0, 0, 0)]
  keypoints, depth = _keypoints(rows)
  out = jax.jit(safety.separation_monitor)(keypoints, depth, ROBOT, np.array([0.2, 0, 0]), CONFIG)
  assert math.isnan(float(out.distance))
  assert float(out.limit) == pytest.approx(0.02)
  assert float(out.scaling) == pytest.approx(0.1)


def _random_scene(rng, batch, joints=25):
  keypoints = np.stack([
      rng.uniform(-5, W + 5, (batch, joints)),
      rng.uniform(-5, H + 5, (batch, joints)),
      rng.uniform(0, 1, (batch, joints))
  ], -1).astype(np.float32)
  depth = rng.uniform(0.3, 3.0, (batch, joints)).astype(np.float32)
  depth[rng.uniform(size=depth.shape) < 0.1] = np.nan
  robot = np.full((batch, H, W), np.inf, np.float32)
  for b in range(batch):
    x0, y0 = rng.integers(0, W - 10), rng.integers(0, H - 10)
    robot[b, y0:y0 + rng.integers(5, 30), x0:x0 + rng.integers(5, 30)] = rng.uniform(0.5, 2.5)
    # Some joints read the robot's depth (occluded by it).
    rows = np.round(keypoints[b, :, 1]).astype(int)
    cols = np.round(keypoints[b, :, 0]).astype(int)
    in_image = (rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)
    on_robot = in_image & np.isfinite(robot[b, rows.clip(0, H - 1), cols.clip(0, W - 1)])
    take = on_robot & (rng.uniform(size=joints) < 0.5)
    depth[b, take] = robot[b, rows[take], cols[take]]
  velocity = rng.normal(0, 0.2, (batch, 3)).astype(np.float32)
  return keypoints, depth, robot, velocity


def _reference(keypoints, depth, robot, velocity, config):
  """Slow loops over frames and joints (ch. 3.5's rule, written out)."""
  distances, limits, scalings = [], [], []
  for b in range(len(keypoints)):
    best = math.inf
    for j in range(keypoints.shape[1]):
      x, y, c = (float(v) for v in keypoints[b, j])
      d = float(depth[b, j])
      if not (c > config.confidence_threshold and math.isfinite(d) and d > 0):
        continue
      col, row = round(x), round(y)  # both halves-to-even, like jnp.round
      if 0 <= col < W and 0 <= row < H and math.isfinite(robot[b, row, col]):
        if d >= robot[b, row, col] - config.occlusion_margin_m:
          continue
      best = min(best, d)
    distance = best if best < math.inf else math.nan
    if math.isnan(distance):
      limit = config.near_velocity
    else:
      t = (distance - config.near_distance_m) / (config.far_distance_m - config.near_distance_m)
      t = min(1.0, max(0.0, t))
      limit = config.near_velocity + t * (config.far_velocity - config.near_velocity)
    speed = math.sqrt(sum(float(v)**2 for v in velocity[b]))
    distances.append(distance)
    limits.append(limit)
    scalings.append(1.0 if speed <= limit else limit / speed)
  return np.array(distances), np.array(limits), np.array(scalings)


def test_batch_matches_a_loop_reference():
  rng = np.random.default_rng(2)
  inputs = _random_scene(rng, 64)
  out = jax.jit(safety.separation_monitor_batch)(*inputs, CONFIG)
  distances, limits, scalings = _reference(*inputs, CONFIG)
  assert np.isnan(distances).sum() < 10 and (~np.isnan(distances)).sum() > 40
  np.testing.assert_allclose(out.distance, distances, rtol=1e-6, equal_nan=True)
  np.testing.assert_allclose(out.limit, limits, rtol=1e-5)
  np.testing.assert_allclose(out.scaling, scalings, rtol=1e-5)


def test_jit_equals_eager():
  keypoints, depth, robot, velocity = _random_scene(np.random.default_rng(3), 1)
  args = (keypoints[0], depth[0], robot[0], velocity[0], CONFIG)
  eager = safety.separation_monitor(*args)
  jitted = jax.jit(safety.separation_monitor)(*args)
  for a, b in zip(eager, jitted):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_occluded_readings_never_change_the_distance_and_closer_ones_lower_it():
  rng = np.random.default_rng(4)
  keypoints, depth, robot, _ = _random_scene(rng, 32)
  for b in range(32):
    occluded = np.asarray(
        occluded_by_robot(keypoints[b], depth[b], robot[b], CONFIG.occlusion_margin_m))
    kept = keypoints[b].copy()
    kept[occluded, 2] = 0.0  # drop the occluded readings by hand
    full = float(closest_distance(keypoints[b], depth[b], robot[b], CONFIG))
    dropped = float(closest_distance(kept, depth[b], robot[b], CONFIG))
    np.testing.assert_equal(full, dropped)
    closer = np.concatenate([keypoints[b], [[-1.0, -1.0, 0.99]]]).astype(np.float32)
    closer_depth = np.concatenate([depth[b], [0.25]]).astype(np.float32)
    assert float(closest_distance(closer, closer_depth, robot[b], CONFIG)) == (pytest.approx(0.25))


@pytest.mark.parametrize('change, match', [
    (dict(near_distance_m=2.0, far_distance_m=1.0), 'near_distance_m'),
    (dict(near_velocity=0.5), 'near_velocity'),
    (dict(confidence_threshold=1.5), 'confidence_threshold'),
    (dict(occlusion_margin_m=-0.1), 'occlusion_margin_m'),
    (dict(far_velocity=float('nan')), 'far_velocity'),
])
def test_check_config_names_the_field(change, match):
  with pytest.raises(ValueError, match=match):
    safety.check_config(CONFIG._replace(**change))
  assert safety.check_config(CONFIG) is CONFIG
