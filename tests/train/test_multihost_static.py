"""The static experiment through `gesture-jax train`: 2 processes x 4 devices = 1 x 8 (SPEC 8)."""

import pytest

from tests.train import multihost

pytestmark = pytest.mark.slow


@pytest.fixture(scope='module')
def static_raw(tmp_path_factory):
  from gesture_jax.data.synthetic import static_hands
  raw = tmp_path_factory.mktemp('static_raw')
  static_hands.generate_static_dataset(str(raw), subjects=5, frames_per_class=2, seed=0, width=160,
                                       height=120, focal_px=168.0, progress=False)
  return raw


def test_the_static_experiment_on_two_processes_matches_one(tmp_path, static_raw):
  """`gesture-jax train` as two processes of 4 devices vs one of 8: the same run.

  Each run gets a fresh TFDS folder: in the pair, process 0 builds it while
  process 1 waits, then opens it. With SGD. Under Adam the two agree to 1e-6
  for the first steps and then drift apart by ~1e-3 in the loss over 20
  steps (measured): the processes' gradient all-reduce (gloo) adds in
  another order than the in-process one, and Adam's normalized update turns
  last-bit differences of near-zero gradients into whole steps. SGD keeps
  them at rounding size.
  """

  def args(run):
    return [
        'train', '--config', 'static_synthetic:tiny', f'--config.data.manual_dir={static_raw}',
        f'--config.data.data_dir={tmp_path / ("tfds_" + run)}', '--config.model.dtype=float32',
        '--config.optim.name=sgd', '--config.optim.learning_rate=0.01',
        '--config.optim.warmup_steps=0'
    ]

  multihost.cli_single_and_pair(args, tmp_path)
  got, want = multihost.assert_same_run(tmp_path / 'pair', tmp_path / 'single')
  for split in ('validation', 'test'):
    assert got[split]['confusion_matrix'] == want[split]['confusion_matrix']
