"""Tests for gesture_jax.pose.focus: scale normalization, hand centres, boxes and crops."""

import math

import jax
import numpy as np
import pytest

from gesture_jax.pose import focus
from gesture_jax.pose import hands
from gesture_jax.pose import skeleton


def _pose(relbow=(100, 200), rwrist=(100, 140), lelbow=(300, 200), lwrist=(360, 200)):
  pose = np.zeros((25, 3), np.float32)
  pose[skeleton.NECK] = (200, 100, 0.9)
  for joint, xy in ((skeleton.RELBOW, relbow), (skeleton.RWRIST, rwrist), (skeleton.LELBOW, lelbow),
                    (skeleton.LWRIST, lwrist)):
    if xy is not None:
      pose[joint] = (*xy, 0.8)
  return pose


def _hand(points):
  hand = np.zeros((21, 3), np.float32)
  for i, xy in enumerate(points):
    hand[i] = (*xy, 0.7)
  return hand


def test_normalize_scale_hand_computed():
  pose = np.zeros((2, 8, 3), np.float32)
  pose[:, 1] = (100, 50, 0.8)
  pose[:, 4] = (30, 20, 0.5)
  pose[1, 4] = (np.nan, 20, 0.5)  # NaN joint: missing
  out = np.asarray(focus.normalize_scale(pose, np.array([6.0, 1.5]), reference_depth=3.0))
  np.testing.assert_allclose(out[0, 1], (200, 100, 0.8), rtol=1e-6)  # x 6 / 3, confidence kept
  np.testing.assert_allclose(out[0, 4], (60, 40, 0.5), rtol=1e-6)
  np.testing.assert_allclose(out[1, 1], (50, 25, 0.8), rtol=1e-6)  # x 1.5 / 3
  np.testing.assert_array_equal(out[1, 4], 0)
  np.testing.assert_array_equal(out[:, 0], 0)  # missing stays missing
  # Default reference depth, and invalid depths give an all-missing pose.
  np.testing.assert_allclose(focus.normalize_scale(pose[0], focus.REFERENCE_NECK_DEPTH_M), pose[0],
                             rtol=1e-6)
  for bad in (0.0, -1.0, np.nan, np.inf):
    np.testing.assert_array_equal(focus.normalize_scale(pose[0], bad), 0)


def test_normalize_scale_jit_vmap():
  rng = np.random.default_rng(0)
  pose = rng.uniform(1, 100, (4, 5, 25, 3)).astype(np.float32)
  depth = rng.uniform(1, 5, (4, 5)).astype(np.float32)
  batched = jax.jit(jax.vmap(focus.normalize_scale))(pose, depth)
  np.testing.assert_allclose(batched, focus.normalize_scale(pose, depth), rtol=1e-6)
  np.testing.assert_allclose(batched[2, 3, :, :2], pose[2, 3, :, :2] * depth[2, 3] / 3.0, rtol=1e-6)


def test_hand_center_mean_of_present_keypoints():
  # eq. 4.4: the mean of the present points only; NaN and (0, 0) are missing.
  hand = _hand([(10, 20), (30, 40), (50, 90)])
  hand[5] = (np.nan, 3.0, 0.9)
  center, valid, from_kp = focus.hand_center(hand, _pose(), 'right')
  np.testing.assert_allclose(center, (30, 50), rtol=1e-6)
  assert bool(valid) and bool(from_kp)


def test_hand_center_falls_back_to_forearm():
  # No hand keypoints: wrist + (wrist - elbow) / 3 (ch. 3.2.2).
  center, valid, from_kp = focus.hand_center(np.zeros((21, 3)), _pose(), 'right')
  np.testing.assert_allclose(center, (100, 120), rtol=1e-6)
  assert bool(valid) and not bool(from_kp)
  center, valid, _ = focus.hand_center(np.zeros((21, 3)), _pose(), 'left')
  np.testing.assert_allclose(center, (380, 200), rtol=1e-6)
  # Neither hand nor forearm: invalid, centre (0, 0).
  center, valid, _ = focus.hand_center(np.zeros((21, 3)), _pose(rwrist=None), 'right')
  assert not bool(valid)
  np.testing.assert_array_equal(center, 0)


