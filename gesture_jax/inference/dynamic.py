"""The dynamic-gesture classifier of a run folder: whole sequences or one frame at a time.

    >>> from gesture_jax.inference import load_dynamic_classifier
    >>> classify = load_dynamic_classifier('checkpoints/dynamic')
    >>> labels, probs = classify(pose, left, right, mask)   # [N, 40, 129], [N, 40, 1024] x 2, [N, 40]
    >>> classify.class_names[labels[0]]
    >>> labels, probs = classify.jitted(classify.variables, pose, left, right, mask)  # pure form
    >>> state = classify.init_state()                       # online recognition, batch 1
    >>> state, probs_t = classify.step(state, pose_t, left_t, right_t)   # [129], [1024] x 2

Inputs are what ``gesture-jax prepare`` stores (``data.dynamic_records``):
per frame the 129-d pose vector and the static CNN's left / right hand
embeddings, and the validity mask of the symmetric zero padding. The run's
training-split normalization (saved in its checkpoint metadata,
``tasks.dynamic_gestures``) is applied inside the jitted functions, padded
steps set to 0 as in training, so the callers pass raw prepared features. A
model trained without a stream (the ablations: pose only, hands only) takes
None for it.

The streaming form advances the LSTM states by one frame per call: after
the frames of a sequence its probabilities equal the whole-sequence
classifier's on the same frames (unpadded; with a masked model, also
padded). Inputs are checked on the host (shapes, finite values); any N runs
through a few compiled programs (``batching.bucket_size``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import batching
from gesture_jax.inference import runs

# Sequences per padded chunk: 64 x 40 x (129 + 2 x 1024) float32 is ~22 MB.
CHUNK = 64
# Model stream -> the prepared record field (and normalization key) it reads.
STREAM_FIELDS = {'pose': 'pose', 'left': 'emb_left', 'right': 'emb_right'}


def _normalized(model, consts, arrays: Mapping, mask):
  """Applies the training normalization to the streams' features; masked steps -> 0."""
  out = {}
  for stream in model.streams:
    x = jnp.asarray(arrays[stream], jnp.float32)
    field = STREAM_FIELDS[stream]
    if field in consts['shift']:
      x = (x - consts['shift'][field]) / consts['scale'][field]
      if mask is not None:
        x = jnp.where(mask[..., None], x, 0.0)
    out[stream] = x
  return out


def classify(model, consts, variables, pose, left, right, mask):
  """Pure whole-sequence inference: raw features -> (labels int32 [N], probs float32 [N, C])."""
  from gesture_jax.models import cnn_lstm
  mask = jnp.asarray(mask, bool)
  x = _normalized(model, consts, {'pose': pose, 'left': left, 'right': right}, mask)
  return cnn_lstm.predict(model, variables, x.get('pose'), x.get('left'), x.get('right'), mask)


def step(model, consts, variables, state, pose_t, left_t, right_t, valid_t):
  """Pure one-frame step: (state, raw frame features [N, D]) -> (state, probs [N, C])."""
  from gesture_jax.models import cnn_lstm
  valid_t = jnp.asarray(valid_t, bool)
  x = _normalized(model, consts, {'pose': pose_t, 'left': left_t, 'right': right_t}, valid_t)
  state, logits = cnn_lstm.step(model, variables, state, x.get('pose'), x.get('left'),
                                x.get('right'), valid_t)
  return state, jax.nn.softmax(logits, axis=-1)


def _check(name: str, x, shape: tuple, what: str) -> np.ndarray:
  """A float32 host array of `shape` (None entries: any size), finite; errors name `name`."""
  a = np.asarray(x)
  if a.ndim != len(shape) or any(s is not None and a.shape[i] != s for i, s in enumerate(shape)):
    want = ', '.join('N' if s is None else str(s) for s in shape)
    raise ValueError(f'{name} must be {what} [{want}], got shape {a.shape}')
  if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
    raise ValueError(f'{name} must be numeric, got dtype {a.dtype}')
  a = a.astype(np.float32)
  if not np.all(np.isfinite(a)):
    raise ValueError(f'{name} holds NaN or inf ({int(np.sum(~np.isfinite(a)))} values); '
                     'prepared features are finite (missing joints are 0)')
  return a


