"""CNNLSTM: LSTM math (numpy loop, Keras), masking, streaming, streams, freezing, head swap, e2e.

References are independent: a float64 numpy loop with every gate written
out, Keras 3's ``keras.layers.LSTM`` with the same weights, and the
two-stage path (CNN embeddings first) for the end-to-end variant.
Variables are random numpy draws over ``jax.eval_shape`` (no init compile).
"""

import logging
import os

os.environ.setdefault('KERAS_BACKEND', 'jax')  # Must precede the first keras import.

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.models import cnn_lstm, common, small_cnn
from gesture_jax.train import freeze

N, T, POSE, EMB, CLASSES = 3, 6, 10, 12, 5
BN_EPS = 1e-3


def tiny(**kw) -> cnn_lstm.CNNLSTM:
  cfg = dict(num_classes=CLASSES, pose_dim=POSE, embedding_dim=EMB, pose_widths=(6,),
             hand_widths=(7,), lstm_widths=(8, 9), head_width=4)
  return cnn_lstm.CNNLSTM(**dict(cfg, **kw))


def make_inputs(n=N, t=T, seed=0, mask=None):
  rng = np.random.default_rng(seed)
  x = {
      'pose': rng.normal(size=(n, t, POSE)).astype(np.float32),
      'left': rng.normal(size=(n, t, EMB)).astype(np.float32),
      'right': rng.normal(size=(n, t, EMB)).astype(np.float32),
  }
  if mask is not None:
    x['mask'] = mask
  return x


def random_variables(model, inputs, seed=0, scale=0.5):
  """Random values on the model's variable tree; BatchNorm variances in [0.5, 2]."""
  shapes = jax.eval_shape(lambda x: model.init(jax.random.key(0), x), inputs)
  rng = np.random.default_rng(seed)

  def fill(path, leaf):
    if path[-1].key == 'var':
      return rng.uniform(0.5, 2.0, leaf.shape).astype(np.float32)
    return (scale * rng.normal(size=leaf.shape)).astype(np.float32)

  return jax.tree_util.tree_map_with_path(fill, shapes)


# ----------------------------------------------------------------------------
# The independent reference: float64 numpy, every gate written out.
# ----------------------------------------------------------------------------


def sigmoid(z):
  return 1.0 / (1.0 + np.exp(-z))


def np_lstm(x, kernel, recurrent, bias, valid=None):
  """Keras LSTM, gates (i, f, c, o); masked steps keep (c, h). Returns (outputs, c, h)."""
  n, t, _ = x.shape
  hidden = recurrent.shape[0]
  c, h = np.zeros((n, hidden)), np.zeros((n, hidden))
  outputs = []
  for s in range(t):
    z = x[:, s] @ kernel + h @ recurrent + bias
    i = sigmoid(z[:, :hidden])
    f = sigmoid(z[:, hidden:2 * hidden])
    g = np.tanh(z[:, 2 * hidden:3 * hidden])
    o = sigmoid(z[:, 3 * hidden:])
    c_new = f * c + i * g
    h_new = o * np.tanh(c_new)
    keep = np.ones((n, 1), bool) if valid is None else valid[:, s, None]
    c, h = np.where(keep, c_new, c), np.where(keep, h_new, h)
    outputs.append(h)
  return np.stack(outputs, 1), c, h


def np_forward(model, variables, inputs, valid=None):
  """The whole model in eval mode: stream Dense/BN/ReLU, concat, LSTMs, fc, classifier."""
  p = jax.tree.map(lambda a: np.asarray(a, np.float64), variables['params'])
  s = jax.tree.map(lambda a: np.asarray(a, np.float64), variables['batch_stats'])
  parts = []
  for stream in model.streams:
    h = np.asarray(inputs[stream], np.float64)
    for i in range(len(model.stream_widths(stream))):
      name = f'{stream}_dense{i}'
      h = h @ p[name]['dense']['kernel'] + p[name]['dense']['bias']
      bn, st = p[name]['batch_norm'], s[name]['batch_norm']
      h = (h - st['mean']) / np.sqrt(st['var'] + BN_EPS) * bn['scale'] + bn['bias']
      h = np.maximum(h, 0.0)
    parts.append(h)
  h = np.concatenate(parts, -1)
  for i in range(len(model.lstm_widths)):
    q = p[f'lstm{i}']
    h, _, last = np_lstm(h, q['kernel'], q['recurrent_kernel'], q['bias'], valid)
  fc = np.maximum(last @ p['fc']['kernel'] + p['fc']['bias'], 0.0)
  return fc @ p['classifier']['kernel'] + p['classifier']['bias']


