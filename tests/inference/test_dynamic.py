"""The dynamic-gesture predictor: whole sequences, one frame at a time, exported."""

import jax
import numpy as np
import pytest

from gesture_jax.inference import dynamic
from gesture_jax.models import cnn_lstm

T, POSE, EMB, CLASSES = 6, 129, 5, 4
NAMES = ('wave', 'push', 'swipe', 'stop')


def make(streams=cnn_lstm.STREAMS, use_mask=False, seed=0):
  """A tiny CNN-LSTM with random (not trained) weights and random normalization."""
  model = cnn_lstm.from_config(
      dict(streams=streams, pose_widths=(6,), hand_widths=(4,), lstm_widths=(5, 3), head_width=4,
           use_mask=use_mask), CLASSES, POSE, EMB)
  rng = np.random.default_rng(seed)
  example = {'mask': np.ones((1, T), bool)}
  for s in model.streams:
    example[s] = np.zeros((1, T, model.input_dim(s)), np.float32)
  variables = cnn_lstm.host_init(model, jax.random.key(seed), example)
  # Non-trivial running statistics, so that inference mode is tested.
  variables['batch_stats'] = jax.tree.map(
      lambda x: rng.uniform(0.5, 1.5, x.shape).astype(np.float32), variables['batch_stats'])
  consts = {
      'shift': {
          'pose': rng.normal(size=POSE).astype(np.float32),
          'emb_left': rng.normal(size=EMB).astype(np.float32)
      },
      'scale': {
          'pose': rng.uniform(0.5, 2, POSE).astype(np.float32),
          'emb_left': rng.uniform(0.5, 2, EMB).astype(np.float32)
      },
  }
  clf = dynamic.make_dynamic_classifier(model, variables, consts, NAMES, T, EMB)
  return model, variables, consts, clf


def data(n, seed=1):
  rng = np.random.default_rng(seed)
  pose = rng.normal(2.0, 3.0, (n, T, POSE)).astype(np.float32)
  left = rng.normal(1.0, 2.0, (n, T, EMB)).astype(np.float32)
  right = rng.normal(-1.0, 2.0, (n, T, EMB)).astype(np.float32)
  mask = np.ones((n, T), bool)
  mask[:, 0] = mask[:, -1] = False  # Symmetric padding of one step.
  return pose, left, right, mask


def by_hand(model, variables, consts, pose, left, right, mask):
  """Normalization written out in numpy, then the model's own apply."""
  x = {
      'pose': (pose - consts['shift']['pose']) / consts['scale']['pose'],
      'left': (left - consts['shift']['emb_left']) / consts['scale']['emb_left'], 'right': right
  }  # No statistics for the right hand: used as stored.
  x = {k: np.where(mask[..., None], v, 0.0) if k != 'right' else v for k, v in x.items()}
  x = {k: v for k, v in x.items() if k in model.streams}
  logits, _ = model.apply(variables, {**x, 'mask': mask}, train=False)
  return np.asarray(jax.nn.softmax(logits, -1))


