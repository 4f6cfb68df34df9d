"""Batches of prepared dynamic-gesture records on their way into the CNN-LSTM; pure, jit-able.

The records of ``gesture-jax prepare`` (`gesture_jax.data.dynamic_records`:
40 steps of the 129-d pose vector and the two hands' embeddings, with a
mask) are augmented and normalized inside the jitted training step:

    >>> from gesture_jax.data import dynamic_batches
    >>> batch = dynamic_batches.mirror_batch(batch, flip, mirror_label)   # left <-> right
    >>> batch = dynamic_batches.time_warp_batch(batch, rates)             # replay speed
    >>> stats = dynamic_batches.mirrored_stats(stats)   # statistics of the data and its mirror
    >>> preprocess = dynamic_batches.make_preprocess(('pose', 'left', 'right'), mirror_prob=0.5)
    >>> inputs, labels = preprocess(key, batch, consts, train=True)       # model inputs

The dynamic-gesture task (`gesture_jax.tasks.dynamic_gestures`) builds
``consts`` (normalization and the mirror label permutation) from the
training split and the class names.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax.models import cnn_lstm
from gesture_jax.pose import features

# Model input stream -> record field.
STREAM_FIELDS = {'pose': 'pose', 'left': 'emb_left', 'right': 'emb_right'}


def mirrored_stats(stats: Mapping) -> dict:
  """{field: FeatureStats} of the data pooled with its mirror image (an equal mix).

  The pose's mirror is `features.mirror_dynamic_129` (a signed permutation),
  the hands' is left <-> right. Mean and variance are the mixture's:
  ((m + m') / 2, (v + v') / 2 + ((m - m') / 2)**2); min and max its range.
  Fields without a mirror partner are returned as they are.
  """
  out = dict(stats)

  def arrays(st):
    return dataclasses.replace(
        st, **{k: np.asarray(getattr(st, k), np.float32) for k in ('mean', 'std', 'min', 'max')})

  def pooled(a, b):
    a, b = arrays(a), arrays(b)
    var = (a.std**2 + b.std**2) / 2.0 + ((a.mean - b.mean) / 2.0)**2
    return dataclasses.replace(a, mean=(a.mean + b.mean) / 2.0, std=np.sqrt(var),
                               min=np.minimum(a.min, b.min), max=np.maximum(a.max, b.max))

  if 'pose' in stats and len(stats['pose'].mean) == len(features.DYNAMIC_129_NAMES):
    st = arrays(stats['pose'])
    idx, sign = features.DYNAMIC_129_MIRROR, features.DYNAMIC_129_MIRROR_SIGN
    lo, hi = st.min[idx] * sign, st.max[idx] * sign
    image = dataclasses.replace(st, mean=st.mean[idx] * sign, std=st.std[idx],
                                min=np.minimum(lo, hi), max=np.maximum(lo, hi))
    out['pose'] = pooled(st, image)
  if 'emb_left' in stats and 'emb_right' in stats:
    out['emb_left'] = out['emb_right'] = pooled(stats['emb_left'], stats['emb_right'])
  return out


def mirror_batch(batch: Mapping, flip, mirror_label) -> dict:
  """The videos of `batch` where `flip` (bool [N]) mirrored left-right; pure, jit-able.

  The pose vectors go through `features.mirror_dynamic_129`, ``emb_left`` and
  ``emb_right`` swap (when present), labels become ``mirror_label[label]``.
  Rows whose label has no mirror image (``mirror_label`` -1) stay as they are.
  """
  labels = jnp.asarray(batch['label'], jnp.int32)
  target = jnp.asarray(mirror_label)[labels]
  flip = flip & (target >= 0)
  out = dict(batch, label=jnp.where(flip, target, labels))

  def pick(a, b):  # a where flipped, else b, rows broadcast over the trailing axes.
    return jnp.where(flip.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)

  pose = jnp.asarray(batch['pose'], jnp.float32)
  out['pose'] = pick(features.mirror_dynamic_129(pose), pose)
  if 'emb_left' in batch and 'emb_right' in batch:
    left, right = jnp.asarray(batch['emb_left']), jnp.asarray(batch['emb_right'])
    out['emb_left'], out['emb_right'] = pick(right, left), pick(left, right)
  return out


# Per 129-d component, its power of the playback rate: velocities scale with
# it, accelerations with its square, positions, lengths and angles not at all.
_RATE_POWER = np.array(
    [{'vel': 1, 'acc': 2}.get(n.split(':')[0], 0) for n in features.DYNAMIC_129_NAMES], np.float32)


def time_warp_batch(batch: Mapping, rates) -> dict:
  """The videos of `batch` replayed at `rates` (float [N] > 0); pure, jit-able.

  Each record's valid steps (``mask``; the first to the last of them) are
  resampled about their centre by linear interpolation: output step j reads
  the source at ``centre_in + (j - centre_out) * rate``. A rate r > 1
  (faster) leaves floor(n / r) valid steps, centred and zero-padded as
  `gesture_jax.data.sequences.symmetric_window` pads; r < 1 (slower) plays
  the middle n * r steps over min(T, n / r) steps. The ``pose`` velocities are multiplied by r
  and its accelerations by r**2 (`features.DYNAMIC_129_NAMES`); the hand
  embeddings are interpolated. Rate 1 returns the record unchanged; a record
  without valid steps stays empty.
  """
  mask = jnp.asarray(batch['mask']).astype(bool)
  steps = mask.shape[1]
  rates = jnp.asarray(rates, jnp.float32)
  fields = [f for f in STREAM_FIELDS.values() if f in batch]
  if 'pose' in batch and batch['pose'].shape[-1] != len(_RATE_POWER):
    raise ValueError(f'time_warp_batch: expected 129-d pose vectors, got {batch["pose"].shape}')

  def one(m, rate, *xs):
    n = jnp.sum(m).astype(jnp.float32)
    first = jnp.argmax(m).astype(jnp.float32)
    last = first + jnp.maximum(n - 1.0, 0.0)
    n_out = jnp.clip(jnp.floor(n / rate + 1e-4), jnp.minimum(n, 1.0), steps)
    start = jnp.floor((steps - n_out) / 2.0)
    j = jnp.arange(steps, dtype=jnp.float32)
    valid = (j >= start) & (j < start + n_out)
    t = jnp.clip(first + (n - 1.0) / 2.0 + (j - start - (n_out - 1.0) / 2.0) * rate, first, last)
    lo = jnp.floor(t).astype(jnp.int32)
    hi = jnp.minimum(lo + 1, last.astype(jnp.int32))
    w = (t - lo)[:, None]
    out = []
    for x in xs:
      x = jnp.asarray(x, jnp.float32)
      y = x[lo] * (1.0 - w) + x[hi] * w
      out.append(jnp.where(valid[:, None], y, 0.0))
    return valid, out

  valid, warped = jax.vmap(one)(mask, rates, *[batch[f] for f in fields])
  out = dict(batch, mask=valid.astype(jnp.asarray(batch['mask']).dtype))
  for f, x in zip(fields, warped):
    if f == 'pose':
      x = x * rates[:, None, None]**jnp.asarray(_RATE_POWER)
    out[f] = x.astype(jnp.asarray(batch[f]).dtype)
  return out


def make_preprocess(streams: Sequence[str], mirror_prob: float = 0.0, time_warp: float = 0.0):
  """(key, batch, consts, train) -> (model inputs, labels); pure, jit-able.

  In training, each video is mirrored (`mirror_batch`, ``consts['mirror_label']``)
  with probability `mirror_prob`, and replayed at a random speed
  (`time_warp_batch`, rates log-uniform in [1 / (1 + time_warp), 1 +
  time_warp]) when `time_warp` > 0. Then the streams' record fields become
  the model's inputs (``emb_left`` -> ``left``); fields in ``consts['shift']``
  are normalized, and their padded (masked) steps set to 0.
  """
  streams = tuple(streams)

  def preprocess(key, batch, consts, train):
    if train and mirror_prob > 0:
      flip = jax.random.bernoulli(key, mirror_prob, (len(batch['label']),))
      batch = mirror_batch(batch, flip, consts['mirror_label'])
    if train and time_warp > 0:
      span = np.log1p(time_warp)
      rates = jnp.exp(
          jax.random.uniform(jax.random.fold_in(key, 1), (len(batch['label']),), minval=-span,
                             maxval=span))
      batch = time_warp_batch(batch, rates)
    mask = jnp.asarray(batch['mask']).astype(bool)
    inputs = {cnn_lstm.MASK_KEY: mask}
    for stream in streams:
      field = STREAM_FIELDS[stream]
      x = jnp.asarray(batch[field], jnp.float32)
      if field in consts['shift']:
        x = (x - consts['shift'][field]) / consts['scale'][field]
        x = jnp.where(mask[..., None], x, 0.0)
      inputs[stream] = x
    return inputs, jnp.asarray(batch['label'], jnp.int32)

  return preprocess
