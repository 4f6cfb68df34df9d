"""DepthMLP: 9 Dense layers of the configured widths, a plain ReLU MLP, dropout."""

import jax
import numpy as np
import pytest

from gesture_jax.models import depth_mlp


def _dense_layers(params):
  return [k for k in params if 'kernel' in params[k]]


@pytest.mark.parametrize('widths, dim', [
    (depth_mlp.DEFAULT_WIDTHS, 97),
    ((7, 6, 5, 4, 3, 3, 2, 2), 54),
])
def test_nine_dense_layers_with_the_configured_widths(widths, dim):
  model = depth_mlp.DepthMLP(widths=widths)
  params = jax.eval_shape(model.init, jax.random.PRNGKey(0), np.zeros((2, dim), np.float32))
  params = params['params']
  names = [f'dense{i}' for i in range(8)] + ['output']
  assert _dense_layers(params) == names  # 8 hidden + output = 9
  fan_in = (dim,) + tuple(widths)
  fan_out = tuple(widths) + (1,)
  for name, i, o in zip(names, fan_in, fan_out):
    assert params[name]['kernel'].shape == (i, o), name
    assert params[name]['bias'].shape == (o,), name


def test_forward_is_a_relu_mlp_with_scalar_output():
  model = depth_mlp.DepthMLP(widths=(5, 4, 4, 3, 3, 3, 2, 2))
  x = np.random.default_rng(0).normal(size=(6, 10)).astype(np.float32)
  variables = depth_mlp.host_init(model, jax.random.PRNGKey(1), x)
  y, aux = jax.jit(model.apply)(variables, x)
  assert y.shape == (6,)
  h = x.astype(np.float64)
  p = variables['params']
  for i in range(8):
    h = np.maximum(h @ p[f'dense{i}']['kernel'] + p[f'dense{i}']['bias'], 0.0)
  expected = (h @ p['output']['kernel'] + p['output']['bias'])[:, 0]
  np.testing.assert_allclose(np.asarray(y), expected, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(np.asarray(aux['embedding']), h, rtol=1e-5, atol=1e-6)


def test_dropout_only_while_training():
  model = depth_mlp.DepthMLP(widths=(16,) * 8, dropout_rate=0.5)
  plain = depth_mlp.DepthMLP(widths=(16,) * 8)
  x = np.random.default_rng(0).normal(size=(4, 8)).astype(np.float32)
  variables = depth_mlp.host_init(model, jax.random.PRNGKey(0), x)
  y_eval, _ = jax.jit(model.apply)(variables, x)
  np.testing.assert_array_equal(np.asarray(y_eval),
                                np.asarray(jax.jit(plain.apply)(variables, x)[0]))
  y_train, _ = jax.jit(lambda v, x, r: model.apply(v, x, train=True, rngs={'dropout': r}))(
      variables, x, jax.random.PRNGKey(3))
  assert not np.allclose(np.asarray(y_train), np.asarray(y_eval))


def test_host_init_has_flax_init_tree_and_lecun_distribution():
  model = depth_mlp.DepthMLP(widths=(400, 300, 8, 8, 8, 8, 8, 8))
  x = np.zeros((2, 200), np.float32)
  flax_params = jax.eval_shape(model.init, jax.random.PRNGKey(0), x)['params']
  host = depth_mlp.host_init(model, jax.random.PRNGKey(0), x)['params']
  assert jax.tree.structure(host) == jax.tree.structure(flax_params)
  for a, b in zip(jax.tree.leaves(host), jax.tree.leaves(flax_params)):
    assert a.shape == b.shape and a.dtype == b.dtype
  for name, fan_in in (('dense0', 200), ('dense1', 400)):
    k = host[name]['kernel']
    # LeCun normal: variance 1 / fan_in, truncated at 2 std of the untruncated normal.
    assert np.std(k) == pytest.approx(np.sqrt(1.0 / fan_in), rel=0.02)
    assert np.mean(k) == pytest.approx(0.0, abs=0.05 * np.sqrt(1.0 / fan_in))
    assert np.abs(k).max() <= 2.0 * np.sqrt(1.0 / fan_in) / 0.87962566103423978 + 1e-7
    assert not np.any(host[name]['bias'])
  again = depth_mlp.host_init(model, jax.random.PRNGKey(0), x)['params']
  other = depth_mlp.host_init(model, jax.random.PRNGKey(1), x)['params']
  np.testing.assert_array_equal(again['dense0']['kernel'], host['dense0']['kernel'])
  assert not np.array_equal(other['dense0']['kernel'], host['dense0']['kernel'])
