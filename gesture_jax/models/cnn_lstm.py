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
dropout after the first), or none (``hand_widths=()``: the raw embeddings).
The streams are concatenated, optionally go through time-distributed
fusion layers, and feed stacked recurrent layers (3 x 1024 LSTMs); the state
after the last frame goes through the head, ``fc`` Dense + ReLU and
``classifier`` Dense (softmax lives in the loss). The curriculum of ch.
4.6.2 / 4.7 replaces the head (the softmax layer and the FC layer before
it) and unfreezes top-down in 4 phases: `HEAD_PATTERN`, `HEAD_DONT_LOAD` and
`phase_rules` are those rules.

Two architectures in one module (``experiments/dynamic_chalearn.py`` names
both): the thesis text's (ch. 4.5.3, Fig. 4.7: the defaults), and the
author's published script (rnn_skeleton_3.py ``conv_lstm()``): pose ->
Dense(256) -> ReLU -> Dropout -> BatchNorm (``batch_norm_last``), the raw
hand embeddings concatenated as (left, pose, right) (``concat_order``),
Dense(1024) -> ReLU (``fusion_widths``), 3 Keras 2.2 GRUs (``cell='gru'``,
``reset_after=False``, ``recurrent_activation='hard_sigmoid'``,
``recurrent_dropout``) with Dropout -> BatchNorm -> Dropout between them
(``rnn_batch_norm``), Dense(512) -> ReLU -> Dropout -> BatchNorm
(``head_batch_norm``, no ``last_state_dropout``) -> the classifier.

Parameter tree (top-level names are the freezing blocks)::

    pose_dense0/{dense/kernel, dense/bias, batch_norm/{scale, bias}}   (+ batch_stats)
    left_dense0/..., right_dense0/..., [fusion_dense0/...]
    lstm0/{kernel [D, 4H], recurrent_kernel [H, 4H], bias [4H]}       (Keras layout)
    lstm1/..., lstm2/...
    fc/{kernel, bias}, classifier/{kernel, bias}

    with cell='gru': gru0/{kernel [D, 3H], recurrent_kernel [H, 3H],
    bias [3H] ([2, 3H] with reset_after)}, ...; with rnn_batch_norm
    gru0_bn/{scale, bias}, gru1_bn/...; with head_batch_norm fc_bn/{scale, bias}.

The LSTM is Keras's (gate order i, f, c, o; tanh, and sigmoid or Keras 2's
hard sigmoid; forget-gate bias initialised to 1 as ``unit_forget_bias``),
the GRU is Keras's (gate order z, r, h; both ``reset_after`` forms;
recurrent dropout with one mask per gate as Keras 2's ``implementation=1``),
so Keras weights import as they are. The input projection of all frames is
one matmul before the time loop; each step then does the recurrent matmul.

Masking (``use_mask``): sequences are padded symmetrically (zeros before and
after the video, SPEC 5), so a masked step leaves the recurrent state unchanged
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
covers it); the streaming state holds both copies (`state_widths`): (c, h)
per LSTM, h per GRU.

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

import functools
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
# immediately preceding it"), as a '/'-joined parameter path regex; ``fc_bn``
# is the BatchNorm between them of the author's script (``head_batch_norm``).
HEAD_MODULES = ('fc', 'fc_bn', 'classifier')
HEAD_PATTERN = '(fc|fc_bn|classifier)/.*'
# merge_params' dont_load for the top-K -> all-classes head swap (variables paths).
HEAD_DONT_LOAD = ('params/(fc|fc_bn|classifier)/.*', 'batch_stats/fc_bn/.*')

CELLS = ('lstm', 'gru')  # The recurrent layers; their blocks are named lstm0 ... or gru0 ...
RECURRENT_ACTIVATIONS = ('sigmoid', 'hard_sigmoid')

# Keras defaults: Dense / LSTM / GRU kernels glorot_uniform, recurrent kernel
# orthogonal, BatchNormalization momentum 0.99 and epsilon 1e-3.
KERNEL_INIT = nn.initializers.glorot_uniform()
RECURRENT_INIT = nn.initializers.orthogonal()
BN_EPSILON = 1e-3

# One recurrent layer's state, float32 [N, H] each: (c, h) of an LSTM, (h,) of
# a GRU; the output h is always the last entry.
Carry = tuple[jax.Array, ...]


