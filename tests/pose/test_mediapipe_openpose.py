"""Tests of pose.mediapipe_openpose: BlazePose -> BODY_25 conversion and the JSON round trip."""

import subprocess
import sys

import numpy as np
import pytest

from gesture_jax.pose import mediapipe_openpose as mo
from gesture_jax.pose import confidence, openpose, skeleton

W, H = 320, 240


def _landmarks():
  lm = np.zeros((33, 4))
  lm[:, 3] = 0.9
  lm[:, 0] = np.linspace(0.1, 0.9, 33)
  lm[:, 1] = np.linspace(0.2, 0.8, 33)
  return lm


def test_mapping_midpoints_and_zeroing():
  lm = _landmarks()
  lm[11, :2], lm[12, :2] = (0.6, 0.5), (0.4, 0.5)  # left / right shoulder
  lm[23, 3] = 0.3  # a weak left hip: MidHip and LHip missing
  lm[16, 0] = 1.2  # right wrist off the image
  lm[14, 3] = 0.5  # visibility exactly at the threshold is kept
  out = mo.landmarks_to_body25(lm, W, H)
  np.testing.assert_allclose(out[skeleton.NOSE], (lm[0, 0] * W, lm[0, 1] * H, 0.9), rtol=1e-6)
  np.testing.assert_allclose(out[skeleton.NECK], (160.0, 120.0, 0.9), rtol=1e-6)
  np.testing.assert_allclose(out[skeleton.RSHOULDER, :2], (128.0, 120.0), rtol=1e-6)
  np.testing.assert_allclose(out[skeleton.LSHOULDER, :2], (192.0, 120.0), rtol=1e-6)
  np.testing.assert_allclose(out[skeleton.RELBOW], (lm[14, 0] * W, lm[14, 1] * H, 0.5), rtol=1e-6)
  np.testing.assert_allclose(out[skeleton.LWRIST, :2], lm[15, :2] * (W, H), rtol=1e-6)
  np.testing.assert_array_equal(out[skeleton.RWRIST], 0)
  np.testing.assert_array_equal(out[skeleton.MIDHIP], 0)
  np.testing.assert_array_equal(out[skeleton.LHIP], 0)
  np.testing.assert_allclose(out[skeleton.RHIP, :2], lm[24, :2] * (W, H), rtol=1e-6)
  np.testing.assert_allclose(out[skeleton.REYE, :2], lm[5, :2] * (W, H), rtol=1e-6)
  np.testing.assert_allclose(out[skeleton.LEAR, :2], lm[7, :2] * (W, H), rtol=1e-6)
  np.testing.assert_array_equal(out[skeleton.LSMALLTOE], 0)  # no BlazePose landmark


def test_hand_conversion():
  hand = np.stack([np.linspace(0.1, 0.5, 21), np.linspace(0.3, 0.6, 21), np.zeros(21)], 1)
  hand[3, 1] = -0.1  # above the image
  out = mo.hand_to_openpose(hand, W, H, hand_confidence=0.8)
  np.testing.assert_allclose(out[0], (0.1 * W, 0.3 * H, 0.8), rtol=1e-6)
  np.testing.assert_array_equal(out[3], 0)
  np.testing.assert_array_equal(mo.hand_to_openpose(None, W, H), np.zeros((21, 3)))


def test_json_round_trip_through_openpose_reader(tmp_path):
  poses, lefts = [], []
  for t in range(3):
    lm = _landmarks()
    lm[:, 0] += 0.01 * t
    poses.append(mo.landmarks_to_body25(lm, W, H))
    hand = np.stack([np.linspace(0.2, 0.3, 21) + 0.01 * t, np.linspace(0.4, 0.5, 21)], 1)
    lefts.append(mo.hand_to_openpose(hand, W, H))
    mo.write_openpose_frame(str(tmp_path / mo.frame_filename('M_00001', t)), poses[-1], lefts[-1],
                            np.zeros((21, 3)))
  seq = openpose.read_sequence(tmp_path, thresholds=confidence.Thresholds(0, 0))
  np.testing.assert_array_equal(seq.frame_index, [0, 1, 2])
  np.testing.assert_allclose(seq.pose, np.stack(poses), rtol=1e-6)
  np.testing.assert_allclose(seq.hand_left, np.stack(lefts), rtol=1e-6)
  assert not seq.hand_right.any()


@pytest.mark.parametrize('module', ['mediapipe_openpose', 'mediapipe_worker'])
def test_module_has_no_heavy_imports(module):
  # Both run in the MediaPipe venv, where these are absent or would clash.
  code = (f'import sys, gesture_jax.pose.{module}; '
          'print(sorted(m for m in ("jax", "flax", "tensorflow", "cv2", "mediapipe", "orbax") '
          'if m in sys.modules))')
  out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
  assert out.stdout.strip() == '[]'


def test_resize_before_the_model_keeps_the_videos_pixels():
  assert mo.parse_size('1440x1080') == (1440, 1080)
  for bad in ('1440', '0x10', 'axb', '1x2x3'):
    with pytest.raises(ValueError, match='--resize'):
      mo.parse_size(bad)
  frame = np.zeros((240, 320, 3), np.uint8)
  frame[60:120, 80:160] = 255  # a box in the top-left quarter
  big = mo.model_frame(frame, (1440, 1080))
  assert big.shape == (1080, 1440, 3) and mo.model_frame(frame, None) is frame
  # The box's normalized position is the same in both, so landmarks that
  # MediaPipe reports normalized map back to the same video pixels.
  ys, xs = np.nonzero(big[..., 0] > 127)
  assert (xs.min() / 1440, ys.min() / 1080) == pytest.approx((80 / 320, 60 / 240), abs=2e-3)
  assert mo.landmarks_to_body25(_landmarks(), W, H)[0, 0] == pytest.approx(_landmarks()[0, 0] * W)
