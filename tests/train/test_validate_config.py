"""Config checks before long work: one-line errors naming the key, nothing written."""

import os

import pytest

from gesture_jax.config import ConfigError
from gesture_jax.train import loop
from tests.train import toy


@pytest.mark.parametrize('overrides, message', [
    ({'train.batch_size': 0}, r'^config\.train\.batch_size=0 must be an integer >= 1$'),
    ({'train.batch_size': -8}, r'^config\.train\.batch_size=-8 must be an integer >= 1$'),
    ({'train.batch_size': 128
     }, r'^config\.train\.batch_size=128 is larger than the training split \(64 examples\)$'),
    ({'train.eval_batch_size': 0}, r'^config\.train\.eval_batch_size=0 must be an integer >= 1$'),
    ({'train.log_every_steps': 0}, r'^config\.train\.log_every_steps=0 must be an integer >= 1$'),
    ({'train.checkpoint_every_steps': -1
     }, r'^config\.train\.checkpoint_every_steps=-1 must be an integer >= 0$'),
    ({'phases.all.epochs': -1}, r'^config\.phases\.all\.epochs=-1 must be an integer >= 0$'),
    ({'phases.head.epochs': 0, 'phases.all.epochs': 0
     }, r'^config\.phases\.\{head,all\}\.epochs are all 0: nothing would be trained'),
    ({'phase_order': ('head', 'missing')
     }, r"^config\.phase_order names 'missing' but config\.phases has no such entry "
     r'\(has: all, head\)$'),
    ({'phase_order': ()}, r'^config\.phase_order=\(\) must be a non-empty sequence'),
    ({'checkpoint.keep': 0}, r'^config\.checkpoint\.keep=0 must be an integer >= 1$'),
    ({'optim.name': 'rmsprop'}, r"^config\.optim\.name must be 'adam' or 'sgd', got 'rmsprop'$"),
    ({'optim.learning_rate': 0.0}, r'^config\.optim\.learning_rate=0\.0 must be a positive'),
    ({'train.label_smoothing': 1.0}, r'^config\.train\.label_smoothing=1\.0 must be in \[0, 1\)$'),
])
def test_bad_value_fails_before_anything_is_written(tmp_path, overrides, message):
  config = toy.config()
  for key, value in overrides.items():
    parent, _, name = key.rpartition('.')
    setattr(_node(config, parent), name, value)
  workdir = tmp_path / 'run'
  with pytest.raises(ConfigError, match=message):
    loop.train_and_evaluate(config, str(workdir), toy.task())
  assert not workdir.exists()


def _node(config, dotted):
  for part in filter(None, dotted.split('.')):
    config = config[part]
  return config


def test_batch_must_split_over_the_devices():
  loop.validate_config(toy.config(), num_devices=4)  # 16 and 16 split four ways.
  with pytest.raises(ConfigError, match=r'^config\.train\.batch_size=16 must be divisible by '
                     r'the 3 devices$'):
    loop.validate_config(toy.config(), num_devices=3)
  config = toy.config(**{'train.eval_batch_size': 10})
  with pytest.raises(ConfigError, match=r'^config\.train\.eval_batch_size=10 must be divisible'):
    loop.validate_config(config, num_devices=4)


def test_missing_key_is_named():
  config = toy.config()
  del config.train['log_every_steps']
  with pytest.raises(ConfigError, match=r'^config\.train\.log_every_steps is missing$'):
    loop.validate_config(config)


def test_workdir_that_is_a_file_fails_before_training(tmp_path):
  workdir = tmp_path / 'run'
  workdir.write_text('not a folder')
  with pytest.raises(NotADirectoryError, match=r'--workdir .*run is a file, not a folder'):
    loop.train_and_evaluate(toy.config(), str(workdir), toy.task())
  assert workdir.read_text() == 'not a folder'
  assert sorted(os.listdir(tmp_path)) == ['run']
