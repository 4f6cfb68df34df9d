"""Dynamic gestures from a stream (runtime.dynamic_stream) equal the preparation of the whole video."""

import jax
import numpy as np
import pytest

from gesture_jax import batching
from gesture_jax.data import dynamic_prepare
from gesture_jax.inference import dynamic
from gesture_jax.models import cnn_lstm
from gesture_jax.runtime import dynamic_stream

from tests.run_fixtures import FOCAL_PX

T, L, FPS, K = 30, 8, 20.0, 7
NAMES = ('wave', 'push', 'swipe')


def _classifier(embedding_dim, seed=0):
  model = cnn_lstm.from_config(
      dict(streams=cnn_lstm.STREAMS, pose_widths=(6,), hand_widths=(4,), lstm_widths=(5, 3),
           head_width=4, use_mask=False), len(NAMES), 129, embedding_dim)
  example = {'mask': np.ones((1, L), bool)}
  for s in model.streams:
    example[s] = np.zeros((1, L, model.input_dim(s)), np.float32)
  variables = cnn_lstm.host_init(model, jax.random.key(seed), example)
  rng = np.random.default_rng(seed)
  consts = {
      'shift': {'pose': rng.normal(size=129).astype(np.float32)},
      'scale': {'pose': rng.uniform(0.5, 2, 129).astype(np.float32)}
  }
  return dynamic.make_dynamic_classifier(model, variables, consts, NAMES, L, embedding_dim)


def _stream_inputs(seed=0):
  """T frames 160 x 120: arms moving, joints dropping out, depths with gaps."""
  rng = np.random.default_rng(seed)
  rgb = rng.integers(0, 256, (T, 120, 160, 3), dtype=np.uint8)
  base = rng.uniform([40, 30], [120, 90], (dynamic_stream.JOINTS, 2)).astype(np.float32)
  t = np.arange(T, dtype=np.float32)[:, None, None]
  xy = base[None] + 6.0 * np.sin(0.3 * t + rng.uniform(0, 6, (1, dynamic_stream.JOINTS, 1)))
  conf = rng.uniform(0.3, 1.0, (T, dynamic_stream.JOINTS, 1)).astype(np.float32)
  joints = np.concatenate([xy, conf], -1).astype(np.float32)
  joints[5:7, 7] = 0.0  # the left wrist drops out for two frames
  joints[12, 4] = np.nan  # a NaN right wrist
  joints[20:, 30:40] = 0.0  # part of the left hand lost for good
  depths = rng.uniform(1.2, 2.5, (T, 3)).astype(np.float32)
  depths[9, 1] = np.nan
  return rgb, joints, depths


def _prepared(joints, depths, rgb, embedder):
  """The preparation's rows of the whole video (dynamic_prepare.pose_part / embed_part)."""
  padded = batching.bucket_size(T, minimum=16)
  filtered = dynamic_prepare.filter_padded(batching.pad_to(joints, padded), T, K)
  pad = lambda d: batching.pad_to(d, padded, np.nan)
  x, (center, side, angle, valid) = dynamic_prepare.pose_and_boxes(filtered, T, pad(depths[:, 0]),
                                                                   pad(depths[:, 1]),
                                                                   pad(depths[:, 2]), FPS, FOCAL_PX,
                                                                   3.0)
  x, center, side, angle, valid = (np.asarray(a)[:T] for a in (x, center, side, angle, valid))
  emb, _ = embedder.jitted(embedder.variables, rgb, center, np.where(valid, side, 0.0), angle)
  return x, np.where(valid[..., None], np.asarray(emb), 0.0)


