"""dynamic_batches: mirroring, replay speed and statistics against slow references."""

import jax
import numpy as np

from gesture_jax.data import dynamic_batches
from gesture_jax.data import dynamic_records as dr
from gesture_jax.data import sequences
from gesture_jax.pose import features

EMB = 8


def test_mirror_batch_mirrors_pose_swaps_hands_and_labels():
  rng = np.random.default_rng(3)
  batch = {
      'pose': rng.normal(size=(4, 40, dr.POSE_DIM)).astype(np.float32),
      'emb_left': rng.normal(size=(4, 40, EMB)).astype(np.float32),
      'emb_right': rng.normal(size=(4, 40, EMB)).astype(np.float32), 'mask': np.ones(
          (4, 40), bool), 'label': np.array([0, 1, 2, 1], np.int32)
  }
  mirror_label = np.array([0, 2, 1], np.int32)
  flip = np.array([True, True, False, True])
  out = jax.jit(dynamic_batches.mirror_batch)(batch, flip, mirror_label)
  np.testing.assert_array_equal(out['label'], [0, 2, 2, 2])
  for i in (0, 1, 3):  # Mirrored rows: pose by the feature map, hands swapped.
    np.testing.assert_allclose(out['pose'][i], features.mirror_dynamic_129(batch['pose'][i]))
    np.testing.assert_array_equal(out['emb_left'][i], batch['emb_right'][i])
    np.testing.assert_array_equal(out['emb_right'][i], batch['emb_left'][i])
  for k in ('pose', 'emb_left', 'emb_right'):  # The row not flipped is untouched.
    np.testing.assert_array_equal(out[k][2], batch[k][2])
  # A label without a mirror image (-1) is never flipped.
  kept = jax.jit(dynamic_batches.mirror_batch)(batch, np.ones(4, bool),
                                               np.array([0, -1, 1], np.int32))
  np.testing.assert_array_equal(kept['label'], [0, 1, 1, 1])
  np.testing.assert_array_equal(kept['pose'][1], batch['pose'][1])
  # In training the preprocess flips about mirror_prob of the videos; never in evaluation.
  consts = {'shift': {}, 'scale': {}, 'mirror_label': mirror_label}
  pre = jax.jit(dynamic_batches.make_preprocess(('pose', 'left', 'right'), mirror_prob=0.5),
                static_argnums=3)
  big = {k: np.repeat(v, 64, axis=0) for k, v in batch.items()}
  inputs, labels = pre(jax.random.key(0), big, consts, True)
  flipped = np.any(np.asarray(inputs['left']) != big['emb_left'], axis=(1, 2))
  assert 0.35 < flipped.mean() < 0.65
  np.testing.assert_array_equal(np.asarray(labels)[flipped], mirror_label[big['label'][flipped]])
  inputs, labels = pre(None, big, consts, False)
  np.testing.assert_array_equal(inputs['left'], big['emb_left'])


def _warp_reference(x, mask, rate):
  """`time_warp_batch` of one [T, D] record, by a slow loop over the steps."""
  steps = len(mask)
  idx = np.flatnonzero(mask)
  out, valid = np.zeros_like(x), np.zeros(steps, bool)
  if not len(idx):
    return out, valid
  first, n = idx[0], len(idx)
  n_out = min(steps, max(1, int(np.floor(n / rate + 1e-4))))
  start = (steps - n_out) // 2
  for j in range(start, start + n_out):
    t = first + (n - 1) / 2 + (j - start - (n_out - 1) / 2) * rate
    t = min(max(t, first), first + n - 1)
    lo = int(np.floor(t))
    hi = min(lo + 1, first + n - 1)
    out[j] = x[lo] * (1 - (t - lo)) + x[hi] * (t - lo)
    valid[j] = True
  return out, valid


def test_time_warp_matches_a_slow_loop_and_scales_the_motion_features():
  rng = np.random.default_rng(5)
  n, steps = 6, 40
  mask = np.zeros((n, steps), bool)
  for i, (a, b) in enumerate([(0, 40), (0, 40), (5, 35), (10, 31), (0, 40), (0, 0)]):
    mask[i, a:b] = True
  batch = {
      'pose': rng.normal(size=(n, steps, dr.POSE_DIM)).astype(np.float32),
      'emb_left': rng.normal(size=(n, steps, EMB)).astype(np.float32),
      'emb_right': rng.normal(size=(n, steps, EMB)).astype(np.float32), 'mask': mask,
      'label': np.arange(n, dtype=np.int32)
  }
  rates = np.array([1.0, 2.0, 0.5, 1.3, 0.8, 1.5], np.float32)
  out = jax.jit(dynamic_batches.time_warp_batch)(batch, rates)
  power = np.array(
      [{'vel': 1, 'acc': 2}.get(name.split(':')[0], 0) for name in features.DYNAMIC_129_NAMES])
  assert power.sum() == 16 * 1 + 16 * 2
  for i in range(n):
    for field in ('pose', 'emb_left', 'emb_right'):
      want, valid = _warp_reference(batch[field][i], mask[i], rates[i])
      if field == 'pose':
        want = want * rates[i]**power
      np.testing.assert_allclose(out[field][i], want, rtol=1e-5, atol=1e-5, err_msg=f'{field} {i}')
      np.testing.assert_array_equal(out['mask'][i], valid)
  # Hand-computed: rate 1 is the identity; rate 2 on 40 steps leaves 20,
  # centred (steps 10..29), each the mean of a source pair (0.5, 2.5, ...).
  np.testing.assert_array_equal(out['pose'][0], batch['pose'][0])
  ramp = dict(
      batch, pose=np.broadcast_to(
          np.arange(steps, dtype=np.float32)[None, :, None], (n, steps, dr.POSE_DIM)).copy())
  r2 = dynamic_batches.time_warp_batch(ramp, np.full(n, 2.0, np.float32))
  np.testing.assert_array_equal(np.flatnonzero(r2['mask'][0]), np.arange(10, 30))
  np.testing.assert_allclose(r2['pose'][0, 10:30, 0], 0.5 + 2 * np.arange(20))
  assert out['mask'][5].sum() == 0 and np.all(out['pose'][5] == 0)  # Empty stays empty.
  assert out['label'] is batch['label'] or np.array_equal(out['label'], batch['label'])