# ----------------------------------------------------------------------------
# LSTM math.
# ----------------------------------------------------------------------------


@pytest.mark.parametrize('masked', [False, True])
def test_lstm_layer_matches_numpy_loop(masked):
  rng = np.random.default_rng(1)
  x = rng.normal(size=(N, T, 5)).astype(np.float32)
  valid = rng.uniform(size=(N, T)) < 0.6 if masked else None
  layer = cnn_lstm.LSTM(4, 5)
  params = random_variables(layer, x, seed=2)
  (c, h), outputs = jax.jit(layer.apply)(params, x, valid)
  q = params['params']
  want, want_c, want_h = np_lstm(x.astype(np.float64), q['kernel'], q['recurrent_kernel'],
                                 q['bias'], valid)
  np.testing.assert_allclose(np.asarray(outputs), want, atol=2e-6)
  np.testing.assert_allclose(np.asarray(c), want_c, atol=2e-6)
  np.testing.assert_allclose(np.asarray(h), want_h, atol=2e-6)
  assert float(np.std(want)) > 0.05  # saturated or dead gates would hide a wrong order


@pytest.mark.filterwarnings('ignore:Layer .lstm. .of type LSTM. was passed an input with a mask')
def test_lstm_layer_matches_keras():
  try:
    import keras
  except ImportError as e:
    pytest.skip(f'keras unavailable: {e}')
  if keras.backend.backend() != 'jax':
    pytest.skip('keras was imported with another backend before this module')
  rng = np.random.default_rng(3)
  x = rng.normal(size=(N, T, 5)).astype(np.float32)
  valid = np.ones((N, T), bool)
  valid[0, :2] = valid[0, -1] = valid[2, -3:] = False  # symmetric-style padding
  layer = cnn_lstm.LSTM(4, 5)
  q = random_variables(layer, x, seed=4)['params']
  ref = keras.layers.LSTM(4, return_sequences=True, return_state=True)
  ref.build((None, T, 5))
  ref.set_weights(
      [np.asarray(q['kernel']),
       np.asarray(q['recurrent_kernel']),
       np.asarray(q['bias'])])
  for mask in (None, valid):
    seq, keras_h, keras_c = ref(x, mask=mask)
    (c, h), outputs = layer.apply({'params': q}, x, mask)
    np.testing.assert_allclose(np.asarray(h), np.asarray(keras_h), atol=1e-5)
    np.testing.assert_allclose(np.asarray(c), np.asarray(keras_c), atol=1e-5)
    if mask is None:  # Keras zeroes masked outputs; we carry h (only the states must agree).
      np.testing.assert_allclose(np.asarray(outputs), np.asarray(seq), atol=1e-5)


def test_whole_model_matches_numpy_forward():
  model = tiny(fusion_widths=())
  x = make_inputs()
  variables = random_variables(model, x, seed=5)
  logits, aux = jax.jit(model.apply)(variables, x)
  assert logits.shape == (N, CLASSES) and aux['features'].shape == (N, 9)
  want = np_forward(model, variables, x)
  np.testing.assert_allclose(np.asarray(logits), want, rtol=1e-5, atol=1e-5)
  assert float(np.std(want)) > 0.05