def test_hand_box_side_and_angle():
  hand = _hand([(95, 100), (105, 110)])
  box = focus.hand_box(hand, _pose(), 'right', wrist_depth=1.5, focal_px=336.0)
  np.testing.assert_allclose(box.center, (100, 105), rtol=1e-6)  # keypoints win
  np.testing.assert_allclose(box.side, 56.0, rtol=1e-6)  # 336 * 0.25 / 1.5
  np.testing.assert_allclose(box.angle, -math.pi / 2, atol=1e-6)  # forearm points up
  assert bool(box.valid) and bool(box.from_keypoints)
  # Same side and angle as forearm_box.
  c, s, a = hands.forearm_box(np.array([300., 200.]), np.array([360., 200.]), 2.0, 500.0)
  left = focus.hand_box(np.zeros((21, 3)), _pose(), 'left', 2.0, 500.0)
  np.testing.assert_allclose(left.center, c, rtol=1e-6)
  np.testing.assert_allclose(left.side, s, rtol=1e-6)
  np.testing.assert_allclose(left.angle, a, atol=1e-6)
  # Elbow missing but keypoints found: upright box (no rotation).
  box = focus.hand_box(hand, _pose(relbow=None), 'right', 1.5, 336.0)
  assert bool(box.valid)
  np.testing.assert_allclose(box.angle, -math.pi / 2, atol=1e-6)
  # Invalid depth: side 0, not valid.
  for bad in (0.0, np.nan):
    box = focus.hand_box(hand, _pose(), 'right', bad, 336.0)
    assert float(box.side) == 0 and not bool(box.valid)


def test_hand_boxes_batched_under_jit():
  rng = np.random.default_rng(1)
  t = 6
  poses = np.stack([_pose(rwrist=(100 + i, 140)) for i in range(t)])
  hands_r = np.zeros((t, 21, 3), np.float32)
  hands_r[::2, :5] = np.concatenate(
      [rng.uniform(50, 150, (t // 2, 5, 2)),
       np.full((t // 2, 5, 1), 0.5)], -1)
  depth = np.linspace(1, 3, t).astype(np.float32)
  fn = jax.jit(lambda p, hl, hr, dl, dr: focus.hand_boxes(p, hl, hr, dl, dr, 336.0))
  left, right = fn(poses, np.zeros_like(hands_r), hands_r, depth, depth)
  assert right.center.shape == (t, 2) and left.side.shape == (t,)
  for i in range(t):
    one = focus.hand_box(hands_r[i], poses[i], 'right', depth[i], 336.0)
    np.testing.assert_allclose(right.center[i], one.center, rtol=1e-5)
    np.testing.assert_allclose(right.side[i], one.side, rtol=1e-5)
    assert bool(right.from_keypoints[i]) == (i % 2 == 0)


def test_crop_hands_rotated_and_left_mirrored():
  rng = np.random.default_rng(2)
  image = rng.integers(0, 256, (240, 480, 3), dtype=np.uint8)
  pose = _pose()
  hand_l = np.zeros((21, 3), np.float32)
  hand_r = _hand([(95, 100), (105, 110)])
  left, right, ok_l, ok_r = focus.crop_hands(image, pose, hand_l, hand_r, 2.0, 1.5, 336.0,
                                             out_size=32)
  assert ok_l and ok_r and left.shape == right.shape == (32, 32, 3) and left.dtype == np.uint8
  box_r = focus.hand_box(hand_r, pose, 'right', 1.5, 336.0)
  np.testing.assert_array_equal(
      right,
      hands.crop_rotated(image, np.asarray(box_r.center), float(box_r.side), float(box_r.angle),
                         32))
  box_l = focus.hand_box(hand_l, pose, 'left', 2.0, 336.0)
  plain_left = hands.crop_rotated(image, np.asarray(box_l.center), float(box_l.side),
                                  float(box_l.angle), 32)
  np.testing.assert_array_equal(left, plain_left[:, ::-1])  # mirrored to a right hand
  unmirrored, _, _, _ = focus.crop_hands(image, pose, hand_l, hand_r, 2.0, 1.5, 336.0, out_size=32,
                                         mirror_left=False)
  np.testing.assert_array_equal(unmirrored, plain_left)
  # No left forearm and no left keypoints: a black crop and False.
  left, _, ok_l, _ = focus.crop_hands(image, _pose(lwrist=None), hand_l, hand_r, 2.0, 1.5, 336.0,
                                      out_size=32)
  assert not ok_l and left.shape == (32, 32, 3) and not left.any()


def test_bad_inputs():
  with pytest.raises(ValueError, match='reference_depth'):
    focus.normalize_scale(np.zeros((8, 3)), 2.0, reference_depth=0.0)
  with pytest.raises(ValueError, match='pose must be'):
    focus.normalize_scale(np.zeros(8), 2.0)
  with pytest.raises(ValueError, match="'left' or 'right'"):
    focus.hand_box(np.zeros((21, 3)), _pose(), 'middle', 1.0, 336.0)
  with pytest.raises(ValueError, match='21'):
    focus.hand_box(np.zeros((20, 3)), _pose(), 'left', 1.0, 336.0)
  with pytest.raises(ValueError, match='8 or 25'):
    focus.hand_box(np.zeros((21, 3)), np.zeros((18, 3)), 'left', 1.0, 336.0)
