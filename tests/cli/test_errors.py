"""Bad input to the command line: one line on stderr, exit 2, before any long work."""

import json
import os
import time

import pytest

from gesture_jax import cli


def _run(argv, capsys):
  rc = cli.main(argv)
  err = capsys.readouterr().err.strip()
  return rc, err


def _one_line_error(rc, err, *phrases):
  assert rc == 2, err
  assert len(err.splitlines()) == 1, err  # One line, no traceback.
  assert 'Traceback' not in err
  for phrase in phrases:
    assert phrase in err, err


@pytest.mark.parametrize('override, phrases', [
    ('--config.train.bach_size=3',
     ("unknown config key 'train.bach_size'", "did you mean 'train.batch_size'")),
    ('--config.train.batch_size=0', ('train.batch_size', '0')),
    ('--config.train.batch_size=-8', ('train.batch_size', '-8')),
    ('--config.phases.all.epochs=0', ('epochs',)),
    ('--config.model.name=resnet', ('config.model.name', 'resnet')),
    ('--config.seed=abc', ('config.seed',)),
])
def test_demo_bad_override_fails_in_seconds_before_any_data(tmp_path, capsys, override, phrases):
  out = tmp_path / 'demo'
  t0 = time.perf_counter()
  rc, err = _run(['demo', '--out', str(out), override], capsys)
  _one_line_error(rc, err, *phrases)
  assert time.perf_counter() - t0 < 30
  # Nothing was generated (the demo would write data/static first).
  assert not (out / 'data').exists()
  assert not (out / 'static' / 'checkpoints').exists()


def test_unknown_builtin_config_lists_the_builtin_ones(tmp_path, capsys):
  rc, err = _run(['train', '--config', 'static_synthetc:quick', '--workdir', str(tmp_path)], capsys)
  _one_line_error(rc, err, 'config file not found: static_synthetc.py', 'static_synthetic')


def test_unknown_variant_names_the_file(tmp_path, capsys):
  rc, err = _run(['train', '--config', 'static_synthetic:huge', '--workdir', str(tmp_path)], capsys)
  _one_line_error(rc, err, 'static_synthetic.py', "'huge'")


@pytest.mark.parametrize('make, phrase', [
    (lambda root: str(root / 'missing'), 'no such folder'),
    (lambda root:
     (root / 'file.bin').write_bytes(b'x') and str(root / 'file.bin'), 'is not a folder'),
    (lambda root: '', 'is empty'),
])
def test_train_bad_manual_dir_is_one_line(tmp_path, capsys, make, phrase):
  manual = make(tmp_path)
  rc, err = _run([
      'train', '--config', 'static_synthetic:tiny', '--workdir',
      str(tmp_path / 'run'), f'--config.data.manual_dir={manual}'
  ], capsys)
  _one_line_error(rc, err, 'manual_dir', phrase)
  assert not (tmp_path / 'run' / 'checkpoints').exists()


def test_train_workdir_that_is_a_file(tmp_path, capsys):
  (tmp_path / 'data').mkdir()
  (tmp_path / 'run').write_text('not a folder')
  rc, err = _run([
      'train', '--config', 'static_synthetic:tiny', '--workdir',
      str(tmp_path / 'run'), f'--config.data.manual_dir={tmp_path / "data"}'
  ], capsys)
  _one_line_error(rc, err, '--workdir', 'is a file')


def test_train_workdir_under_a_file(tmp_path, capsys):
  (tmp_path / 'data').mkdir()
  (tmp_path / 'blocker').write_text('x')
  rc, err = _run([
      'train', '--config', 'static_synthetic:tiny', '--workdir',
      str(tmp_path / 'blocker' / 'run'), f'--config.data.manual_dir={tmp_path / "data"}'
  ], capsys)
  _one_line_error(rc, err, '--workdir', 'not a folder')


def test_missing_keras_weights_file(tmp_path, capsys):
  (tmp_path / 'data').mkdir()
  rc, err = _run([
      'train', '--config', 'static_synthetic:inception', '--workdir',
      str(tmp_path / 'run'), f'--config.data.manual_dir={tmp_path / "data"}',
      f'--config.model.keras_weights={tmp_path / "w.h5"}'
  ], capsys)
  _one_line_error(rc, err, 'keras_weights', 'w.h5', 'no such file')


def test_pose3d_out_is_a_file_checked_before_fitting(tmp_path, capsys):
  clip = tmp_path / 'json'
  clip.mkdir()
  (tmp_path / 'out').write_text('x')
  rc, err = _run(['pose3d', '--keypoints', str(clip), '--out', str(tmp_path / 'out')], capsys)
  _one_line_error(rc, err, '--out', 'is a file')


def test_pose3d_missing_keypoints_folder(tmp_path, capsys):
  rc, err = _run(['pose3d', '--keypoints',
                  str(tmp_path / 'nope'), '--out',
                  str(tmp_path / 'out')], capsys)
  _one_line_error(rc, err, '--keypoints', 'no such folder')
  assert not (tmp_path / 'out').exists()


