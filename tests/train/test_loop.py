"""The training engine on a toy model: freezing, resume, NaN guard, phases."""

import json
import os
import shutil

import jax
import numpy as np
import pytest

from gesture_jax.data import pipeline
from gesture_jax.train import freeze, loop, steps
from tests.train import toy


def _init_state(model, rules, tx_base):
  x = np.ones((16, 8), np.float32)
  variables = model.init(jax.random.PRNGKey(0), x)
  mask = freeze.trainable_mask(rules, variables['params'])
  tx = freeze.masked_optimizer(tx_base, mask)
  state = {
      'params': variables['params'], 'batch_stats': variables['batch_stats'],
      'opt_state': tx.init(variables['params']), 'step': np.int32(0), 'rng': jax.random.PRNGKey(1)
  }
  return state, mask, tx


def test_frozen_params_and_batch_stats_bitwise_unchanged():
  model = toy.ToyNet(3)
  rules = (('block2/.*', True), ('classifier/.*', True), ('.*', False))
  state, mask, tx = _init_state(model, rules, loop.make_optimizer(toy.config().optim))
  frozen = freeze.frozen_blocks(mask)
  assert frozen == {'block1'}
  before = jax.tree.map(np.array, state)
  step = jax.jit(steps.make_train_step(model.apply, tx, mask, frozen, toy.preprocess))
  batch = toy.blobs(16, seed=5)[np.arange(16)]
  new, m = step(state, batch, {'scale': np.float32(1.0)})
  new = jax.device_get(new)
  for path, leaf in jax.tree_util.tree_flatten_with_path(before['params']['block1'])[0]:
    after = new['params']['block1']
    for k in path:
      after = after[k.key]
    assert after.tobytes() == leaf.tobytes(), path
  for k in ('mean', 'var'):
    b1 = before['batch_stats']['block1']['BatchNorm_0'][k]
    assert new['batch_stats']['block1']['BatchNorm_0'][k].tobytes() == b1.tobytes()
    # The trainable block's BatchNorm statistics do move.
    assert not np.array_equal(new['batch_stats']['block2']['BatchNorm_0'][k],
                              before['batch_stats']['block2']['BatchNorm_0'][k])
  assert not np.array_equal(new['params']['block2']['Dense_0']['kernel'],
                            before['params']['block2']['Dense_0']['kernel'])
  assert not np.array_equal(new['params']['classifier']['kernel'],
                            before['params']['classifier']['kernel'])
  assert int(new['step']) == 1 and np.isfinite(m['loss'])


@pytest.mark.parametrize('rules, match', [
    ((('classifier/.*', True),), 'match no freeze rule'),
    ((('[', True),), 'bad regex'),
    ((('.*', 'yes'),), 'must be \\(regex, bool\\)'),
])
def test_rule_errors(rules, match):
  params = toy.ToyNet(3).init(jax.random.PRNGKey(0), np.ones((2, 8), np.float32))['params']
  with pytest.raises(ValueError, match=match):
    freeze.trainable_mask(rules, params)


def test_first_matching_rule_wins_and_counts():
  params = toy.ToyNet(3).init(jax.random.PRNGKey(0), np.ones((2, 8), np.float32))['params']
  mask = freeze.trainable_mask((('block1/.*', False), ('block.*', True), ('.*', False)), params)
  assert mask['block1']['Dense_0']['kernel'] is False
  assert mask['block2']['Dense_0']['kernel'] is True
  assert mask['classifier']['kernel'] is False
  trainable, total = freeze.count(mask, params)
  assert trainable == 16 * 16 + 2 * 16  # block2: Dense kernel 16x16, BN scale + bias.
  assert total == (8 * 16 + 32) + (16 * 16 + 32) + (16 * 3 + 3)


def test_resume_after_kill_gives_identical_metrics(tmp_path, full_run):
  full_dir, full = full_run
  killed = str(tmp_path / 'killed')
  # 64 examples / 16 = 4 steps per epoch; step 5 is mid-epoch in phase 1 and
  # its last checkpoint is step 4 (epoch end) -- one step is redone.
  with pytest.raises(KeyboardInterrupt):
    loop.train_and_evaluate(toy.config(), killed, toy.task(), interrupt_at_step=5)
  # Kill again in phase 2, right after a mid-epoch checkpoint (step 9).
  with pytest.raises(KeyboardInterrupt):
    loop.train_and_evaluate(toy.config(), killed, toy.task(), interrupt_at_step=10)
  resumed = loop.train_and_evaluate(toy.config(), killed, toy.task())
  assert full['final_step'] == resumed['final_step'] == 16
  for split in ('validation', 'test'):
    assert full[split]['accuracy'] == resumed[split]['accuracy']
    assert full[split]['loss'] == resumed[split]['loss']
  assert toy.records(full_dir) == toy.records(killed)
  assert os.path.exists(os.path.join(killed, 'curves.png'))
  assert full['test']['accuracy'] > 0.8  # The blobs are separable: it learned.


