"""Inception V3: Keras parity (both .h5 layouts), weight-import errors, freezing, bf16.

The reference is Keras 3's own ``keras.applications.InceptionV3`` (JAX
backend) with randomised BatchNorm statistics, saved both by Keras 3's
legacy HDF5 writer and in the keras-applications (Keras 2) layout.
"""

import os

os.environ.setdefault('KERAS_BACKEND', 'jax')  # Must precede the first keras import.

import re

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.models import inception_v3 as iv3

SIZE, BATCH, CLASSES = 75, 2, 10
FROZEN_0_8 = frozenset(iv3.BLOCKS[:10])  # stem, mixed0 .. mixed8

# ----------------------------------------------------------------------------
# Fixtures: a Keras model with non-trivial statistics, its two .h5 files.
# ----------------------------------------------------------------------------


def _keras2_name(name: str) -> str:
  """Keras-3 auto name -> the Keras-2 name of the same layer (numbers from 1)."""
  if name == 'input_layer':
    return 'input_1'
  m = re.fullmatch(
      r'(conv2d|batch_normalization|activation|max_pooling2d|average_pooling2d|'
      r'concatenate)(?:_(\d+))?', name)
  return f'{m.group(1)}_{int(m.group(2) or 0) + 1}' if m else name


def write_keras2_h5(path, model):
  """The keras-applications layout: layer_names/weight_names attrs, 'x/kernel:0' datasets."""
  with h5py.File(path, 'w') as f:
    f.attrs['layer_names'] = np.array([_keras2_name(l.name).encode() for l in model.layers])
    f.attrs['backend'] = b'tensorflow'
    f.attrs['keras_version'] = b'2.1.5'
    for layer in model.layers:
      name = _keras2_name(layer.name)
      group = f.create_group(name)
      names = [f'{name}/{w.name}:0' for w in layer.weights]
      group.attrs['weight_names'] = np.array([n.encode() for n in names], dtype='S')
      for n, w in zip(names, layer.weights):
        group.create_dataset(n, data=np.asarray(w.numpy()))


@pytest.fixture(scope='module')
def keras_model():
  import keras
  if keras.backend.backend() != 'jax':
    pytest.skip('keras was imported with another backend before this module')
  rng = np.random.default_rng(0)

  def numpy_uniform(shape, minval=0.0, maxval=1.0, dtype=None, seed=None):
    del seed  # Keras compiles one jax.random program per kernel shape (~25 s in all).
    return jnp.asarray(rng.uniform(minval, maxval, shape), dtype or 'float32')

  with pytest.MonkeyPatch.context() as mp:
    mp.setattr(keras.src.backend.random, 'uniform', numpy_uniform)
    model = keras.applications.InceptionV3(include_top=False, weights=None,
                                           input_shape=(SIZE, SIZE, 3))
  for layer in model.layers:
    if isinstance(layer, keras.layers.BatchNormalization):
      assert [w.name for w in layer.weights] == ['beta', 'moving_mean', 'moving_variance']
      c = layer.weights[0].shape[0]
      layer.set_weights([rng.normal(0, 0.1, c), rng.normal(0, 0.1, c), rng.uniform(0.5, 2.0, c)])
  return model


@pytest.fixture(scope='module')
def h5_files(keras_model, tmp_path_factory):
  from keras.src.legacy.saving import legacy_h5_format
  d = tmp_path_factory.mktemp('keras_h5')
  k3, k2 = d / 'keras3_legacy.h5', d / 'inception_v3_weights_tf_dim_ordering_tf_kernels_notop.h5'
  with h5py.File(k3, 'w') as f:
    legacy_h5_format.save_weights_to_hdf5_group(f, keras_model)
  write_keras2_h5(k2, keras_model)
  return k3, k2


@pytest.fixture(scope='module')
def images():
  return np.random.default_rng(1).uniform(-1, 1, (BATCH, SIZE, SIZE, 3)).astype(np.float32)