def test_host_init_tree_and_keras_initializers():
  model = tiny(hand_widths=(300,), lstm_widths=(40,))
  x = make_inputs(n=1, t=2)
  shapes = jax.eval_shape(lambda x: model.init(jax.random.key(0), x), x)
  v = cnn_lstm.host_init(model, jax.random.key(7), x)
  assert jax.tree.structure(v) == jax.tree.structure(shapes)
  for a, b in zip(jax.tree.leaves(v), jax.tree.leaves(shapes)):
    assert a.shape == b.shape and a.dtype == b.dtype
  p = v['params']
  k = p['left_dense0']['dense']['kernel']  # glorot uniform: U(-l, l), l = sqrt(6 / (in + out))
  limit = np.sqrt(6.0 / (EMB + 300))
  assert np.abs(k).max() <= limit and np.std(k) == pytest.approx(limit / np.sqrt(3), rel=0.05)
  u = p['lstm0']['recurrent_kernel']  # orthogonal [H, 4H]: orthonormal rows
  np.testing.assert_allclose(u @ u.T, np.eye(40), atol=1e-5)
  np.testing.assert_array_equal(p['lstm0']['bias'], np.repeat([0.0, 1.0, 0.0, 0.0], 40))
  assert not np.any(p['fc']['bias']) and np.all(p['pose_dense0']['batch_norm']['scale'] == 1)
  stats = v['batch_stats']['pose_dense0']['batch_norm']
  assert not np.any(stats['mean']) and np.all(stats['var'] == 1)
  again = cnn_lstm.host_init(model, jax.random.key(7), x)['params']
  other = cnn_lstm.host_init(model, jax.random.key(8), x)['params']
  np.testing.assert_array_equal(again['lstm0']['kernel'], p['lstm0']['kernel'])
  assert not np.array_equal(other['lstm0']['kernel'], p['lstm0']['kernel'])
  # The module's own initializers give the same forget-gate bias.
  np.testing.assert_array_equal(cnn_lstm.lstm_forget_bias_init(None, (160,)), p['lstm0']['bias'])


# ----------------------------------------------------------------------------
# Masking, streaming, predict.
# ----------------------------------------------------------------------------


def padded(x, before, after):
  """Symmetric zero padding of every stream, and the mask of the valid frames."""
  out = {k: np.pad(v, ((0, 0), (before, after), (0, 0))) for k, v in x.items()}
  n, t = x['pose'].shape[:2]
  mask = np.zeros((n, before + t + after), bool)
  mask[:, before:before + t] = True
  return dict(out, mask=mask)


