"""Subject-independent train / validation / test splits (SPEC 2.2: 3:1:1 by subject).

Every data set here is split by person, so that validation and test measure
how a model does on people it never saw. One function assigns whole
subjects to the three splits; the OpenSign builder, the depth-estimator task
and the synthetic generators all call it, so a seed means the same split
everywhere.

    >>> from gesture_jax.data import splits
    >>> splits.split_subjects([f's{i}' for i in range(10)], seed=3)
    {'train': [...6 names], 'validation': [...2], 'test': [...2]}

`split_random` is the other protocol, a random 3:1:1 split of items (images
or frames) that ignores who is in them; only the thesis-reproduction
protocols use it, and they warn that it leaks subjects.

The split names are `SPLITS` in all Python code. On-disk folder names of a
real data set stay as the data set has them (IsoGD's ``valid``:
`gesture_jax.data.isogd.SPLIT_FOLDERS`).
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Sequence

import numpy as np

SPLITS = ('train', 'validation', 'test')
# SPEC 2.2 / ch. 3.3.1: train : validation : test = 3 : 1 : 1.
FRACTIONS = (3, 1, 1)
# Each split needs at least one subject.
MIN_SUBJECTS = len(SPLITS)


def split_sizes(num_subjects: int, fractions: Sequence[float] = FRACTIONS) -> dict[str, int]:
  """Subjects per split: validation and test round(N x share) (at least 1), train the rest.

  Args:
    num_subjects: N, the number of distinct subjects.
    fractions: (train, validation, test) weights, e.g. (3, 1, 1).

  Returns:
    {'train': n, 'validation': n, 'test': n}, summing to N.

  Raises:
    ValueError: bad fractions, fewer than `MIN_SUBJECTS` subjects, or no
      subject left for train.
  """
  if len(fractions) != len(SPLITS) or any(not f >= 0 for f in fractions) or fractions[0] <= 0:
    raise ValueError(f'fractions must be (train, validation, test) weights >= 0 with train > 0, '
                     f'got {tuple(fractions)}')
  if num_subjects < MIN_SUBJECTS:
    raise ValueError(f'need >= {MIN_SUBJECTS} subjects for a subject-independent '
                     f'{"/".join(SPLITS)} split, got {num_subjects}')
  total = sum(fractions)
  # Python's round (half to even) on purpose: it fixes which subjects land
  # where for every existing seed.
  validation = max(1, round(num_subjects * fractions[1] / total))
  test = max(1, round(num_subjects * fractions[2] / total))
  train = num_subjects - validation - test
  if train < 1:
    raise ValueError(f'{num_subjects} subjects leave none for train with fractions '
                     f'{tuple(fractions)} (validation {validation}, test {test})')
  return {'train': train, 'validation': validation, 'test': test}


def split_subjects(subjects: Iterable[Hashable], seed: int | Sequence[int] = 0,
                   fractions: Sequence[float] = FRACTIONS, *,
                   deal_order: Sequence[str] = SPLITS) -> dict[str, list]:
  """Assigns whole subjects to train / validation / test.

  The distinct subjects are sorted (so the input order and repeats do not
  matter), shuffled by ``np.random.default_rng(seed)``, and dealt out to the
  splits in `deal_order`, each taking its `split_sizes` share from the front
  of the shuffled list.

  Args:
    subjects: subject names or indices (one entry per frame is fine).
    seed: a non-negative integer, or a sequence of them (e.g. a generator's
      (seed, stream) pair: `np.random.SeedSequence` entropy).
    fractions: (train, validation, test) weights.
    deal_order: the order in which the splits take their subjects from the
      shuffled list. The same seed with another order gives another split,
      so each caller keeps the order its data sets were made with.

  Returns:
    {'train': [...], 'validation': [...], 'test': [...]}, each sorted; the
    elements are the input's (Python str / int for str / int input).

  Raises:
    ValueError: too few subjects for the fractions, or a bad `deal_order`.
  """
  if sorted(deal_order) != sorted(SPLITS):
    raise ValueError(f'deal_order must be a permutation of {SPLITS}, got {tuple(deal_order)}')
  unique = sorted(set(subjects))
  sizes = split_sizes(len(unique), fractions)
  # .tolist(): numpy scalars back to Python str / int (JSON-ready).
  order = np.random.default_rng(seed).permutation(unique).tolist()
  out, start = {}, 0
  for name in deal_order:
    out[name] = sorted(order[start:start + sizes[name]])
    start += sizes[name]
  return {name: out[name] for name in SPLITS}


def split_random(num_items: int, seed: int | Sequence[int] = 0,
                 fractions: Sequence[float] = FRACTIONS) -> dict[str, np.ndarray]:
  """A random train / validation / test split of item indices (subjects leak).

  The items are shuffled by ``np.random.default_rng(seed)``; validation and
  test take ``round(N x share)`` each after the ``round(N x share)`` of train,
  and test the rest.

  Args:
    num_items: N.
    seed: a non-negative integer or a sequence of them.
    fractions: (train, validation, test) weights.

  Returns:
    {'train': int64 [n], 'validation': [n], 'test': [n]}: disjoint indices
    covering range(N), each in shuffled order.
  """
  if len(fractions) != len(SPLITS) or any(not f >= 0 for f in fractions) or fractions[0] <= 0:
    raise ValueError(f'fractions must be (train, validation, test) weights >= 0 with train > 0, '
                     f'got {tuple(fractions)}')
  total = sum(fractions)
  order = np.random.default_rng(seed).permutation(num_items)
  n_train = round(num_items * (fractions[0] / total))
  n_val = round(num_items * (fractions[1] / total))
  return {
      'train': order[:n_train], 'validation': order[n_train:n_train + n_val],
      'test': order[n_train + n_val:]
  }
