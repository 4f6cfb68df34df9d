"""Tests for the one subject split (train / validation / test, 3:1:1 by subject)."""

import numpy as np
import pytest

from gesture_jax.data import opensign
from gesture_jax.data import splits
from gesture_jax.data.synthetic import seeding
from gesture_jax.data.synthetic import upper_body


# The two splits the project had before there was one function, verbatim:
# existing data sets must keep their subjects in the same splits.
def _opensign_split_before(subjects, seed=0, ratios=(3, 1, 1)):
  subjects = sorted(set(subjects))
  order = list(np.random.default_rng(seed).permutation(subjects))
  total = sum(ratios)
  n_val = max(1, round(len(order) * ratios[1] / total))
  n_test = max(1, round(len(order) * ratios[2] / total))
  n_train = len(order) - n_val - n_test
  return {
      'train': sorted(order[:n_train]), 'validation': sorted(order[n_train:n_train + n_val]),
      'test': sorted(order[n_train + n_val:])
  }


def _generator_split_before(seed, subjects):
  order = np.random.default_rng(np.random.SeedSequence([seed, 4])).permutation(subjects)
  held = max(1, int(round(subjects * 1 / 5)))
  return {
      'train': sorted(int(s) for s in order[2 * held:]),
      'validation': sorted(int(s) for s in order[:held]),
      'test': sorted(int(s) for s in order[held:2 * held])
  }


@pytest.mark.parametrize('seed', [0, 1, 2, 3, 7, 12345])
@pytest.mark.parametrize('n', [3, 4, 5, 7, 10, 12, 23, 40])
def test_opensign_assignments_unchanged(seed, n):
  names = [f'subject_{i:02d}' for i in range(n)]
  assert splits.split_subjects(names, seed) == _opensign_split_before(names, seed)
  assert opensign.split_subjects(names, seed) == _opensign_split_before(names, seed)


@pytest.mark.parametrize('seed', [0, 1, 2, 3, 7, 12345])
@pytest.mark.parametrize('n', [5, 6, 7, 10, 12, 23, 40])
def test_generator_assignments_unchanged(seed, n):
  assert upper_body.subject_split(seed, n) == _generator_split_before(seed, n)
  assert seeding.DYNAMIC_SPLIT == 4


def test_known_assignments():
  # Written down from the implementations before the merge.
  assert upper_body.subject_split(
      0, 10) == {'train': [1, 2, 3, 4, 6, 8], 'validation': [5, 9], 'test': [0, 7]}
  assert upper_body.subject_split(3,
                                  7) == {'train': [0, 1, 3, 5, 6], 'validation': [4], 'test': [2]}
  names = [f'subject_{i:02d}' for i in range(7)]
  assert splits.split_subjects(names, 1) == {
      'train': ['subject_00', 'subject_01', 'subject_02', 'subject_04', 'subject_05'],
      'validation': ['subject_06'], 'test': ['subject_03']
  }
  assert splits.split_subjects(['x', 'y', 'z', 'w'],
                               2) == {'train': ['y', 'z'], 'validation': ['w'], 'test': ['x']}


def test_sizes_and_partition():
  assert splits.split_sizes(10) == {'train': 6, 'validation': 2, 'test': 2}
  assert splits.split_sizes(3) == {'train': 1, 'validation': 1, 'test': 1}
  assert splits.split_sizes(12) == {'train': 8, 'validation': 2, 'test': 2}  # round(2.4) = 2
  assert splits.split_sizes(8, (2, 1, 1)) == {'train': 4, 'validation': 2, 'test': 2}
  subjects = [f's{i}' for i in range(23)]
  out = splits.split_subjects(subjects, seed=5)
  assert tuple(out) == splits.SPLITS
  assert sorted(sum(out.values(), [])) == sorted(subjects)
  assert all(isinstance(s, str) for s in sum(out.values(), []))
  ints = splits.split_subjects(range(10), seed=5)
  assert all(type(s) is int for s in sum(ints.values(), []))


def test_input_order_and_repeats_do_not_matter():
  # One entry per frame (as the depth-estimator task passes them) is fine.
  frames = np.array(['b', 'a', 'c', 'a', 'e', 'd', 'b'] * 3)
  assert splits.split_subjects(frames, 9) == splits.split_subjects(['a', 'b', 'c', 'd', 'e'], 9)


def test_deal_order_changes_only_which_split_takes_which_share():
  a = splits.split_subjects(range(10), 0)
  b = splits.split_subjects(range(10), 0, deal_order=('validation', 'test', 'train'))
  assert {k: len(v) for k, v in a.items()} == {k: len(v) for k, v in b.items()}
  assert a != b
  with pytest.raises(ValueError, match='deal_order'):
    splits.split_subjects(range(10), 0, deal_order=('train', 'valid', 'test'))


@pytest.mark.parametrize('subjects, fractions, message', [
    (['a', 'b'], (3, 1, 1), '>= 3 subjects'),
    (['a', 'a', 'b'], (3, 1, 1), '>= 3 subjects'),
    (['a', 'b', 'c', 'd'], (1, 2, 2), 'none for train'),
    (['a', 'b', 'c'], (0, 1, 1), 'fractions'),
    (['a', 'b', 'c'], (3, 1), 'fractions'),
])
def test_bad_input_is_named(subjects, fractions, message):
  with pytest.raises(ValueError, match=message):
    splits.split_subjects(subjects, 0, fractions)
  with pytest.raises(ValueError, match='subjects must be >= 5'):
    upper_body.subject_split(0, 4)
