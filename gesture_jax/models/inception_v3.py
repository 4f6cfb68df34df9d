"""Inception V3 in the Keras layout, and the Keras ImageNet weight import.

The static-gesture classifier of ch. 3 (SPEC 3): Keras's
``InceptionV3(include_top=False)`` backbone -- top-level blocks ``stem``
(Keras conv2d_1..conv2d_5 and the two max pools) and ``mixed0`` ..
``mixed10`` -- and the new head: global average pool -> ``embedding``
Dense(1024) + ReLU (the 1024-d hand embedding) -> dropout -> ``classifier``.

    >>> model = InceptionV3(num_classes=10)
    >>> variables = load_keras_weights(
    ...     'inception_v3_weights_tf_dim_ordering_tf_kernels_notop.h5', num_classes=10)
    >>> logits, out = model.apply(variables, images)  # eval; images [N, H, W, 3] in [-1, 1]
    >>> (logits, out), upd = model.apply(variables, images, train=True,
    ...     frozen=frozenset(BLOCKS[:10]), rngs={'dropout': key}, mutable=['batch_stats'])
    >>> out['features'].shape, out['embedding'].shape            # (N, 2048), (N, 1024)

Blocks named in ``frozen`` run every BatchNorm in inference mode (running
statistics used and left unchanged) even when ``train=True``, as Keras does for
layers with ``trainable=False`` (SPEC 3). Which parameters train is decided by
the optimizer masks (gesture_jax.train.freeze), not here.

Numerics follow Keras: bias-free convolutions, BatchNorm with scale=False,
epsilon 1e-3, momentum 0.99, 'same' average pooling that ignores padding.
With ``fuse_1x1=True`` (default) the 1x1 convolutions of a block that read the
same input run as one matmul (`layers.fused_conv_bn`); the parameters and the
result are the same as unfused, only faster. ``dtype=jnp.bfloat16`` computes
the backbone in bf16 (float32 parameters, BatchNorm statistics, accumulation
and head): ~1.5x the float32 train-step throughput on an AMX CPU.

Variables: ``params[block][unit] = {'kernel' [kh, kw, C_in, C_out], 'bias'
[C_out] (BN beta)}``, ``batch_stats[block][unit] = {'mean', 'var'}``, with
torchvision's unit names (``branch1x1``, ``branch5x5_1``, ``branch_pool``,
...; the stem's ``conv_1a_3x3`` .. ``conv_4a_3x3``), plus ``embedding`` and
``classifier`` Dense params. `keras_unit_order` maps them to Keras layers.
"""

from __future__ import annotations

import functools
import os
import re
from collections.abc import Mapping

import flax.linen as nn
import h5py
import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax.models.common import ParamsMismatchError, merge_params
from gesture_jax.models.layers import (EMBEDDING_DIM, ConvBN, Dtype, avg_pool_same,
                                       check_image_batch, classification_head, concat_channels,
                                       fused_conv_bn, max_pool)

BLOCKS = ('stem',) + tuple(f'mixed{i}' for i in range(11))
HEAD = ('embedding', 'classifier')
MIN_SIZE = 75  # Keras: "width and height should be no smaller than 75".
FEATURE_DIM = 2048


class Stem(nn.Module):
  """Keras conv2d_1..conv2d_5 with the two 3x3/2 max pools: [N,H,W,3] -> [N,h,w,192]."""
  dtype: Dtype = jnp.float32

  # Keras creation order of the units (= conv2d_N numbering).
  KERAS_ORDER = ('conv_1a_3x3', 'conv_2a_3x3', 'conv_2b_3x3', 'conv_3b_1x1', 'conv_4a_3x3')

  @nn.compact
  def __call__(self, x, *, use_running_average: bool):
    unit = functools.partial(ConvBN, dtype=self.dtype)
    bn = dict(use_running_average=use_running_average)
    x = unit(32, (3, 3), x.shape[-1], (2, 2), 'VALID', name='conv_1a_3x3')(x, **bn)
    x = unit(32, (3, 3), 32, padding='VALID', name='conv_2a_3x3')(x, **bn)
    x = unit(64, (3, 3), 32, name='conv_2b_3x3')(x, **bn)
    x = max_pool(x)
    x = unit(80, (1, 1), 64, padding='VALID', name='conv_3b_1x1')(x, **bn)
    x = unit(192, (3, 3), 80, padding='VALID', name='conv_4a_3x3')(x, **bn)
    return max_pool(x)