def test_masked_padding_gives_the_unpadded_logits_and_batch_statistics():
  model = tiny(use_mask=True, first_dropout=0.0, dropout_rate=0.0)
  x = make_inputs(t=4)
  pad = padded(x, 2, 3)
  variables = random_variables(model, pad, seed=6)
  unpadded = np_forward(model, variables, x)
  np.testing.assert_allclose(np.asarray(jax.jit(model.apply)(variables, pad)[0]), unpadded,
                             atol=1e-5)
  # Without masking the padded zeros are frames (as in the thesis): other logits.
  unmasked = jax.jit(tiny(use_mask=False).apply)(variables, pad)[0]
  np.testing.assert_allclose(np.asarray(unmasked), np_forward(model, variables, pad), atol=1e-5)
  assert not np.allclose(np.asarray(unmasked), unpadded, atol=1e-3)
  # Training mode: BatchNorm statistics over the valid frames only.
  train = jax.jit(functools.partial(model.apply, train=True, mutable=('batch_stats',)))
  (got, _), got_stats = train(variables, pad)
  (want, _), want_stats = train(variables, x)
  np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5)
  for a, b in zip(jax.tree.leaves(got_stats), jax.tree.leaves(want_stats)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
  assert not np.allclose(np.asarray(got), unpadded, atol=1e-3)  # batch statistics were used


@pytest.mark.parametrize('use_mask', [True, False])
def test_streaming_steps_equal_the_full_forward(use_mask):
  model = tiny(use_mask=use_mask)
  pad = padded(make_inputs(t=4, seed=8), 1, 2)
  pad['mask'][1, -3] = False  # a sequence shorter than the others
  variables = random_variables(model, pad, seed=9)
  step = jax.jit(functools.partial(cnn_lstm.step, model))
  state = cnn_lstm.init_state(model, N)
  assert [s[0].shape for s in state] == [(N, 8), (N, 9)]
  for t in range(pad['mask'].shape[1]):
    state, logits = step(variables, state, pad['pose'][:, t], pad['left'][:, t], pad['right'][:, t],
                         pad['mask'][:, t])
    prefix = {k: v[:, :t + 1] for k, v in pad.items()}
    want = np_forward(model, variables, prefix, prefix['mask'] if use_mask else None)
    np.testing.assert_allclose(np.asarray(logits), want, atol=1e-5, err_msg=f'frame {t}')
  np.testing.assert_allclose(np.asarray(logits),
                             np.asarray(jax.jit(model.apply)(variables, pad)[0]), atol=1e-6)


def test_mirror_averaging_is_the_mean_log_probability_of_video_and_mirror():
  from gesture_jax.pose import features
  perm = (0, 2, 1, 3, 4)
  model = tiny(pose_dim=129, use_mask=True, mirror_labels=perm)
  x = make_inputs(t=5, seed=12)
  x['pose'] = np.random.default_rng(13).normal(size=(N, 5, 129)).astype(np.float32)
  x['mask'] = np.ones((N, 5), bool)
  x['mask'][0, -1] = False
  variables = random_variables(model, x, seed=14)
  mirror = {
      'pose': np.asarray(features.mirror_dynamic_129(x['pose'])), 'left': x['right'],
      'right': x['left'], 'mask': x['mask']
  }
  a = np_forward(model, variables, x, x['mask'])  # The plain model on both (float64).
  b = np_forward(model, variables, mirror, x['mask'])

  def log_softmax(z):
    z = z - z.max(-1, keepdims=True)
    return z - np.log(np.exp(z).sum(-1, keepdims=True))

  want = 0.5 * (log_softmax(a) + log_softmax(b)[:, list(perm)])
  got, aux = model.apply(variables, x)
  np.testing.assert_allclose(np.asarray(got), want, atol=1e-5)
  assert aux['features'].shape == (N, 9)
  # Equivariant: the mirror image gets the permuted output.
  np.testing.assert_allclose(np.asarray(model.apply(variables, mirror)[0]),
                             np.asarray(got)[:, list(perm)], atol=1e-5)
  # Training is the plain model (the mirror augmentation covers it).
  train_logits, _ = model.apply(variables, x, train=True, rngs={'dropout': jax.random.key(0)},
                                mutable=['batch_stats'])[0]
  assert train_logits.shape == (N, CLASSES)
  with pytest.raises(ValueError, match='its own inverse'):
    tiny(pose_dim=129, mirror_labels=(1, 2, 0, 3, 4)).init(jax.random.key(0), x)
  with pytest.raises(ValueError, match='needs the 129-d pose'):
    tiny(mirror_labels=perm).init(jax.random.key(0), make_inputs())
  with pytest.raises(ValueError, match='both hand streams or neither'):
    tiny(pose_dim=129, streams=('pose', 'left'), mirror_labels=perm).init(jax.random.key(0), x)


def test_jitted_predict_equals_apply():
  model = tiny(use_mask=True)
  x = padded(make_inputs(seed=10), 1, 1)
  variables = random_variables(model, x, seed=11)
  labels, probs = jax.jit(functools.partial(cnn_lstm.predict,
                                            model))(variables, x['pose'], x['left'], x['right'],
                                                    x['mask'])
  logits = np_forward(model, variables, x, x['mask'])
  want = np.exp(logits - logits.max(-1, keepdims=True))
  want /= want.sum(-1, keepdims=True)
  np.testing.assert_allclose(np.asarray(probs), want, atol=1e-6)
  np.testing.assert_array_equal(np.asarray(labels), want.argmax(-1))
  assert labels.dtype == jnp.int32


# ----------------------------------------------------------------------------
# Streams, widths, input errors.
# ----------------------------------------------------------------------------


@pytest.mark.parametrize('streams, lstm_in', [
    (('pose',), 5),
    (('left', 'right'), 14),
    (('pose', 'left', 'right'), 19),
])
def test_stream_subsets_and_widths_shape_the_parameter_tree(streams, lstm_in):
  model = tiny(streams=streams, pose_widths=(6, 5), fusion_widths=())
  x = {k: v for k, v in make_inputs().items() if k in streams}
  params = jax.eval_shape(lambda x: model.init(jax.random.key(0), x), x)['params']
  expected = {'lstm0', 'lstm1', 'fc', 'classifier'}
  if 'pose' in streams:
    expected |= {'pose_dense0', 'pose_dense1'}
    assert params['pose_dense0']['dense']['kernel'].shape == (POSE, 6)
    assert params['pose_dense1']['dense']['kernel'].shape == (6, 5)
  for hand in ('left', 'right'):
    if hand in streams:
      expected.add(f'{hand}_dense0')
      assert params[f'{hand}_dense0']['dense']['kernel'].shape == (EMB, 7)
  assert set(params) == expected == set(model.block_names())
  assert params['lstm0']['kernel'].shape == (lstm_in, 32)
  assert params['lstm1']['recurrent_kernel'].shape == (9, 36)
  assert params['classifier']['kernel'].shape == (4, CLASSES)
  # Streams the model lacks are ignored when given.
  jax.eval_shape(lambda x: model.init(jax.random.key(0), x), make_inputs())


def test_fusion_layers_sit_between_concatenation_and_lstm():
  model = tiny(fusion_widths=(11,))
  params = jax.eval_shape(lambda x: model.init(jax.random.key(0), x), make_inputs())['params']
  assert params['fusion_dense0']['dense']['kernel'].shape == (6 + 7 + 7, 11)
  assert params['lstm0']['kernel'].shape == (11, 32)


@pytest.mark.parametrize('change, message', [
    (lambda x: x.pop('left'), r"missing input streams \['left'\]"),
    (lambda x: x.update(pose=x['pose'][..., :9]), r"'pose' must be \[N, T, 10\], got shape"),
    (lambda x: x.update(right=x['right'][0]), r"'right' must be \[N, T, 12\], got shape \(6, 12\)"),
    (lambda x: x.update(left=x['left'][:, :5]), r"'left' has leading shape \(3, 5\)"),
    (lambda x: x.update(mask=np.ones((3, 5), bool)), r"'mask' must have shape \(3, 6\)"),
    (lambda x: x.update(mask=np.ones((3, 6), np.float32)), r"'mask' must be bool"),
    (lambda x: x.update(pose=x['pose'].astype(np.int32)), r"'pose' must be float"),
    (lambda x: x.update(poses=x['pose']), r"unknown input keys \['poses'\]"),
    (lambda x: x.update({k: v[:, :0] for k, v in x.items()}), r'empty sequences'),
])
def test_bad_inputs_raise_naming_the_input(change, message):
  model = tiny()
  x = make_inputs()
  change(x)
  with pytest.raises(ValueError, match=message):
    jax.eval_shape(lambda x: model.init(jax.random.key(0), x), x)


def test_bad_config_and_frozen_names_raise():
  with pytest.raises(ValueError, match='streams must be distinct names'):
    jax.eval_shape(lambda x: tiny(streams=('pose', 'hands')).init(jax.random.key(0), x),
                   make_inputs())
  with pytest.raises(ValueError, match='streams must be in the order'):
    jax.eval_shape(lambda x: tiny(streams=('right', 'left')).init(jax.random.key(0), x),
                   make_inputs())
  model = tiny()
  variables = random_variables(model, make_inputs())
  with pytest.raises(ValueError, match=r"unknown block names in frozen: \['lstm7'\]"):
    model.apply(variables, make_inputs(), frozen=frozenset({'lstm7'}))
  with pytest.raises(ValueError, match='inputs must be a dict'):
    model.apply(variables, make_inputs()['pose'])


# ----------------------------------------------------------------------------
# Curriculum: freezing phases and the head swap.
# ----------------------------------------------------------------------------


@pytest.mark.parametrize('num_lstm', [1, 3])
def test_phase_rules_cover_every_parameter_once(num_lstm):
  model = tiny(lstm_widths=(8,) * num_lstm, fusion_widths=(5,))
  params = jax.eval_shape(lambda x: model.init(jax.random.key(0), x), make_inputs())['params']
  names = list(common.flatten_with_paths(params))
  phases = cnn_lstm.phase_rules(num_lstm)
  assert cnn_lstm.PHASE_RULES == cnn_lstm.phase_rules(3)
  last = f'lstm{num_lstm - 1}'
  trains = [
      {'fc', 'classifier'},
      {'fc', 'classifier', last},
      {'fc', 'classifier'} | {f'lstm{i}' for i in range(num_lstm)},
      set(model.block_names()),
  ]
  for rules, blocks in zip(phases, trains):
    for name in names:
      hits = [r for r, _ in rules if re.fullmatch(r, name)]
      assert len(hits) == 1, (name, hits)
    mask = common.flatten_with_paths(freeze.trainable_mask(rules, params))
    assert {n for n, m in mask.items() if m} == {n for n in names if n.split('/')[0] in blocks}
    assert freeze.frozen_blocks(freeze.trainable_mask(rules,
                                                      params)) == (model.block_names() - blocks)


def test_head_swap_loads_all_but_the_head(caplog):
  top_k, full = tiny(num_classes=3), tiny(num_classes=7)
  x = make_inputs()
  pretrained = random_variables(top_k, x, seed=12)
  fresh = random_variables(full, x, seed=13)
  with pytest.raises(common.ParamsMismatchError) as error:
    common.merge_params(pretrained, fresh)
  assert [m[0] for m in error.value.mismatched
         ] == ['params/classifier/bias', 'params/classifier/kernel']
  caplog.set_level(logging.INFO, logger=common.__name__)
  merged = common.merge_params(pretrained, fresh, dont_load=cnn_lstm.HEAD_DONT_LOAD)
  assert '4 leaves (%d values) kept' % (4 * 7 + 7 + 9 * 4 + 4) in caplog.text
  flat_m, flat_p = common.flatten_with_paths(merged), common.flatten_with_paths(pretrained)
  flat_f = common.flatten_with_paths(fresh)
  head = {n for n in flat_m if re.fullmatch(cnn_lstm.HEAD_DONT_LOAD[0], n)}
  assert head == {f'params/{m}/{k}' for m in ('fc', 'classifier') for k in ('kernel', 'bias')}
  for name, value in flat_m.items():
    np.testing.assert_array_equal(value, (flat_f if name in head else flat_p)[name], err_msg=name)


# ----------------------------------------------------------------------------
# The end-to-end variant.
# ----------------------------------------------------------------------------


def test_end_to_end_equals_two_stage_and_trains_the_cnn():
  cnn = small_cnn.SmallCNN(4, widths=(4,), dropout_rate=0.0)
  seq_kw = dict(embedding_dim=1024, lstm_widths=(8,), use_mask=True, first_dropout=0.0,
                dropout_rate=0.0)
  model = cnn_lstm.CNNLSTMEndToEnd(CLASSES, pose_dim=POSE, pose_widths=(6,), hand_widths=(7,),
                                   head_width=4, cnn=cnn, **seq_kw)
  seq_model = tiny(**seq_kw)
  n, t, size = 2, 3, 16
  rng = np.random.default_rng(14)
  crops = rng.uniform(-1, 1, (2, n, t, size, size, 3)).astype(np.float32)  # left, right
  mask = np.array([[True, True, False], [True, True, True]])
  x = {
      'pose': rng.normal(size=(n, t, POSE)).astype(np.float32), 'left_crops': crops[0],
      'right_crops': crops[1], 'mask': mask
  }
  variables = random_variables(model, x, seed=15, scale=0.3)
  assert set(variables['params']) == model.block_names() == seq_model.block_names() | {'cnn'}
  cnn_vars = {k: v['cnn'] for k, v in variables.items()}
  seq_vars = {k: {b: w for b, w in v.items() if b != 'cnn'} for k, v in variables.items()}

  def two_stage(cnn_params, train):
    # Both hands' crops in one CNN batch, as the end-to-end model does (same BatchNorm batch).
    (_, out), _ = cnn.apply(dict(cnn_vars, params=cnn_params),
                            crops.reshape(2 * n * t, size, size, 3), train=train,
                            mutable=['batch_stats'])
    emb = out['embedding'].reshape(2, n, t, -1)
    (logits,
     _), _ = seq_model.apply(seq_vars,
                             {'pose': x['pose'], 'left': emb[0], 'right': emb[1], 'mask': mask},
                             train=train, mutable=['batch_stats'])
    return logits

  def end_to_end(cnn_params, train):
    params = dict(variables['params'], cnn=cnn_params)
    (logits, aux), _ = model.apply(dict(variables, params=params), x, train=train,
                                   mutable=['batch_stats'])
    return logits, aux

  # Train mode (BatchNorm batch statistics in both parts): the same logits and CNN gradients.
  weights = np.arange(CLASSES, dtype=np.float32)

  def e2e_loss(p):
    logits, aux = end_to_end(p, True)
    return jnp.sum(logits * weights), (logits, aux)

  def two_stage_loss(p):
    logits = two_stage(p, True)
    return jnp.sum(logits * weights), logits

  assert 'remat' in str(jax.make_jaxpr(e2e_loss)(cnn_vars['params']))  # the CNN is rematerialized
  (_, (logits, aux)), grads = jax.jit(jax.value_and_grad(e2e_loss,
                                                         has_aux=True))(cnn_vars['params'])
  (_, want), want_grads = jax.jit(jax.value_and_grad(two_stage_loss,
                                                     has_aux=True))(cnn_vars['params'])
  np.testing.assert_allclose(np.asarray(logits), np.asarray(want), atol=1e-5)
  assert aux['static_logits']['left'].shape == (n, t, 4)
  for (name, g), w in zip(common.flatten_with_paths(grads).items(), jax.tree.leaves(want_grads)):
    if not name.startswith('classifier'):  # the static head does not feed the embedding
      assert float(jnp.abs(g).max()) > 0, name
    np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-4, atol=1e-6, err_msg=name)


