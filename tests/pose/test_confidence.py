"""Per-joint confidence thresholds: weak points are missing everywhere downstream."""

import jax
import numpy as np
import pytest

from gesture_jax.kinematics import body, normalize
from gesture_jax.pose import confidence, features, filtering, focus, hands, openpose, skeleton
from tests.pose import crowds


def test_drop_weak_hand_computed():
  kp = np.array([[10.0, 20.0, 0.5], [30.0, 40.0, 0.51], [50.0, 60.0, np.nan], [1.0, 2.0, 0.9]],
                np.float32)
  out = confidence.drop_weak(kp, np.array([0.5, 0.5, 0.0, 0.95], np.float32))
  # Kept only when strictly above the threshold (the thesis's c_i > 0.5); NaN is weak.
  np.testing.assert_array_equal(
      out, np.array([[0, 0, 0], [30, 40, 0.51], [0, 0, 0], [0, 0, 0]], np.float32))
  assert isinstance(out, np.ndarray) and out.dtype == np.float32
  jitted = jax.jit(confidence.drop_weak)(kp[None], 0.5)
  np.testing.assert_array_equal(np.asarray(jitted[0]), confidence.drop_weak(kp, 0.5))
  with pytest.raises(ValueError, match='threshold of shape'):
    confidence.drop_weak(kp, np.zeros(3))


def test_from_config_per_joint_and_errors():
  th = confidence.from_config({'body': 0.1, 'body_joints': {'RWrist': 0.3}, 'hand': 0.25})
  assert th.body.shape == (25,) and th.hand.shape == (21,)
  assert th.body[skeleton.RWRIST] == pytest.approx(0.3) and th.body[skeleton.LWRIST] == 0.1
  np.testing.assert_allclose(th.hand, 0.25)
  default = confidence.from_config(None)
  np.testing.assert_allclose(default.body, confidence.DEFAULT_BODY)
  np.testing.assert_allclose(default.hand, confidence.DEFAULT_HAND)
  with pytest.raises(ValueError, match=r"config.data.confidence: unknown key\(s\) \['bodyy'\]"):
    confidence.from_config({'bodyy': 0.1}, 'config.data.confidence')
  with pytest.raises(ValueError, match="unknown joint 'RHand'"):
    confidence.from_config({'body_joints': {'RHand': 0.1}})
  with pytest.raises(ValueError, match=r'hand_joints.Wrist must be in \[0, 1\], got 1.5'):
    confidence.from_config({'hand_joints': {'Wrist': 1.5}})
  with pytest.raises(ValueError, match='body must be in'):
    confidence.from_config({'body': float('nan')})


def _hand_at(center, conf):
  rng = np.random.default_rng(0)
  hand = np.zeros((21, 3))
  hand[:, :2] = np.asarray(center) + rng.uniform(-8, 8, (21, 2))
  hand[:, 2] = conf
  return hand


def test_weak_hand_file_falls_back_to_the_forearm_box(tmp_path):
  # A real failure: all 21 hand points at 0.17 or below, drawn far from the arm.
  pose = crowds.person((300.0, 200.0), 150.0, 0.8)
  pose[skeleton.RELBOW, :2] = (250.0, 260.0)
  pose[skeleton.RWRIST, :2] = (250.0, 200.0)  # forearm pointing straight up
  weak = _hand_at((500.0, 500.0), np.linspace(0.05, 0.17, 21))
  path = tmp_path / openpose.frame_filename('weak', 0)
  openpose.write_frame(path, pose, hand_right=weak, hand_left=_hand_at((350.0, 120.0), 0.6))
  body, left, right = openpose.read_frame(path)
  assert not right.any() and left.any()  # every weak point is missing; the good hand stays
  box = focus.hand_box(right, body, 'right', 2.0, 1000.0)
  assert not bool(box.from_keypoints) and bool(box.valid)
  # The forearm rule: wrist + (wrist - elbow) / 3 = (250, 180).
  np.testing.assert_allclose(np.asarray(box.center), (250.0, 180.0), atol=1e-4)
  raw = openpose.read_frame(path, thresholds=None)[2]
  assert bool(focus.hand_box(raw, body, 'right', 2.0, 1000.0).from_keypoints)  # the old way
  strict_hand = openpose.read_frame(path, thresholds=confidence.Thresholds(hand=0.7))[1]
  assert not strict_hand.any()


def test_a_weak_joint_is_missing_in_filtering_features_and_the_fit(tmp_path):
  rng = np.random.default_rng(1)
  t, weak_frame = 9, 4
  clip = np.stack([crowds.person((400.0 + i, 200.0), 150.0, 0.8, rng, 0.5) for i in range(t)])
  clip[weak_frame, skeleton.RELBOW] = (700.0, 650.0, 0.04)  # a wild, weak guess
  for i in range(t):
    openpose.write_frame(tmp_path / openpose.frame_filename('c', i), clip[i])
  seq = openpose.read_sequence(tmp_path)
  assert seq.present.all()
  missing = clip.astype(np.float32).copy()
  missing[weak_frame, skeleton.RELBOW] = 0.0
  np.testing.assert_array_equal(seq.pose, missing)
  # Filtering: the gap is bridged from the neighbours, never pulled to (700, 650).
  np.testing.assert_array_equal(np.asarray(filtering.filter_sequence(seq.pose)),
                                np.asarray(filtering.filter_sequence(missing)))
  assert abs(
      float(filtering.filter_sequence(seq.pose)[weak_frame, skeleton.RELBOW, 0]) -
      clip[weak_frame - 1, skeleton.RELBOW, 0]) < 5
  # Features: the same as for a missing elbow.
  np.testing.assert_array_equal(np.asarray(features.upper_body_97(seq.pose[weak_frame])),
                                np.asarray(features.upper_body_97(missing[weak_frame])))
  assert not np.array_equal(np.asarray(features.upper_body_97(seq.pose[weak_frame])),
                            np.asarray(features.upper_body_97(clip[weak_frame])))
  # The 3D fit: weight 0.
  obs = normalize.observe(seq.pose[weak_frame])
  assert float(obs.weight[body.Keypoint.RELBOW]) == 0.0
  assert float(obs.weight[body.Keypoint.LELBOW]) > 0.0
  # The static crop rule needs more than the defaults: 0.8 > 0.5 keeps the arms.
  assert clip[0, skeleton.LWRIST, 2] > hands.ARM_CONFIDENCE_THRESHOLD
