"""The dynamic experiment through `gesture-jax train-dynamic`: 2 processes x 4 devices = 1 x 8."""

import pytest

from tests.train import multihost

pytestmark = pytest.mark.slow


@pytest.fixture(scope='module')
def prepared(tmp_path_factory):
  """A prepared dynamic folder in the real format (ArrayRecord shards, manifest, stats)."""
  from tests.tasks.test_dynamic_gestures import COUNTS, write_prepared
  return write_prepared(tmp_path_factory.mktemp('prepared'), COUNTS)


def test_the_dynamic_experiment_on_two_processes_matches_one(tmp_path, prepared):
  """The CNN-LSTM curriculum (top-K pretraining, head swap, 4 phases); SGD, as for the static."""
  args = [
      'train-dynamic', '--config', 'dynamic_synthetic:tiny',
      f'--config.data.prepared_dir={prepared}', '--config.model.dtype=float32',
      '--config.optim.name=sgd', '--config.optim.learning_rate=0.05',
      '--config.curriculum.pretrain.learning_rate=0.05'
  ]
  multihost.cli_single_and_pair(args, tmp_path)
  # The top-K pretraining (a sub-folder), then the main run from its swapped head.
  multihost.assert_same_run(tmp_path / 'pair' / 'pretrain_top2',
                            tmp_path / 'single' / 'pretrain_top2')
  got, want = multihost.assert_same_run(tmp_path / 'pair', tmp_path / 'single')
  assert got['test']['top5_accuracy'] == want['test']['top5_accuracy']
