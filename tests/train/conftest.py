"""Toy runs shared by the train tests (each costs seconds on 2 CPU cores)."""

from __future__ import annotations

import os

import pytest

from gesture_jax.train import loop
from tests.train import toy


@pytest.fixture(scope='session')
def full_run(tmp_path_factory):
  """An uninterrupted toy run: (workdir, summary)."""
  workdir = str(tmp_path_factory.mktemp('full') / 'run')
  return workdir, loop.train_and_evaluate(toy.config(), workdir, toy.task())


@pytest.fixture(scope='session')
def killed_run(tmp_path_factory):
  """A toy run killed at step 10: checkpoints 8 (epoch end) and 9 (every 3 steps) remain."""
  workdir = str(tmp_path_factory.mktemp('killed') / 'run')
  with pytest.raises(KeyboardInterrupt):
    loop.train_and_evaluate(toy.config(), workdir, toy.task(), interrupt_at_step=10)
  assert sorted(os.listdir(os.path.join(workdir, 'checkpoints'))) == ['8', '9']
  return workdir