@pytest.fixture(scope='module')
def variables(h5_files):
  return iv3.load_keras_weights(h5_files[1], CLASSES, seed=0)


def run_once(fn, *args):
  """fn(*args) compiled at LLVM -O0: half the XLA:CPU compile time, same HLO."""
  return jax.jit(fn).lower(*args).compile(compiler_options={'xla_backend_optimization_level': 0})(
      *args)


@pytest.fixture(scope='module')
def eval_outputs(variables, images):
  return run_once(lambda v, x: iv3.InceptionV3(CLASSES).apply(v, x, train=False), variables, images)


# ----------------------------------------------------------------------------
# Keras parity and parameter counts.
# ----------------------------------------------------------------------------


def test_features_match_keras_for_both_h5_layouts(keras_model, h5_files, images, variables,
                                                  eval_outputs):
  import keras
  v3 = iv3.load_keras_weights(h5_files[0], CLASSES, seed=0)
  # Both layouts describe the same weights: identical variables.
  assert jax.tree.structure(v3) == jax.tree.structure(variables)
  for a, b in zip(jax.tree.leaves(v3), jax.tree.leaves(variables)):
    np.testing.assert_array_equal(a, b)
  pooled = keras.layers.GlobalAveragePooling2D()(keras_model.output)
  reference = keras.Model(keras_model.input, pooled)
  tv = [w.value for w in reference.trainable_variables]
  ntv = [w.value for w in reference.non_trainable_variables]
  keras_features = run_once(lambda tv, ntv, x: reference.stateless_call(tv, ntv, x)[0], tv, ntv,
                            images)
  logits, out = eval_outputs
  assert out['features'].shape == (BATCH, 2048)
  assert out['embedding'].shape == (BATCH, 1024) and logits.shape == (BATCH, CLASSES)
  assert float(jnp.std(keras_features)) > 0.05  # the comparison is not between zeros
  np.testing.assert_allclose(out['features'], keras_features, atol=1e-4, rtol=0)
  assert np.all(np.asarray(out['embedding']) >= 0)  # after ReLU


def test_parameter_counts_match_keras(keras_model, variables):
  count = lambda tree: sum(int(np.prod(a.shape)) for a in jax.tree.leaves(tree))
  backbone = {k: v for k, v in variables['params'].items() if k not in iv3.HEAD}
  trainable = sum(int(np.prod(w.shape)) for w in keras_model.trainable_weights)
  non_trainable = sum(int(np.prod(w.shape)) for w in keras_model.non_trainable_weights)
  assert (trainable, non_trainable) == (21_768_352, 34_432)  # Keras's documented counts
  assert count(backbone) == trainable
  assert count(variables['batch_stats']) == non_trainable
  assert keras_model.count_params() == count(backbone) + count(variables['batch_stats'])
  head = variables['params']
  assert head['embedding']['kernel'].shape == (2048, 1024)
  assert head['classifier']['kernel'].shape == (1024, CLASSES)


def test_keras_unit_order_covers_every_unit_once():
  order = iv3.keras_unit_order()
  shapes = jax.eval_shape(
      iv3.InceptionV3(CLASSES).init, jax.random.key(0),
      jax.ShapeDtypeStruct((1, SIZE, SIZE, 3), jnp.float32))
  units = {(b, u) for b, block in shapes['params'].items() if b not in iv3.HEAD for u in block}
  assert len(order) == 94 and len(set(order)) == 94 and set(order) == units
  # Keras's conv2d_1..conv2d_5 are the stem; conv2d_94 is mixed10's pool branch.
  assert [b for b, _ in order[:5]] == ['stem'] * 5 and order[-1] == ('mixed10', 'branch_pool')


# ----------------------------------------------------------------------------
# Import errors (synthetic files from our own shapes: no Keras needed).
# ----------------------------------------------------------------------------


