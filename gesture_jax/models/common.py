"""Parameter trees shared by the models: '/'-joined paths and pretrained-weight merging.

Parameters are named by their '/'-joined key path (``mixed9/branch3x3_1/kernel``);
the freezing rules (gesture_jax.train.freeze) and `merge_params`' ``dont_load``
regexes match these names. `merge_params` puts pretrained values into a freshly
initialised tree and refuses any mismatch it was not told to expect:

    >>> fresh = model.init(key, x)                       # the new head included
    >>> variables = merge_params(pretrained, fresh,
    ...                          dont_load=('params/(embedding|classifier)/.*',))
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

log = logging.getLogger(__name__)


def path_str(path: jax.tree_util.KeyPath) -> str:
  """'/'-joined names of a jax key path: dict keys, attribute names or indices."""
  return jax.tree_util.keystr(path, simple=True, separator='/')


def flatten_with_paths(tree) -> dict[str, Any]:
  """{path_str(path): leaf} of a pytree, in flattening order.

  Raises:
    ValueError: if two leaves get the same name (e.g. a list index 0 and a
      dict key '0' under the same parent).
  """
  pairs = [(path_str(p), leaf) for p, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]]
  flat = dict(pairs)
  if len(flat) != len(pairs):
    names = [n for n, _ in pairs]
    twice = sorted({n for n in names if names.count(n) > 1})
    raise ValueError(f'leaves with the same path name: {twice}')
  return flat


class ParamsMismatchError(ValueError):
  """`merge_params` found keys or shapes that do not fit; names all of them.

  Attributes:
    missing: paths in the initialised tree that the loaded one lacks.
    unexpected: paths in the loaded tree that the initialised one lacks.
    mismatched: (path, loaded shape, expected shape) of leaves in both.
  """

  def __init__(self, missing: Sequence[str], unexpected: Sequence[str],
               mismatched: Sequence[tuple[str, tuple[int, ...], tuple[int, ...]]]):
    self.missing, self.unexpected = tuple(missing), tuple(unexpected)
    self.mismatched = tuple(mismatched)
    super().__init__(self.describe())

  def describe(self, name=lambda path: path) -> str:
    """The message, with each path shown as name(path) (e.g. a checkpoint's own names)."""
    lines = [
        f'{len(self.missing)} missing, {len(self.unexpected)} unexpected and '
        f'{len(self.mismatched)} mis-shaped parameters (not covered by dont_load):'
    ]
    lines += [f'  missing {name(p)}' for p in self.missing]
    lines += [f'  unexpected {name(p)}' for p in self.unexpected]
    lines += [f'  {name(p)} has shape {got}, expected {want}' for p, got, want in self.mismatched]
    return '\n'.join(lines)


def _compile(patterns: Sequence[str]) -> list[re.Pattern]:
  if isinstance(patterns, str):
    raise ValueError(f'dont_load must be a sequence of regexes, got the string {patterns!r}')
  compiled = []
  for p in patterns:
    try:
      compiled.append(re.compile(p))
    except re.error as e:
      raise ValueError(f'dont_load: bad regex {p!r}: {e}') from e
  return compiled


def merge_params(loaded, initialized, dont_load: Sequence[str] = ()):
  """`initialized` with every leaf replaced by `loaded`'s leaf of the same path.

  Paths are '/'-joined (`path_str`) and matched by ``re.fullmatch``. A path
  matching any `dont_load` regex keeps its initialised value (and need not
  be in `loaded`); a loaded path matching one is dropped (and need not be in
  `initialized`), so a replaced head can be skipped on both sides. Values are
  not cast or copied: a loaded leaf keeps its dtype, a kept one its own.
  `initialized`'s leaves only need a ``shape`` where `loaded` provides the
  value (e.g. ``jax.ShapeDtypeStruct`` from ``jax.eval_shape``).

  Args:
    loaded: pytree of pretrained values (nested dicts, e.g. from a checkpoint).
    initialized: pytree of the model's fresh variables; its structure is kept.
    dont_load: regexes of paths that keep their initialised value.

  Returns:
    A pytree with the structure of `initialized`.

  Raises:
    ParamsMismatchError (a ValueError): one error naming every missing key,
      every unexpected key and every shape mismatch (path, loaded shape,
      expected shape).
    ValueError: a malformed `dont_load` regex.
  """
  patterns = _compile(dont_load)
  skipped = lambda name: any(p.fullmatch(name) for p in patterns)
  loaded_flat = flatten_with_paths(loaded)
  init_flat = flatten_with_paths(initialized)
  missing, mismatched = [], []
  counts = {'loaded': [0, 0], 'kept': [0, 0]}

  def take(path, init_leaf):
    name = path_str(path)
    if skipped(name):
      counts['kept'][0] += 1
      counts['kept'][1] += int(np.prod(np.shape(init_leaf)))
      return init_leaf
    if name not in loaded_flat:
      missing.append(name)
      return init_leaf
    value = loaded_flat[name]
    got, want = tuple(np.shape(value)), tuple(np.shape(init_leaf))
    if got != want:
      mismatched.append((name, got, want))
    counts['loaded'][0] += 1
    counts['loaded'][1] += int(np.prod(got))
    return value

  merged = jax.tree_util.tree_map_with_path(take, initialized)
  extra = [n for n in loaded_flat if n not in init_flat]
  unexpected = [n for n in extra if not skipped(n)]
  if missing or unexpected or mismatched:
    raise ParamsMismatchError(sorted(missing), sorted(unexpected), sorted(mismatched))
  log.info(
      'merge_params: %d leaves (%d values) loaded, %d leaves (%d values) kept at '
      'their initial value, %d loaded leaves dropped (dont_load)', *counts['loaded'],
      *counts['kept'], len(extra))
  return merged