# ----------------------------------------------------------------------------
# The GRU and the author's script's architecture (rnn_skeleton_3.py conv_lstm()).
# ----------------------------------------------------------------------------


def keras2_hard_sigmoid(z):
  return np.clip(0.2 * z + 0.5, 0.0, 1.0)


def np_gru(x, kernel, recurrent, bias, reset_after, gate=sigmoid, valid=None, masks=None):
  """Keras GRU, gates (z, r, h), one recurrent-dropout mask per gate. Returns (outputs, h)."""
  n, t, _ = x.shape
  hidden = recurrent.shape[0]
  u_z, u_r, u_h = recurrent[:, :hidden], recurrent[:, hidden:2 * hidden], recurrent[:, 2 * hidden:]
  b_in = bias[0] if reset_after else bias
  m = np.ones((3, n, hidden)) if masks is None else masks
  h = np.zeros((n, hidden))
  outputs = []
  for s in range(t):
    xw = x[:, s] @ kernel + b_in
    x_z, x_r, x_h = xw[:, :hidden], xw[:, hidden:2 * hidden], xw[:, 2 * hidden:]
    if reset_after:
      b_z, b_r, b_h = bias[1, :hidden], bias[1, hidden:2 * hidden], bias[1, 2 * hidden:]
      z = gate(x_z + (h * m[0]) @ u_z + b_z)
      r = gate(x_r + (h * m[1]) @ u_r + b_r)
      cand = np.tanh(x_h + r * ((h * m[2]) @ u_h + b_h))
    else:
      z = gate(x_z + (h * m[0]) @ u_z)
      r = gate(x_r + (h * m[1]) @ u_r)
      cand = np.tanh(x_h + (r * (h * m[2])) @ u_h)
    h_new = z * h + (1.0 - z) * cand
    keep = np.ones((n, 1), bool) if valid is None else valid[:, s, None]
    h = np.where(keep, h_new, h)
    outputs.append(h)
  return np.stack(outputs, 1), h