def _constant_keras_weights():
  """[(conv_kernel, beta, mean, var)] in Keras order with our shapes.

  Each layer's arrays are constant with a value that encodes its Keras
  number, so a wrong layer order shows, and the files stay tiny (HDF5 fill
  values are not written to disk).
  """
  shapes = jax.eval_shape(
      iv3.InceptionV3(CLASSES).init, jax.random.key(0),
      jax.ShapeDtypeStruct((1, SIZE, SIZE, 3), jnp.float32))
  out = []
  for k, (block, unit) in enumerate(iv3.keras_unit_order(), start=1):
    shape = shapes['params'][block][unit]['kernel'].shape
    c = shape[-1]
    out.append((np.full(shape, 0.01 * k, np.float32), np.full(c, -0.01 * k, np.float32),
                np.full(c, 0.02 * k, np.float32), np.full(c, 1 + 0.01 * k, np.float32)))
  return out


def write_synthetic_h5(path, weights, *, keras3=False, offset=0, edit=None):
  """A weights file in the Keras-2 (default) or Keras-3 legacy layout.

  edit(layers) may change the {layer_name: {weight_name: array}} dict first.
  """
  layers_ = {}
  for k, (kernel, beta, mean, var) in enumerate(weights):
    n = k + offset + (0 if keras3 else 1)
    conv = 'conv2d' if n == 0 else f'conv2d_{n}'
    bn = 'batch_normalization' if n == 0 else f'batch_normalization_{n}'
    layers_[conv] = {'kernel': kernel}
    layers_[bn] = {'beta': beta, 'moving_mean': mean, 'moving_variance': var}
  if edit:
    edit(layers_)
  with h5py.File(path, 'w') as f:
    f.attrs['layer_names'] = np.array([n.encode() for n in ['input_1'] + list(layers_)])
    f.attrs['backend'] = b'jax' if keras3 else b'tensorflow'
    f.attrs['keras_version'] = b'3.16.0' if keras3 else b'2.1.5'
    f.create_group('input_1').attrs['weight_names'] = np.array([], dtype='S')
    for name, ws in layers_.items():
      g = f.create_group(name)
      full = [f'{name}/{w}' if keras3 else f'{name}/{w}:0' for w in ws]
      g.attrs['weight_names'] = np.array([n.encode() for n in full])
      for n, arr in zip(full, ws.values()):
        arr = np.asarray(arr)
        if arr.size > 1 and np.all(arr == arr.flat[0]):
          g.create_dataset(n, shape=arr.shape, dtype=arr.dtype, fillvalue=arr.flat[0])
        else:
          g.create_dataset(n, data=arr)
  return path


@pytest.fixture(scope='module')
def synthetic():
  return _constant_keras_weights()


def test_synthetic_layouts_load_identically(tmp_path, synthetic):
  a = iv3.load_keras_weights(write_synthetic_h5(tmp_path / 'k2.h5', synthetic), 3)
  b = iv3.load_keras_weights(write_synthetic_h5(tmp_path / 'k3.h5', synthetic, keras3=True), 3)
  # A Keras-3 session that built layers before numbers them from conv2d_94 on.
  c = iv3.load_keras_weights(
      write_synthetic_h5(tmp_path / 'k3o.h5', synthetic, keras3=True, offset=94), 3)
  for x, y, z in zip(jax.tree.leaves(a), jax.tree.leaves(b), jax.tree.leaves(c)):
    np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(x, z)
  # conv2d_5 is the stem's last conv; batch_normalization_94 is mixed10's pool branch.
  np.testing.assert_array_equal(a['params']['stem']['conv_4a_3x3']['kernel'], synthetic[4][0])
  np.testing.assert_array_equal(a['batch_stats']['mixed10']['branch_pool']['var'], synthetic[93][3])
  np.testing.assert_array_equal(a['params']['mixed10']['branch_pool']['bias'], synthetic[93][1])


