"""The camera-loop step: 5-frame activation, confidence-gated joint depth, scan = loop."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.inference import frame_predictor, frames, streaming
from gesture_jax.pose import confidence, skeleton
from tests.inference import fakes

A, B, NONE_CLASS = 0, 1, 9
H, W = 60, 80
FOCAL = 40.0


def _activation(labels):
  """(count, fired, held) per frame of one hand's label sequence (the other hand missing)."""
  state = streaming.init_state()
  rows = []
  for label in labels:
    label = jnp.asarray([label, frames.MISSING], jnp.int32)
    count, fired, held = streaming.activation(state, label)
    state = state._replace(label=label, count=count)
    rows.append((int(count[0]), bool(fired[0]), bool(held[0])))
  return [list(col) for col in zip(*rows)]


def test_activation_after_five_equal_frames():
  count, fired, held = _activation([A, A, A, A, B, A, A, A, A, A, A])
  assert count == [1, 2, 3, 4, 1, 1, 2, 3, 4, 5, 6]
  assert fired == [False] * 9 + [True, False]  # once, when the run reaches 5
  assert held == [False] * 9 + [True, True]  # and held while it lasts
  assert _activation([A] * 5)[1] == [False] * 4 + [True]


@pytest.mark.parametrize('interruption', [NONE_CLASS, frames.NONE, frames.MISSING, frames.NO_DEPTH])
def test_none_and_missing_frames_restart_the_run(interruption):
  count, fired, _ = _activation([A, A, A, A, interruption, A, A, A, A, A])
  assert count == [1, 2, 3, 4, 1, 1, 2, 3, 4, 5]
  assert fired == [False] * 9 + [True]


def test_none_activates_but_missing_never_does():
  assert _activation([frames.NONE] * 5)[1][-1] is True
  assert _activation([NONE_CLASS] * 6)[1] == [False] * 4 + [True, False]
  for code in (frames.MISSING, frames.NO_DEPTH):
    count, fired, held = _activation([code] * 7)
    assert count == [1, 2, 3, 4, 5, 6, 7] and not any(fired) and not any(held)


def _predictor(estimators=None):
  return frame_predictor.make_frame_predictor(fakes.intensity_classifier(), estimators, FOCAL)


def _frame(k):
  """A uniform frame that the intensity classifier reads as class k."""
  return np.full((H, W, 3), 20 * k, np.uint8)


def test_labels_through_the_step():
  predict = _predictor()
  kp = fakes.pose(left=((30, 50), (30, 30)), right=((60, 30), (60, 50)))  # left up, right down
  depth = np.full((H, W), 2.0, np.float32)
  state = predict.init_state()
  got = []
  for k in [A, A, A, A, B, A, A, A, A, A, A]:
    state, out = predict.step(state, _frame(k), kp, depth)
    got.append((out.hands.names[0], out.hands.names[1], int(out.count[0]), bool(out.fired[0])))
  assert [g[0] for g in got] == ['A'] * 4 + ['F'] + ['A'] * 6
  assert [g[1] for g in got] == ['None'] * 11  # the lowered hand
  assert [g[3] for g in got] == [False] * 9 + [True, False]
  assert got[-1][2] == 6


def test_joint_depth_is_updated_only_above_confidence_one_half():
  predict = _predictor()
  state = predict.init_state()
  steps = [(0.4, 2.0, np.nan), (0.9, 2.0, 2.0), (0.4, 3.0, 2.0), (0.5, 3.0, 2.0), (0.6, 3.0, 3.0),
           (0.9, np.nan, 3.0)]  # (confidence, depth map, kept)
  for conf, measured, kept in steps:
    kp = fakes.pose(left=((30, 50), (30, 30)), right=None)
    kp[skeleton.LWRIST, 2] = conf
    state, out = predict.step(state, _frame(A), kp, np.full((H, W), measured, np.float32))
    np.testing.assert_allclose(out.joint_depth[skeleton.LWRIST], kept)
    np.testing.assert_allclose(out.hands.wrist_depth[0], kept)
    if np.isnan(kept):  # No depth yet: no box.
      assert out.hands.names[0] == 'no_depth'
    else:
      np.testing.assert_allclose(out.hands.side[0], FOCAL * 0.25 / kept, rtol=1e-6)
      assert out.hands.names[0] == 'A'
  assert np.isnan(out.joint_depth[skeleton.RWRIST])  # missing: never measured


