"""Tests for gesture_jax.pose.filtering: rules (a)-(c) of thesis Fig. 4.2 and smoothing."""

import importlib.util
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.pose import filtering

_BENCH = pathlib.Path(__file__).resolve().parents[2] / 'benchmarks' / 'pose_features.py'
_spec = importlib.util.spec_from_file_location('pose_features_reference', _BENCH)
ref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ref)

_E = math.exp(-0.5)
W3 = np.array([_E, 1.0, _E]) / (1 + 2 * _E)  # K = 3, sigma = 1


def _frames(xs):
  """One joint per frame: x given, y = x + 0.5, confidence 0.9; None = missing."""
  out = np.zeros((len(xs), 1, 3), np.float32)
  for t, x in enumerate(xs):
    if x is not None:
      out[t, 0] = (x, x + 0.5, 0.9)
  return out


def _stream(xs, window=3):
  """Runs the streaming filter; returns windows' x [T, K], counters [T], outputs x [T]."""
  step = jax.jit(filtering.filter_step)
  state = filtering.init_filter(1, window=window)
  windows, counters, outs = [], [], []
  for frame in _frames(xs):
    state, out = step(state, frame)
    windows.append(np.asarray(state.window[:, 0, 0]))
    counters.append(int(state.counter[0]))
    outs.append(np.asarray(out[0]))
  return np.array(windows), counters, np.array(outs)


def test_gaussian_weights():
  np.testing.assert_allclose(filtering.gaussian_weights(3), W3, rtol=1e-6)
  w = np.asarray(filtering.gaussian_weights(7))
  assert w.shape == (7,) and abs(w.sum() - 1) < 1e-6 and w.argmax() == 3
  np.testing.assert_allclose(w, w[::-1], rtol=1e-6)
  np.testing.assert_allclose(w[2] / w[3], _E, rtol=1e-6)


# ---------------------------------------------------------------------------
# Fig. 4.2 cases, hand built (K = 3)
# ---------------------------------------------------------------------------


def test_fig42a_missing_value_copies_previous():
  windows, counters, outs = _stream([10, 20, None, None, 50])
  np.testing.assert_array_equal(
      windows, [[10, 10, 10], [10, 10, 20], [10, 20, 20], [20, 20, 20], [20, 20, 50]])
  assert counters == [0, 0, 1, 2, 0]  # a present value resets the counter
  expected = [10, W3 @ [10, 10, 20], W3 @ [10, 20, 20], 20, W3 @ [20, 20, 50]]
  np.testing.assert_allclose(outs[:, 0], expected, rtol=1e-6)
  np.testing.assert_allclose(outs[:, 1], np.array(expected) + 0.5, rtol=1e-6)
  np.testing.assert_allclose(outs[:, 2], 0.9, rtol=1e-6)  # the confidence is copied too


def test_fig42b_zeroes_window_after_k_copies():
  windows, counters, outs = _stream([10, None, None, None, None, None])
  np.testing.assert_array_equal(windows[:4], 10)  # K = 3 copies are allowed
  assert counters == [0, 1, 2, 3, 0, 0]
  np.testing.assert_array_equal(windows[4:], 0)  # the (K+1)-th missing frame clears
  np.testing.assert_allclose(outs[:4, 0], 10, rtol=1e-6)
  np.testing.assert_array_equal(outs[4:], 0)  # missing stays missing: (0, 0, 0)


def test_fig42c_present_after_missing_fills_window():
  windows, counters, outs = _stream([None, None, 30, 40])
  np.testing.assert_array_equal(windows, [[0, 0, 0], [0, 0, 0], [30, 30, 30], [30, 30, 40]])
  assert counters == [0, 0, 0, 0]
  np.testing.assert_array_equal(outs[:2], 0)
  np.testing.assert_allclose(outs[2:, 0], [30, W3 @ [30, 30, 40]], rtol=1e-6)


def test_counter_resets_on_present_value():
  # Runs of exactly K missing frames never clear the window ...
  windows, counters, _ = _stream([10, None, None, None, 20, None, None, None, 30])
  assert counters == [0, 1, 2, 3, 0, 1, 2, 3, 0]
  assert np.all(windows != 0)
  np.testing.assert_array_equal(windows[-1], [20, 20, 30])
  # ... one more does, and a missing value after a missing one keeps i = 0.
  _, counters, outs = _stream([10, None, None, None, None, None, 20])
  assert counters == [0, 1, 2, 3, 0, 0, 0]
  np.testing.assert_allclose(outs[-1, 0], 20, rtol=1e-6)  # rule (c) after the reset


