"""Early stopping: the pure rule on hand-made metric sequences, and the loop stopping on it."""

import pytest

from gesture_jax.config import ConfigError
from gesture_jax.train import early_stopping, loop
from tests.train import toy


def _run(rule, values, phase='p', monitor='val/accuracy'):
  state = early_stopping.initial_state()
  for step, value in enumerate(values, start=1):
    state = early_stopping.update(rule, state, {monitor: value}, phase, step)
  return state


def test_stops_after_patience_validations_without_improvement():
  rule = early_stopping.EarlyStopping(patience=2, min_delta=0.01)
  # 0.50 best; 0.60 > 0.51 best; 0.605 <= 0.61 bad 1; 0.62 > 0.61 best (reset);
  # 0.615 bad 1; 0.62 <= 0.63 bad 2 -> stop at the 6th validation.
  state = _run(rule, [0.50, 0.60, 0.605, 0.62, 0.615, 0.62, 0.99])
  assert state == {'best': 0.62, 'best_step': 4, 'bad_evaluations': 2, 'stopped_at': 6}


def test_min_mode_on_the_loss():
  rule = early_stopping.EarlyStopping(patience=2, monitor='val/loss', mode='min')
  state = _run(rule, [1.0, 0.9, 0.95, 0.9, 0.5], monitor='val/loss')
  # 0.9 best at 2; 0.95 bad 1; 0.9 (not below 0.9) bad 2 -> stop at 4.
  assert state['stopped_at'] == 4 and state['best'] == 0.9 and state['best_step'] == 2


def test_other_phases_and_off_leave_the_state_alone():
  rule = early_stopping.EarlyStopping(patience=1, phases=('top4',))
  state = _run(rule, [0.9, 0.1, 0.1], phase='head')
  assert state == early_stopping.initial_state()
  assert _run(None, [0.9, 0.1, 0.1]) == early_stopping.initial_state()
  with pytest.raises(
      KeyError, match="monitor='val/accuracy' is not among the validation metrics "
      r"\['val/loss'\]"):
    early_stopping.update(rule, early_stopping.initial_state(), {'val/loss': 1.0}, 'top4', 1)


def _config(**early):
  config = toy.config()
  config.train.early_stopping = dict(early)
  return config


def test_loop_stops_at_the_hand_computed_step_and_stays_stopped(tmp_path):
  # 64 examples / batch 16 = 4 steps an epoch; phases head 2 + all 2 epochs: validations at
  # steps 4, 8, 12, 16. min_delta 1 makes every validation after the first one "no
  # improvement", so patience 2 stops at the third validation: step 12.
  config = _config(patience=2, min_delta=1.0)
  workdir = str(tmp_path / 'run')
  summary = loop.train_and_evaluate(config, workdir, toy.task())
  assert summary['early_stopped_at'] == 12 and summary['final_step'] == 12
  val_steps = [r['step'] for r in toy.records(workdir) if 'val/accuracy' in r]
  assert val_steps == [4, 8, 12]
  assert summary['best_step'] in (4, 8, 12)  # The best checkpoint is what is evaluated.
  # Run again in the same folder: it resumes stopped and trains no further.
  again = loop.train_and_evaluate(config, workdir, toy.task())
  assert again['final_step'] == 12 and again['early_stopped_at'] == 12
  assert [r['step'] for r in toy.records(workdir) if 'val/accuracy' in r] == [4, 8, 12]
  assert again['test'] == summary['test']


def test_loop_counts_only_the_named_phases(tmp_path):
  # 'all' runs epochs 3..6: validations at 12, 16, 20, 24; the first counted one (12) sets the
  # best, 16 and 20 are bad -> stop at 20. Without early stopping the run ends at 24.
  config = _config(patience=2, min_delta=1.0, phases=('all',))
  config.phases.all.epochs = 4
  summary = loop.train_and_evaluate(config, str(tmp_path / 'run'), toy.task())
  assert summary['early_stopped_at'] == 20 and summary['final_step'] == 20


@pytest.mark.parametrize('early, message', [
    ({'patience': -1}, r'^config\.train\.early_stopping\.patience=-1 must be an integer >= 0'),
    ({'patience': 2.5}, r'^config\.train\.early_stopping\.patience=2\.5 must be an integer'),
    ({'patiense': 3}, r"^config\.train\.early_stopping has unknown keys \['patiense'\]"),
    ({'min_delta': -0.1}, r'^config\.train\.early_stopping\.min_delta=-0\.1 must be a finite'),
    ({'monitor': 'val/f1'}, r"^config\.train\.early_stopping\.monitor must be one of "
     r"\('val/accuracy', 'val/loss'\), got 'val/f1'$"),
    ({'mode': 'up'}, r"^config\.train\.early_stopping\.mode must be 'max' or 'min', got 'up'$"),
    ({'phases': ('top4',)}, r"^config\.train\.early_stopping\.phases names \['top4'\] that are "
     r"not in config\.phase_order \('head', 'all'\)$"),
    ({'phases': 'all'}, r"^config\.train\.early_stopping\.phases='all' must be a sequence"),
])
def test_bad_settings_fail_before_anything_is_written(tmp_path, early, message):
  workdir = tmp_path / 'run'
  with pytest.raises(ConfigError, match=message):
    loop.train_and_evaluate(_config(**early), str(workdir), toy.task())
  assert not workdir.exists()