def _blocks_rules(trainable: Sequence[str]) -> list[tuple[str, bool]]:
  """Two disjoint rules: parameters of the `trainable` blocks train, all others are frozen."""
  names = '|'.join(trainable)
  return [(f'({names})/.*', True), (f'(?!({names})/).*', False)]


def phase_rules(num_lstm_layers: int = 3, cell: str = 'lstm') -> tuple[list[tuple[str, bool]], ...]:
  """The 4 unfreezing phases of ch. 4.7 as `gesture_jax.train.freeze` rules.

  (1) the new head only, (2) + the last LSTM ("network layers until the last
  LSTM block are unlocked"), (3) + all LSTMs (with the BatchNorm layers
  between them, ``<cell><i>_bn``), (4) everything. Within a phase the rules
  are disjoint: each parameter path fully matches exactly one rule, so
  their order does not matter.

  Args:
    num_lstm_layers: stacked recurrent layers of the model (``len(model.lstm_widths)``).
    cell: the model's recurrent cell, 'lstm' or 'gru' (the blocks' name).

  Returns:
    Four lists of (regex, trainable) rules.
  """
  if num_lstm_layers < 1:
    raise ValueError(f'phase_rules: num_lstm_layers must be >= 1, got {num_lstm_layers}')
  if cell not in CELLS:
    raise ValueError(f'phase_rules: cell must be one of {CELLS}, got {cell!r}')
  return (_blocks_rules(HEAD_MODULES),
          _blocks_rules(HEAD_MODULES + (f'{cell}{num_lstm_layers - 1}',)),
          _blocks_rules(HEAD_MODULES + (rf'{cell}\d+', rf'{cell}\d+_bn')), [('.*', True)])


PHASE_RULES = phase_rules(3)


def hard_sigmoid(x: jax.Array) -> jax.Array:
  """Keras 2's ``hard_sigmoid``: clip(0.2 x + 0.5, 0, 1) (Keras 3's has slope 1/6)."""
  return jnp.clip(0.2 * x + 0.5, 0.0, 1.0)


def _gate_fn(name: str):
  return hard_sigmoid if name == 'hard_sigmoid' else jax.nn.sigmoid


def lstm_forget_bias_init(key, shape, dtype=jnp.float32):
  """Keras ``unit_forget_bias``: zeros, ones for the forget gate (the 2nd quarter)."""
  del key
  units = shape[0] // 4
  return jnp.zeros(shape, dtype).at[units:2 * units].set(1.0)


def _recurrent_dot(h: jax.Array, u: jax.Array, masks: jax.Array | None) -> jax.Array:
  """h [N, H] @ u [H, G*H] -> [N, G*H] float32; masks [G, N, H] drop h separately per gate."""
  if masks is None:
    return jnp.dot(h.astype(u.dtype), u, preferred_element_type=jnp.float32)
  gates = masks.shape[0]
  hg = (h[None] * masks).astype(u.dtype)
  ug = u.reshape(u.shape[0], gates, -1)
  out = jnp.einsum('gnh,hgk->ngk', hg, ug, preferred_element_type=jnp.float32)
  return out.reshape(h.shape[0], -1)


def lstm_cell(recurrent_kernel: jax.Array, carry: Carry, xw: jax.Array,
              valid: jax.Array | None = None, masks: jax.Array | None = None,
              gate=jax.nn.sigmoid) -> Carry:
  """One LSTM step (thesis eq. 4.10) from a precomputed input projection.

  Args:
    recurrent_kernel: [H, 4H] in the compute dtype, gates (i, f, c, o).
    carry: (c [N, H], h [N, H]) float32.
    xw: [N, 4H] input projection x_t @ kernel + bias.
    valid: optional bool [N]; where False the carry passes through unchanged.
    masks: optional [4, N, H] recurrent-dropout masks (Keras
      ``recurrent_dropout``: h is dropped separately for each gate).
    gate: the recurrent activation (sigmoid, or Keras 2's `hard_sigmoid`).

  Returns:
    The new (c, h), float32.
  """
  c, h = carry
  z = xw.astype(jnp.float32) + _recurrent_dot(h, recurrent_kernel, masks)
  i, f, g, o = jnp.split(z, 4, axis=-1)
  c_new = gate(f) * c + gate(i) * jnp.tanh(g)
  h_new = gate(o) * jnp.tanh(c_new)
  if valid is not None:
    keep = valid[:, None]
    c_new, h_new = jnp.where(keep, c_new, c), jnp.where(keep, h_new, h)
  return c_new, h_new