def test_head_is_seeded_and_glorot(tmp_path, synthetic):
  path = write_synthetic_h5(tmp_path / 'w.h5', synthetic)
  a, b = (iv3.load_keras_weights(path, CLASSES, seed=s) for s in (0, 0))
  c = iv3.load_keras_weights(path, CLASSES, seed=1)
  for name, (fan_in, fan_out) in zip(iv3.HEAD, ((2048, 1024), (1024, CLASSES))):
    kernel = np.asarray(a['params'][name]['kernel'])
    np.testing.assert_array_equal(kernel, b['params'][name]['kernel'])
    assert not np.allclose(kernel, c['params'][name]['kernel'])
    limit = np.sqrt(6 / (fan_in + fan_out))  # glorot_uniform, Keras's Dense default
    assert np.abs(kernel).max() <= limit and np.abs(kernel).max() > 0.9 * limit
    np.testing.assert_array_equal(a['params'][name]['bias'], 0)
  np.testing.assert_array_equal(c['params']['mixed5']['branch7x7_2']['kernel'],
                                a['params']['mixed5']['branch7x7_2']['kernel'])


def _drop(name):
  return lambda d: d.pop(name)


def _set(layer, weight, value):

  def edit(d):
    d[layer][weight] = value(d[layer][weight]) if callable(value) else value

  return edit


ERROR_CASES = {
    'missing layer': (_drop('batch_normalization_7'), r'missing batch_normalization_7'),
    'missing conv': (_drop('conv2d_40'), r'missing conv2d_40'),
    'mis-shaped kernel': (_set('conv2d_5', 'kernel', lambda a: a[:, :, :, :100]),
                          r'conv2d_5/kernel has shape \(3, 3, 80, 100\), '
                          r'expected \(3, 3, 80, 192\)'),
    'mis-shaped variance': (_set('batch_normalization_9', 'moving_variance', np.ones(3)),
                            r'batch_normalization_9/moving_variance has shape \(3,\)'),
    'unexpected gamma': (_set('batch_normalization_2', 'gamma',
                              np.ones(32, np.float32)), r'unexpected batch_normalization_2/gamma'),
    'missing beta':
        (lambda d: d['batch_normalization_3'].pop('beta'), r'missing batch_normalization_3/beta'),
    'unexpected bias': (_set('conv2d_8', 'bias', np.zeros(64, np.float32)), r'conv2d_8'),
    'unexpected layer': (lambda d: d.update(predictions={'kernel': np.ones(
        (2048, 1000))}), r"unexpected weights in layer 'predictions'.*include_top"),
    'extra conv': (lambda d: d.update(conv2d_95={'kernel': np.ones(
        (1, 1, 2, 2))}), r'unexpected conv2d_95'),
    'nan': (_set('conv2d_11', 'kernel',
                 lambda a: np.where(np.arange(a.size).reshape(a.shape) == 7, np.nan, a)),
            r'conv2d_11/kernel contains NaN'),
}


@pytest.mark.parametrize('case', sorted(ERROR_CASES))
def test_bad_weights_are_named(tmp_path, synthetic, case):
  edit, pattern = ERROR_CASES[case]
  path = write_synthetic_h5(tmp_path / 'bad.h5', synthetic, edit=edit)
  with pytest.raises(ValueError, match=pattern) as info:
    iv3.load_keras_weights(path, CLASSES)
  assert str(path) in str(info.value)


def test_every_misshaped_weight_is_named_in_one_error(tmp_path, synthetic):

  def edit(d):
    d['conv2d_5']['kernel'] = d['conv2d_5']['kernel'][:, :, :, :100]
    d['batch_normalization_9']['moving_variance'] = np.ones(3, np.float32)
    d['conv2d_94']['kernel'] = np.ones((1, 1, 2048, 7), np.float32)

  path = write_synthetic_h5(tmp_path / 'bad.h5', synthetic, edit=edit)
  with pytest.raises(iv3.KerasWeightsError) as info:
    iv3.load_keras_weights(path, CLASSES)
  lines = str(info.value).splitlines()
  assert lines[0] == f'{path}: 0 missing, 0 unexpected and 3 mis-shaped parameters ' \
                     '(not covered by dont_load):'
  assert sorted(lines[1:]) == sorted([
      '  conv2d_5/kernel has shape (3, 3, 80, 100), expected (3, 3, 80, 192)',
      '  conv2d_94/kernel has shape (1, 1, 2048, 7), expected (1, 1, 2048, 192)',
      '  batch_normalization_9/moving_variance has shape (3,), expected (64,)'
  ])


