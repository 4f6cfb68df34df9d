"""What the predictors accept: dtypes, ranges, shapes, N = 0, batch buckets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.inference import depth as depth_lib
from gesture_jax.inference import inputs
from gesture_jax.inference import static as static_lib
from tests.inference import fakes


def _recording_classifier(shapes):
  """Probs = per-crop mean intensity in class 0 (else 1 - it); records the shapes it ran on."""

  def jitted(variables, images):
    shapes.append(images.shape)
    m = jnp.asarray(images, jnp.float32).mean(axis=(1, 2, 3)) / 255.0
    return (m > 0.5).astype(jnp.int32), jnp.stack([m, 1 - m], -1)

  return static_lib.StaticClassifier(('a', 'b'), 8, {}, jitted)


@pytest.mark.parametrize('images, error, match', [
    ([[[[0, 0, 0]]]], TypeError, 'must be a numpy or jax array'),
    (np.full((2, 8, 8, 3), 0.5,
             np.float32), ValueError, r'values look like \[0, 1\].*pass uint8 or \[0, 255\]'),
    (np.full((2, 8, 8, 3), 1000, np.int64), ValueError, r'must lie in \[0, 255\].*1000'),
    (np.full((2, 8, 8, 3), -1, np.int16), ValueError, r'must lie in \[0, 255\]'),
    (np.full((2, 8, 8, 3), np.nan, np.float32), ValueError, 'NaN or inf'),
    (np.zeros((2, 8, 8), np.uint8), ValueError, r'RGB images \[N, H, W, 3\]'),
    (np.zeros((2, 8, 8, 4), np.uint8), ValueError, r'RGB images \[N, H, W, 3\]'),
    (np.zeros((2, 8, 8, 3), bool), TypeError, 'dtype bool'),
    (np.zeros((2, 0, 8, 3), np.uint8), ValueError, 'images of size 0x8 are empty'),
])
def test_bad_crops_are_one_line_errors_before_the_model(images, error, match):
  shapes = []
  with pytest.raises(error, match=match) as e:
    _recording_classifier(shapes)(images)
  assert '\n' not in str(e.value) and shapes == []


def test_accepted_dtypes_give_the_same_labels():
  rng = np.random.default_rng(0)
  crops = rng.integers(0, 256, (5, 8, 8, 3)).astype(np.uint8)
  clf = _recording_classifier([])
  want = clf(crops)
  for x in (crops.astype(np.int64), crops.astype(np.float32), crops.astype(np.float64),
            jnp.asarray(crops)):
    got = clf(x)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_allclose(got[1], want[1], rtol=1e-6)
  # All-zero float crops are black, not "[0, 1]".
  assert clf(np.zeros((1, 8, 8, 3), np.float32))[0].tolist() == [0]


def test_empty_batches_do_not_call_the_models():

  def boom(*_):
    raise AssertionError('the model was called')

  clf = static_lib.StaticClassifier(tuple('abcd'), 8, {}, boom)
  labels, probs = clf(np.zeros((0, 8, 8, 3), np.uint8))
  assert labels.shape == (0,) and labels.dtype == np.int32 and probs.shape == (0, 4)
  est = depth_lib.DepthEstimators({}, boom, {})
  out = est(np.zeros((0, 25, 3), np.float32))
  assert len(out) == 3 and all(o.shape == (0,) and o.dtype == np.float32 for o in out)
  assert all(o.shape == (0,) for o in est(np.zeros((0, 8, 2), np.float32)))


def test_batches_are_padded_to_buckets_and_trimmed():
  shapes = []
  clf = _recording_classifier(shapes)
  rng = np.random.default_rng(1)
  crops = rng.integers(0, 256, (17, 8, 8, 3)).astype(np.uint8)
  labels, probs = clf(crops)
  assert [s[0] for s in shapes] == [24]  # bucket_size(17)
  m = crops.reshape(17, -1).mean(1) / 255.0
  np.testing.assert_allclose(probs[:, 0], m, rtol=1e-5)
  np.testing.assert_array_equal(labels, (m > 0.5).astype(np.int32))
  for n, bucket in ((1, 1), (3, 8), (9, 12)):
    shapes.clear()
    assert clf(crops[:n])[1].shape == (n, 2) and shapes[0][0] == bucket


def test_keypoints_are_normalized_to_body25_with_missing_zeroed():
  kp = np.zeros((2, 8, 2), np.float32)
  kp[0, 1] = (10, 20)
  kp[0, 4] = (np.nan, 5)
  kp[1, 7] = (30, 40)
  out = inputs.keypoint_batch(kp)
  assert out.shape == (2, 25, 3) and out.dtype == np.float32
  np.testing.assert_array_equal(out[0, 1], [10, 20, 1])  # (x, y) only: confidence 1
  np.testing.assert_array_equal(out[0, 4], [0, 0, 0])  # NaN -> missing
  np.testing.assert_array_equal(out[0, 0], [0, 0, 0])  # (0, 0) stays missing
  assert not out[:, 8:].any()
  neg = np.ones((1, 25, 3), np.float32)
  neg[0, 3, 2] = -1.0
  assert not inputs.keypoint_batch(neg)[0, 3].any()


@pytest.mark.parametrize('kp, error, match', [
    (np.zeros((3, 21, 3)), ValueError, r'\[N, 25 \| 8, 2 \| 3\]'),
    (np.zeros((25, 3)), ValueError, r'\[N, 25 \| 8, 2 \| 3\]'),
    ([[0.0, 0.0]], TypeError, 'numpy or jax array'),
    (np.zeros((1, 25, 3), complex), TypeError, 'float or integer'),
])
def test_bad_keypoints(kp, error, match):
  with pytest.raises(error, match=match):
    fakes.constant_estimators()(kp)


def test_depth_maps_must_be_float_metres_of_the_frames_size():
  shape = (2, 6, 8, 3)
  ok = inputs.depth_batch(np.full((2, 6, 8), 2.0), shape)
  assert ok.dtype == np.float32
  invalid = np.full((2, 6, 8), np.nan, np.float32)  # no measurement at all is fine
  assert np.isnan(inputs.depth_batch(invalid, shape)).all()
  with pytest.raises(TypeError, match=r'millimetres\? divide by 1000'):
    inputs.depth_batch(np.full((2, 6, 8), 2000, np.uint16), shape)
  with pytest.raises(ValueError, match=r'does not look like metres'):
    inputs.depth_batch(np.full((2, 6, 8), 2000.0, np.float32), shape)
  with pytest.raises(ValueError, match=r'\(2, 6, 8\) like the rgb frames, got shape \(2, 6, 7\)'):
    inputs.depth_batch(np.ones((2, 6, 7), np.float32), shape)


def test_jax_arrays_are_accepted():
  est = fakes.constant_estimators(left=2.0)
  kp = np.tile(fakes.pose()[None], (3, 1, 1))
  np.testing.assert_array_equal(est(jax.device_put(kp))[1], [2.0, 2.0, 2.0])