class InceptionA(nn.Module):
  """mixed0..mixed2 (35x35 at 299 input): 1x1, 5x5, double 3x3, pool branches."""
  pool_features: int
  dtype: Dtype = jnp.float32
  fuse_1x1: bool = True

  KERAS_ORDER = ('branch1x1', 'branch5x5_1', 'branch5x5_2', 'branch3x3dbl_1', 'branch3x3dbl_2',
                 'branch3x3dbl_3', 'branch_pool')

  @nn.compact
  def __call__(self, x, *, use_running_average: bool):
    unit = functools.partial(ConvBN, dtype=self.dtype)
    bn = dict(use_running_average=use_running_average)
    cin = x.shape[-1]
    b1x1 = unit(64, (1, 1), cin, name='branch1x1')
    b5x5_1 = unit(48, (1, 1), cin, name='branch5x5_1')
    b5x5_2 = unit(64, (5, 5), 48, name='branch5x5_2')
    dbl_1 = unit(64, (1, 1), cin, name='branch3x3dbl_1')
    dbl_2 = unit(96, (3, 3), 64, name='branch3x3dbl_2')
    dbl_3 = unit(96, (3, 3), 96, name='branch3x3dbl_3')
    pool = unit(self.pool_features, (1, 1), cin, name='branch_pool')
    if self.fuse_1x1:
      y1x1, y5x5, ydbl, ypool = fused_conv_bn(x, [b1x1, b5x5_1, dbl_1], pool_unit=pool, **bn)
    else:
      y1x1, y5x5, ydbl = b1x1(x, **bn), b5x5_1(x, **bn), dbl_1(x, **bn)
      ypool = pool(avg_pool_same(x), **bn)
    y5x5 = b5x5_2(y5x5, **bn)
    ydbl = dbl_3(dbl_2(ydbl, **bn), **bn)
    return concat_channels([y1x1, y5x5, ydbl, ypool])


class InceptionB(nn.Module):
  """mixed3: grid reduction 35 -> 17 (stride-2 3x3, double 3x3, max pool)."""
  dtype: Dtype = jnp.float32
  fuse_1x1: bool = True  # Nothing to fuse here; kept for a uniform interface.

  KERAS_ORDER = ('branch3x3', 'branch3x3dbl_1', 'branch3x3dbl_2', 'branch3x3dbl_3')

  @nn.compact
  def __call__(self, x, *, use_running_average: bool):
    unit = functools.partial(ConvBN, dtype=self.dtype)
    bn = dict(use_running_average=use_running_average)
    cin = x.shape[-1]
    y3x3 = unit(384, (3, 3), cin, (2, 2), 'VALID', name='branch3x3')(x, **bn)
    ydbl = unit(64, (1, 1), cin, name='branch3x3dbl_1')(x, **bn)
    ydbl = unit(96, (3, 3), 64, name='branch3x3dbl_2')(ydbl, **bn)
    ydbl = unit(96, (3, 3), 96, (2, 2), 'VALID', name='branch3x3dbl_3')(ydbl, **bn)
    return concat_channels([y3x3, ydbl, max_pool(x)])


