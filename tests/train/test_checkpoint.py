"""Damaged checkpoints and run folders of another model: fall back, or one-line errors."""

import glob
import logging
import os
import shutil
import time

import numpy as np
import pytest

from gesture_jax.train import checkpoint as ckpt_lib
from gesture_jax.train import loop
from tests.train import toy


def _truncate_arrays(step_dir):  # A copy or a disk that stopped half-way.
  for path in glob.glob(os.path.join(step_dir, 'state', '**', 'd', '*'), recursive=True):
    with open(path, 'r+b') as f:
      f.truncate(os.path.getsize(path) // 2)


def _delete_arrays(step_dir):
  for path in glob.glob(os.path.join(step_dir, 'state', '**', 'd', '*'), recursive=True):
    os.remove(path)


def _garble_meta(step_dir):
  with open(os.path.join(step_dir, 'meta', 'metadata'), 'w') as f:
    f.write('{"step": ')


def _truncate_manifest(step_dir):
  # TensorStore then fails many reads at once; each stray completion would
  # print an 'Event loop is closed' traceback after the one-line error.
  with open(os.path.join(step_dir, 'state', 'manifest.ocdbt'), 'r+b') as f:
    f.truncate(10)


DAMAGES = {
    'truncated arrays': _truncate_arrays, 'deleted arrays': _delete_arrays,
    'garbled metadata': _garble_meta, 'truncated manifest': _truncate_manifest
}


def _quiet(capfd):
  time.sleep(0.2)  # Stray reports of a failed read would arrive about now.
  err = capfd.readouterr().err
  assert 'Event loop is closed' not in err and 'Traceback' not in err, err[-2000:]


@pytest.mark.parametrize('damage', sorted(DAMAGES))
def test_resume_falls_back_to_the_newest_intact_step(tmp_path, killed_run, full_run, damage, caplog,
                                                     capfd):
  workdir = str(tmp_path / 'run')
  shutil.copytree(killed_run, workdir)
  DAMAGES[damage](os.path.join(workdir, 'checkpoints', '9'))
  caplog.set_level(logging.INFO)
  summary = loop.train_and_evaluate(toy.config(), workdir, toy.task())
  warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
  assert any('checkpoints: step 9 is damaged (' in w and 'using step 8 instead' in w
             for w in warnings), warnings
  assert 'resumed from step 8 (phase head)' in caplog.messages
  # Training from step 8 ends exactly where the uninterrupted run ended.
  full_dir, full = full_run
  assert summary['final_step'] == 16
  for split in ('validation', 'test'):
    assert summary[split]['accuracy'] == full[split]['accuracy']
    assert summary[split]['loss'] == full[split]['loss']
  assert toy.records(workdir) == toy.records(full_dir)
  # The damaged step is kept aside; the resumed run saved its own step 9.
  names = sorted(os.listdir(os.path.join(workdir, 'checkpoints')))
  assert names == ['15', '16', '9.damaged']
  _quiet(capfd)


def test_no_intact_step_is_a_one_line_error(tmp_path, killed_run, capfd):
  workdir = str(tmp_path / 'run')
  shutil.copytree(killed_run, workdir)
  _truncate_manifest(os.path.join(workdir, 'checkpoints', '9'))
  _garble_meta(os.path.join(workdir, 'checkpoints', '8'))
  with pytest.raises(ckpt_lib.DamagedCheckpointError) as e:
    loop.train_and_evaluate(toy.config(), workdir, toy.task())
  message = str(e.value)
  assert message.startswith(f'{workdir}/checkpoints/9: checkpoint is damaged (state: ')
  assert message.endswith('; so is the older step 8')
  assert '\n' not in message and len(message) < 400, message
  # Nothing was renamed: the folder is as it was, for a look or a repair.
  assert sorted(os.listdir(os.path.join(workdir, 'checkpoints'))) == ['8', '9']
  _quiet(capfd)


def test_restore_variables_of_a_damaged_series(tmp_path, killed_run, capfd, caplog):
  workdir = str(tmp_path / 'run')
  shutil.copytree(killed_run, workdir)
  best = os.path.join(workdir, 'best')
  (step,) = os.listdir(best)
  _truncate_manifest(os.path.join(best, step))
  with pytest.raises(ckpt_lib.DamagedCheckpointError) as e:
    ckpt_lib.restore_variables(best)
  message = str(e.value)
  assert message.startswith(f'{best}/{step}: checkpoint is damaged (')
  assert message.endswith('Error decoding local file "state/manifest.ocdbt": Error decoding '
                          'manifest: Encoded length (10) is less than minimum length (16))')
  assert '\n' not in message and len(message) - len(best) < 300, message
  _quiet(capfd)
  # The latest series has an older intact step: used, with a warning.
  _delete_arrays(os.path.join(workdir, 'checkpoints', '9'))
  state, meta = ckpt_lib.restore_variables(os.path.join(workdir, 'checkpoints'))
  assert meta['step'] == 8 and state['step'] == 8
  assert any('step 9 is damaged' in m and 'using step 8' in m for m in caplog.messages)
  # Inference only reads: the damaged step is still there.
  assert sorted(os.listdir(os.path.join(workdir, 'checkpoints'))) == ['8', '9']


def test_resuming_with_another_model_names_the_parameters(tmp_path, killed_run):
  workdir = str(tmp_path / 'run')
  shutil.copytree(killed_run, workdir)
  with open(os.path.join(workdir, 'config.json')) as f:
    config_before = f.read()
  with pytest.raises(ckpt_lib.ModelMismatchError) as e:
    loop.train_and_evaluate(toy.config(), workdir, toy.task(num_classes=4))
  message = str(e.value)
  assert message.startswith(f'{workdir}/checkpoints/9: the run folder holds another model '
                            'than the config builds; 6 entries differ: ')
  # Classifier kernel and bias, and Adam's two moments of each.
  assert 'params/classifier/bias (3,) in the checkpoint, (4,) from the config' in message
  assert 'params/classifier/kernel (16, 3) in the checkpoint, (16, 4) from the config' in message
  assert message.endswith(' and 2 more. Use a new --workdir for this config.')
  assert '\n' not in message
  with open(os.path.join(workdir, 'config.json')) as f:
    assert f.read() == config_before  # The folder still describes its own model.


def test_check_same_tree_names_missing_and_unexpected_entries():
  import jax
  import numpy as np
  abstract = {
      'params': {
          'a': jax.ShapeDtypeStruct((2,), np.float32), 'b': jax.ShapeDtypeStruct((3,), np.float32)
      }, 'opt_state': {'mu': jax.ShapeDtypeStruct((2,), np.float32)}
  }
  ckpt_lib.check_same_tree('here', {'params/a': (2,), 'params/b': (3,), 'opt_state/mu': (2,)},
                           abstract)
  with pytest.raises(
      ckpt_lib.ModelMismatchError,
      match=r'^here: the run folder holds another model than the config builds; '
      r'2 entries differ: params/b \(not in the checkpoint\); params/c '
      r'\(only in the checkpoint\)\. Use a new --workdir'):
    ckpt_lib.check_same_tree('here', {'params/a': (2,), 'params/c': (3,), 'opt_state/mu': (2,)},
                             abstract)
  with pytest.raises(ckpt_lib.ModelMismatchError, match='holds another optimizer state'):
    ckpt_lib.check_same_tree('here', {'params/a': (2,), 'params/b': (3,), 'opt_state/nu': (2,)},
                             abstract)


def test_short_cause_is_the_innermost_first_line():
  try:
    try:
      raise ValueError('NOT_FOUND: file x\nspec {...}\n' + 'y' * 5000)
    except ValueError as inner:
      raise RuntimeError('Encountered error. See full TensorStore details: <spec>') from inner
  except RuntimeError as e:
    assert ckpt_lib.short_cause(e) == 'ValueError: NOT_FOUND: file x'
  assert ckpt_lib.short_cause(KeyError()) == 'KeyError'
  error = OSError('Error reading "a/0" in OCDBT database at local file "/r/8/state/": '
                  'Error decoding local file "/r/8/state/d/x"')
  assert ckpt_lib.short_cause(
      error, '/r/8') == ('OSError: Error reading "a/0": Error decoding local file "state/d/x"')
  assert len(ckpt_lib.short_cause(ValueError('z' * 1000))) == len('ValueError: ') + 240
  # A long text keeps its start and its end (where TensorStore puts the innermost detail).
  long = ckpt_lib.short_cause(ValueError('context ' + 'z' * 1000 + ' the detail'))
  assert long.startswith('ValueError: context zz') and long.endswith('zz the detail')
  assert ' ... ' in long and len(long) == len('ValueError: ') + 240


@pytest.mark.parametrize('mode', ['max', 'min'])
def test_best_series_writes_only_the_steps_it_keeps(tmp_path, mode):
  sign = 1.0 if mode == 'max' else -1.0
  state = {'w': np.arange(3, dtype=np.float32)}
  written = []

  def checkpointer():
    ckpt = ckpt_lib.Checkpointer(str(tmp_path), keep=5, best_mode=mode)
    save = ckpt.best.save
    ckpt.best.save = lambda step, **kw: written.append(step) or save(step, **kw)
    return ckpt

  ckpt = checkpointer()
  # Hand-worked: 0.5 (the first), 0.7 (better), 0.6 (worse: skipped), 0.7
  # (equal: written; orbax keeps the newest of equals).
  for step, value in ((1, 0.5), (2, 0.7), (3, 0.6), (4, 0.7)):
    ckpt.save(step, state, meta={'phase': 0}, metrics={'val/accuracy': sign * value}, latest=step
              != 3)
  ckpt.wait()
  assert written == [1, 2, 4] and ckpt.best.best_step() == 4
  assert ckpt.latest.all_steps() == [1, 2, 4]  # (step 3: latest=False)
  ckpt.close()
  # A resumed run reads the kept step's metric: worse is skipped, better written.
  ckpt = checkpointer()
  ckpt.save(5, state, meta={'phase': 0}, metrics={'val/accuracy': sign * 0.65})
  ckpt.save(6, state, meta={'phase': 0}, metrics={'val/accuracy': sign * 0.8})
  ckpt.save(7, state, meta={'phase': 0}, metrics={'val/accuracy': float('nan')})
  ckpt.wait()
  assert written == [1, 2, 4, 6, 7]
  ckpt.close()


def test_reading_a_checkpoint_logs_no_read_only_warning(full_run, caplog, monkeypatch):
  workdir, _ = full_run
  with caplog.at_level(logging.INFO):
    state, meta = ckpt_lib.restore_variables(os.path.join(workdir, 'checkpoints'))
  assert meta['step'] == state['step'] > 0
  assert not [r for r in caplog.records if 'read only' in r.getMessage()], caplog.text
  # The filter is gone afterwards (orbax's other warnings still show; a Checkpointer's filter of
  # orbax's failed-save reports may stay).
  assert not [
      f for f in logging.getLogger('absl').filters if isinstance(f, ckpt_lib._NotReadOnlyNote)
  ]
  # Without the filter orbax does log it: the test reads what it claims to remove.
  monkeypatch.setattr(ckpt_lib._NotReadOnlyNote, 'filter', lambda self, record: True)
  with caplog.at_level(logging.INFO):
    ckpt_lib.restore_variables(os.path.join(workdir, 'checkpoints'))
  assert [r for r in caplog.records if 'Given directory is read only' in r.getMessage()]