def gru_cell(recurrent_kernel: jax.Array, carry: Carry, xw: jax.Array,
             valid: jax.Array | None = None, masks: jax.Array | None = None, gate=jax.nn.sigmoid,
             recurrent_bias: jax.Array | None = None) -> Carry:
  """One Keras GRU step from a precomputed input projection.

  z = gate(x W_z + h U_z [+ b'_z]), r = gate(x W_r + h U_r [+ b'_r]),
  without `recurrent_bias` (``reset_after=False``, Keras 2's default)
  h~ = tanh(x W_h + (r * h) U_h), with it (``reset_after=True``, cuDNN's)
  h~ = tanh(x W_h + r * (h U_h + b'_h)); then h' = z * h + (1 - z) * h~.

  Args:
    recurrent_kernel: [H, 3H] in the compute dtype, gates (z, r, h) as Keras.
    carry: (h [N, H],) float32.
    xw: [N, 3H] input projection x_t @ kernel + input bias.
    valid: optional bool [N]; where False the carry passes through unchanged.
    masks: optional [3, N, H] recurrent-dropout masks, one per gate (Keras
      2's ``implementation=1``).
    gate: the recurrent activation (sigmoid, or Keras 2's `hard_sigmoid`).
    recurrent_bias: [3H] for ``reset_after=True``, else None.

  Returns:
    The new (h,), float32.
  """
  (h,) = carry
  width = h.shape[-1]
  x_z, x_r, x_h = jnp.split(xw.astype(jnp.float32), 3, axis=-1)
  if recurrent_bias is not None:
    h_z, h_r, h_h = jnp.split(_recurrent_dot(h, recurrent_kernel, masks) + recurrent_bias, 3, -1)
    z, r = gate(x_z + h_z), gate(x_r + h_r)
    candidate = jnp.tanh(x_h + r * h_h)
  else:
    zr_masks = None if masks is None else masks[:2]
    h_z, h_r = jnp.split(_recurrent_dot(h, recurrent_kernel[:, :2 * width], zr_masks), 2, -1)
    z, r = gate(x_z + h_z), gate(x_r + h_r)
    h_in = r * (h if masks is None else h * masks[2])
    candidate = jnp.tanh(x_h + jnp.dot(h_in.astype(
        recurrent_kernel.dtype), recurrent_kernel[:,
                                                  2 * width:], preferred_element_type=jnp.float32))
  h_new = z * h + (1.0 - z) * candidate
  if valid is not None:
    h_new = jnp.where(valid[:, None], h_new, h)
  return (h_new,)


class _Recurrent(nn.Module):
  """A Keras-layout recurrent layer; subclasses give ``setup`` (the weights) and ``cell``.

  Attributes:
    features: H, the state width.
    in_features: D, the input width.
    dtype: compute dtype of the matmuls (state, gates and params stay float32).
    unroll: time steps per iteration of the scan loop.
    recurrent_activation: 'sigmoid' or 'hard_sigmoid' (Keras 2's, `hard_sigmoid`).
    recurrent_dropout: Keras ``recurrent_dropout`` while training: per
      sequence and gate, one mask on h (the same at every step) before the
      recurrent matmul.
  """
  features: int
  in_features: int
  dtype: Any = jnp.float32
  unroll: int = 1
  recurrent_activation: str = 'sigmoid'
  recurrent_dropout: float = 0.0

  GATES = 0
  CARRY_SIZE = 1

  def project(self, x: jax.Array) -> jax.Array:
    """[..., D] -> [..., G*H] float32: the input half of every gate, for all frames at once."""
    return jnp.dot(x.astype(self.dtype), self.kernel.astype(self.dtype),
                   preferred_element_type=jnp.float32) + self.input_bias()

  def input_bias(self) -> jax.Array:
    return self.bias

  def initial_carry(self, batch: int) -> Carry:
    return tuple(jnp.zeros((batch, self.features), jnp.float32) for _ in range(self.CARRY_SIZE))

  def cell_fn(self):
    """The pure step ``(carry, xw, valid=None, masks=None) -> carry`` with this layer's weights."""
    raise NotImplementedError

  def _masks(self, batch: int, deterministic: bool) -> jax.Array | None:
    rate = self.recurrent_dropout
    if deterministic or rate == 0.0:
      return None
    keep = jax.random.bernoulli(self.make_rng('dropout'), 1.0 - rate,
                                (self.GATES, batch, self.features))
    return keep.astype(jnp.float32) / (1.0 - rate)

  def __call__(self, x: jax.Array, valid: jax.Array | None = None,
               deterministic: bool = True) -> tuple[Carry, jax.Array]:
    """Runs the sequence from a zero state.

    Args:
      x: [N, T, D] inputs.
      valid: optional bool [N, T]; masked steps keep the carry (and output it).
      deterministic: no recurrent dropout (else it needs rngs={'dropout': key}).

    Returns:
      (final carry [N, H] each, outputs h_t [N, T, H] float32).
    """
    xw = jnp.swapaxes(self.project(x), 0, 1)  # [T, N, G*H]: scan runs over the leading axis.
    masks = self._masks(x.shape[0], deterministic)
    cell = self.cell_fn()  # The weights are read here, outside the scan.

    def body(carry, frame):
      carry = cell(carry, *frame, masks=masks)
      return carry, carry[-1]

    frames = (xw,) if valid is None else (xw, jnp.swapaxes(valid, 0, 1))
    carry, hs = jax.lax.scan(body, self.initial_carry(x.shape[0]), frames, unroll=self.unroll)
    return carry, jnp.swapaxes(hs, 0, 1)

  def step(self, carry: Carry, x: jax.Array, valid: jax.Array | None = None) -> Carry:
    """One frame in inference mode: x [N, D], carry [N, H] each -> the new carry."""
    return self.cell_fn()(carry, self.project(x), valid)