def test_sequences_equal_normalization_and_model_by_hand():
  model, variables, consts, clf = make()
  pose, left, right, mask = data(5)
  labels, probs = clf(pose, left, right, mask)
  want = by_hand(model, variables, consts, pose, left, right, mask)
  np.testing.assert_allclose(probs, want, rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(labels, want.argmax(-1))
  assert labels.dtype == np.int32 and probs.shape == (5, CLASSES)
  # The padded steps' raw values do not matter (they are zeroed after normalizing).
  pose2 = pose.copy()
  pose2[:, 0] = 1e3
  np.testing.assert_allclose(clf(pose2, left, right, mask)[1], probs, rtol=1e-6)
  # A pure form for other jitted code: the same numbers.
  np.testing.assert_allclose(
      clf.jitted(clf.variables, pose, left, right, mask)[1], probs, rtol=1e-6)
  # Any N, and N = 0.
  assert clf(pose[:0], left[:0], right[:0], mask[:0])[1].shape == (0, CLASSES)
  np.testing.assert_allclose(
      clf(pose[:3], left[:3], right[:3], mask[:3])[1], probs[:3], rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize('use_mask', [False, True])
def test_streaming_equals_the_whole_sequence(use_mask):
  model, variables, consts, clf = make(use_mask=use_mask)
  pose, left, right, _ = data(2, seed=3)
  full = np.ones((2, T), bool)
  _, want = clf(pose, left, right, full)
  state = clf.init_state(batch=2)
  for t in range(T):
    state, probs_t = clf.step(state, pose[:, t], left[:, t], right[:, t])
  np.testing.assert_allclose(probs_t, want, rtol=1e-5, atol=1e-6)
  # Batch 1 with 1-d frames.
  state = clf.init_state()
  for t in range(T):
    state, p1 = clf.step(state, pose[0, t], left[0, t], right[0, t])
  np.testing.assert_allclose(p1[0], want[0], rtol=1e-5, atol=1e-6)
  if use_mask:  # A masked model ignores invalid frames: padded equals unpadded.
    state = clf.init_state(2)
    for t in range(T):
      state, _ = clf.step(state, pose[:, t], left[:, t], right[:, t])
      state, p_pad = clf.step(state, pose[:, t] * 0 + 7, left[:, t], right[:, t],
                              valid_t=np.zeros(2, bool))
    np.testing.assert_allclose(p_pad, want, rtol=1e-5, atol=1e-6)


def test_stream_subsets_and_bad_inputs():
  model, variables, consts, clf = make(streams=('pose',))
  pose, left, right, mask = data(3)
  _, probs = clf(pose, mask=mask)
  np.testing.assert_allclose(probs, by_hand(model, variables, consts, pose, left, right, mask),
                             rtol=1e-5, atol=1e-6)
  with pytest.raises(ValueError, match="no 'left' stream"):
    clf(pose, left, mask=mask)
  _, _, _, full = make()
  with pytest.raises(ValueError, match='right is required'):
    full(pose, left, None, mask)
  with pytest.raises(ValueError, match=r'pose must be .*\[N, 6, 129\], got shape \(3, 5, 129\)'):
    full(pose[:, :5], left, right, mask)
  bad = pose.copy()
  bad[0, 2, 7] = np.nan
  with pytest.raises(ValueError, match='pose holds NaN'):
    full(bad, left, right, mask)
  with pytest.raises(ValueError, match=r'mask must be \[N, T\] = \[3, 6\]'):
    full(pose, left, right, mask[:, :4])
  with pytest.raises(ValueError, match='state was made for 1'):
    full.step(full.init_state(1), pose[:2, 0], left[:2, 0], right[:2, 0])


def test_exported_dynamic_equals_in_process(tmp_path):
  from gesture_jax.inference import export
  from tests.inference import fakes
  _, _, _, clf = make()
  pose, left, right, mask = data(3, seed=5)
  path = str(tmp_path / 'g.gjx')
  manifest = export.write_export(path, fakes.constant_classifier(), None, focal_px=500.0,
                                 platforms=('cpu',), dynamic=clf)
  assert {'dynamic', 'dynamic_step'} <= set(manifest['functions'])
  assert manifest['dynamic']['class_names'] == list(NAMES)
  loaded = export.load_exported(path).dynamic
  assert loaded.class_names == NAMES and loaded.streams == cnn_lstm.STREAMS
  # Symbolic batch: any N through the same program.
  for n in (1, 3):
    np.testing.assert_allclose(
        loaded(pose[:n], left[:n], right[:n], mask[:n])[1],
        clf(pose[:n], left[:n], right[:n], mask[:n])[1], rtol=1e-5, atol=1e-6)
  state_a, state_b = loaded.init_state(3), clf.init_state(3)
  for t in range(T):
    state_a, pa = loaded.step(state_a, pose[:, t], left[:, t], right[:, t])
    state_b, pb = clf.step(state_b, pose[:, t], left[:, t], right[:, t])
  np.testing.assert_allclose(pa, pb, rtol=1e-5, atol=1e-6)


def test_mirror_averaged_classifier_is_equivariant_streams_and_exports(tmp_path):
  """A model with mirror_labels on mirror-symmetric statistics (`mirrored_stats`):
  the mirrored video gets the permuted probabilities; streaming and the
  exported functions agree with the whole-sequence form (state widths doubled)."""
  from gesture_jax.data import sequences
  from gesture_jax.inference import export
  from gesture_jax.pose import features
  from gesture_jax.data import dynamic_batches
  from tests.inference import fakes
  perm = (0, 1, 3, 2)  # swipe <-> stop
  model = cnn_lstm.from_config(
      dict(pose_widths=(6,), hand_widths=(4,), lstm_widths=(5, 3), head_width=4, use_mask=True,
           mirror_labels=perm), CLASSES, POSE, EMB)
  assert model.state_widths() == (10, 6)
  example = {'mask': np.ones((1, T), bool)}
  for s in model.streams:
    example[s] = np.zeros((1, T, model.input_dim(s)), np.float32)
  variables = cnn_lstm.host_init(model, jax.random.key(2), example)
  rng = np.random.default_rng(4)

  def stats(d):
    lo = rng.normal(size=d).astype(np.float32)
    return sequences.FeatureStats(mean=rng.normal(size=d).astype(np.float32),
                                  std=rng.uniform(0.5, 2, d).astype(np.float32), min=lo, max=lo + 3,
                                  count=10)

  sym = dynamic_batches.mirrored_stats(
      {'pose': stats(POSE), 'emb_left': stats(EMB), 'emb_right': stats(EMB)})
  consts = {
      'shift': {k: v.mean for k, v in sym.items()}, 'scale': {k: v.std for k, v in sym.items()}
  }
  clf = dynamic.make_dynamic_classifier(model, variables, consts, NAMES, T, EMB)
  pose, left, right, mask = data(3, seed=6)
  _, probs = clf(pose, left, right, mask)
  _, mirrored = clf(np.asarray(features.mirror_dynamic_129(pose)), right, left, mask)
  np.testing.assert_allclose(mirrored, probs[:, list(perm)], rtol=1e-5, atol=1e-6)
  # Not the plain model's probabilities (the averaging is on).
  plain = cnn_lstm.from_config(
      dict(pose_widths=(6,), hand_widths=(4,), lstm_widths=(5, 3), head_width=4, use_mask=True),
      CLASSES, POSE, EMB)
  _, plain_probs = dynamic.make_dynamic_classifier(plain, variables, consts, NAMES, T,
                                                   EMB)(pose, left, right, mask)
  assert np.abs(plain_probs - probs).max() > 1e-3
  state = clf.init_state(3)
  assert [c.shape for c, _ in state] == [(3, 10), (3, 6)]
  for t in range(T):
    state, probs_t = clf.step(state, pose[:, t], left[:, t], right[:, t], mask[:, t])
  np.testing.assert_allclose(probs_t, probs, rtol=1e-5, atol=1e-6)
  path = str(tmp_path / 'm.gjx')
  export.write_export(path, fakes.constant_classifier(), None, focal_px=500.0, platforms=('cpu',),
                      dynamic=clf)
  loaded = export.load_exported(path).dynamic
  np.testing.assert_allclose(loaded(pose, left, right, mask)[1], probs, rtol=1e-5, atol=1e-6)
  state = loaded.init_state(3)
  for t in range(T):
    state, pt = loaded.step(state, pose[:, t], left[:, t], right[:, t], mask[:, t])
  np.testing.assert_allclose(pt, probs, rtol=1e-5, atol=1e-6)