@dataclasses.dataclass(frozen=True)
class DynamicClassifier:
  """Prepared 40-step sequences (or single frames) -> dynamic gesture labels.

  Attributes:
    class_names: the C label names, in logit order.
    streams: the model's input streams ('pose', 'left', 'right' or a subset).
    length: the sequence length it was trained on (40).
    pose_dim, embedding_dim: feature widths of the pose and hand streams.
    variables: the model variables (on device).
    jitted: ``(variables, pose, left, right, mask) -> (labels int32 [N],
      probs float32 [N, C])``, raw prepared features (None for a stream the
      model lacks), for other jitted code and ``jax.export``.
    step_jitted: ``(variables, state, pose_t, left_t, right_t, valid_t) ->
      (state, probs [N, C])``, one frame.
    state_widths: the LSTM state widths (for `init_state`).
  """
  class_names: tuple[str, ...]
  streams: tuple[str, ...]
  length: int
  pose_dim: int
  embedding_dim: int
  variables: Any
  jitted: Callable
  step_jitted: Callable
  state_widths: tuple[int, ...]

  @property
  def num_classes(self) -> int:
    return len(self.class_names)

  def _width(self, stream: str) -> int:
    return self.pose_dim if stream == 'pose' else self.embedding_dim

  def _streams_in(self, given: Mapping, lead: tuple) -> dict:
    out = {}
    for stream, value in given.items():
      if stream not in self.streams:
        if value is not None:
          raise ValueError(f'this model has no {stream!r} stream (streams {self.streams}); '
                           f'pass {stream}=None')
        out[stream] = None
        continue
      if value is None:
        raise ValueError(f'{stream} is required: the model reads streams {self.streams}')
      what = 'the 129-d pose vectors' if stream == 'pose' else f'the {stream} hand embeddings'
      out[stream] = _check(stream, value, lead + (self._width(stream),), what)
    return out

  def __call__(self, pose=None, left=None, right=None, mask=None):
    """Classifies prepared sequences.

    Args:
      pose: [N, T, pose_dim] raw 129-d pose vectors (None if the model has no
        pose stream); left, right: [N, T, embedding_dim] hand embeddings
        (None likewise). T is the training length (`length`).
      mask: [N, T] bool valid steps; None: every step valid.

    Returns:
      (labels int32 [N] indices into ``class_names``, probs float32 [N, C]).
    """
    x = self._streams_in({'pose': pose, 'left': left, 'right': right}, (None, self.length))
    n = next(len(v) for v in x.values() if v is not None)
    if any(v is not None and len(v) != n for v in x.values()):
      raise ValueError(f'pose, left and right must have the same N, got '
                       f'{ {k: None if v is None else len(v) for k, v in x.items()} }')
    if mask is None:
      mask = np.ones((n, self.length), bool)
    mask = np.asarray(mask)
    if mask.shape != (n, self.length):
      raise ValueError(f'mask must be [N, T] = [{n}, {self.length}], got shape {mask.shape}')
    mask = mask.astype(bool)
    if n == 0:
      return np.zeros((0,), np.int32), np.zeros((0, self.num_classes), np.float32)
    names = [k for k in ('pose', 'left', 'right') if x[k] is not None]

    def run(*arrays):
      named = dict(zip(names + ['mask'], arrays))
      return self.jitted(self.variables, named.get('pose'), named.get('left'), named.get('right'),
                         named['mask'])

    return batching.map_padded(run, *[x[k] for k in names], mask, chunk=CHUNK)

  def init_state(self, batch: int = 1):
    """The streaming state before the first frame (zero LSTM states for `batch` streams)."""
    return tuple((jnp.zeros((batch, w), jnp.float32), jnp.zeros((batch, w), jnp.float32))
                 for w in self.state_widths)

  def step(self, state, pose_t=None, left_t=None, right_t=None, valid_t=None):
    """Advances the online recognizer by one frame.

    Args:
      state: `init_state(batch)` or the previous step's state.
      pose_t: [pose_dim] (batch 1) or [B, pose_dim] raw pose vector;
        left_t, right_t: [embedding_dim] or [B, embedding_dim]; None for a
        stream the model lacks.
      valid_t: [B] bool (default all True); a masked model keeps a False
        entry's state.

    Returns:
      (new state, probs float32 [B, C] of the frames so far), probs as numpy.
    """
    given = {'pose': pose_t, 'left': left_t, 'right': right_t}
    single = any(v is not None and np.ndim(v) == 1 for v in given.values())
    if single:
      given = {k: None if v is None else np.asarray(v)[None] for k, v in given.items()}
    x = self._streams_in(given, (None,))
    b = next(len(v) for v in x.values() if v is not None)
    if b != state[0][0].shape[0]:
      raise ValueError(f'the frame has batch {b} but the state was made for '
                       f'{state[0][0].shape[0]} (init_state(batch))')
    valid = np.ones((b,), bool) if valid_t is None else np.asarray(valid_t, bool).reshape(b)
    state, probs = self.step_jitted(self.variables, state, x['pose'], x['left'], x['right'], valid)
    return state, np.asarray(probs)


