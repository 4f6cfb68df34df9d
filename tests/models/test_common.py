"""merge_params and parameter paths: exact trees, every mismatch named at once, dont_load."""

import logging
import re

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.models import common


def _init():
  return {
      'params': {
          'conv': {'kernel': np.zeros((3, 3, 2, 4), np.float32), 'bias': np.zeros(4, np.float32)},
          'head': {'kernel': np.full((4, 5), 7.0, np.float32), 'bias': np.full(5, 7.0, np.float32)}
      }, 'batch_stats': {'conv': {'mean': np.zeros(4, np.float32), 'var': np.ones(4, np.float32)}}
  }


def _loaded():
  return {
      'params': {
          'conv': {
              'kernel': np.arange(72, dtype=np.float32).reshape(3, 3, 2, 4),
              'bias': np.array([1., 2., 3., 4.], np.float32)
          }, 'head': {'kernel': np.ones((4, 5), np.float32), 'bias': np.ones(5, np.float32)}
      }, 'batch_stats': {
          'conv': {'mean': np.full(4, 0.5, np.float32), 'var': np.full(4, 2.0, np.float32)}
      }
  }


def test_path_str_is_slash_joined_for_dicts_lists_and_attributes():
  tree = {
      'mixed9': {'branch3x3_1': {'kernel': 1}}, 'seq': [2, (3,)],
      'frozen': flax.core.FrozenDict({'a': 4})
  }
  assert list(common.flatten_with_paths(tree)) == [
      'frozen/a', 'mixed9/branch3x3_1/kernel', 'seq/0', 'seq/1/0'
  ]
  state = jax.tree_util.tree_flatten_with_path(jax.ShapeDtypeStruct((2,), jnp.float32))
  assert common.path_str(state[0][0][0]) == ''  # a leaf at the root has the empty path


def test_flatten_with_paths_rejects_ambiguous_names():
  with pytest.raises(ValueError, match=re.escape("same path name: ['a/b']")):
    common.flatten_with_paths({'a/b': 1, 'a': {'b': 2}})


def test_merge_takes_every_loaded_leaf_and_keeps_the_structure():
  init = flax.core.FrozenDict(_init())
  loaded = _loaded()
  merged = common.merge_params(loaded, init)
  assert jax.tree.structure(merged) == jax.tree.structure(init)  # FrozenDict kept
  merged_flat, loaded_flat = common.flatten_with_paths(merged), common.flatten_with_paths(loaded)
  assert list(merged_flat) == list(common.flatten_with_paths(init))
  for name, leaf in merged_flat.items():
    assert leaf is loaded_flat[name], name  # the loaded value itself: no copy, no cast


def test_dont_load_keeps_fresh_values_and_excuses_both_sides():
  init, loaded = _init(), _loaded()
  del loaded['params']['head']['bias']  # missing, but dont_load'ed
  loaded['params']['old_head'] = {'kernel': np.ones((4, 1000), np.float32)}  # dropped
  merged = common.merge_params(loaded, init, dont_load=('params/head/.*', 'params/old_head/.*'))
  assert merged['params']['head']['kernel'] is init['params']['head']['kernel']
  assert merged['params']['head']['bias'] is init['params']['head']['bias']
  np.testing.assert_array_equal(merged['params']['head']['kernel'], 7.0)
  assert merged['params']['conv']['kernel'] is loaded['params']['conv']['kernel']
  assert 'old_head' not in merged['params']
  # fullmatch: 'params/head' alone does not cover 'params/head/kernel'.
  with pytest.raises(common.ParamsMismatchError, match='missing params/head/bias'):
    common.merge_params(loaded, init, dont_load=('params/head', 'params/old_head/.*'))


def test_dtypes_are_preserved_on_both_sides():
  init = _init()
  loaded = _loaded()
  loaded['params']['conv']['kernel'] = jnp.asarray(loaded['params']['conv']['kernel'], jnp.bfloat16)
  init['params']['head']['kernel'] = init['params']['head']['kernel'].astype(np.float16)
  merged = common.merge_params(loaded, init, dont_load=('params/head/kernel',))
  assert merged['params']['conv']['kernel'].dtype == jnp.bfloat16
  assert merged['params']['head']['kernel'].dtype == np.float16
  assert merged['params']['conv']['bias'].dtype == np.float32


def test_abstract_initialized_leaves_take_the_loaded_values():
  init = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), _init())
  merged = common.merge_params(_loaded(), init)
  np.testing.assert_array_equal(merged['batch_stats']['conv']['var'], 2.0)


def test_one_error_names_every_missing_unexpected_and_misshaped_key():
  loaded = _loaded()
  del loaded['params']['conv']['bias']
  del loaded['batch_stats']['conv']['mean']
  loaded['params']['conv']['gamma'] = np.ones(4, np.float32)
  loaded['params']['predictions'] = {'kernel': np.ones((2048, 1000), np.float32)}
  loaded['params']['conv']['kernel'] = np.ones((3, 3, 2, 8), np.float32)
  loaded['params']['head']['bias'] = np.ones(6, np.float32)
  with pytest.raises(common.ParamsMismatchError) as info:
    common.merge_params(loaded, _init())
  e = info.value
  assert isinstance(e, ValueError)
  assert e.missing == ('batch_stats/conv/mean', 'params/conv/bias')
  assert e.unexpected == ('params/conv/gamma', 'params/predictions/kernel')
  assert e.mismatched == (('params/conv/kernel', (3, 3, 2, 8), (3, 3, 2, 4)), ('params/head/bias',
                                                                               (6,), (5,)))
  assert str(e).splitlines() == [
      '2 missing, 2 unexpected and 2 mis-shaped parameters (not covered by dont_load):',
      '  missing batch_stats/conv/mean', '  missing params/conv/bias',
      '  unexpected params/conv/gamma', '  unexpected params/predictions/kernel',
      '  params/conv/kernel has shape (3, 3, 2, 8), expected (3, 3, 2, 4)',
      '  params/head/bias has shape (6,), expected (5,)'
  ]
  renamed = e.describe(lambda p: p.upper())
  assert '  missing PARAMS/CONV/BIAS' in renamed.splitlines()


@pytest.mark.parametrize('dont_load, match', [
    (('[',), r"bad regex '\['"),
    ('params/.*', 'sequence of regexes'),
])
def test_malformed_dont_load(dont_load, match):
  with pytest.raises(ValueError, match=match):
    common.merge_params(_loaded(), _init(), dont_load=dont_load)


def test_logs_a_parameter_overview(caplog):
  with caplog.at_level(logging.INFO, logger='gesture_jax.models.common'):
    common.merge_params(_loaded(), _init(), dont_load=('params/head/.*',))
  # loaded: conv kernel 72 + bias 4 + mean 4 + var 4; kept: head kernel 20 + bias 5.
  assert ('4 leaves (84 values) loaded, 2 leaves (25 values) kept at their initial value, '
          '0 loaded leaves dropped') in caplog.text