def test_unreadable_files_are_named(tmp_path, synthetic):
  garbage = tmp_path / 'garbage.h5'
  garbage.write_bytes(b'this is not an HDF5 file' * 100)
  good = write_synthetic_h5(tmp_path / 'good.h5', synthetic)
  truncated = tmp_path / 'truncated.h5'
  truncated.write_bytes(good.read_bytes()[:good.stat().st_size // 2])
  no_layers = tmp_path / 'not_weights.h5'
  with h5py.File(no_layers, 'w') as f:
    f.create_dataset('x', data=np.ones(3))
  for path, pattern in ((garbage, 'not a readable HDF5'), (truncated, 'HDF5|cannot read'),
                        (no_layers, "no 'layer_names'")):
    with pytest.raises(ValueError, match=pattern) as info:
      iv3.load_keras_weights(path, CLASSES)
    assert str(path) in str(info.value)
  with pytest.raises(FileNotFoundError, match='missing.h5'):
    iv3.load_keras_weights(tmp_path / 'missing.h5', CLASSES)


# ----------------------------------------------------------------------------
# Freezing: frozen blocks keep BatchNorm in inference mode.
# ----------------------------------------------------------------------------


def _train_apply(frozen, variables, images):
  model = iv3.InceptionV3(CLASSES)
  return run_once(
      lambda v, x: model.apply(v, x, train=True, frozen=frozen, rngs={'dropout': jax.random.key(0)},
                               mutable=['batch_stats']), variables, images)


def test_frozen_blocks_keep_batch_stats(variables, images):
  (_, _), updates = _train_apply(FROZEN_0_8, variables, images)
  new, old = updates['batch_stats'], variables['batch_stats']
  for block in iv3.BLOCKS:
    leaves = zip(jax.tree.leaves(new[block]), jax.tree.leaves(old[block]))
    same = all(np.array_equal(a, b) for a, b in leaves)
    assert same == (block in FROZEN_0_8), block


def test_fully_frozen_train_step_equals_eval(variables, images, eval_outputs):
  everything = frozenset(iv3.BLOCKS)
  (_, out), updates = _train_apply(everything, variables, images)
  _, reference = eval_outputs
  np.testing.assert_array_equal(out['features'], reference['features'])
  np.testing.assert_array_equal(out['embedding'], reference['embedding'])
  for a, b in zip(jax.tree.leaves(updates['batch_stats']),
                  jax.tree.leaves(variables['batch_stats'])):
    np.testing.assert_array_equal(a, b)


def test_bad_inputs_raise(variables, images):
  model = iv3.InceptionV3(CLASSES)
  with pytest.raises(ValueError, match='smaller than the minimum 75x75'):
    model.apply(variables, images[:, :74])
  with pytest.raises(ValueError, match=r'\[N, H, W, 3\]'):
    model.apply(variables, images[..., :1])
  with pytest.raises(ValueError, match="unknown block names in frozen: \\['mixed11'\\]"):
    model.apply(variables, images, frozen=frozenset({'mixed11'}))


# ----------------------------------------------------------------------------
# Fused 1x1 convolutions and bf16 compute are the same model.
# ----------------------------------------------------------------------------

BLOCK_CASES = {
    'A': (lambda fuse: iv3.InceptionA(64, fuse_1x1=fuse), (2, 9, 9, 288)),
    'C': (lambda fuse: iv3.InceptionC(160, fuse_1x1=fuse), (2, 9, 9, 768)),
    'D': (lambda fuse: iv3.InceptionD(fuse_1x1=fuse), (2, 9, 9, 768)),
    'E': (lambda fuse: iv3.InceptionE(fuse_1x1=fuse), (2, 5, 5, 1280)),
}


def _random_block_variables(block, shape, seed=0):
  spec = jax.eval_shape(
      lambda: block.init(jax.random.key(0), jnp.zeros(shape), use_running_average=False))
  tree = jax.tree.structure(spec)
  rng = np.random.default_rng(seed)
  values = []
  for path, leaf in jax.tree_util.tree_flatten_with_path(spec)[0]:
    if path[-1].key == 'var':
      values.append(rng.uniform(0.5, 2.0, leaf.shape).astype(np.float32))
    else:
      values.append(rng.normal(0, 0.1, leaf.shape).astype(np.float32))
  return jax.tree.unflatten(tree, values)


@pytest.mark.parametrize('name', sorted(BLOCK_CASES))
def test_fused_1x1_block_equals_unfused(name):
  make, shape = BLOCK_CASES[name]
  v = _random_block_variables(make(True), shape)
  x = np.random.default_rng(1).normal(0, 1, shape).astype(np.float32)
  run = jax.jit(lambda v, x: [[
      make(fuse).apply(v, x, use_running_average=not train, mutable=['batch_stats']) for fuse in
      (True, False)
  ] for train in (False, True)])
  for train, ((y_fused, s_fused), (y_plain, s_plain)) in zip((False, True), run(v, x)):
    # Float32 rounding (sums reordered), relative to the output scale; batch
    # statistics of 2x9x9 pixels amplify it in train mode.
    tol = (1e-3 if train else 2e-5) * float(np.abs(y_plain).max())
    np.testing.assert_allclose(y_fused, y_plain, rtol=0, atol=tol)
    for a, b in zip(jax.tree.leaves(s_fused), jax.tree.leaves(s_plain)):
      np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_bfloat16_block_matches_float32_and_its_gradients():
  make, shape = BLOCK_CASES['C']
  v = _random_block_variables(make(True), shape)
  x = np.random.default_rng(1).normal(0, 1, shape).astype(np.float32)

  @jax.jit
  def run(params):

    def loss(params, dtype):
      block = iv3.InceptionC(160, dtype=dtype)
      y = block.apply({'params': params, 'batch_stats': v['batch_stats']}, x.astype(dtype),
                      use_running_average=True)
      return jnp.sum(y.astype(jnp.float32)**2), y

    return [
        jax.value_and_grad(loss, has_aux=True)(params, dt) for dt in (jnp.float32, jnp.bfloat16)
    ]

  ((_, y32), g32), ((_, y16), g16) = run(v['params'])
  assert y16.dtype == jnp.bfloat16
  rel = float(jnp.max(jnp.abs(y16.astype(jnp.float32) - y32)) / jnp.max(jnp.abs(y32)))
  assert rel < 3e-2
  for a, b in zip(jax.tree.leaves(g32), jax.tree.leaves(g16)):
    cosine = float(jnp.sum(a * b) / jnp.sqrt(jnp.sum(a * a) * jnp.sum(b * b)))
    assert cosine > 0.99


def test_bfloat16_network_gradients_run_and_track_float32(variables, images, eval_outputs):
  # Compiles the whole bf16 network with its custom gradients (XLA:CPU bf16
  # dot paths can only fail at run time). Eval mode: float32 is a reference
  # (train-mode BatchNorm on 2 images is chaotic at bf16 rounding).
  model = iv3.InceptionV3(CLASSES, dtype=jnp.bfloat16)

  def loss(params):
    logits, out = model.apply({'params': params, 'batch_stats': variables['batch_stats']}, images)
    return jnp.mean(logits**2), out['features']

  (value, features), grads = run_once(jax.value_and_grad(loss, has_aux=True), variables['params'])
  assert np.isfinite(float(value))
  assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
  assert float(jnp.sum(jnp.abs(grads['stem']['conv_1a_3x3']['kernel']))) > 0
  _, ref = eval_outputs
  rel = float(jnp.max(jnp.abs(features - ref['features'])) / jnp.max(jnp.abs(ref['features'])))
  assert rel < 5e-2
