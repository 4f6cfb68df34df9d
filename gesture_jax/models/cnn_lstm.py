"""The CNN-LSTM many-to-one classifier of dynamic gestures (thesis ch. 4.5.3, Fig. 4.7).

    >>> from gesture_jax.models import cnn_lstm
    >>> model = cnn_lstm.CNNLSTM(num_classes=249)            # the thesis sizes
    >>> inputs = {'pose': pose, 'left': left, 'right': right, 'mask': mask}
    >>> # pose [N, 40, 129], left / right [N, 40, 1024] hand embeddings, mask [N, 40] bool
    >>> variables = cnn_lstm.host_init(model, jax.random.key(0), inputs)
    >>> logits, aux = model.apply(variables, inputs)          # [N, 249]
    >>> labels, probs = jax.jit(functools.partial(cnn_lstm.predict, model))(
    ...     variables, pose, left, right, mask)
    >>> state = cnn_lstm.init_state(model, batch=1)            # online: one frame at a time
    >>> state, logits_t = cnn_lstm.step(model, variables, state, pose_t, left_t, right_t)

Per frame, each input stream (the 129-d augmented pose, the left and right
1024-d hand embeddings of the static CNN) goes through its own
time-distributed Dense -> BatchNorm -> ReLU -> Dropout layers (thesis: 0.85
dropout after the first; the author's published script: Dense(256) on the
pose, Dense(1024) on the hands). The streams are concatenated and fed to
stacked LSTMs (3 x 1024); the state after the last frame goes through the
head, ``fc`` Dense + ReLU and ``classifier`` Dense (softmax lives in the
loss). The curriculum of ch. 4.6.2 / 4.7 replaces the head (the softmax
layer and the FC layer before it) and unfreezes top-down in 4 phases:
`HEAD_PATTERN`, `HEAD_DONT_LOAD` and `phase_rules` are those rules.

Parameter tree (top-level names are the freezing blocks)::

    pose_dense0/{dense/kernel, dense/bias, batch_norm/{scale, bias}}   (+ batch_stats)
    left_dense0/..., right_dense0/..., [fusion_dense0/...]
    lstm0/{kernel [D, 4H], recurrent_kernel [H, 4H], bias [4H]}       (Keras layout)
    lstm1/..., lstm2/...
    fc/{kernel, bias}, classifier/{kernel, bias}

The LSTM is Keras's (gate order i, f, c, o; sigmoid and tanh; forget-gate
bias initialised to 1 as ``unit_forget_bias``), so Keras weights import
as they are. The input projection of all frames is one matmul before the
time loop; each step then does one [N, H] x [H, 4H] matmul.

Masking (``use_mask``): sequences are padded symmetrically (zeros before and
after the video, SPEC 5), so a masked step leaves the LSTM state unchanged
and the many-to-one output is the state after the last valid frame; the
BatchNorm statistics skip padded frames too. Without masking the padded
zeros are processed as frames, as the thesis did.

Mirror averaging (``mirror_labels``, a permutation of the classes): in
inference mode the model also classifies each sequence's left-right mirror
image (the 129-d pose vectors by `features.mirror_dynamic_129`, the hands
swapped) and averages the two log-probabilities, the mirror's read through
the permutation (e.g. swipe_left <-> swipe_right). The prediction is then
exactly mirror-equivariant, whatever the training left of a bias towards one
side. The pose must be standardized with mirror-symmetric statistics
(``tasks.dynamic_gestures`` symmetrizes them), so that mirroring commutes
with the normalization. Training is unchanged (the mirror augmentation
covers it); the streaming state holds both copies (`state_widths`).

`CNNLSTMEndToEnd` puts the hand CNN in the graph (rematerialized): hand crops
in, the same sequence model on the CNN's embeddings.

Why one module: like the flax examples' ``models.py``, the network and
everything that depends on its block names stay together: the freezing
rules and head keys (`phase_rules`, `HEAD_DONT_LOAD`), the jitted inference
forms (`predict`, the streaming `step` with `init_state`), host init and
the end-to-end variant all read the same module tree, and a rename in one
must be seen in the others.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import precision
from gesture_jax.pose import features as pose_features

STREAMS = ('pose', 'left', 'right')
POSE_DIM = 129  # ch. 4.4: the augmented pose vector.
EMBEDDING_DIM = 1024  # ch. 4.5.3: the static CNN's hand embedding.
MASK_KEY = 'mask'

# The replaced head (ch. 4.7: "the softmax layer ... plus the FC layer
# immediately preceding it"), as a '/'-joined parameter path regex.
HEAD_MODULES = ('fc', 'classifier')
HEAD_PATTERN = '(fc|classifier)/.*'
# merge_params' dont_load for the top-K -> all-classes head swap (variables paths).
HEAD_DONT_LOAD = ('params/(fc|classifier)/.*',)

# Keras defaults: Dense / LSTM kernels glorot_uniform, recurrent kernel
# orthogonal, BatchNormalization momentum 0.99 and epsilon 1e-3.
KERNEL_INIT = nn.initializers.glorot_uniform()
RECURRENT_INIT = nn.initializers.orthogonal()
BN_EPSILON = 1e-3

Carry = tuple[jax.Array, jax.Array]  # (c [N, H], h [N, H]), float32


def _blocks_rules(trainable: Sequence[str]) -> list[tuple[str, bool]]:
  """Two disjoint rules: parameters of the `trainable` blocks train, all others are frozen."""
  names = '|'.join(trainable)
  return [(f'({names})/.*', True), (f'(?!({names})/).*', False)]


def phase_rules(num_lstm_layers: int = 3) -> tuple[list[tuple[str, bool]], ...]:
  """The 4 unfreezing phases of ch. 4.7 as `gesture_jax.train.freeze` rules.

  (1) the new head only, (2) + the last LSTM ("network layers until the last
  LSTM block are unlocked"), (3) + all LSTMs, (4) everything. Within a
  phase the rules are disjoint: each parameter path fully matches exactly
  one rule, so their order does not matter.

  Args:
    num_lstm_layers: stacked LSTMs of the model (``len(model.lstm_widths)``).

  Returns:
    Four lists of (regex, trainable) rules.
  """
  if num_lstm_layers < 1:
    raise ValueError(f'phase_rules: num_lstm_layers must be >= 1, got {num_lstm_layers}')
  return (_blocks_rules(HEAD_MODULES),
          _blocks_rules(HEAD_MODULES + (f'lstm{num_lstm_layers - 1}',)),
          _blocks_rules(HEAD_MODULES + (r'lstm\d+',)), [('.*', True)])


PHASE_RULES = phase_rules(3)


def lstm_forget_bias_init(key, shape, dtype=jnp.float32):
  """Keras ``unit_forget_bias``: zeros, ones for the forget gate (the 2nd quarter)."""
  del key
  units = shape[0] // 4
  return jnp.zeros(shape, dtype).at[units:2 * units].set(1.0)


def lstm_cell(recurrent_kernel: jax.Array, carry: Carry, xw: jax.Array,
              valid: jax.Array | None = None) -> Carry:
  """One LSTM step (thesis eq. 4.10) from a precomputed input projection.

  Args:
    recurrent_kernel: [H, 4H] in the compute dtype, gates (i, f, c, o).
    carry: (c [N, H], h [N, H]) float32.
    xw: [N, 4H] input projection x_t @ kernel + bias.
    valid: optional bool [N]; where False the carry passes through unchanged.

  Returns:
    The new (c, h), float32.
  """
  c, h = carry
  z = xw.astype(jnp.float32) + jnp.dot(h.astype(recurrent_kernel.dtype), recurrent_kernel,
                                       preferred_element_type=jnp.float32)
  i, f, g, o = jnp.split(z, 4, axis=-1)
  c_new = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
  h_new = jax.nn.sigmoid(o) * jnp.tanh(c_new)
  if valid is not None:
    keep = valid[:, None]
    c_new, h_new = jnp.where(keep, c_new, c), jnp.where(keep, h_new, h)
  return c_new, h_new


class LSTM(nn.Module):
  """Keras-layout LSTM layer: ``kernel`` [D, 4H], ``recurrent_kernel`` [H, 4H], ``bias`` [4H].

  Attributes:
    features: H, the state width.
    in_features: D, the input width.
    dtype: compute dtype of the matmuls (state, gates and params stay float32).
    unroll: time steps per iteration of the scan loop.
  """
  features: int
  in_features: int
  dtype: Any = jnp.float32
  unroll: int = 1

  def setup(self):
    self.kernel = self.param('kernel', KERNEL_INIT, (self.in_features, 4 * self.features),
                             jnp.float32)
    self.recurrent_kernel = self.param('recurrent_kernel', RECURRENT_INIT,
                                       (self.features, 4 * self.features), jnp.float32)
    self.bias = self.param('bias', lstm_forget_bias_init, (4 * self.features,), jnp.float32)

  def project(self, x: jax.Array) -> jax.Array:
    """[..., D] -> [..., 4H] float32: the input half of every gate, for all frames at once."""
    return jnp.dot(x.astype(self.dtype), self.kernel.astype(self.dtype),
                   preferred_element_type=jnp.float32) + self.bias

  def initial_carry(self, batch: int) -> Carry:
    zeros = jnp.zeros((batch, self.features), jnp.float32)
    return zeros, zeros

  def __call__(self, x: jax.Array, valid: jax.Array | None = None) -> tuple[Carry, jax.Array]:
    """Runs the sequence from a zero state.

    Args:
      x: [N, T, D] inputs.
      valid: optional bool [N, T]; masked steps keep the carry (and output it).

    Returns:
      (final carry (c, h) [N, H] each, outputs h_t [N, T, H] float32).
    """
    xw = jnp.swapaxes(self.project(x), 0, 1)  # [T, N, 4H]: scan runs over the leading axis.
    u = self.recurrent_kernel.astype(self.dtype)

    def body(carry, frame):
      carry = lstm_cell(u, carry, *frame)
      return carry, carry[1]

    frames = (xw,) if valid is None else (xw, jnp.swapaxes(valid, 0, 1))
    carry, hs = jax.lax.scan(body, self.initial_carry(x.shape[0]), frames, unroll=self.unroll)
    return carry, jnp.swapaxes(hs, 0, 1)

  def step(self, carry: Carry, x: jax.Array, valid: jax.Array | None = None) -> Carry:
    """One frame: x [N, D], carry (c, h) [N, H] -> the new carry."""
    return lstm_cell(self.recurrent_kernel.astype(self.dtype), carry, self.project(x), valid)


class StreamLayer(nn.Module):
  """Time-distributed Dense -> BatchNorm -> ReLU -> Dropout on [..., D] (any leading axes).

  Attributes:
    features: Dense outputs.
    dropout_rate: dropout after the ReLU while training.
    batch_norm: BatchNorm between Dense and ReLU (Keras defaults: momentum
      0.99, epsilon 1e-3; statistics over every leading axis, i.e. batch and time).
    bn_momentum: BatchNorm running-average momentum.
    dtype: compute dtype of the Dense.
  """
  features: int
  dropout_rate: float = 0.0
  batch_norm: bool = True
  bn_momentum: float = 0.99
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, *, train: bool, use_running_average: bool, mask=None):
    """x: [..., D]; mask: optional bool [...] of entries that count in the batch statistics."""
    h = nn.Dense(self.features, dtype=self.dtype, kernel_init=KERNEL_INIT, name='dense')(x)
    h = h.astype(jnp.float32)
    if self.batch_norm:
      h = nn.BatchNorm(use_running_average=use_running_average, momentum=self.bn_momentum,
                       epsilon=BN_EPSILON,
                       name='batch_norm')(h, mask=None if mask is None else mask[..., None])
    h = nn.relu(h)
    return nn.Dropout(self.dropout_rate, deterministic=not train)(h)


class CNNLSTM(nn.Module):
  """The sequence model of Fig. 4.7 on precomputed hand embeddings and pose.

  Call it with a dict ``{'pose': [N, T, pose_dim], 'left': [N, T,
  embedding_dim], 'right': [N, T, embedding_dim], 'mask': [N, T] bool}``
  (streams not in ``streams`` may be absent; ``mask`` is optional).

  Attributes:
    num_classes: classifier outputs.
    streams: the input streams in the graph, a subset of ``STREAMS`` in that
      order (ablations: ``('pose',)``, ``('left', 'right')``); the others
      have no parameters.
    pose_dim: width of the pose vectors (129).
    embedding_dim: width of the hand embeddings (1024).
    pose_widths: time-distributed Dense widths of the pose stream (thesis
      script: (256,)); layers ``pose_dense0`` ...
    hand_widths: the same for each hand stream (thesis script: (1024,));
      ``left_dense0`` ..., ``right_dense0`` ...
    fusion_widths: time-distributed Dense layers after the concatenation,
      ``fusion_dense0`` ... (none by default).
    lstm_widths: state width of each stacked LSTM, ``lstm0`` ... (3 x 1024).
    head_width: width of the ``fc`` layer before the classifier.
    first_dropout: dropout after the first layer of each stream (thesis 0.85).
    dropout_rate: dropout after the other stream and fusion layers, each LSTM
      and ``fc``.
    batch_norm: BatchNorm in the stream and fusion layers.
    bn_momentum: their running-average momentum (Keras 0.99).
    use_mask: masked steps leave the LSTM state unchanged (off = the thesis).
    dtype: compute dtype of the matmuls (params, states and BatchNorm stay float32).
    unroll: LSTM time steps per scan iteration.
    mirror_labels: () (off), or for each class the class of its mirror image
      (a permutation that is its own inverse): inference averages the
      sequence's and its mirror image's log-probabilities (see the module
      docstring). Needs the 129-d pose and both hands or neither.
  """
  num_classes: int
  streams: tuple[str, ...] = STREAMS
  pose_dim: int = POSE_DIM
  embedding_dim: int = EMBEDDING_DIM
  pose_widths: tuple[int, ...] = (256,)
  hand_widths: tuple[int, ...] = (1024,)
  fusion_widths: tuple[int, ...] = ()
  lstm_widths: tuple[int, ...] = (1024, 1024, 1024)
  head_width: int = 1024
  first_dropout: float = 0.85
  dropout_rate: float = 0.5
  batch_norm: bool = True
  bn_momentum: float = 0.99
  use_mask: bool = False
  dtype: Any = jnp.float32
  unroll: int = 1
  mirror_labels: tuple[int, ...] = ()

  def setup(self):
    self._check_config()
    # Submodules are attributes named like their parameter blocks (flax names them so).
    width = 0
    for stream in self.streams:
      widths = (self.input_dim(stream),) + self.stream_widths(stream)
      for i, features in enumerate(widths[1:]):
        setattr(self, f'{stream}_dense{i}', self._stream_layer(features, i))
      width += widths[-1]
    for i, features in enumerate(self.fusion_widths):
      setattr(self, f'fusion_dense{i}', self._stream_layer(features, -1))
      width = features
    for i, features in enumerate(self.lstm_widths):
      setattr(self, f'lstm{i}', LSTM(features, width, self.dtype, self.unroll))
      width = features
    self.fc = nn.Dense(self.head_width, dtype=self.dtype, kernel_init=KERNEL_INIT)
    self.classifier = nn.Dense(self.num_classes, kernel_init=KERNEL_INIT)
    self.dropout = nn.Dropout(self.dropout_rate)

  # --------------------------------------------------------------------------
  # Configuration and input checks.
  # --------------------------------------------------------------------------

  def _check_config(self):
    streams = tuple(self.streams)
    if not streams or len(set(streams)) != len(streams) or set(streams) - set(STREAMS):
      raise ValueError(f'CNNLSTM: streams must be distinct names from {STREAMS}, got {streams}')
    if streams != tuple(s for s in STREAMS if s in streams):
      raise ValueError(f'CNNLSTM: streams must be in the order {STREAMS}, got {streams}')
    if not self.lstm_widths:
      raise ValueError('CNNLSTM: lstm_widths is empty; at least one LSTM is needed')
    widths = (tuple(self.pose_widths) + tuple(self.hand_widths) + tuple(self.fusion_widths) +
              tuple(self.lstm_widths) + (self.head_width, self.num_classes))
    if any(int(w) < 1 for w in widths):
      raise ValueError(f'CNNLSTM: every width and num_classes must be >= 1, got {widths}')
    if self.mirror_labels:
      perm = np.asarray(self.mirror_labels)
      if (perm.shape != (self.num_classes,) or perm.min() < 0 or perm.max() >= self.num_classes or
          np.any(perm[perm] != np.arange(self.num_classes))):
        raise ValueError(f'CNNLSTM: mirror_labels must map each of the {self.num_classes} '
                         f'classes to its mirror class (its own inverse), got {self.mirror_labels}')
      if self.pose_dim != len(pose_features.DYNAMIC_129_NAMES) and 'pose' in streams:
        raise ValueError(f'CNNLSTM: mirror_labels needs the 129-d pose vectors, got pose_dim '
                         f'{self.pose_dim}')
      if ('left' in streams) != ('right' in streams):
        raise ValueError(
            f'CNNLSTM: mirror_labels needs both hand streams or neither, got {streams}')

  def _stream_layer(self, features: int, index: int) -> StreamLayer:
    rate = self.first_dropout if index == 0 else self.dropout_rate
    return StreamLayer(int(features), rate, self.batch_norm, self.bn_momentum, self.dtype)

  def stream_widths(self, stream: str) -> tuple[int, ...]:
    """The time-distributed Dense widths of one stream."""
    return tuple(self.pose_widths if stream == 'pose' else self.hand_widths)

  def input_dim(self, stream: str) -> int:
    return self.pose_dim if stream == 'pose' else self.embedding_dim

  def block_names(self) -> frozenset[str]:
    """Top-level parameter blocks (the names `frozen` and the freezing rules use)."""
    names = {f'{s}_dense{i}' for s in self.streams for i in range(len(self.stream_widths(s)))}
    names |= {f'fusion_dense{i}' for i in range(len(self.fusion_widths))}
    names |= {f'lstm{i}' for i in range(len(self.lstm_widths))}
    return frozenset(names | set(HEAD_MODULES))

  def check_inputs(self, inputs: Mapping, time_axis: bool = True) -> tuple[dict, jax.Array | None]:
    """The active streams of `inputs` and the mask, or a ValueError naming the bad input.

    Args:
      inputs: mapping with the streams' arrays ([N, T, D], or [N, D] when not
        `time_axis`) and optionally ``mask`` ([N, T] or [N], bool or integer).
      time_axis: whether inputs are sequences (``__call__``) or one frame (``step``).

    Returns:
      ({stream: array}, mask as bool or None).
    """
    if not isinstance(inputs, Mapping):
      raise ValueError(f'CNNLSTM: inputs must be a dict with keys {self.streams} (+ '
                       f"'{MASK_KEY}'), got {type(inputs).__name__}")
    unknown = set(inputs) - set(STREAMS) - {MASK_KEY}
    if unknown:
      raise ValueError(f'CNNLSTM: unknown input keys {sorted(unknown)}; expected {STREAMS} '
                       f"and '{MASK_KEY}'")
    missing = [s for s in self.streams if inputs.get(s) is None]
    if missing:
      raise ValueError(f'CNNLSTM: missing input streams {missing} (model streams {self.streams})')
    lead = '[N, T, ' if time_axis else '[N, '
    arrays, batch = {}, None
    for stream in self.streams:
      x = inputs[stream]
      shape, dim = tuple(np.shape(x)), self.input_dim(stream)
      if len(shape) != (3 if time_axis else 2) or shape[-1] != dim:
        raise ValueError(f"CNNLSTM: input '{stream}' must be {lead}{dim}], got shape {shape}")
      if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"CNNLSTM: input '{stream}' must be float, got dtype {x.dtype}")
      if batch is None:
        batch = shape[:-1]
      elif shape[:-1] != batch:
        raise ValueError(f"CNNLSTM: input '{stream}' has leading shape {shape[:-1]}, but "
                         f"'{self.streams[0]}' has {batch}")
      arrays[stream] = x
    if time_axis and batch[1] == 0:
      raise ValueError(f'CNNLSTM: empty sequences (T = 0) in inputs of shape {batch}')
    mask = inputs.get(MASK_KEY)
    if mask is not None:
      if tuple(np.shape(mask)) != batch:
        raise ValueError(f"CNNLSTM: input '{MASK_KEY}' must have shape {batch} (the streams' "
                         f'leading axes), got {tuple(np.shape(mask))}')
      if not (mask.dtype == jnp.bool_ or jnp.issubdtype(mask.dtype, jnp.integer)):
        raise ValueError(f"CNNLSTM: input '{MASK_KEY}' must be bool (or 0/1 integers), got "
                         f'dtype {mask.dtype}')
      mask = jnp.asarray(mask).astype(bool)
    return arrays, mask

  def _check_frozen(self, frozen):
    unknown = set(frozen) - self.block_names()
    if unknown:
      raise ValueError(f'CNNLSTM: unknown block names in frozen: {sorted(unknown)}; blocks are '
                       f'{sorted(self.block_names())}')

  def state_widths(self) -> tuple[int, ...]:
    """Widths of the streaming (c, h) state per LSTM: doubled with mirror averaging."""
    copies = 2 if self.mirror_labels else 1
    return tuple(copies * int(w) for w in self.lstm_widths)

  def _with_mirror(self, arrays: Mapping, mask):
    """The streams (and mask) of N sequences followed by their N mirror images."""
    out = {}
    for stream, x in arrays.items():
      if stream == 'pose':
        m = pose_features.mirror_dynamic_129(x)
      else:
        m = arrays['right' if stream == 'left' else 'left']
      out[stream] = jnp.concatenate([x, m.astype(x.dtype)], axis=0)
    return out, None if mask is None else jnp.concatenate([mask, mask], axis=0)

  def _mirror_average(self, logits: jax.Array) -> jax.Array:
    """[2N, C] logits of sequences and mirrors -> [N, C] averaged log-probabilities."""
    n = logits.shape[0] // 2
    logp = jax.nn.log_softmax(logits, axis=-1)
    return 0.5 * (logp[:n] + logp[n:][:, jnp.asarray(self.mirror_labels)])

  # --------------------------------------------------------------------------
  # The forward pass, shared by the sequence and the one-frame forms.
  # --------------------------------------------------------------------------

  def frame_features(self, arrays: Mapping, train: bool = False, frozen=frozenset(),
                     mask=None) -> jax.Array:
    """Stream layers, concatenation and fusion layers: [..., D_s] each -> [..., F]."""
    parts = []
    for stream in self.streams:
      h = arrays[stream]
      for i in range(len(self.stream_widths(stream))):
        name = f'{stream}_dense{i}'
        h = getattr(self, name)(h, train=train, use_running_average=not train or name in frozen,
                                mask=mask)
      parts.append(h.astype(jnp.float32))
    h = jnp.concatenate(parts, axis=-1) if len(parts) > 1 else parts[0]
    for i in range(len(self.fusion_widths)):
      name = f'fusion_dense{i}'
      h = getattr(self, name)(h, train=train, use_running_average=not train or name in frozen,
                              mask=mask)
    return h

  def head(self, h: jax.Array, train: bool = False) -> tuple[jax.Array, jax.Array]:
    """Last LSTM state [N, H] -> (logits [N, num_classes] float32, fc output [N, head_width])."""
    h = self.dropout(h, deterministic=not train)
    embedding = nn.relu(self.fc(h).astype(jnp.float32))
    logits = self.classifier(self.dropout(embedding, deterministic=not train))
    return logits.astype(jnp.float32), embedding

  def __call__(self, inputs: Mapping, train: bool = False, frozen=frozenset()):
    """Classifies a batch of sequences.

    Args:
      inputs: ``{'pose': [N, T, pose_dim], 'left' / 'right': [N, T,
        embedding_dim], 'mask': [N, T] bool (optional; used with use_mask)}``.
      train: batch statistics in BatchNorm (outside `frozen`) and dropout
        (needs rngs={'dropout': key}).
      frozen: top-level block names whose BatchNorm stays in inference mode.

    Returns:
      (logits [N, num_classes] float32, {'features': [N, H] last LSTM state,
      'embedding': [N, head_width] fc output after ReLU}). With
      ``mirror_labels`` and not `train`, the logits are the averaged
      log-probabilities of the sequences and their mirror images (the aux
      outputs are the sequences').
    """
    self._check_frozen(frozen)
    arrays, mask = self.check_inputs(inputs)
    mirrored = bool(self.mirror_labels) and not train
    if mirrored:
      arrays, mask = self._with_mirror(arrays, mask)
    valid = mask if self.use_mask else None
    h = self.frame_features(arrays, train, frozen, valid)
    for i in range(len(self.lstm_widths)):
      if i:
        h = self.dropout(h, deterministic=not train)
      (_, last), h = getattr(self, f'lstm{i}')(h, valid)
    logits, embedding = self.head(last, train)
    if mirrored:
      n = logits.shape[0] // 2
      return self._mirror_average(logits), {'features': last[:n], 'embedding': embedding[:n]}
    return logits, {'features': last, 'embedding': embedding}

  def step(self, state: Sequence[Carry], frame: Mapping) -> tuple[tuple[Carry, ...], jax.Array]:
    """One frame of every sequence in inference mode (the online form of ``__call__``).

    Args:
      state: one (c, h) [N, W_l] pair per LSTM (`init_state`; W_l =
        `state_widths`: with mirror averaging the sequence's and its mirror
        image's states side by side).
      frame: ``{'pose': [N, pose_dim], 'left' / 'right': [N, embedding_dim],
        'mask': [N] bool (optional)}``; with use_mask, a False entry leaves
        that sequence's state unchanged.

    Returns:
      (new state, logits [N, num_classes] of the frames seen so far).
    """
    if len(state) != len(self.lstm_widths):
      raise ValueError(f'CNNLSTM.step: state has {len(state)} (c, h) pairs, the model '
                       f'{len(self.lstm_widths)} LSTMs; start from init_state(model, batch)')
    widths = self.state_widths()
    for i, (c, h) in enumerate(state):
      if c.shape[-1] != widths[i] or h.shape[-1] != widths[i]:
        raise ValueError(f'CNNLSTM.step: state {i} has width {c.shape[-1]}, the model '
                         f'{widths[i]}; start from init_state(model, batch)')
    arrays, mask = self.check_inputs(frame, time_axis=False)
    mirrored = bool(self.mirror_labels)
    if mirrored:  # [N, 2H] side by side <-> [2N, H] stacked.
      arrays, mask = self._with_mirror(arrays, mask)
      state = tuple(
          tuple(jnp.concatenate(jnp.split(x, 2, axis=-1), axis=0)
                for x in carry)
          for carry in state)
    valid = mask if self.use_mask else None
    h = self.frame_features(arrays)
    new_state = []
    for i in range(len(self.lstm_widths)):
      carry = getattr(self, f'lstm{i}').step(state[i], h, valid)
      new_state.append(carry)
      h = carry[1]
    logits = self.head(h)[0]
    if mirrored:
      new_state = [
          tuple(jnp.concatenate(jnp.split(x, 2, axis=0), axis=-1)
                for x in carry)
          for carry in new_state
      ]
      logits = self._mirror_average(logits)
    return tuple(new_state), logits


# ----------------------------------------------------------------------------
# Pure functions: inference and the streaming state.
# ----------------------------------------------------------------------------

# `from_config`'s keys: the `CNNLSTM` attributes a config sets (the others
# come from the data: classes, feature widths).
CONFIG_KEYS = ('streams', 'pose_widths', 'hand_widths', 'fusion_widths', 'lstm_widths',
               'head_width', 'first_dropout', 'dropout_rate', 'batch_norm', 'bn_momentum',
               'use_mask', 'dtype', 'unroll', 'mirror_labels')
_TUPLE_KEYS = ('pose_widths', 'hand_widths', 'fusion_widths', 'lstm_widths', 'mirror_labels')


def from_config(model_config: Mapping, num_classes: int, pose_dim: int = POSE_DIM,
                embedding_dim: int = EMBEDDING_DIM) -> CNNLSTM:
  """The `CNNLSTM` of a config block (``config.model`` of a dynamic run, or its saved copy).

  Args:
    model_config: a mapping with any of `CONFIG_KEYS` (absent keys keep the
      attribute defaults; other keys are ignored, e.g. ``name``).
    num_classes: classifier outputs.
    pose_dim, embedding_dim: the prepared data's feature widths
      (``embedding_dim`` 0, pose-only data, is kept at 1: no hand stream
      reads it).

  Raises:
    ValueError: a value of the wrong kind (names the key).
  """
  kwargs = {}
  for key in CONFIG_KEYS:
    if key not in model_config:
      continue
    value = model_config[key]
    try:
      if key in _TUPLE_KEYS:
        value = tuple(int(w) for w in value)
      elif key == 'streams':
        value = tuple(str(v) for v in value)
      elif key in ('head_width', 'unroll'):
        value = int(value)
      elif key in ('first_dropout', 'dropout_rate', 'bn_momentum'):
        value = float(value)
      elif key in ('batch_norm', 'use_mask'):
        value = bool(value)
      elif key == 'dtype':  # 'auto': bfloat16 where it is fast (gesture_jax.precision)
        value = precision.compute_dtype(value) if value == 'auto' else jnp.dtype(value)
    except (TypeError, ValueError) as e:
      raise ValueError(f'model config {key}={value!r}: {e}') from None
    kwargs[key] = value
  return CNNLSTM(num_classes=int(num_classes), pose_dim=int(pose_dim),
                 embedding_dim=max(int(embedding_dim), 1), **kwargs)


def _stream_inputs(pose, left, right, mask) -> dict:
  named = {'pose': pose, 'left': left, 'right': right, MASK_KEY: mask}
  return {k: v for k, v in named.items() if v is not None}


def predict(model: CNNLSTM, variables, pose=None, left=None, right=None, mask=None):
  """Pure inference on whole sequences; jit it with the model bound.

  Args:
    model: the module.
    variables: {'params', 'batch_stats'}.
    pose: [N, T, pose_dim] or None (a model without the pose stream).
    left, right: [N, T, embedding_dim] hand embeddings or None.
    mask: [N, T] bool valid frames or None (all valid).

  Returns:
    (labels int32 [N], probs float32 [N, num_classes] softmax).
  """
  logits, _ = model.apply(variables, _stream_inputs(pose, left, right, mask), train=False)
  probs = jax.nn.softmax(logits, axis=-1)
  return jnp.argmax(probs, axis=-1).astype(jnp.int32), probs


def init_state(model: CNNLSTM, batch: int = 1) -> tuple[Carry, ...]:
  """The streaming state before the first frame: zero (c, h) [batch, W] per LSTM (`state_widths`)."""
  return tuple((jnp.zeros((batch, w), jnp.float32), jnp.zeros((batch, w), jnp.float32))
               for w in model.state_widths())


def step(model: CNNLSTM, variables, state, pose_t=None, left_t=None, right_t=None, valid_t=None):
  """Advances the LSTM state one frame (online recognition); pure and jittable.

  After the frames of a sequence the logits equal ``model.apply`` on the
  whole sequence (train=False).

  Args:
    model: the module (bind it, and variables, with functools.partial).
    variables: {'params', 'batch_stats'}.
    state: `init_state` or the previous step's state.
    pose_t: [N, pose_dim] or None; left_t, right_t: [N, embedding_dim] or None.
    valid_t: [N] bool or None; with ``model.use_mask`` a False entry keeps
      that sequence's state (and logits); ignored without masking.

  Returns:
    (new state, logits [N, num_classes] float32 of the frames so far).
  """
  return model.apply(variables, state, _stream_inputs(pose_t, left_t, right_t, valid_t),
                     method=CNNLSTM.step)


# ----------------------------------------------------------------------------
# Host-side initialisation.
# ----------------------------------------------------------------------------


def host_init(model: CNNLSTM, rng, inputs: Mapping) -> dict:
  """``{'params', 'batch_stats'}`` for `model` on inputs like `inputs`, drawn with numpy.

  Same tree and distributions as ``model.init``: glorot-uniform kernels,
  orthogonal recurrent kernels, zero biases (forget gate 1), BatchNorm scale
  1 / bias 0 / mean 0 / var 1. Deterministic in `rng` (a PRNG key), with no
  XLA compilation: the jitted ``model.init`` compiles threefry samplers and
  a QR decomposition per LSTM, tens of seconds for the thesis-size model on
  a busy 2-core CPU, where this costs the three [4096, 1024] QRs (a few
  seconds) and nothing for small models.

  Args:
    model: a `CNNLSTM` (not the end-to-end variant: its CNN has its own init).
    rng: PRNG key.
    inputs: example inputs (arrays or ``jax.ShapeDtypeStruct``), as for ``init``.

  Returns:
    The variables dict.
  """
  shapes = jax.eval_shape(lambda x: model.init(jax.random.key(0), x), dict(inputs))
  gen = np.random.default_rng(np.asarray(jax.random.key_data(rng)).ravel().tolist())

  def draw(path, leaf):
    names = [getattr(k, 'key', str(k)) for k in path]
    shape, name = leaf.shape, names[-1]
    if names[0] == 'batch_stats' or name in ('scale', 'bias'):
      fill = 1.0 if name in ('scale', 'var') else 0.0
      value = np.full(shape, fill)
      if name == 'bias' and re.fullmatch(r'lstm\d+', names[-2]):
        value[shape[0] // 4:shape[0] // 2] = 1.0  # unit_forget_bias
    elif name == 'recurrent_kernel':
      q, r = np.linalg.qr(gen.standard_normal((shape[1], shape[0]), np.float32))
      value = (q * np.sign(np.diag(r))).T  # [H, 4H] with orthonormal rows.
    elif name == 'kernel':
      limit = np.sqrt(6.0 / (shape[0] + shape[1]))
      value = gen.uniform(-limit, limit, shape)
    else:
      raise ValueError(f'host_init: no initializer for {"/".join(names)}')
    return np.asarray(value, leaf.dtype)

  return jax.tree_util.tree_map_with_path(draw, shapes)


# ----------------------------------------------------------------------------
# The end-to-end variant: the hand CNN inside the graph.
# ----------------------------------------------------------------------------

CROP_KEYS = {'left': 'left_crops', 'right': 'right_crops'}


def _cnn_embeddings(cnn: nn.Module, crops: jax.Array, train: bool):
  logits, out = cnn(crops, train=train)
  return out['embedding'], logits


class CNNLSTMEndToEnd(CNNLSTM):
  """`CNNLSTM` with the hand CNN in the graph: hand crops in, embeddings inside.

  Inputs ``{'pose': [N, T, pose_dim], 'left_crops' / 'right_crops': [N, T,
  H, W, C] (for the active hand streams), 'mask': [N, T]}``. One CNN (the
  static classifier, e.g. ``small_cnn.SmallCNN``; its ``aux['embedding']``
  [M, embedding_dim] is used) embeds every crop of both hands in one batch,
  under ``nn.remat``: its activations are recomputed in the backward pass
  instead of stored for all N x T x 2 crops. Its parameters are the
  top-level block ``cnn``; the sequence blocks are named as in `CNNLSTM`,
  so the same variables (with ``cnn`` removed) run the two-stage path on
  precomputed embeddings. A frozen ``cnn`` runs in inference mode.

  Attributes:
    cnn: the hand CNN module; ``cnn(x [M, H, W, C], train=...) -> (logits,
      {'embedding': [M, embedding_dim]})``.
  """
  cnn: nn.Module | None = None

  def block_names(self) -> frozenset[str]:
    return super().block_names() | {'cnn'}

  def __call__(self, inputs: Mapping, train: bool = False, frozen=frozenset()):
    """As `CNNLSTM.__call__` with crops for the hands.

    Returns:
      (logits [N, num_classes], aux of `CNNLSTM` + 'static_logits': {hand:
      [N, T, C_static] the CNN's per-frame hand-gesture logits}).
    """
    if self.cnn is None:
      raise ValueError('CNNLSTMEndToEnd: no cnn module given')
    self._check_frozen(frozen)
    if not isinstance(inputs, Mapping):
      raise ValueError(f'CNNLSTMEndToEnd: inputs must be a dict, got {type(inputs).__name__}')
    hands = [s for s in self.streams if s != 'pose']
    crops = []
    for hand in hands:
      x = inputs.get(CROP_KEYS[hand])
      if x is None or x.ndim != 5:
        raise ValueError(f"CNNLSTMEndToEnd: input '{CROP_KEYS[hand]}' must be [N, T, H, W, C] "
                         f'crops, got {None if x is None else tuple(x.shape)}')
      if crops and x.shape != crops[0].shape:
        raise ValueError(f"CNNLSTMEndToEnd: '{CROP_KEYS[hand]}' has shape {tuple(x.shape)}, "
                         f"'{CROP_KEYS[hands[0]]}' has {tuple(crops[0].shape)}")
      crops.append(x)
    seq = {k: v for k, v in inputs.items() if k not in CROP_KEYS.values()}
    static_logits = {}
    if crops:
      n, t = crops[0].shape[:2]
      stacked = jnp.concatenate([c.reshape((n * t,) + c.shape[2:]) for c in crops])
      embed = nn.remat(_cnn_embeddings, static_argnums=(2,))
      embedding, logits = embed(self.cnn, stacked, train and 'cnn' not in frozen)
      for k, hand in enumerate(hands):
        rows = slice(k * n * t, (k + 1) * n * t)
        seq[hand] = embedding[rows].reshape(n, t, -1).astype(jnp.float32)
        static_logits[hand] = logits[rows].reshape(n, t, -1)
    out_logits, aux = super().__call__(seq, train, frozenset(frozen) - {'cnn'})
    return out_logits, dict(aux, static_logits=static_logits)