def test_eval_on_a_depth_run_says_what_it_is(tmp_path, capsys):
  from gesture_jax import config as config_lib
  config = config_lib.load_config('depth_estimators:tiny')
  run = tmp_path / 'depth'
  run.mkdir()
  (run / 'config.json').write_text(config.to_json_best_effort())
  rc, err = _run(['eval', '--workdir', str(run)], capsys)
  _one_line_error(rc, err, 'is a depth-estimator run', 'train-depth')


def test_eval_on_a_folder_that_is_not_a_run(tmp_path, capsys):
  rc, err = _run(['eval', '--workdir', str(tmp_path)], capsys)
  _one_line_error(rc, err, 'is not a run directory', 'config.json')
  rc, err = _run(['eval', '--workdir', str(tmp_path / 'nope')], capsys)
  _one_line_error(rc, err, 'no such folder')


def test_train_depth_bad_source_fails_before_generating(tmp_path, capsys):
  rc, err = _run([
      'train-depth', '--config', 'depth_estimators:tiny', '--workdir',
      str(tmp_path / 'run'), '--config.data.source=kinect'
  ], capsys)
  _one_line_error(rc, err, 'config.data.source', 'kinect')
  assert not (tmp_path / 'run' / 'data').exists()


def test_generate_static_width_zero_then_retry(tmp_path, capsys):
  out = tmp_path / 'static'
  rc, err = _run([
      'generate', 'static', '--out',
      str(out), '--width', '0', '--subjects', '1', '--frames-per-class', '1'
  ], capsys)
  _one_line_error(rc, err, 'width')
  # The failed call left nothing that blocks a corrected retry.
  rc = cli.main([
      'generate', 'static', '--out',
      str(out), '--subjects', '1', '--frames-per-class', '1', '--width', '160', '--height', '120',
      '--focal-px', '168', '--num-workers', '1'
  ])
  assert rc == 0
  with open(out / 'camera.json') as f:
    assert json.load(f)['width'] == 160
  assert os.path.exists(out / 'ground_truth.jsonl')


def test_demo_with_one_class_fails_before_any_data(tmp_path, capsys):
  rc, err = _run(['demo', '--out', str(tmp_path / 'demo'), '--classes', '1'], capsys)
  _one_line_error(rc, err, '--classes must be >= 2')
  assert not (tmp_path / 'demo' / 'data').exists()


@pytest.mark.parametrize('classes, top_k', [(12, 6), (7, 6), (6, 3), (5, 2), (4, 2), (3, 0)])
def test_demo_with_few_classes_pretrains_on_half_of_them(tmp_path, classes, top_k):
  # Found by running `demo --classes 3`: the curriculum's top-6 failed after the
  # world, the depth estimators and the preparation had been made.
  import argparse

  from gesture_jax.cli import demo
  args = argparse.Namespace(subjects=5, frames_per_class=4, epochs=1, dynamic_subjects=5,
                            classes=classes, videos_per_class=11, seed=0)
  dynamic = demo._configs(args, str(tmp_path / 'demo'), ())[-1]
  assert dynamic.curriculum.top_k == top_k
  assert not (tmp_path / 'demo' / 'data').exists()


def test_demo_too_few_videos_for_a_batch_fails_before_any_data(tmp_path, capsys):
  # 4 classes x 1 video x 3 training subjects = 12 videos, 6 in the top-2
  # pretraining: less than the batch of 32 (found after minutes of work before).
  rc, err = _run([
      'demo', '--out',
      str(tmp_path / 'demo'), '--classes', '4', '--videos-per-class', '1', '--dynamic-subjects', '5'
  ], capsys)
  _one_line_error(rc, err, 'give 12 training videos (6 in the top-2 pretraining)', 'batch of 32',
                  '--videos-per-class 6 or more')
  assert not (tmp_path / 'demo' / 'data').exists()


def test_a_write_failure_is_one_line_naming_the_output(tmp_path):
  """A file size limit (``ulimit -f``, as a full disk would) while writing: no traceback."""
  import resource
  import subprocess
  import sys
  out = tmp_path / 'static'

  def limit():
    resource.setrlimit(resource.RLIMIT_FSIZE, (50_000, 50_000))

  proc = subprocess.run([
      sys.executable, '-c', 'import sys; from gesture_jax.cli import main; sys.exit(main())',
      'generate', 'static', '--out',
      str(out), '--subjects', '3', '--frames-per-class', '1'
  ], preexec_fn=limit, capture_output=True, text=True, timeout=300, check=False)
  lines = [line for line in proc.stderr.splitlines() if 'error' in line]
  assert proc.returncode == 1, proc.stderr[-2000:]
  assert lines == [f'gesture-jax generate: error: writing under {out}: File too large']
  assert 'Traceback' not in proc.stderr