def test_reading_back_every_step_changes_no_record(tmp_path, full_run):
  # The same run with the host reading the measurements after each step
  # (the benchmark's baseline): identical records, summary facts merged in.
  full_dir, full = full_run
  workdir = str(tmp_path / 'sync')
  summary = loop.train_and_evaluate(toy.config(), workdir, toy.task(summary={'bad_samples': 3}),
                                    sync_every_step=True)
  assert toy.records(workdir) == toy.records(full_dir)
  assert summary['test'] == full['test']
  with open(os.path.join(workdir, 'summary.json')) as f:
    written = json.load(f)
  assert written['bad_samples'] == summary['bad_samples'] == 3
  assert written['train_steps_per_s'] > 0
  assert 'bad_samples' not in full


def test_validation_every_n_epochs_and_at_each_phase_end(tmp_path):
  # 4 steps per epoch; phases of 3 and 2 epochs end at steps 12 and 20.
  overrides = {'train.eval_every_epochs': 2, 'phases.head.epochs': 3}
  workdir = str(tmp_path / 'every2')
  summary = loop.train_and_evaluate(toy.config(**overrides), workdir, toy.task())
  validated = [r['step'] for r in toy.records(workdir) if 'val/accuracy' in r]
  assert validated == [8, 12, 16, 20]
  assert summary['best_step'] in validated
  # Killed between validations (step 6, checkpoint of epoch 1) and resumed: the same records.
  killed = str(tmp_path / 'killed')
  with pytest.raises(KeyboardInterrupt):
    loop.train_and_evaluate(toy.config(**overrides), killed, toy.task(), interrupt_at_step=6)
  loop.train_and_evaluate(toy.config(**overrides), killed, toy.task())
  assert toy.records(killed) == toy.records(workdir)
  with pytest.raises(Exception, match='eval_every_epochs'):
    loop.validate_config(toy.config(**{'train.eval_every_epochs': 0}))


def test_checkpoints_every_n_epochs_and_at_each_phase_end(tmp_path, full_run):
  # 4 steps per epoch, phases of 2 + 2 epochs: every 3rd epoch (step 12) and
  # the phase ends (8, 16). The checkpoints' frequency changes no record.
  full_dir, full = full_run
  overrides = {
      'checkpoint.every_epochs': 3, 'checkpoint.keep': 10, 'train.checkpoint_every_steps': 0
  }
  workdir = str(tmp_path / 'every3')
  summary = loop.train_and_evaluate(toy.config(**overrides), workdir, toy.task())
  assert sorted(int(s) for s in os.listdir(os.path.join(workdir, 'checkpoints'))) == [8, 12, 16]
  assert toy.records(workdir) == toy.records(full_dir)
  assert summary['test'] == full['test']
  # Killed at step 7 (no checkpoint yet): it starts again and ends the same.
  killed = str(tmp_path / 'killed')
  with pytest.raises(KeyboardInterrupt):
    loop.train_and_evaluate(toy.config(**overrides), killed, toy.task(), interrupt_at_step=7)
  assert loop.train_and_evaluate(toy.config(**overrides), killed,
                                 toy.task())['test'] == full['test']
  with pytest.raises(Exception, match='every_epochs'):
    loop.validate_config(toy.config(**{'checkpoint.every_epochs': 0}))


def test_task_summary_may_not_replace_the_loops_keys(tmp_path):
  with pytest.raises(ValueError, match=r"Task.summary keys \['test'\] are written by the loop"):
    loop.train_and_evaluate(toy.config(), str(tmp_path / 'x'), toy.task(summary={'test': 1}))
  assert not os.path.exists(tmp_path / 'x')