def make_dynamic_classifier(model, variables, consts: Mapping, class_names, length: int,
                            embedding_dim: int) -> DynamicClassifier:
  """A `DynamicClassifier` of a model, its variables and normalization constants.

  Args:
    model: a ``models.cnn_lstm.CNNLSTM``.
    variables: {'params', 'batch_stats'}.
    consts: {'shift': {field: [D]}, 'scale': {field: [D]}} (fields as in
      `STREAM_FIELDS`; a field without an entry is not normalized).
    class_names: the label names.
    length: the training sequence length.
    embedding_dim: the hand embeddings' width (0 for pose-only data).
  """
  consts = {
      k: {f: jnp.asarray(v, jnp.float32) for f, v in consts.get(k, {}).items()}
      for k in ('shift', 'scale')
  }
  return DynamicClassifier(class_names=tuple(str(c) for c in class_names), streams=tuple(
      model.streams), length=int(length), pose_dim=int(model.pose_dim),
                           embedding_dim=int(embedding_dim), variables=jax.device_put(variables),
                           jitted=jax.jit(functools.partial(classify, model, consts)),
                           step_jitted=jax.jit(functools.partial(step, model, consts)),
                           state_widths=model.state_widths())


def load_dynamic_classifier(run_dir: str, which: str = 'best') -> DynamicClassifier:
  """The classifier of a dynamic-gesture run folder (``gesture-jax train-dynamic`` / ``demo``).

  Args:
    run_dir: the run folder (its ``best/`` and ``checkpoints/`` orbax series;
      a curriculum run's main folder, not its ``pretrain_top<K>/``).
    which: 'best' (best validation checkpoint) or 'latest'.

  Raises:
    FileNotFoundError: no such folder / no checkpoint.
    ValueError: a damaged checkpoint, or one that is not a dynamic run or
      does not fit its model record (one line, naming the folder).
  """
  from gesture_jax.models import cnn_lstm
  variables, meta = runs.read_run(run_dir, which)
  record = meta.get('dynamic')
  if not isinstance(record, Mapping) or 'class_names' not in meta:
    raise ValueError(f'{run_dir}: checkpoint metadata lacks the dynamic-model record; '
                     'not a dynamic-gesture run')
  class_names = tuple(str(c) for c in meta['class_names'])
  try:
    model = cnn_lstm.from_config(record['model'], len(class_names), int(record['pose_dim']),
                                 int(record['embedding_dim']))
    length = int(record['length'])
    consts = record['normalization']
  except (KeyError, TypeError, ValueError) as e:
    raise ValueError(f'{run_dir}: bad dynamic-model record in the checkpoint metadata '
                     f'({type(e).__name__}: {e})') from None
  example = {'mask': jnp.zeros((1, length), bool)}
  for s in model.streams:
    example[s] = jnp.zeros((1, length, model.input_dim(s)), jnp.float32)
  expected = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), example))
  variables = runs.fit_to_model(run_dir, variables, expected)
  return make_dynamic_classifier(model, variables, consts, class_names, length,
                                 int(record['embedding_dim']))