def test_estimated_depth_goes_through_the_same_gate():
  predict = _predictor(fakes.constant_estimators(left=2.5, right=4.0))
  state = predict.init_state()
  kp = fakes.pose()
  kp[skeleton.RWRIST, 2] = 0.3
  state, out = predict.step(state, _frame(A), kp)
  np.testing.assert_allclose(out.hands.wrist_depth, [2.5, np.nan])
  np.testing.assert_allclose(out.joint_depth[skeleton.NECK], 3.0)


@pytest.mark.parametrize('with_depth_map', [True, False])
def test_scan_equals_the_frame_by_frame_loop(with_depth_map):
  predict = _predictor(None if with_depth_map else fakes.constant_estimators())
  rng = np.random.default_rng(0)
  t = 9
  labels = rng.choice([A, B], t, p=[0.8, 0.2])
  rgb = np.stack([_frame(k) for k in labels])
  kp = np.stack([
      fakes.pose(left=((30, 50), (30 + rng.uniform(-5, 5), 30)),
                 right=((60, 30), (60, 30 + rng.uniform(-10, 10))),
                 confidence=rng.uniform(0.3, 0.9)) for _ in range(t)
  ])
  depth = rng.uniform(1.5, 3.0, (t, H, W)).astype(np.float32) if with_depth_map else None
  state = predict.init_state()
  loop = []
  for i in range(t):
    state, out = predict.step(state, rgb[i], kp[i], None if depth is None else depth[i])
    loop.append(out)
  step_fn = functools.partial(predict.step_jitted, predict.variables)
  final, scanned = jax.jit(lambda s, r, k, d: streaming.scan(step_fn, s, r, k, d))(
      predict.init_state(), rgb, kp, depth)
  for i, out in enumerate(loop):
    got = jax.tree.map(lambda a: np.asarray(a)[i], scanned)
    for a, b in zip(jax.tree.leaves(out._replace(hands=out.hands._replace(names=None))),
                    jax.tree.leaves(got)):
      np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
  for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(final)):
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
  assert np.asarray(scanned.count).max() > 1


def test_step_takes_one_frame():
  predict = _predictor()
  with pytest.raises(ValueError, match='step takes one frame'):
    predict.step(predict.init_state(), np.zeros((1, H, W, 3), np.uint8), fakes.pose(),
                 np.ones((H, W), np.float32))


def test_confidence_thresholds_make_weak_arms_missing():
  depth = np.full((H, W), 2.0, np.float32)
  kp = fakes.pose(left=((30, 50), (30, 30)), right=((60, 50), (60, 30)))  # both arms up
  kp[skeleton.LWRIST, 2] = 0.04  # below the default body threshold (0.05)
  kp[skeleton.RWRIST, 2] = 0.4  # above it, below the training crops' 0.5
  out = _predictor()(_frame(A)[None], kp[None], depth[None])
  assert list(out.names[0]) == ['missing', 'A']
  strict = frame_predictor.make_frame_predictor(fakes.intensity_classifier(), None, FOCAL,
                                                arm_min_confidence=0.5)
  assert list(strict(_frame(A)[None], kp[None], depth[None]).names[0]) == ['missing', 'missing']
  state, step_out = strict.step(strict.init_state(), _frame(A), kp, depth)
  assert list(step_out.hands.names) == ['missing', 'missing']
  lenient = frame_predictor.make_frame_predictor(fakes.intensity_classifier(), None, FOCAL,
                                                 thresholds=confidence.Thresholds(body=0.0))
  assert list(lenient(_frame(A)[None], kp[None], depth[None]).names[0]) == ['A', 'A']