@pytest.mark.parametrize('reset_after', [False, True])
@pytest.mark.parametrize('activation', ['sigmoid', 'hard_sigmoid'])
def test_gru_layer_matches_numpy_loop(reset_after, activation):
  rng = np.random.default_rng(21)
  x = rng.normal(size=(N, T, 5)).astype(np.float32)
  valid = rng.uniform(size=(N, T)) < 0.7
  layer = cnn_lstm.GRU(4, 5, reset_after=reset_after, recurrent_activation=activation)
  q = random_variables(layer, x, seed=22)['params']
  assert q['bias'].shape == ((2, 12) if reset_after else (12,))
  gate = keras2_hard_sigmoid if activation == 'hard_sigmoid' else sigmoid
  args = [np.asarray(q[k], np.float64) for k in ('kernel', 'recurrent_kernel', 'bias')]
  for mask in (None, valid):
    (h,), outputs = jax.jit(layer.apply)({'params': q}, x, mask)
    want, want_h = np_gru(x.astype(np.float64), *args, reset_after, gate, mask)
    np.testing.assert_allclose(np.asarray(outputs), want, atol=2e-6)
    np.testing.assert_allclose(np.asarray(h), want_h, atol=2e-6)
  assert float(np.std(want)) > 0.05
  # The other reset_after form on the same numbers is another function.
  if reset_after:
    other, _ = np_gru(x.astype(np.float64), *args[:2], args[2][0], False, gate, valid)
    assert not np.allclose(other, want, atol=1e-3)


