"""Freezing rules: exact masks (first match wins), orphans and malformed rules, frozen updates."""

import re

import jax
import numpy as np
import optax
import pytest

from gesture_jax.train import freeze


def _params():
  """Inception-like names; distinct non-zero values so that any update shows."""
  rng = np.random.default_rng(0)
  leaf = lambda *shape: rng.uniform(0.5, 1.5, shape).astype(np.float32)
  return {
      'stem': {'conv_1a_3x3': {'kernel': leaf(3, 3, 3, 2), 'bias': leaf(2)}}, 'mixed9': {
          'branch3x3_1': {'kernel': leaf(1, 1, 2, 4), 'bias': leaf(4)},
          'branch_pool': {'kernel': leaf(1, 1, 2, 3), 'bias': leaf(3)}
      }, 'embedding': {'kernel': leaf(5, 6), 'bias': leaf(6)},
      'classifier': {'kernel': leaf(6, 2), 'bias': leaf(2)}
  }


def _mask(stem, branch3x3_1, branch_pool, embedding, classifier):
  """A mask whose units are all True or all False; (kernel, bias) pairs where given."""
  unit = lambda v: dict(zip(('kernel', 'bias'), v)) if isinstance(v, tuple) else \
      {'kernel': v, 'bias': v}
  return {
      'stem': {'conv_1a_3x3': unit(stem)},
      'mixed9': {'branch3x3_1': unit(branch3x3_1), 'branch_pool': unit(branch_pool)},
      'embedding': unit(embedding), 'classifier': unit(classifier)
  }


MASK_CASES = {
    'head only': ([('(embedding|classifier)/.*', True),
                   ('.*', False)], _mask(False, False, False, True, True), {'stem', 'mixed9'}),
    'first match wins': ([('mixed9/branch_pool/.*', False), ('mixed9/.*', True),
                          ('.*', False)], _mask(False, True, False, False,
                                                False), {'stem', 'embedding', 'classifier'}),
    'same rules, other order': ([('mixed9/.*', True), ('mixed9/branch_pool/.*', False),
                                 ('.*', False)], _mask(False, True, True, False,
                                                       False), {'stem', 'embedding', 'classifier'}),
    'full match, not search': ([('kernel', True), ('stem', True), ('.*', False)],
                               _mask(False, False, False, False,
                                     False), {'stem', 'mixed9', 'embedding', 'classifier'}),
    'leaf-level rule': ([('.*/kernel', True), ('.*', False)],
                        _mask((True, False), (True, False), (True, False), (True, False),
                              (True, False)), set()),
    'everything, rules as lists': ([['.*', True]], _mask(True, True, True, True, True), set()),
}


@pytest.mark.parametrize('case', sorted(MASK_CASES))
def test_mask_and_frozen_blocks(case):
  rules, expected, frozen = MASK_CASES[case]
  mask = freeze.trainable_mask(rules, _params())
  assert mask == expected
  assert all(type(m) is bool for m in jax.tree.leaves(mask))  # static under jit
  assert freeze.frozen_blocks(mask) == frozen


def test_count():
  mask = freeze.trainable_mask(MASK_CASES['first match wins'][0], _params())
  # Trainable: mixed9/branch3x3_1 = 1*1*2*4 + 4; total adds stem 54 + 2, branch_pool 6 + 3,
  # embedding 30 + 6, classifier 12 + 2.
  assert freeze.count(mask, _params()) == (12, 12 + 56 + 9 + 36 + 14)


ERROR_CASES = {
    'orphans named':
        ([('stem/.*', True), ('embedding/.*', False)],
         re.escape('6 parameters match no freeze rule: classifier/bias, classifier/kernel, '
                   'mixed9/branch3x3_1/bias, mixed9/branch3x3_1/kernel, '
                   'mixed9/branch_pool/bias, mixed9/branch_pool/kernel. '
                   "Add a catch-all rule such as ('.*', False).")),
    'more than 8 orphans':
        ([], re.escape('10 parameters match no freeze rule: classifier/bias, ') + r'.* \.\.\.\. '),
    'bad regex': ([('.*', False), ('[', True)], r"freeze rule 1: bad regex '\['"),
    'non-bool decision':
        ([('.*', 'yes')], r"freeze rule 0 must be \(regex, bool\), got \('\.\*', 'yes'\)"),
    'schedule instead of bool': ([('.*', None)], r'freeze rule 0 must be \(regex, bool\)'),
    'one-element rule': ([('.*',)], r'freeze rule 0 must be \(regex, bool\)'),
    'three-element rule': ([('.*', True, 1)], r'freeze rule 0 must be \(regex, bool\)'),
    'not a pair': ([('.*', True),
                    'stem/.*'], r"freeze rule 1 must be \(regex, bool\), got 'stem/\.\*'"),
    'regex not a string': ([(None, True)], r'freeze rule 0 must be \(regex, bool\)'),
}


@pytest.mark.parametrize('case', sorted(ERROR_CASES))
def test_rule_errors(case):
  rules, pattern = ERROR_CASES[case]
  with pytest.raises(ValueError, match=pattern):
    freeze.trainable_mask(rules, _params())


def test_frozen_leaves_are_bit_identical_after_steps_and_keep_no_state():
  params = _params()
  mask = freeze.trainable_mask(MASK_CASES['first match wins'][0], params)
  tx = freeze.masked_optimizer(optax.chain(optax.add_decayed_weights(0.1), optax.adam(0.1)), mask)
  state = tx.init(params)
  # The optimizer keeps state only for the trainable leaves (Adam's mu and nu).
  n_state = sum(np.size(a) for a in jax.tree.leaves(state))
  assert n_state == 1 + 2 * freeze.count(mask, params)[0]  # + Adam's step count
  assert set(state.inner_states) == {'trainable', 'frozen'}  # checkpoint keys

  @jax.jit
  def step(params, state, grads):
    updates, state = tx.update(grads, state, params)
    return optax.apply_updates(params, updates), state, updates

  # Even non-finite gradients of frozen leaves never reach them.
  grads = jax.tree.map(lambda p, m: np.ones_like(p) if m else np.full_like(p, np.inf), params, mask)
  new, state_1 = params, state
  for _ in range(3):
    new, state_1, updates = step(new, state_1, grads)
  for (path, before), after, update, trainable in zip(
      jax.tree_util.tree_flatten_with_path(params)[0], jax.tree.leaves(new),
      jax.tree.leaves(updates), jax.tree.leaves(mask)):
    if trainable:
      assert np.all(np.asarray(after) != before), path
    else:
      assert np.asarray(after).tobytes() == before.tobytes(), path
      assert np.asarray(update).tobytes() == np.zeros_like(before).tobytes(), path
