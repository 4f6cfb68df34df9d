"""Frame-level inference: each rule of inference.frames on hand-computed frames."""

import math

import numpy as np
import pytest

from gesture_jax.inference import frame_predictor, frames
from tests.inference import fakes

H, W = 120, 160
FOCAL = 40.0  # With a 2 m wrist: side = 40 * 0.25 / 2 = 5 px.


def _ramp():
  y, x = np.mgrid[:H, :W]
  return np.stack([x, y * 2, (x * 7 + y * 3) % 256], -1).astype(np.uint8)


def _frames(n=1):
  return np.repeat(_ramp()[None], n, 0), np.full((n, H, W), 2.0, np.float32)


def test_forearm_down_is_none_without_the_classifier():
  calls = []
  predict = frame_predictor.make_frame_predictor(fakes.constant_classifier(3, calls=calls), None,
                                                 FOCAL)
  rgb, depth = _frames()
  # Left forearm points down (wrist below elbow), right one up.
  kp = fakes.pose(left=((100, 60), (100, 90)), right=((40, 90), (40, 60)))[None]
  out = predict(rgb, kp, depth)
  assert out.label.tolist() == [[9, 3]] and out.names.tolist() == [['None', 'L']]
  assert out.score.tolist() == [[1.0, 1.0]]
  assert not out.probs[0, 0].any() and out.probs[0, 1, 3] == 1.0
  assert calls == [2]  # one classifier run, on both crops of the frame
  # Both forearms down: the classifier does not run at all.
  calls.clear()
  down = fakes.pose(left=((100, 60), (100, 90)), right=((40, 60), (40, 61)))[None]
  out = predict(rgb, down, depth)
  assert out.names.tolist() == [['None', 'None']] and calls == []
  # A horizontal forearm is not "low": it is classified.
  flat = fakes.pose(left=((100, 60), (130, 60)), right=((40, 60), (40, 61)))[None]
  assert predict(rgb, flat, depth).label.tolist() == [[3, 9]]


def test_none_label_without_a_none_class():
  clf = fakes.constant_classifier(1, class_names=('a', 'b', 'c'))
  predict = frame_predictor.make_frame_predictor(clf, None, FOCAL)
  rgb, depth = _frames()
  out = predict(rgb, fakes.pose(left=((100, 60), (100, 90)))[None], depth)
  assert out.label.tolist() == [[frames.NONE, 1]] and out.names.tolist() == [['None', 'b']]


def test_missing_elbow_or_wrist():
  predict = frame_predictor.make_frame_predictor(fakes.constant_classifier(3), None, FOCAL)
  rgb, depth = _frames(3)
  kp = np.stack([fakes.pose(left=None), fakes.pose(), fakes.pose()])
  kp[1, 4] = np.nan  # right wrist NaN
  kp[2, 3, 2] = -1.0  # right elbow with negative confidence
  out = predict(rgb, kp, depth)
  assert out.label.tolist() == [[frames.MISSING, 3], [3, frames.MISSING], [3, frames.MISSING]]
  assert out.names[0, 0] == 'missing' and out.score[0, 0] == 0.0 and out.side[0, 0] == 0.0


def test_known_boxes_crop_the_expected_patches():
  predict = frame_predictor.make_frame_predictor(fakes.crop_echo_classifier(5), None, FOCAL)
  rgb, depth = _frames()
  # Right forearm straight up: centre = wrist + (wrist - elbow) / 3 = (50, 40), no rotation.
  # Left forearm pointing right: centre (130, 60), the image's +x becomes the crop's up.
  kp = fakes.pose(left=((90, 60), (120, 60)), right=((50, 80), (50, 50)))[None]
  out = predict(rgb, kp, depth)
  np.testing.assert_allclose(out.center[0], [[130, 60], [50, 40]], atol=1e-4)
  np.testing.assert_allclose(out.side[0], [5, 5], rtol=1e-6)
  np.testing.assert_allclose(out.angle[0], [0, -math.pi / 2], atol=1e-6)
  image = _ramp().astype(np.float32)
  np.testing.assert_allclose(out.probs[0, 1].reshape(5, 5, 3), image[38:43, 48:53], atol=1e-3)
  np.testing.assert_allclose(out.probs[0, 0].reshape(5, 5, 3), np.rot90(image[58:63, 128:133]),
                             atol=1e-3)