class InceptionC(nn.Module):
  """mixed4..mixed7 (17x17): factorised 7x7 branches with c7 channels."""
  channels_7x7: int
  dtype: Dtype = jnp.float32
  fuse_1x1: bool = True

  KERAS_ORDER = ('branch1x1', 'branch7x7_1', 'branch7x7_2', 'branch7x7_3', 'branch7x7dbl_1',
                 'branch7x7dbl_2', 'branch7x7dbl_3', 'branch7x7dbl_4', 'branch7x7dbl_5',
                 'branch_pool')

  @nn.compact
  def __call__(self, x, *, use_running_average: bool):
    unit = functools.partial(ConvBN, dtype=self.dtype)
    bn = dict(use_running_average=use_running_average)
    cin, c7 = x.shape[-1], self.channels_7x7
    b1x1 = unit(192, (1, 1), cin, name='branch1x1')
    b7_1 = unit(c7, (1, 1), cin, name='branch7x7_1')
    b7_2 = unit(c7, (1, 7), c7, name='branch7x7_2')
    b7_3 = unit(192, (7, 1), c7, name='branch7x7_3')
    d7_1 = unit(c7, (1, 1), cin, name='branch7x7dbl_1')
    d7_2 = unit(c7, (7, 1), c7, name='branch7x7dbl_2')
    d7_3 = unit(c7, (1, 7), c7, name='branch7x7dbl_3')
    d7_4 = unit(c7, (7, 1), c7, name='branch7x7dbl_4')
    d7_5 = unit(192, (1, 7), c7, name='branch7x7dbl_5')
    pool = unit(192, (1, 1), cin, name='branch_pool')
    if self.fuse_1x1:
      y1x1, y7, yd7, ypool = fused_conv_bn(x, [b1x1, b7_1, d7_1], pool_unit=pool, **bn)
    else:
      y1x1, y7, yd7 = b1x1(x, **bn), b7_1(x, **bn), d7_1(x, **bn)
      ypool = pool(avg_pool_same(x), **bn)
    y7 = b7_3(b7_2(y7, **bn), **bn)
    yd7 = d7_5(d7_4(d7_3(d7_2(yd7, **bn), **bn), **bn), **bn)
    return concat_channels([y1x1, y7, yd7, ypool])


class InceptionD(nn.Module):
  """mixed8: grid reduction 17 -> 8."""
  dtype: Dtype = jnp.float32
  fuse_1x1: bool = True

  KERAS_ORDER = ('branch3x3_1', 'branch3x3_2', 'branch7x7x3_1', 'branch7x7x3_2', 'branch7x7x3_3',
                 'branch7x7x3_4')

  @nn.compact
  def __call__(self, x, *, use_running_average: bool):
    unit = functools.partial(ConvBN, dtype=self.dtype)
    bn = dict(use_running_average=use_running_average)
    cin = x.shape[-1]
    b3_1 = unit(192, (1, 1), cin, name='branch3x3_1')
    b3_2 = unit(320, (3, 3), 192, (2, 2), 'VALID', name='branch3x3_2')
    b7_1 = unit(192, (1, 1), cin, name='branch7x7x3_1')
    b7_2 = unit(192, (1, 7), 192, name='branch7x7x3_2')
    b7_3 = unit(192, (7, 1), 192, name='branch7x7x3_3')
    b7_4 = unit(192, (3, 3), 192, (2, 2), 'VALID', name='branch7x7x3_4')
    if self.fuse_1x1:
      y3, y7 = fused_conv_bn(x, [b3_1, b7_1], **bn)
    else:
      y3, y7 = b3_1(x, **bn), b7_1(x, **bn)
    y3 = b3_2(y3, **bn)
    y7 = b7_4(b7_3(b7_2(y7, **bn), **bn), **bn)
    return concat_channels([y3, y7, max_pool(x)])