class LSTM(_Recurrent):
  """Keras-layout LSTM layer: ``kernel`` [D, 4H], ``recurrent_kernel`` [H, 4H], ``bias`` [4H].

  Gates (i, f, c, o); the carry is (c, h). Attributes as `_Recurrent`.
  """
  GATES = 4
  CARRY_SIZE = 2

  def setup(self):
    self.kernel = self.param('kernel', KERNEL_INIT, (self.in_features, 4 * self.features),
                             jnp.float32)
    self.recurrent_kernel = self.param('recurrent_kernel', RECURRENT_INIT,
                                       (self.features, 4 * self.features), jnp.float32)
    self.bias = self.param('bias', lstm_forget_bias_init, (4 * self.features,), jnp.float32)

  def cell_fn(self):
    return functools.partial(lstm_cell, self.recurrent_kernel.astype(self.dtype),
                             gate=_gate_fn(self.recurrent_activation))


class GRU(_Recurrent):
  """Keras-layout GRU layer: ``kernel`` [D, 3H], ``recurrent_kernel`` [H, 3H], ``bias``.

  Gates (z, r, h) as Keras; the carry is (h,). ``bias`` is [3H] with
  ``reset_after=False`` (Keras 2.2's default, the Keras of the author's
  script), [2, 3H] (input bias, recurrent bias) with ``reset_after=True``
  (Keras 2.3+ / tf.keras 2 / Keras 3's default). Other attributes as `_Recurrent`.
  """
  reset_after: bool = False

  GATES = 3
  CARRY_SIZE = 1

  def setup(self):
    self.kernel = self.param('kernel', KERNEL_INIT, (self.in_features, 3 * self.features),
                             jnp.float32)
    self.recurrent_kernel = self.param('recurrent_kernel', RECURRENT_INIT,
                                       (self.features, 3 * self.features), jnp.float32)
    shape = (2, 3 * self.features) if self.reset_after else (3 * self.features,)
    self.bias = self.param('bias', nn.initializers.zeros, shape, jnp.float32)

  def input_bias(self) -> jax.Array:
    return self.bias[0] if self.reset_after else self.bias

  def cell_fn(self):
    return functools.partial(gru_cell, self.recurrent_kernel.astype(self.dtype),
                             gate=_gate_fn(self.recurrent_activation),
                             recurrent_bias=self.bias[1] if self.reset_after else None)