def test_wrist_depth_is_the_mean_of_the_valid_6x6_patch():
  predict = frame_predictor.make_frame_predictor(fakes.constant_classifier(3), None, FOCAL)
  rgb, _ = _frames()
  depth = np.ones((1, H, W), np.float32)
  # Right wrist at (50, 50): the patch is rows and columns 47..52.
  depth[0, 47:53, 47:53] = 2.0
  depth[0, 47, 47], depth[0, 48, 50], depth[0, 52, 52] = 0.0, np.nan, np.inf  # invalid
  depth[0, 50, 49] = 3.0
  depth[0, 46, 47:53] = depth[0, 53, 47:53] = 100.0  # just outside
  depth[0, 47:53, 46] = depth[0, 47:53, 53] = 100.0
  kp = fakes.pose(right=((50, 80), (50, 50)))[None]
  out = predict(rgb, kp, depth)
  want = (32 * 2.0 + 3.0) / 33
  np.testing.assert_allclose(out.wrist_depth[0, 1], want, rtol=1e-6)
  np.testing.assert_allclose(out.side[0, 1], FOCAL * 0.25 / want, rtol=1e-6)
  # No valid pixel at the wrist: no box size, no label.
  depth[0, 47:53, 47:53] = np.nan
  out = predict(rgb, kp, depth)
  assert out.label[0, 1] == frames.NO_DEPTH and out.names[0, 1] == 'no_depth'
  assert out.side[0, 1] == 0.0 and out.score[0, 1] == 0.0


def test_depth_from_the_estimators_without_a_depth_map():
  predict = frame_predictor.make_frame_predictor(fakes.constant_classifier(3),
                                                 fakes.constant_estimators(left=2.5, right=4.0),
                                                 FOCAL)
  rgb, _ = _frames(2)
  out = predict(rgb, np.stack([fakes.pose(), fakes.pose()]))
  np.testing.assert_allclose(out.wrist_depth, [[2.5, 4.0]] * 2)
  np.testing.assert_allclose(out.side, [[FOCAL * 0.25 / 2.5, FOCAL * 0.25 / 4.0]] * 2)
  assert out.label.tolist() == [[3, 3]] * 2
  no_estimators = frame_predictor.make_frame_predictor(fakes.constant_classifier(), None, FOCAL)
  with pytest.raises(ValueError, match='no depth map given and no depth estimators'):
    no_estimators(rgb, np.stack([fakes.pose(), fakes.pose()]))


def test_batches_equal_single_frames_and_empty_batches():
  predict = frame_predictor.make_frame_predictor(fakes.intensity_classifier(), None, FOCAL)
  rng = np.random.default_rng(0)
  n = 5
  rgb = (rng.integers(0, 10, (n, 1, 1, 1)) * 20 * np.ones((1, H, W, 3))).astype(np.uint8)
  kp = np.stack([
      fakes.pose(left=((100, 90), (100 + rng.uniform(-20, 20), 60)),
                 right=((40, 90), (40, 60 + rng.uniform(-10, 50)))) for _ in range(n)
  ])
  depth = rng.uniform(1.5, 3.0, (n, H, W)).astype(np.float32)
  out = predict(rgb, kp, depth)
  assert len(set(out.label[:, 0].tolist())) > 1  # frames with different labels
  for i in range(n):
    one = predict(rgb[i:i + 1], kp[i:i + 1], depth[i:i + 1])
    for field in frames.HandOutputs._fields:  # Floats: another program, ulp differences.
      a, b = getattr(one, field)[0], getattr(out, field)[i]
      if a.dtype.kind == 'f':
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6, err_msg=field)
      else:
        np.testing.assert_array_equal(a, b, field)
  empty = predict(rgb[:0], kp[:0], depth[:0])
  assert empty.label.shape == (0, 2) and empty.probs.shape == (0, 2, 10)
  assert empty.names.shape == (0, 2)
  with pytest.raises(ValueError, match='different batch sizes'):
    predict(rgb, kp[:2], depth)