class InceptionE(nn.Module):
  """mixed9, mixed10 (8x8): expanded filter banks, 2048 output channels."""
  dtype: Dtype = jnp.float32
  fuse_1x1: bool = True

  KERAS_ORDER = ('branch1x1', 'branch3x3_1', 'branch3x3_2a', 'branch3x3_2b', 'branch3x3dbl_1',
                 'branch3x3dbl_2', 'branch3x3dbl_3a', 'branch3x3dbl_3b', 'branch_pool')

  @nn.compact
  def __call__(self, x, *, use_running_average: bool):
    unit = functools.partial(ConvBN, dtype=self.dtype)
    bn = dict(use_running_average=use_running_average)
    cin = x.shape[-1]
    b1x1 = unit(320, (1, 1), cin, name='branch1x1')
    b3_1 = unit(384, (1, 1), cin, name='branch3x3_1')
    b3_2a = unit(384, (1, 3), 384, name='branch3x3_2a')
    b3_2b = unit(384, (3, 1), 384, name='branch3x3_2b')
    d3_1 = unit(448, (1, 1), cin, name='branch3x3dbl_1')
    d3_2 = unit(384, (3, 3), 448, name='branch3x3dbl_2')
    d3_3a = unit(384, (1, 3), 384, name='branch3x3dbl_3a')
    d3_3b = unit(384, (3, 1), 384, name='branch3x3dbl_3b')
    pool = unit(192, (1, 1), cin, name='branch_pool')
    if self.fuse_1x1:
      y1x1, y3, yd3, ypool = fused_conv_bn(x, [b1x1, b3_1, d3_1], pool_unit=pool, **bn)
    else:
      y1x1, y3, yd3 = b1x1(x, **bn), b3_1(x, **bn), d3_1(x, **bn)
      ypool = pool(avg_pool_same(x), **bn)
    yd3 = d3_2(yd3, **bn)
    return concat_channels(
        [y1x1, b3_2a(y3, **bn),
         b3_2b(y3, **bn),
         d3_3a(yd3, **bn),
         d3_3b(yd3, **bn), ypool])


def _backbone_blocks(dtype: Dtype, fuse_1x1: bool) -> list[nn.Module]:
  """The 12 top-level blocks, unbound, in network (= Keras creation) order."""
  kw = dict(dtype=dtype, fuse_1x1=fuse_1x1)
  return ([Stem(dtype=dtype, name='stem')] +
          [InceptionA(p, **kw, name=f'mixed{i}') for i, p in enumerate((32, 64, 64))] +
          [InceptionB(**kw, name='mixed3')] +
          [InceptionC(c7, **kw, name=f'mixed{4 + i}') for i, c7 in enumerate((128, 160, 160, 192))
          ] + [InceptionD(**kw, name='mixed8')] +
          [InceptionE(**kw, name=f'mixed{9 + i}') for i in range(2)])


def keras_unit_order() -> list[tuple[str, str]]:
  """(block, unit) of the 94 ConvBN units in Keras creation order.

  The k-th entry is Keras-2's ``conv2d_{k+1}`` / ``batch_normalization_{k+1}``.
  """
  order = []
  for block in _backbone_blocks(jnp.float32, True):
    order += [(block.name, unit) for unit in type(block).KERAS_ORDER]
  return order