def test_default_window_allows_seven_copies():
  state = filtering.init_filter(1)  # K = 7
  frames = _frames([10] + [None] * 8)
  step = jax.jit(filtering.filter_step)
  outs = []
  for frame in frames:
    state, out = step(state, frame)
    outs.append(float(out[0, 0]))
  np.testing.assert_allclose(outs[:8], 10, rtol=1e-6)
  assert outs[8] == 0


def test_offline_hand_built_sequence():
  # Frame 0 is back-filled by rule (c) at frame 1; frames 3-6 are missing, a
  # run of 4 > K = 3, so the window is cleared at step 6 (frame 5 zero); 70
  # then fills the window again; the end replicates the last entry.
  xs = [None, 10, 20, None, None, None, None, 70]
  out = np.asarray(filtering.filter_sequence(_frames(xs), window=3))
  expected_x = [10, W3 @ [10, 10, 20], W3 @ [10, 20, 20], 20, 20, 0, 70, 70]
  np.testing.assert_allclose(out[:, 0, 0], expected_x, rtol=1e-6)
  alive = np.array(expected_x) != 0
  np.testing.assert_allclose(out[:, 0, 1], np.where(alive,
                                                    np.array(expected_x) + 0.5, 0), rtol=1e-6)
  np.testing.assert_allclose(out[:, 0, 2], np.where(alive, 0.9, 0), rtol=1e-6)
  np.testing.assert_allclose(ref.reference_filter_sequence(_frames(xs), 3), out, rtol=1e-6)


def test_short_video_and_edges_replicated():
  # T = 2 < K = 7: frames a, b. The centre of the flushed window for frame 0 is
  # [a a a | a | b b b], for frame 1 [a a a | b | b b b].
  a, b = 100.0, 200.0
  x = _frames([a, b])
  w = np.asarray(filtering.gaussian_weights(7), np.float64)
  out = np.asarray(filtering.filter_sequence(x))
  np.testing.assert_allclose(out[:, 0, 0],
                             [a * w[:4].sum() + b * w[4:].sum(), a * w[:3].sum() + b * w[3:].sum()],
                             rtol=1e-6)
  # T = 1 gives back its frame; a missing single frame stays missing.
  np.testing.assert_allclose(filtering.filter_sequence(_frames([5.0])), _frames([5.0]), rtol=1e-6)
  np.testing.assert_array_equal(filtering.filter_sequence(_frames([None])), 0)


def test_empty_sequences():
  assert filtering.filter_sequence(np.zeros((0, 25, 3))).shape == (0, 25, 3)
  assert filtering.filter_sequence(np.zeros((4, 0, 21, 3))).shape == (4, 0, 21, 3)
  assert filtering.filter_sequence(np.zeros((0, 40, 25, 3))).shape == (0, 40, 25, 3)


def test_nan_and_negative_confidence_are_missing():
  x = _frames([10, 20, 30, 40, 50, 60])
  bad = x.copy()
  bad[2, 0] = (np.nan, 31.0, 0.9)
  bad[4, 0, 2] = -1.0  # a negative confidence
  expected = x.copy()
  expected[2] = 0
  expected[4] = 0
  out = np.asarray(filtering.filter_sequence(bad, window=3))
  assert np.all(np.isfinite(out))
  np.testing.assert_array_equal(out, np.asarray(filtering.filter_sequence(expected, window=3)))
  state = filtering.init_filter(1, window=3)
  step = jax.jit(filtering.filter_step)
  for frame in bad:
    state, o = step(state, frame)
    assert np.all(np.isfinite(o))


# ---------------------------------------------------------------------------
# Random sequences: streaming == offline == NumPy reference
# ---------------------------------------------------------------------------


