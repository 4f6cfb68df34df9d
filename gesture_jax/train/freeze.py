"""Freezing as data: ordered (regex, trainable) rules compiled to static masks.

A training phase lists rules like big_vision's ``schedule``/``frozen`` rules:
the first rule whose regex fully matches a parameter's path ('/'-joined by
`gesture_jax.models.common.path_str`, e.g. ``mixed9/branch3x3_1/kernel``)
decides whether it trains. Every parameter must match some rule, otherwise
compiling raises and names the orphans.

    >>> rules = [('(embedding|classifier)/.*', True), ('.*', False)]
    >>> mask = trainable_mask(rules, params)       # pytree of Python bools
    >>> tx = masked_optimizer(optax.adam(1e-3), mask)
    >>> blocks = frozen_blocks(mask)               # e.g. {'stem', 'mixed0', ...}

Masks hold Python bools so they are static under jit: a phase change builds a
new optimizer and the step recompiles once (SPEC 8).
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import jax
import optax

from gesture_jax.models.common import path_str

Rules = Sequence[tuple[str, bool]]


def trainable_mask(rules: Rules, params):
  """Compiles ordered (regex, trainable) rules to a bool pytree like params.

  Args:
    rules: ordered pairs; the first regex that fully matches a path wins.
    params: the parameter pytree.

  Returns:
    A pytree with the structure of `params` and Python bool leaves.

  Raises:
    ValueError: if a rule is malformed or any parameter matches no rule (the
      message lists them).
  """
  compiled = []
  for i, rule in enumerate(rules):
    if (not isinstance(rule, (tuple, list)) or len(rule) != 2 or not isinstance(rule[0], str) or
        not isinstance(rule[1], bool)):
      raise ValueError(f'freeze rule {i} must be (regex, bool), got {rule!r}')
    try:
      compiled.append((re.compile(rule[0]), rule[1]))
    except re.error as e:
      raise ValueError(f'freeze rule {i}: bad regex {rule[0]!r}: {e}') from e
  orphans = []

  def decide(path, _):
    name = path_str(path)
    for regex, trainable in compiled:
      if regex.fullmatch(name):
        return trainable
    orphans.append(name)
    return False

  mask = jax.tree_util.tree_map_with_path(decide, params)
  if orphans:
    shown = ', '.join(orphans[:8]) + (' ...' if len(orphans) > 8 else '')
    raise ValueError(f'{len(orphans)} parameters match no freeze rule: {shown}. '
                     "Add a catch-all rule such as ('.*', False).")
  return mask


def frozen_blocks(mask) -> frozenset[str]:
  """Top-level modules whose parameters are all frozen.

  Their BatchNorm layers run in inference mode (Keras semantics for layers
  with ``trainable=False``; SPEC 3).
  """
  state: dict[str, bool] = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(mask)[0]:
    top = path_str(path[:1])
    state[top] = state.get(top, False) or bool(leaf)
  return frozenset(k for k, any_trainable in state.items() if not any_trainable)


def count(mask, params) -> tuple[int, int]:
  """(trainable, total) parameter counts."""
  sizes = jax.tree.map(lambda p, m: (p.size if m else 0, p.size), params, mask)
  leaves = jax.tree.leaves(sizes, is_leaf=lambda x: isinstance(x, tuple))
  return sum(t for t, _ in leaves), sum(n for _, n in leaves)


def masked_optimizer(tx: optax.GradientTransformation, mask) -> optax.GradientTransformation:
  """`tx` on trainable leaves, zero updates (and no state) on frozen ones.

  ``optax.partition`` hands `tx` only the trainable leaves (the frozen ones
  are ``optax.MaskedNode``), so `tx` keeps no state for frozen parameters.
  This is ``optax.selective_transform`` with the group labels 'trainable' /
  'frozen', which are keys of the optimizer state and so of every checkpoint.

  Args:
    tx: the optimizer of the trainable parameters.
    mask: bool pytree like the parameters (True = trainable), e.g. from
      `trainable_mask`.

  Returns:
    The masked optimizer.
  """
  labels = jax.tree.map(lambda m: 'trainable' if m else 'frozen', mask)
  return optax.partition({'trainable': tx, 'frozen': optax.set_to_zero()}, labels)