def test_nan_batch_stops_with_clear_error(tmp_path):
  # Example 5 is NaN. Read-backs happen at steps 2, 3 and 4 (log every 2,
  # checkpoint every 3, epoch end 4): the error names the steps since the
  # last read-back and the first bad one, found from the epoch order.
  position = int(np.flatnonzero(pipeline.epoch_order(64, 0, 0) == 5)[0])
  bad = position // 16 + 1
  since, until = {1: (1, 2), 2: (1, 2), 3: (3, 3), 4: (4, 4)}[bad]
  where = f'at step {bad}' if since == until else f'between steps {since} and {until}'
  with pytest.raises(loop.NonFiniteError) as e:
    loop.train_and_evaluate(toy.config(), str(tmp_path / 'nan'), toy.task(nan=True))
  assert str(e.value).startswith(f"non-finite loss {where} in phase 'head' (first at step {bad}")
  assert f"the input batch of step {bad} has non-finite values in ['x']" in str(e.value)


def test_nan_after_resume_names_the_range_and_keeps_the_checkpoints(tmp_path, killed_run):
  # Resumed from step 9 with example 5 now NaN, and a read-back only at epoch
  # ends (log every 4, no periodic checkpoints): steps 10-12 or 13-16.
  workdir = str(tmp_path / 'run')
  shutil.copytree(killed_run, workdir)

  def in_batch(i):  # Whether step index i's batch holds example 5.
    return 5 in pipeline.epoch_order(64, 0, i // 4)[(i % 4) * 16:(i % 4 + 1) * 16]

  bad = next(i for i in range(9, 16) if in_batch(i)) + 1
  since, until = (10, 12) if bad <= 12 else (13, 16)
  config = toy.config(**{'train.log_every_steps': 4, 'train.checkpoint_every_steps': 0})
  with pytest.raises(
      loop.NonFiniteError,
      match=rf"between steps {since} and {until} in phase 'all' \(first at step "
      rf"{bad}: loss nan\).*non-finite values in \['x'\]"):
    loop.train_and_evaluate(config, workdir, toy.task(nan=True))
  # The last good checkpoints are kept and nothing non-finite was saved.
  saved = sorted(int(d) for d in os.listdir(os.path.join(workdir, 'checkpoints')) if d.isdigit())
  assert saved == ([8, 9] if bad <= 12 else [9, 12])


def test_read_back_checks_every_pending_step():
  ok = {'loss': np.float32(0.5), 'grad_norm': np.float32(1.0)}
  nan = {'loss': np.float32(np.nan), 'grad_norm': np.float32(1.0)}
  inf_grad = {'loss': np.float32(0.5), 'grad_norm': np.float32(np.inf)}
  assert loop.read_back([ok, ok], step=2, phase='p') == {'loss': 0.5, 'grad_norm': 1.0}
  asked = []

  def batch_at(i):
    asked.append(i)
    return {'x': np.array([1.0, np.nan]), 'label': np.array([1])}

  with pytest.raises(
      loop.NonFiniteError, match=r"between steps 10 and 12 in phase 'p' \(first at "
      r"step 11: loss nan\): the input batch of step 11 has non-finite values in "
      r"\['x'\]"):
    loop.read_back([ok, nan, nan], step=12, phase='p', batch_at=batch_at)
  assert asked == [10]  # The 0-based index of step 11's batch.
  with pytest.raises(loop.NonFiniteError, match=r"at step 7 in phase 'p' .*model diverged"):
    loop.read_back([inf_grad], step=7, phase='p', batch_at=lambda i: {'x': np.ones(2)})


def _learning_rates(optim: dict, num_steps: int, count: int) -> list[float]:
  """The per-step learning rates of make_optimizer, read off SGD updates of a unit gradient."""
  import ml_collections
  import jax.numpy as jnp
  tx = loop.make_optimizer(ml_collections.ConfigDict(dict(name='sgd', momentum=0.0, **optim)),
                           num_steps)
  params = jnp.zeros(())
  state = tx.init(params)
  rates = []
  for _ in range(count):
    updates, state = tx.update(jnp.ones(()), state, params)
    rates.append(-float(updates))
  return rates


def test_cosine_schedule_warms_up_then_decays_over_the_phase():
  rates = _learning_rates(
      dict(learning_rate=2.0, schedule='cosine', warmup_steps=4, final_lr_fraction=0.0),
      num_steps=12, count=13)
  # Linear warm-up 0 -> 2 over 4 steps, then 2 * (1 + cos(pi * k / 8)) / 2.
  expected = [0.0, 0.5, 1.0, 1.5] + [1.0 + np.cos(np.pi * k / 8) for k in range(9)]
  np.testing.assert_allclose(rates, expected, atol=1e-6)


def test_inverse_time_schedule_is_keras_decay():
  rates = _learning_rates(dict(learning_rate=1.0, decay=0.5), num_steps=None, count=3)
  np.testing.assert_allclose(rates, [1.0, 1 / 1.5, 1 / 2.0], rtol=1e-6)


def test_unknown_schedule_and_missing_length_are_errors():
  with pytest.raises(ValueError, match="optim.schedule must be"):
    _learning_rates(dict(learning_rate=1.0, schedule='step'), num_steps=10, count=1)
  with pytest.raises(ValueError, match='needs the phase length'):
    _learning_rates(dict(learning_rate=1.0, schedule='cosine'), num_steps=None, count=1)


class _Slow:
  """A data source that takes `delay_s` per read: an input pipeline that cannot keep up."""

  def __init__(self, source, delay_s):
    self.source, self.delay_s = source, delay_s

  def __len__(self):
    return len(self.source)

  def __getitem__(self, indices):
    import time
    time.sleep(self.delay_s)
    return self.source[indices]


def test_the_summary_says_whether_training_waits_for_input(tmp_path):
  # 8 steps an epoch, validation every 2nd epoch, no step checkpoints, nothing
  # put on the devices ahead: few untimed pauses in which the prefetch thread
  # could read ahead, even on a loaded machine.
  config = toy.config(
      **{
          'train.batch_size': 8, 'train.checkpoint_every_steps': 0, 'train.eval_every_epochs': 2,
          'train.prefetch_to_device': 0
      })
  fast = loop.train_and_evaluate(config, str(tmp_path / 'fast'), toy.task())
  task = toy.task()
  task.splits['train'] = _Slow(task.splits['train'], 0.15)
  slow = loop.train_and_evaluate(config, str(tmp_path / 'slow'), task)
  for summary in (fast, slow):
    wait = summary['input_wait']
    assert 0 <= wait['seconds'] <= wait['train_seconds']
    assert wait['fraction'] == pytest.approx(wait['seconds'] / wait['train_seconds'])
  # 150 ms a batch against a step of milliseconds: the slow run waits most of the time
  # (not all: the prefetch thread reads ahead, across epochs, while the loop validates
  # and saves, which is not counted).
  assert slow['input_wait']['fraction'] > 0.5 and slow['input_wait']['ms_per_step'] > 10
  assert fast['input_wait']['fraction'] < slow['input_wait']['fraction']
  assert fast['input_wait']['ms_per_step'] < slow['input_wait']['ms_per_step'] / 3
  with open(tmp_path / 'slow' / 'summary.json') as f:
    assert json.load(f)['input_wait']['fraction'] == slow['input_wait']['fraction']


def test_batches_put_on_the_devices_ahead_change_nothing(tmp_path):
  ahead = loop.train_and_evaluate(toy.config(), str(tmp_path / 'ahead'), toy.task())
  off = loop.train_and_evaluate(toy.config(**{'train.prefetch_to_device': 0}),
                                str(tmp_path / 'off'), toy.task())
  assert off['test'] == ahead['test'] and off['final_step'] == ahead['final_step']
  with open(tmp_path / 'ahead' / 'metrics.jsonl') as a, open(tmp_path / 'off' /
                                                             'metrics.jsonl') as b:
    assert a.read() == b.read()
  with pytest.raises(loop.config_lib.ConfigError, match='train.prefetch_to_device'):
    loop.validate_config(toy.config(**{'train.prefetch_to_device': -1}))


def test_batches_from_worker_processes_change_nothing(tmp_path):
  # Two phases, a checkpoint every 3 steps: each phase's iterator spans epochs.
  thread = loop.train_and_evaluate(toy.config(), str(tmp_path / 'thread'), toy.task())
  workers = loop.train_and_evaluate(toy.config(**{'train.input_workers': 2}),
                                    str(tmp_path / 'workers'), toy.task())
  assert workers['test'] == thread['test'] and workers['final_step'] == thread['final_step']
  with open(tmp_path / 'thread' / 'metrics.jsonl') as a, open(tmp_path / 'workers' /
                                                              'metrics.jsonl') as b:
    assert a.read() == b.read()
  with pytest.raises(loop.config_lib.ConfigError, match='train.input_workers'):
    loop.validate_config(toy.config(**{'train.input_workers': -1}))