@pytest.mark.parametrize('reset_after', [False, True])
def test_gru_recurrent_dropout_is_one_mask_per_gate_and_sequence(reset_after):
  rng = np.random.default_rng(23)
  x = rng.normal(size=(N, T, 5)).astype(np.float32)
  layer = cnn_lstm.GRU(4, 5, reset_after=reset_after, recurrent_dropout=0.5)
  q = random_variables(layer, x, seed=24)['params']
  key = {'dropout': jax.random.key(3)}
  (_, outputs) = layer.apply({'params': q}, x, None, False, rngs=key)
  masks = np.asarray(
      layer.apply({'params': q}, N, False, method=lambda m, n, d: m._masks(n, d), rngs=key),
      np.float64)
  assert masks.shape == (3, N, 4) and set(np.unique(masks)) == {0.0, 2.0}  # kept / (1 - 0.5)
  assert not np.array_equal(masks[0], masks[1])  # one mask per gate
  args = [np.asarray(q[k], np.float64) for k in ('kernel', 'recurrent_kernel', 'bias')]
  want, _ = np_gru(x.astype(np.float64), *args, reset_after, masks=masks)
  np.testing.assert_allclose(np.asarray(outputs), want, atol=2e-6)
  plain, _ = np_gru(x.astype(np.float64), *args, reset_after)
  assert not np.allclose(want, plain, atol=1e-3)
  # Inference (deterministic) has no recurrent dropout.
  np.testing.assert_allclose(np.asarray(layer.apply({'params': q}, x)[1]), plain, atol=2e-6)