class InceptionV3(nn.Module):
  """Inception V3 backbone (Keras layout) + the embedding/classifier head.

  Attributes:
    num_classes: classifier outputs.
    dropout_rate: dropout between embedding and classifier (train only).
    dtype: compute dtype (e.g. jnp.bfloat16); parameters, BN statistics and
      the head stay float32.
    fuse_1x1: run each block's same-input 1x1 convolutions as one matmul.
  """
  num_classes: int
  dropout_rate: float = 0.5
  dtype: Dtype = jnp.float32
  fuse_1x1: bool = True

  @nn.compact
  def __call__(
      self, x: jax.Array, train: bool = False, frozen: frozenset[str] = frozenset()
  ) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Classifies a batch of images.

    Args:
      x: [N, H, W, 3] float images in [-1, 1] (Keras ``preprocess_input``),
        H, W >= 75.
      train: batch statistics in BatchNorm (outside `frozen`) and dropout
        (needs rngs={'dropout': key}).
      frozen: top-level block names (see BLOCKS) whose BatchNorm stays in
        inference mode.

    Returns:
      (logits [N, num_classes] float32, {'features': [N, 2048] pooled backbone
      output, 'embedding': [N, 1024] after ReLU}).
    """
    check_image_batch(x, MIN_SIZE, 'InceptionV3')
    unknown = set(frozen) - set(BLOCKS) - set(HEAD)
    if unknown:
      raise ValueError(f'InceptionV3: unknown block names in frozen: {sorted(unknown)}; '
                       f'blocks are {BLOCKS}')
    x = x.astype(self.dtype)
    for block in _backbone_blocks(self.dtype, self.fuse_1x1):
      x = block(x, use_running_average=(not train) or block.name in frozen)
    features = jnp.mean(x.astype(jnp.float32), axis=(1, 2))
    logits, embedding = classification_head(features, self.num_classes, self.dropout_rate, train)
    return logits, {'features': features, 'embedding': embedding}


# ----------------------------------------------------------------------------
# Keras .h5 weight import.
# ----------------------------------------------------------------------------


class KerasWeightsError(ValueError):
  """A Keras weights file that does not fit our Inception V3."""


_KERAS_LAYER = re.compile(r'^(conv2d|batch_normalization)(?:_(\d+))?$')
_BN_MAP = {
    'beta': ('params', 'bias'), 'moving_mean': ('batch_stats', 'mean'),
    'moving_variance': ('batch_stats', 'var')
}


def _attr_list(group: h5py.Group, name: str) -> list[str] | None:
  """A Keras string-list attribute, also in its chunked form (name0, name1, ...)."""
  if name in group.attrs:
    values = list(np.atleast_1d(group.attrs[name]))
  elif f'{name}0' in group.attrs:
    values, i = [], 0
    while f'{name}{i}' in group.attrs:
      values += list(np.atleast_1d(group.attrs[f'{name}{i}']))
      i += 1
  else:
    return None
  return [v.decode('utf8') if isinstance(v, bytes) else str(v) for v in values]


@functools.lru_cache(maxsize=1)
def _backbone_shapes() -> dict[str, dict]:
  """Shapes of the backbone variables (as InceptionV3.init makes them), head removed."""
  shapes = jax.eval_shape(
      InceptionV3(1).init, jax.random.key(0),
      jax.ShapeDtypeStruct((1, MIN_SIZE, MIN_SIZE, 3), jnp.float32))
  return {
      'params': {k: v for k, v in shapes['params'].items() if k not in HEAD},
      'batch_stats': dict(shapes['batch_stats'])
  }


def _keras_name(prefix: str, number: int) -> str:
  return prefix if number == 0 else f'{prefix}_{number}'


def _read_keras_layers(path: str) -> tuple[dict[str, dict[str, dict[str, np.ndarray]]], str]:
  """({'conv2d'|'batch_normalization': {layer: {weight: array}}}, keras_version) of a .h5."""
  try:
    f = h5py.File(path, 'r')
  except FileNotFoundError:
    raise FileNotFoundError(f'{path}: no such Keras weights file') from None
  except OSError as e:
    raise KerasWeightsError(f'{path}: not a readable HDF5 file ({e})') from None
  layers: dict[str, dict[str, dict[str, np.ndarray]]] = {'conv2d': {}, 'batch_normalization': {}}
  with f:
    # A full model saved with model.save('x.h5') keeps its weights under 'model_weights'.
    root = f['model_weights'] if isinstance(f.get('model_weights'), h5py.Group) else f
    layer_names = _attr_list(root, 'layer_names')
    if layer_names is None:
      raise KerasWeightsError(
          f"{path}: not a Keras legacy-HDF5 weights file (no 'layer_names' attribute; "
          f"Keras-3 '.weights.h5' files are not supported, save with "
          f"keras.src.legacy.saving.legacy_h5_format.save_weights_to_hdf5_group)")
    for layer in layer_names + ['top_level_model_weights']:
      if layer not in root:
        if layer == 'top_level_model_weights':
          continue
        raise KerasWeightsError(f'{path}: layer {layer!r} is listed but has no group')
      group = root[layer]
      weight_names = _attr_list(group, 'weight_names') or []
      if not weight_names:
        continue
      m = _KERAS_LAYER.match(layer)
      if m is None:
        hint = (' (an include_top=True file? use the "_notop" weights)'
                if layer == 'predictions' else '')
        raise KerasWeightsError(f'{path}: unexpected weights in layer {layer!r}: '
                                f'{weight_names}{hint}')
      weights = {}
      for wname in weight_names:
        key = wname.split('/')[-1].split(':')[0]
        try:
          value = np.asarray(group[wname])
        except (KeyError, OSError) as e:
          raise KerasWeightsError(f'{path}: cannot read weight {wname!r} of layer '
                                  f'{layer!r} ({e})') from None
        if key in weights:
          raise KerasWeightsError(f'{path}: layer {layer!r} has two weights named {key!r}')
        weights[key] = value
      layers[m.group(1)][layer] = weights
    version = root.attrs.get('keras_version', b'')
    version = version.decode('utf8') if isinstance(version, bytes) else str(version)
  return layers, version


def _ordered(path: str, prefix: str, layers: Mapping[str, dict], count: int,
             keras_version: str) -> list[str]:
  """Layer names sorted by their Keras number; checks there are `count` in a row."""
  by_number = {int(_KERAS_LAYER.match(name).group(2) or 0): name for name in layers}
  numbers = sorted(by_number)
  if not numbers:
    raise KerasWeightsError(f'{path}: no {prefix} layers with weights found '
                            f'(expected {count})')
  # Keras numbers layers in creation order: Keras 2 from 1 (conv2d_1), Keras 3
  # from 0 ('conv2d'), or later if that session had built layers before.
  if keras_version.startswith(('1.', '2.')):
    start = 1
  else:
    start = 0 if numbers[0] <= 1 else numbers[0]
  expected = set(range(start, start + count))
  missing = sorted(expected - set(numbers))
  extra = sorted(set(numbers) - expected)
  if missing or extra:
    parts = []
    if missing:
      parts.append('missing ' + ', '.join(_keras_name(prefix, n) for n in missing))
    if extra:
      parts.append('unexpected ' + ', '.join(_keras_name(prefix, n) for n in extra))
    first, last = _keras_name(prefix, start), _keras_name(prefix, start + count - 1)
    raise KerasWeightsError(f'{path}: expected {count} {prefix} layers {first}..{last} of '
                            f'InceptionV3(include_top=False), found {len(numbers)}: ' +
                            '; '.join(parts))
  return [by_number[n] for n in numbers]


def load_keras_weights(h5_path: str | os.PathLike, num_classes: int, *,
                       seed: int = 0) -> dict[str, dict]:
  """Variables for `InceptionV3(num_classes)` from a Keras InceptionV3 .h5 file.

  Reads the legacy HDF5 weights layout of ``InceptionV3(include_top=False)``:
  (a) keras-applications' ``inception_v3_weights_tf_dim_ordering_tf_kernels_notop.h5``
  (Keras-2 names conv2d_1..conv2d_94, batch_normalization_1.., weights
  'kernel:0', 'beta:0', 'moving_mean:0', 'moving_variance:0'), or (b) a file
  written by Keras 3's legacy writer (names conv2d, conv2d_1, .., weights
  'conv2d/kernel'); a full ``model.save('x.h5')`` file also works. Layers are
  matched by Keras creation order (`keras_unit_order`) and merged into the
  model's variables with `merge_params`; the head (``embedding``,
  ``classifier``) is left out of the merge (``dont_load``) and freshly
  initialised from `seed` (`fresh_head`).

  Args:
    h5_path: the .h5 file.
    num_classes: classifier outputs of the new head.
    seed: PRNG seed of the head initialisation.

  Returns:
    {'params': ..., 'batch_stats': ...} float32, ready for InceptionV3(num_classes).apply.

  Raises:
    FileNotFoundError: no such file.
    KerasWeightsError (a ValueError): not an HDF5/Keras weights file, or a
      missing, unexpected, mis-shaped (all of them named) or non-finite weight,
      with the file.
  """
  path = os.fspath(h5_path)
  order = keras_unit_order()
  layers, version = _read_keras_layers(path)
  conv_names = _ordered(path, 'conv2d', layers['conv2d'], len(order), version)
  bn_names = _ordered(path, 'batch_normalization', layers['batch_normalization'], len(order),
                      version)
  loaded: dict[str, dict] = {'params': {}, 'batch_stats': {}}
  keras_names = {}  # our path -> the file's layer/weight, for the error messages

  def put(collection, block, unit, ours, layer, key, value):
    if not np.all(np.isfinite(value)):
      raise KerasWeightsError(f'{path}: weight {layer}/{key} contains NaN or inf')
    loaded[collection].setdefault(block,
                                  {}).setdefault(unit, {})[ours] = (jnp.asarray(value, jnp.float32))
    keras_names[f'{collection}/{block}/{unit}/{ours}'] = f'{layer}/{key}'

  for (block, unit), conv, bn in zip(order, conv_names, bn_names):
    conv_w, bn_w = layers['conv2d'][conv], layers['batch_normalization'][bn]
    if set(conv_w) != {'kernel'}:
      raise KerasWeightsError(f'{path}: layer {conv} ({block}/{unit}) has weights '
                              f'{sorted(conv_w)}, expected only kernel (use_bias=False)')
    missing, extra = set(_BN_MAP) - set(bn_w), set(bn_w) - set(_BN_MAP)
    if missing or extra:
      raise KerasWeightsError(
          f'{path}: layer {bn} ({block}/{unit}): ' +
          (f'missing {", ".join(f"{bn}/{k}" for k in sorted(missing))} ' if missing else '') +
          (f'unexpected {", ".join(f"{bn}/{k}" for k in sorted(extra))} ' if extra else '') +
          '(expected beta, moving_mean, moving_variance: BatchNorm(scale=False))')
    put('params', block, unit, 'kernel', conv, 'kernel', conv_w['kernel'])
    for key, (collection, ours) in _BN_MAP.items():
      put(collection, block, unit, ours, bn, key, bn_w[key])

  shapes = _backbone_shapes()
  initialized = {
      'params': {**shapes['params'], **fresh_head(num_classes, seed)},
      'batch_stats': shapes['batch_stats']
  }
  try:
    return merge_params(loaded, initialized, dont_load=[f'params/{h}/.*' for h in HEAD])
  except ParamsMismatchError as e:
    raise KerasWeightsError(f'{path}: ' + e.describe(lambda p: keras_names.get(p, p))) from None


def fresh_head(num_classes: int, seed: int = 0) -> dict[str, dict[str, jax.Array]]:
  """Newly initialised ``embedding`` and ``classifier`` params for `num_classes`.

  Glorot-uniform kernels (Keras's Dense default) and zero biases, drawn with
  NumPy from `seed` so that building them compiles nothing.

  Returns:
    {'embedding': {'kernel' [2048, 1024], 'bias' [1024]},
     'classifier': {'kernel' [1024, num_classes], 'bias' [num_classes]}} float32.
  """
  rng = np.random.default_rng(seed)

  def glorot(fan_in, fan_out):
    limit = np.sqrt(6.0 / (fan_in + fan_out))
    return jnp.asarray(rng.uniform(-limit, limit, (fan_in, fan_out)).astype(np.float32))

  return {
      'embedding': {
          'kernel': glorot(FEATURE_DIM, EMBEDDING_DIM), 'bias': jnp.zeros((EMBEDDING_DIM,),
                                                                          jnp.float32)
      }, 'classifier': {
          'kernel': glorot(EMBEDDING_DIM, num_classes), 'bias': jnp.zeros((num_classes,),
                                                                          jnp.float32)
      }
  }
