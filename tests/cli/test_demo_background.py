"""`gesture-jax demo`'s background stages (world + depth estimators beside the static training)."""

import json
import os

import pytest

from gesture_jax import config as config_lib
from gesture_jax.cli import demo
from gesture_jax.data import dynamic_prepare
from gesture_jax.tasks import dynamic_pipeline

WORLD = dict(subjects=5, classes=2, videos_per_class=1, seed=3, frames=(12, 14))


def depth_config(world):
  config = config_lib.load_config('depth_estimators:tiny')
  config.data.dir = world
  return config


def test_background_stages_report_the_runs_they_wrote(tmp_path, monkeypatch):
  # (The background runs `_world_and_depth`, the function the in-process
  # path calls; one run of it keeps this test to one tiny depth training.)
  out = str(tmp_path / 'run')
  world, depth_run = os.path.join(out, 'world'), os.path.join(out, 'depth')
  prepared = os.path.join(out, 'prepared')
  background = demo._Background(out, world, depth_config(world), depth_run, WORLD,
                                poses_dir=prepared)
  try:
    there = background.result()
  finally:
    background.stop()
  assert background.process.exitcode == 0
  assert there['depth']['run_dir'] == os.path.abspath(depth_run)
  assert set(there['seconds']) == {'dynamic_data', 'depth', 'poses'}
  # The figures are those the child's depth run wrote for itself.
  with open(os.path.join(depth_run, 'summary.json')) as f:
    written = json.load(f)
  assert there['depth']['neck_rel_error'] == written['neck']['mean_relative_error']
  assert there['depth']['wrist_rel_error'] == written['wrist_mean_relative_error']
  assert there['depth']['box_iou_median'] == written['box_iou']['median']
  assert there['depth']['num_test_frames'] == written['frames']['test'] > 0
  with open(os.path.join(world, 'info.json')) as f:  # The world it made is the one asked for.
    info = json.load(f)
  assert len(info['classes']) == WORLD['classes']
  with open(os.path.join(out, demo.WORLD_DEPTH_LOG)) as f:
    assert 'upper-body videos' in f.read()  # The child's progress bars went to its log.
  # The pose pass it did ahead serves stage 4 as the demo runs it: no video
  # goes through tracking, filtering and the depths again.
  assert os.listdir(os.path.join(prepared, dynamic_prepare.POSE_CACHE))
  monkeypatch.setattr(dynamic_prepare, 'pose_part', lambda *a, **k: pytest.fail('not cached'))
  summary = dynamic_pipeline.prepare_synthetic(world, prepared, static_run=None,
                                               depth_run=depth_run, workers=1, progress=False)
  jobs, _ = dynamic_prepare.read_jobs(world, with_ground_truth=True)
  assert summary['splits']['train']['num_records'] == len(jobs['train']) > 0


def test_background_failure_names_the_log_and_the_error(tmp_path):
  out = str(tmp_path / 'run')
  os.makedirs(out)
  world = os.path.join(out, 'world')
  with open(world, 'w') as f:  # A file where the world's folder should be.
    f.write('not a folder')
  background = demo._Background(out, world, depth_config(world), os.path.join(out, 'depth'), WORLD)
  try:
    with pytest.raises(
        RuntimeError, match=r'world / depth stage failed \(exit code 1\); its log '
        r'is .*world_depth\.log') as info:
      background.result()
  finally:
    background.stop()
  assert 'Error' in str(info.value)  # The child's traceback tail.