class StreamLayer(nn.Module):
  """Time-distributed Dense -> BatchNorm -> ReLU -> Dropout on [..., D] (any leading axes).

  Attributes:
    features: Dense outputs.
    dropout_rate: dropout after the ReLU while training.
    batch_norm: BatchNorm between Dense and ReLU (Keras defaults: momentum
      0.99, epsilon 1e-3; statistics over every leading axis, i.e. batch and time).
    bn_momentum: BatchNorm running-average momentum.
    dtype: compute dtype of the Dense.
    batch_norm_last: the BatchNorm after the dropout instead, Dense -> ReLU
      -> Dropout -> BatchNorm (the author's script, rnn_skeleton_3.py:128-130).
  """
  features: int
  dropout_rate: float = 0.0
  batch_norm: bool = True
  bn_momentum: float = 0.99
  dtype: Any = jnp.float32
  batch_norm_last: bool = False

  @nn.compact
  def __call__(self, x, *, train: bool, use_running_average: bool, mask=None):
    """x: [..., D]; mask: optional bool [...] of entries that count in the batch statistics."""
    h = nn.Dense(self.features, dtype=self.dtype, kernel_init=KERNEL_INIT, name='dense')(x)
    h = h.astype(jnp.float32)
    norm = nn.BatchNorm(use_running_average=use_running_average, momentum=self.bn_momentum,
                        epsilon=BN_EPSILON, name='batch_norm') if self.batch_norm else None
    bn_mask = None if mask is None else mask[..., None]
    if norm is not None and not self.batch_norm_last:
      h = norm(h, mask=bn_mask)
    h = nn.Dropout(self.dropout_rate, deterministic=not train)(nn.relu(h))
    if norm is not None and self.batch_norm_last:
      h = norm(h, mask=bn_mask)
    return h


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
    cell: the recurrent layers, 'lstm' (`LSTM`, blocks ``lstm0`` ...) or
      'gru' (`GRU`, blocks ``gru0`` ...); ``lstm_widths`` gives their widths.
    reset_after: the GRU's Keras flag (False: Keras 2.2's default, the
      author's script; True: Keras 2.3+ / Keras 3's).
    recurrent_activation: the gates' 'sigmoid' (Keras 2.3+) or Keras 2's
      'hard_sigmoid' (Keras <= 2.2's default, the author's script).
    recurrent_dropout: Keras ``recurrent_dropout`` of every recurrent layer.
    concat_order: the order of the streams in the concatenation (a
      permutation of ``streams``; () = ``streams``' order). The author's
      script concatenates (left, pose, right).
    batch_norm_last: stream and fusion layers are Dense -> ReLU -> Dropout
      -> BatchNorm (the author's script) instead of Dense -> BatchNorm ->
      ReLU -> Dropout.
    fusion_batch_norm, fusion_dropout: BatchNorm and dropout of the fusion
      layers (None: ``batch_norm`` and ``dropout_rate``).
    rnn_batch_norm: between two recurrent layers Dropout -> BatchNorm
      (block ``<cell><i>_bn`` after layer i) -> Dropout (the author's
      script) instead of one Dropout.
    last_state_dropout: dropout on the last recurrent state before ``fc``
      (the script has none).
    head_batch_norm: ``fc`` -> ReLU -> Dropout -> BatchNorm (block
      ``fc_bn``, part of the replaced head) -> ``classifier`` (the script).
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
  cell: str = 'lstm'
  reset_after: bool = False
  recurrent_activation: str = 'sigmoid'
  recurrent_dropout: float = 0.0
  concat_order: tuple[str, ...] = ()
  batch_norm_last: bool = False
  fusion_batch_norm: bool | None = None
  fusion_dropout: float | None = None
  rnn_batch_norm: bool = False
  last_state_dropout: bool = True
  head_batch_norm: bool = False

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
      setattr(self, self.rnn_name(i), self._recurrent_layer(int(features), width))
      if self.rnn_batch_norm and i < len(self.lstm_widths) - 1:
        setattr(self, f'{self.rnn_name(i)}_bn', self._batch_norm())
      width = features
    self.fc = nn.Dense(self.head_width, dtype=self.dtype, kernel_init=KERNEL_INIT)
    if self.head_batch_norm:
      self.fc_bn = self._batch_norm()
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
    if self.cell not in CELLS:
      raise ValueError(f'CNNLSTM: cell must be one of {CELLS}, got {self.cell!r}')
    if self.recurrent_activation not in RECURRENT_ACTIVATIONS:
      raise ValueError(f'CNNLSTM: recurrent_activation must be one of {RECURRENT_ACTIVATIONS}, '
                       f'got {self.recurrent_activation!r}')
    if not 0.0 <= self.recurrent_dropout < 1.0:
      raise ValueError(f'CNNLSTM: recurrent_dropout must be in [0, 1), got '
                       f'{self.recurrent_dropout}')
    if self.concat_order and sorted(self.concat_order) != sorted(streams):
      raise ValueError(f'CNNLSTM: concat_order must order the streams {streams}, got '
                       f'{tuple(self.concat_order)}')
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
    """Layer `index` of a stream (0: the first), or a fusion layer (-1)."""
    rate, norm = self.dropout_rate, self.batch_norm
    if index == 0:
      rate = self.first_dropout
    elif index < 0:
      rate = rate if self.fusion_dropout is None else self.fusion_dropout
      norm = norm if self.fusion_batch_norm is None else self.fusion_batch_norm
    return StreamLayer(int(features), rate, norm, self.bn_momentum, self.dtype,
                       self.batch_norm_last)

  def _batch_norm(self) -> nn.BatchNorm:
    return nn.BatchNorm(momentum=self.bn_momentum, epsilon=BN_EPSILON)

  def _recurrent_layer(self, features: int, in_features: int) -> _Recurrent:
    kw = dict(dtype=self.dtype, unroll=self.unroll, recurrent_activation=self.recurrent_activation,
              recurrent_dropout=self.recurrent_dropout)
    if self.cell == 'gru':
      return GRU(features, in_features, reset_after=self.reset_after, **kw)
    return LSTM(features, in_features, **kw)

  def rnn_name(self, i: int) -> str:
    """The block name of recurrent layer `i`: ``lstm<i>`` or ``gru<i>``."""
    return f'{self.cell}{i}'

  def carry_size(self) -> int:
    """Arrays in one recurrent layer's streaming state: 2 (c, h) for an LSTM, 1 (h) for a GRU."""
    return GRU.CARRY_SIZE if self.cell == 'gru' else LSTM.CARRY_SIZE

  def stream_widths(self, stream: str) -> tuple[int, ...]:
    """The time-distributed Dense widths of one stream."""
    return tuple(self.pose_widths if stream == 'pose' else self.hand_widths)

  def input_dim(self, stream: str) -> int:
    return self.pose_dim if stream == 'pose' else self.embedding_dim

  def block_names(self) -> frozenset[str]:
    """Top-level parameter blocks (the names `frozen` and the freezing rules use)."""
    names = {f'{s}_dense{i}' for s in self.streams for i in range(len(self.stream_widths(s)))}
    names |= {f'fusion_dense{i}' for i in range(len(self.fusion_widths))}
    names |= {self.rnn_name(i) for i in range(len(self.lstm_widths))}
    if self.rnn_batch_norm:
      names |= {f'{self.rnn_name(i)}_bn' for i in range(len(self.lstm_widths) - 1)}
    names |= {'fc', 'classifier'} | ({'fc_bn'} if self.head_batch_norm else set())
    return frozenset(names)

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
    """Widths of the streaming state per recurrent layer: doubled with mirror averaging."""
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
    parts = {}
    for stream in self.streams:
      h = arrays[stream]
      for i in range(len(self.stream_widths(stream))):
        name = f'{stream}_dense{i}'
        h = getattr(self, name)(h, train=train, use_running_average=not train or name in frozen,
                                mask=mask)
      parts[stream] = h.astype(jnp.float32)
    ordered = [parts[s] for s in (self.concat_order or self.streams)]
    h = jnp.concatenate(ordered, axis=-1) if len(ordered) > 1 else ordered[0]
    for i in range(len(self.fusion_widths)):
      name = f'fusion_dense{i}'
      h = getattr(self, name)(h, train=train, use_running_average=not train or name in frozen,
                              mask=mask)
    return h

  def between(self, i: int, h: jax.Array, train: bool = False, frozen=frozenset(),
              mask=None) -> jax.Array:
    """What recurrent layer `i`'s outputs [..., H] go through before layer i + 1."""
    h = self.dropout(h, deterministic=not train)
    if self.rnn_batch_norm:
      name = f'{self.rnn_name(i)}_bn'
      h = getattr(self, name)(h, use_running_average=not train or name in frozen,
                              mask=None if mask is None else mask[..., None])
      h = self.dropout(h, deterministic=not train)
    return h

  def head(self, h: jax.Array, train: bool = False,
           frozen=frozenset()) -> tuple[jax.Array, jax.Array]:
    """Last recurrent state [N, H] -> (logits [N, num_classes] float32, fc output [N, head_width])."""
    if self.last_state_dropout:
      h = self.dropout(h, deterministic=not train)
    embedding = nn.relu(self.fc(h).astype(jnp.float32))
    h = self.dropout(embedding, deterministic=not train)
    if self.head_batch_norm:
      h = self.fc_bn(h, use_running_average=not train or 'fc_bn' in frozen)
    logits = self.classifier(h)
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
      (logits [N, num_classes] float32, {'features': [N, H] last recurrent state,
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
        h = self.between(i - 1, h, train, frozen, valid)
      carry, h = getattr(self, self.rnn_name(i))(h, valid, not train)
    last = carry[-1]
    logits, embedding = self.head(last, train, frozen)
    if mirrored:
      n = logits.shape[0] // 2
      return self._mirror_average(logits), {'features': last[:n], 'embedding': embedding[:n]}
    return logits, {'features': last, 'embedding': embedding}

  def step(self, state: Sequence[Carry], frame: Mapping) -> tuple[tuple[Carry, ...], jax.Array]:
    """One frame of every sequence in inference mode (the online form of ``__call__``).

    Args:
      state: per recurrent layer its carry of [N, W_l] arrays, (c, h) of an
        LSTM, (h,) of a GRU (`init_state`; W_l = `state_widths`: with mirror
        averaging the sequence's and its mirror image's states side by side).
      frame: ``{'pose': [N, pose_dim], 'left' / 'right': [N, embedding_dim],
        'mask': [N] bool (optional)}``; with use_mask, a False entry leaves
        that sequence's state unchanged.

    Returns:
      (new state, logits [N, num_classes] of the frames seen so far).
    """
    if len(state) != len(self.lstm_widths):
      raise ValueError(f'CNNLSTM.step: state has {len(state)} layer states, the model '
                       f'{len(self.lstm_widths)} recurrent layers; start from '
                       'init_state(model, batch)')
    widths = self.state_widths()
    for i, carry in enumerate(state):
      if len(carry) != self.carry_size() or any(x.shape[-1] != widths[i] for x in carry):
        raise ValueError(f'CNNLSTM.step: state {i} has {len(carry)} arrays of widths '
                         f'{[x.shape[-1] for x in carry]}, the {self.cell} model '
                         f'{self.carry_size()} of {widths[i]}; start from init_state(model, batch)')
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
      if i:
        h = self.between(i - 1, h)
      carry = getattr(self, self.rnn_name(i)).step(tuple(state[i]), h, valid)
      new_state.append(carry)
      h = carry[-1]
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
               'use_mask', 'dtype', 'unroll', 'mirror_labels', 'cell', 'reset_after',
               'recurrent_activation', 'recurrent_dropout', 'concat_order', 'batch_norm_last',
               'fusion_batch_norm', 'fusion_dropout', 'rnn_batch_norm', 'last_state_dropout',
               'head_batch_norm')
_TUPLE_KEYS = ('pose_widths', 'hand_widths', 'fusion_widths', 'lstm_widths', 'mirror_labels')
_BOOL_KEYS = ('batch_norm', 'use_mask', 'reset_after', 'batch_norm_last', 'rnn_batch_norm',
              'last_state_dropout', 'head_batch_norm')
_FLOAT_KEYS = ('first_dropout', 'dropout_rate', 'bn_momentum', 'recurrent_dropout')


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
      elif key in ('streams', 'concat_order'):
        value = tuple(str(v) for v in value)
      elif key in ('cell', 'recurrent_activation'):
        value = str(value)
      elif key in ('head_width', 'unroll'):
        value = int(value)
      elif key in _FLOAT_KEYS:
        value = float(value)
      elif key in _BOOL_KEYS:
        value = bool(value)
      elif key in ('fusion_batch_norm', 'fusion_dropout'):  # None: the layers' defaults
        value = None if value is None else (bool if key == 'fusion_batch_norm' else float)(value)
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
  """The streaming state before the first frame: per recurrent layer zero [batch, W] arrays.

  (c, h) per LSTM, (h,) per GRU (``model.carry_size()``); W = ``model.state_widths()``.
  """
  return tuple(
      tuple(jnp.zeros((batch, w), jnp.float32)
            for _ in range(model.carry_size()))
      for w in model.state_widths())


def step(model: CNNLSTM, variables, state, pose_t=None, left_t=None, right_t=None, valid_t=None):
  """Advances the recurrent state one frame (online recognition); pure and jittable.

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