def test_lstm_recurrent_dropout_masks_each_gate():
  rng = np.random.default_rng(25)
  x = rng.normal(size=(N, T, 5)).astype(np.float32)
  q = random_variables(cnn_lstm.LSTM(4, 5), x, seed=26)['params']
  h = rng.normal(size=(N, 4)).astype(np.float32)
  masks = (rng.uniform(size=(4, N, 4)) < 0.5).astype(np.float32) * 2.0
  xw = rng.normal(size=(N, 16)).astype(np.float32)
  c_new, h_new = cnn_lstm.lstm_cell(q['recurrent_kernel'], (h, h), xw, masks=masks)
  u = np.asarray(q['recurrent_kernel'], np.float64)
  z = xw + np.concatenate([(h * masks[g]) @ u[:, 4 * g:4 * g + 4] for g in range(4)], -1)
  c_want = sigmoid(z[:, 4:8]) * h + sigmoid(z[:, :4]) * np.tanh(z[:, 8:12])
  np.testing.assert_allclose(np.asarray(c_new), c_want, atol=2e-6)
  np.testing.assert_allclose(np.asarray(h_new), sigmoid(z[:, 12:]) * np.tanh(c_want), atol=2e-6)


def _keras_or_skip():
  try:
    import keras
  except ImportError as e:
    pytest.skip(f'keras unavailable: {e}')
  if keras.backend.backend() != 'jax':
    pytest.skip('keras was imported with another backend before this module')
  return keras


@pytest.mark.parametrize('reset_after, activation', [(False, 'hard_sigmoid'), (True, 'sigmoid'),
                                                     (False, 'sigmoid')])
def test_gru_layer_matches_keras(reset_after, activation):
  keras = _keras_or_skip()
  rng = np.random.default_rng(27)
  x = rng.normal(size=(N, T, 5)).astype(np.float32)
  layer = cnn_lstm.GRU(4, 5, reset_after=reset_after, recurrent_activation=activation)
  q = random_variables(layer, x, seed=28)['params']
  # Keras 3's 'hard_sigmoid' has slope 1/6; Keras 2's (the script's) 0.2.
  gate = ((lambda z: keras.ops.clip(0.2 * z + 0.5, 0.0, 1.0))
          if activation == 'hard_sigmoid' else 'sigmoid')
  ref = keras.layers.GRU(4, return_sequences=True, return_state=True, reset_after=reset_after,
                         recurrent_activation=gate)
  ref.build((None, T, 5))
  assert [tuple(w.shape) for w in ref.weights
         ] == [tuple(q[k].shape) for k in ('kernel', 'recurrent_kernel', 'bias')]
  ref.set_weights([np.asarray(q[k]) for k in ('kernel', 'recurrent_kernel', 'bias')])
  seq, keras_h = ref(x)
  (h,), outputs = layer.apply({'params': q}, x)
  np.testing.assert_allclose(np.asarray(outputs), np.asarray(seq), atol=1e-5)
  np.testing.assert_allclose(np.asarray(h), np.asarray(keras_h), atol=1e-5)