def _random_video(rng, t_len, joints, dropout=0.3):
  xy = rng.uniform(50, 600, (1, joints, 2)) + np.cumsum(rng.normal(0, 4, (t_len, joints, 2)), 0)
  x = np.concatenate([xy, rng.uniform(0.1, 1, (t_len, joints, 1))], -1).astype(np.float32)
  drop = rng.random((t_len, joints)) < dropout
  for j in rng.choice(joints, joints // 3, replace=False):  # long gaps: rule (b)
    start = rng.integers(t_len - 10)
    drop[start:start + rng.integers(6, 11), j] = True
  x[drop] = 0
  return x


@pytest.mark.parametrize('joints', [25, 21])  # body and hand keypoints
def test_streaming_equals_offline(joints):
  rng = np.random.default_rng(joints)
  t_len, k = 30, 7
  x = _random_video(rng, t_len, joints)
  offline = np.asarray(filtering.filter_sequence(x, window=k))
  step = jax.jit(filtering.filter_step)
  state = filtering.init_filter(joints, window=k)
  emitted = []
  for frame in x:
    state, out = step(state, frame)
    emitted.append(np.asarray(out))
  half = (k - 1) // 2
  # Interior: streaming step t + half emits offline frame t.
  np.testing.assert_allclose(np.array(emitted[half:]), offline[:t_len - half], rtol=1e-5, atol=1e-3)
  # With the flushed tail the whole video agrees.
  tail = np.asarray(filtering.flush_filter(state))
  np.testing.assert_allclose(tail, offline[t_len - half:], rtol=1e-5, atol=1e-3)


def test_offline_matches_numpy_reference_batched():
  rng = np.random.default_rng(7)
  videos = np.stack([_random_video(rng, 24, 21) for _ in range(3)])
  videos[0, 5, 3] = (np.nan, 1.0, 0.5)
  videos[1, 9, 4, 2] = -0.5
  out = np.asarray(jax.jit(filtering.filter_sequence)(videos))
  expected = np.stack([ref.reference_filter_sequence(v, 7) for v in videos])
  np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-3)
  # Leading axes are just more videos, and vmap over videos gives the same.
  nested = np.asarray(filtering.filter_sequence(videos.reshape(3, 1, 24, 21, 3)))
  np.testing.assert_allclose(nested[:, 0], out, rtol=1e-6, atol=1e-4)
  np.testing.assert_allclose(jax.vmap(filtering.filter_sequence)(videos), out, rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize('window', [1, 3, 7])
def test_padded_videos_equal_each_video_filtered_alone(window):
  # Lengths 0, 1, shorter than the window, up to T_pad; a gap longer than K
  # (rule b) and a missing joint in a video's last frame (the flush rule).
  rng = np.random.default_rng(window)
  t_pad = 24
  lengths = np.array([24, 0, 1, 5, 13, 23])
  videos = np.stack([_random_video(rng, t_pad, 6) for _ in lengths])
  videos[4, 2:12, 1] = 0
  videos[5, 22, 3] = 0
  videos[3, 5:] = np.nan  # Past its length: ignored.
  out = np.asarray(filtering.filter_padded(videos, lengths, window=window))
  for v, t in enumerate(lengths):
    alone = np.asarray(filtering.filter_sequence(videos[v, :t], window=window))
    np.testing.assert_array_equal(out[v, :t], alone)
    np.testing.assert_array_equal(out[v, t:], 0)
  # One program for every mix of lengths of this shape.
  before = filtering._filter_padded._cache_size()
  filtering.filter_padded(videos, lengths[::-1], window=window)
  assert filtering._filter_padded._cache_size() == before
  with pytest.raises(ValueError, match=r'\[..., T, J, C>=2\]'):
    filtering.filter_padded(np.zeros((25, 3)), 3)
  with pytest.raises(ValueError, match=r'lengths must lie in 0..24'):
    filtering.filter_padded(videos, lengths + 1, window=window)


def test_bad_arguments():
  with pytest.raises(ValueError, match='odd'):
    filtering.init_filter(25, window=6)
  with pytest.raises(ValueError, match='odd'):
    filtering.filter_sequence(np.zeros((5, 25, 3)), window=0)
  with pytest.raises(ValueError, match='sigma'):
    filtering.filter_sequence(np.zeros((5, 25, 3)), sigma=0.0)
  with pytest.raises(ValueError, match=r'\[..., T, J, C>=2\]'):
    filtering.filter_sequence(np.zeros((25, 3)))
  with pytest.raises(ValueError, match='frame must be'):
    filtering.filter_step(filtering.init_filter(25), jnp.zeros((21, 3)))
