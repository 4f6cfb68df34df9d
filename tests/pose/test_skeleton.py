"""Tests for the skeleton helpers: mirror maps, missing-joint masks, mirroring."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.pose import skeleton


@pytest.mark.parametrize('names, mirror', [
    (skeleton.BODY_25, skeleton.BODY_25_MIRROR),
    (skeleton.COCO_18, skeleton.COCO_18_MIRROR),
])
def test_mirror_maps_swap_left_and_right(names, mirror):
  assert sorted(mirror) == list(range(len(names)))  # a permutation
  assert all(mirror[mirror[i]] == i for i in range(len(names)))  # an involution
  for i, name in enumerate(names):
    other = names[mirror[i]]
    if name[0] in 'RL' and name[1:] in {n[1:] for n in names if n[0] != name[0]}:
      assert other == {'R': 'L', 'L': 'R'}[name[0]] + name[1:]
    else:
      assert other == name  # Nose, Neck, MidHip


def test_mirror_map_values():
  assert skeleton.UPPER_8_MIRROR == (0, 1, 5, 6, 7, 2, 3, 4)
  assert skeleton.BODY_25_MIRROR[skeleton.RWRIST] == skeleton.LWRIST
  assert skeleton.BODY_25_MIRROR[skeleton.LBIGTOE] == skeleton.RBIGTOE
  assert skeleton.BODY_25_MIRROR[skeleton.MIDHIP] == skeleton.MIDHIP


def test_present_mask_and_clean():
  k = np.array(
      [
          [10, 20, 0.9],  # present
          [0, 0, 0],  # OpenPose's undetected
          [0, 0, 0.7],  # (0, 0) is missing whatever the confidence
          [0, 5, 0.7],  # x = 0 alone is a real coordinate
          [np.nan, 5, 0.7],  # NaN: missing
          [3, np.inf, 0.7],  # inf: missing
          [3, 4, -1.0],  # negative confidence: missing
          [3, 4, 0.0]
      ],  # zero confidence with coordinates: present
      np.float32)
  expected = [True, False, False, True, False, False, False, True]
  np.testing.assert_array_equal(skeleton.present_mask(k), expected)
  np.testing.assert_array_equal(
      skeleton.present_mask(k[:, :2])[[0, 3, 4, 6]], [True, True, False, True])
  clean = skeleton.clean_keypoints(k)
  np.testing.assert_array_equal(clean[~np.array(expected)], 0)
  np.testing.assert_array_equal(clean[np.array(expected)], k[np.array(expected)])
  out = jax.jit(skeleton.clean_keypoints)(jnp.asarray(k))
  np.testing.assert_array_equal(np.asarray(out), clean)


def test_mirror_keypoints_hand_computed_and_involution():
  pose = np.zeros((8, 3), np.float32)
  pose[2] = (100, 50, 0.9)  # RShoulder
  pose[5] = (200, 60, 0.8)  # LShoulder
  pose[4] = (np.nan, 1, 1)  # missing
  m = skeleton.mirror_keypoints(pose, 640, skeleton.UPPER_8_MIRROR)
  np.testing.assert_allclose(m[5], (539, 50, 0.9))  # the old RShoulder is now the left one
  np.testing.assert_allclose(m[2], (439, 60, 0.8))
  np.testing.assert_array_equal(m[7], 0)  # missing stays (0, 0, 0)
  np.testing.assert_array_equal(m[0], 0)
  twice = skeleton.mirror_keypoints(m, 640, skeleton.UPPER_8_MIRROR)
  np.testing.assert_allclose(twice, skeleton.clean_keypoints(pose))
  hand = np.random.default_rng(0).uniform(1, 300, (2, 21, 3)).astype(np.float32)
  mj = jax.jit(lambda h: skeleton.mirror_keypoints(h, 320))(jnp.asarray(hand))
  np.testing.assert_allclose(np.asarray(mj)[..., 0], 319 - hand[..., 0], rtol=1e-6)
  with pytest.raises(ValueError, match='mirror_map'):
    skeleton.mirror_keypoints(pose, 640, skeleton.BODY_25_MIRROR)
