"""The command line and the static pipeline end to end on a small synthetic set."""

import glob
import json
import os

import numpy as np
import pytest

from gesture_jax import cli, inference
from gesture_jax import config as config_lib
from gesture_jax.data.synthetic import static_hands
from gesture_jax.tasks import static_gestures

EXPERIMENT = 'static_synthetic'


def test_help_explains_each_subcommand(capsys):
  parser = cli.build_parser()
  for command, phrase in (('demo', 'end to end on built-in synthetic data'),
                          ('train', '--config.key=value'), ('eval', 'best (or latest)'),
                          ('generate', 'formats of the real data sets')):
    with pytest.raises(SystemExit) as e:
      parser.parse_args([command, '--help'])
    assert e.value.code == 0
    assert phrase in ' '.join(capsys.readouterr().out.split()), command


def test_generate_dynamic_writes_an_isogd_style_set(tmp_path, capsys):
  out = tmp_path / 'dyn'
  assert cli.main([
      'generate', 'dynamic', '--out',
      str(out), '--subjects', '5', '--classes', '2', '--videos-per-class', '1', '--num-workers', '1'
  ]) in (0, None)
  assert 'wrote 10 synthetic gesture videos' in capsys.readouterr().out
  lines = [
      l.split()
      for split in ('train', 'valid', 'test')
      for l in (out / f'{split}_list.txt').read_text().splitlines()
  ]
  assert len(lines) == 10 and all(len(l) == 3 for l in lines)
  assert all((out / l[0]).exists() and (out / l[1]).exists() for l in lines)
  assert (out / 'classes.txt').read_text().split() == ['wave', 'circle']


def test_unknown_config_key_is_a_clear_error(tmp_path, capsys):
  rc = cli.main([
      'train', '--config', EXPERIMENT + ':tiny', '--workdir',
      str(tmp_path), '--config.train.bach_size=3'
  ])
  err = capsys.readouterr().err
  assert rc == 2
  assert "unknown config key 'train.bach_size' (did you mean 'train.batch_size'?)" in err


def test_stray_argument_is_rejected(tmp_path):
  with pytest.raises(SystemExit) as e:
    cli.main(['eval', '--workdir', str(tmp_path), '--bogus'])
  assert e.value.code == 2


@pytest.fixture(scope='module')
def trained(tmp_path_factory):
  root = tmp_path_factory.mktemp('static')
  raw = str(root / 'raw')
  static_hands.generate_static_dataset(raw, subjects=5, frames_per_class=3, seed=0, width=160,
                                       height=120, focal_px=168.0, progress=False)
  # One truncated frame: skipped and counted while the data set is prepared.
  bad = sorted(glob.glob(os.path.join(raw, '*', 'A', '*.bin')))[0]
  with open(bad, 'r+b') as f:
    f.truncate(1000)
  config = config_lib.load_config(
      EXPERIMENT + ':tiny',
      [f'--config.data.manual_dir={raw}', f'--config.data.data_dir={root / "tfds"}'])
  workdir = str(root / 'run')
  summary = static_gestures.train_static(config, workdir)
  return config, workdir, summary


def test_static_run_writes_artifacts(trained):
  _, workdir, summary = trained
  for name in ('summary.json', 'metrics.jsonl', 'curves.png', 'config.json',
               'confusion_matrix_test.png', 'confusion_matrix_validation.png'):
    assert os.path.exists(os.path.join(workdir, name)), name
  assert os.listdir(os.path.join(workdir, 'tensorboard'))
  assert summary['classes'] == list(static_hands.CLASSES)
  cm = np.asarray(summary['test']['confusion_matrix'])
  assert cm.sum() == summary['test']['num_examples'] > 0
  assert np.trace(cm) / cm.sum() == pytest.approx(summary['test']['accuracy'])
  with open(os.path.join(workdir, 'summary.json')) as f:
    assert json.load(f)['bad_samples'] == 1  # The truncated frame.


def test_inference_agrees_with_evaluation(trained):
  config, workdir, summary = trained
  predict = inference.load_static_classifier(workdir)
  assert predict.class_names == tuple(static_hands.CLASSES)
  test = static_gestures.prepare_dataset(config)[1]['test']
  batch = test[np.arange(len(test))]
  labels, probs = predict(batch['image'])
  assert probs.shape == (len(test), 10)
  np.testing.assert_allclose(np.asarray(probs).sum(-1), 1.0, rtol=1e-5)
  assert float(np.mean(np.asarray(labels) == batch['label'])) == pytest.approx(
      summary['test']['accuracy'])
  # Crops of another size are resized inside the jitted function.
  labels_big, _ = predict(np.repeat(np.repeat(batch['image'][:4], 2, 1), 2, 2))
  assert labels_big.shape == (4,)


def test_eval_command_reproduces_summary(trained, capsys):
  _, workdir, summary = trained
  assert cli.main(['eval', '--workdir', workdir]) == 0
  with open(os.path.join(workdir, 'eval_best.json')) as f:
    result = json.load(f)
  assert result['test']['accuracy'] == summary['test']['accuracy']
  assert result['checkpoint_step'] == summary['best_step']
