"""`gesture-jax demo`'s background stages (world + depth estimators beside the static training)."""

import os

import pytest

from gesture_jax import config as config_lib
from gesture_jax.cli import demo

WORLD = dict(subjects=5, classes=2, videos_per_class=1, seed=3, frames=(12, 14))


def depth_config(world):
  config = config_lib.load_config('depth_estimators:tiny')
  config.data.dir = world
  return config


def test_background_stages_equal_the_in_process_stages(tmp_path):
  a, b = str(tmp_path / 'a'), str(tmp_path / 'b')
  world_a, world_b = os.path.join(a, 'world'), os.path.join(b, 'world')
  here = demo._world_and_depth(world_a, depth_config(world_a), os.path.join(a, 'depth'), WORLD,
                               workers=1, progress=False)
  background = demo._Background(b, world_b, depth_config(world_b), os.path.join(b, 'depth'), WORLD)
  try:
    there = background.result()
  finally:
    background.stop()
  assert background.process.exitcode == 0
  for result, root in ((here, a), (there, b)):
    assert result['depth'].pop('run_dir') == os.path.abspath(os.path.join(root, 'depth'))
    assert set(result['seconds']) == {'dynamic_data', 'depth'}
  # The same world and the same estimators: the figures agree exactly.
  assert there['depth'] == here['depth']
  assert there['depth']['num_test_frames'] > 0
  with open(os.path.join(b, demo.WORLD_DEPTH_LOG)) as f:
    assert 'upper-body videos' in f.read()  # The child's progress bars went to its log.
  assert not os.path.exists(os.path.join(a, demo.WORLD_DEPTH_LOG))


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