def test_time_warp_of_features_is_the_features_of_the_faster_motion():
  # The 129-d vectors of a smooth motion at 10 fps, replayed at rate 2,
  # against the vectors of the same motion performed twice as fast.
  steps, fps = 40, 10.0
  t = np.arange(steps, dtype=np.float32)
  base = np.zeros((steps, 8, 3), np.float32)
  for k in range(8):
    base[:, k, 0] = 100 + 20 * k + 15 * np.sin(0.06 * t + k)
    base[:, k, 1] = 200 + 10 * k + 12 * np.cos(0.05 * t + 2 * k)
  base[..., 2] = 1.0
  fast = np.zeros_like(base)
  fast[..., 2] = 1.0
  for k in range(8):  # Twice as fast, about the clip's centre (t = 19.5).
    tt = 19.5 + 2 * (t - 19.5)
    fast[:, k, 0] = 100 + 20 * k + 15 * np.sin(0.06 * tt + k)
    fast[:, k, 1] = 200 + 10 * k + 12 * np.cos(0.05 * tt + 2 * k)
  x = np.asarray(features.dynamic_129(base, fps))[None]
  want = np.asarray(features.dynamic_129(fast, fps))[10:30]
  got = dynamic_batches.time_warp_batch({'pose': x, 'mask': np.ones((1, steps), bool)},
                                        np.array([2.0]))
  got = np.asarray(got['pose'][0, 10:30])
  vel = [i for i, n in enumerate(features.DYNAMIC_129_NAMES) if n.startswith('vel:')]
  pos = [i for i, n in enumerate(features.DYNAMIC_129_NAMES) if n.startswith('vec:')]
  assert pos and vel
  # Interpolating between frames: positions within 0.2 px, velocities within 3 %.
  np.testing.assert_allclose(got[2:-2][:, pos], want[2:-2][:, pos], atol=0.2)
  np.testing.assert_allclose(got[2:-2][:, vel], want[2:-2][:, vel], rtol=0.03, atol=2.0)
  # The records' speed changes: not the identity (the test fails without the scaling).
  assert np.abs(x[0, 10:30][2:-2][:, vel] - want[2:-2][:, vel]).max() > 20


def test_mirrored_stats_are_the_statistics_of_data_and_mirror_image():
  rng = np.random.default_rng(8)
  pose = rng.normal(size=(300, dr.POSE_DIM)).astype(np.float64) * rng.uniform(0.5, 3, dr.POSE_DIM)
  pose += rng.normal(size=dr.POSE_DIM) * 4
  left, right = rng.normal(1, 2, (300, EMB)), rng.normal(-1, 1, (300, EMB))
  stats = {
      'pose': sequences.fit_stats(pose), 'emb_left': sequences.fit_stats(left),
      'emb_right': sequences.fit_stats(right)
  }
  got = dynamic_batches.mirrored_stats(stats)
  # Reference: the statistics of the data stacked with its mirror image.
  both = np.concatenate([pose, np.asarray(features.mirror_dynamic_129(pose))])
  hands = np.concatenate([left, right])
  for field, x in (('pose', both), ('emb_left', hands), ('emb_right', hands)):
    np.testing.assert_allclose(got[field].mean, x.mean(0), rtol=1e-4, atol=1e-4, err_msg=field)
    np.testing.assert_allclose(got[field].std, x.std(0), rtol=1e-4, atol=1e-4, err_msg=field)
    np.testing.assert_allclose(got[field].min, x.min(0), rtol=1e-5, atol=1e-5, err_msg=field)
    np.testing.assert_allclose(got[field].max, x.max(0), rtol=1e-5, atol=1e-5, err_msg=field)
  # Mirroring then commutes with the normalization.
  z = lambda v: (v - got['pose'].mean) / got['pose'].std  # noqa: E731
  np.testing.assert_allclose(z(np.asarray(features.mirror_dynamic_129(pose))),
                             np.asarray(features.mirror_dynamic_129(z(pose))), atol=1e-4)
  assert not np.allclose(stats['pose'].mean, got['pose'].mean, atol=1e-2)