def test_stream_rows_and_windows_equal_the_preparation_of_the_whole_video(static_run):
  embedder = dynamic_prepare.load_embedder(static_run)
  clf = _classifier(embedder.embedding_dim)
  rgb, joints, depths = _stream_inputs()
  stream = dynamic_stream.DynamicStream(clf, embedder, fps=FPS, focal_px=FOCAL_PX, filter_window=K,
                                        every=3, min_prob=0.0)
  want_x, want_emb = _prepared(joints, depths, rgb, embedder)
  lag = (K - 1) // 2 + dynamic_stream.CONTEXT
  results = []
  for i in range(T):
    result = stream.push(rgb[i], joints[i], depths[i])
    rows = max(0, i + 1 - lag)
    assert stream.rows == rows  # row u comes out with frame u + 5
    if rows:
      pose, emb = stream.window()
      np.testing.assert_allclose(pose[-1], want_x[rows - 1], rtol=1e-5, atol=1e-5)
      np.testing.assert_allclose(emb[-1], want_emb[rows - 1], rtol=1e-4, atol=1e-5)
    if result is not None:
      results.append(result)
  assert [r.end for r in results] == list(range(L - 1, T - lag, 3))
  for r in results:
    window = slice(r.end - L + 1, r.end + 1)
    labels, probs = clf(want_x[None, window], want_emb[None, window, 0], want_emb[None, window, 1])
    np.testing.assert_allclose(r.probs, probs[0], rtol=1e-4, atol=1e-5)
    assert r.label == NAMES[labels[0]] and r.detected


def test_stream_checks_its_inputs(static_run):
  embedder = dynamic_prepare.load_embedder(static_run)
  clf = _classifier(embedder.embedding_dim)
  with pytest.raises(ValueError, match='needs the static run'):
    dynamic_stream.DynamicStream(clf, None, fps=FPS, focal_px=FOCAL_PX)
  with pytest.raises(ValueError, match='every'):
    dynamic_stream.DynamicStream(clf, embedder, fps=FPS, focal_px=FOCAL_PX, every=0)
  stream = dynamic_stream.DynamicStream(clf, embedder, fps=FPS, focal_px=FOCAL_PX)
  with pytest.raises(ValueError, match=r'\[67, 3\]'):
    stream.push(np.zeros((120, 160, 3), np.uint8), np.zeros((25, 3)), (1.0, 1.0, 1.0))


def test_gesture_node_feeds_the_stream_gated_depths_every_stride_frames(static_run):
  from gesture_jax.runtime import messages, nodes
  embedder = dynamic_prepare.load_embedder(static_run)
  clf = _classifier(embedder.embedding_dim)
  rgb, joints, _ = _stream_inputs(seed=2)
  rng = np.random.default_rng(3)
  joint_depth = rng.uniform(1.0, 3.0, (T, 25)).astype(np.float32)
  make = lambda: dynamic_stream.DynamicStream(clf, embedder, fps=FPS, focal_px=FOCAL_PX,
                                              filter_window=K, every=2, min_prob=0.0)
  node = nodes._DynamicLabels.__new__(nodes._DynamicLabels)  # without a run folder
  node.stream, node.stride, node.frames = make(), 2, 0
  node.kept = np.full(25, np.nan, np.float32)
  node._init_gates()
  reference, kept, got, want = make(), np.full(25, np.nan, np.float32), [], []
  for i in range(T):
    body = np.nan_to_num(joints[i, :25])
    skeleton = messages.SkeletonMessage(i, 0.0, body, joints[i, 25:46], joints[i, 46:],
                                        joint_depth[i])
    got.append(node.step(skeleton, messages.FrameMessage(i, 0.0, rgb[i])))
    # By hand: depths kept unless confidence > 0.5; every 2nd frame into the stream.
    kept = np.where((body[:, 2] > 0.5) & np.isfinite(joint_depth[i]), joint_depth[i], kept)
    if i % 2 == 0:
      frame_joints = np.concatenate([body, joints[i, 25:46], joints[i, 46:]])
      want.append(reference.push(rgb[i], frame_joints, (kept[1], kept[7], kept[4])))
    else:
      want.append(None)
  assert [g is None for g in got] == [w is None for w in want]
  assert sum(g is not None for g in got) >= 2
  for g, w in zip(got, want):
    if w is not None:
      assert g.end == w.end and g.label == w.label
      np.testing.assert_allclose(g.probs, w.probs, rtol=1e-5, atol=1e-6)
