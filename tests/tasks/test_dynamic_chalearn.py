"""experiments/dynamic_chalearn.py: :thesis and :author_script start on IsoGD-format data.

A synthetic data set in the released IsoGD layout is prepared with the
thesis protocol (`prepare synthetic --protocol thesis`) and the tiny static
run's embeddings; each variant then trains its first steps from the command
line, with its architecture (the LSTM text or the script's GRU network) and
only the widths, batch and epochs shrunk to fit a test.
"""

import json
import os

import numpy as np
import pytest

from gesture_jax import config as config_lib
from gesture_jax.cli import main as cli_main
from gesture_jax.data import isogd_layout
from gesture_jax.data.synthetic import upper_body
from gesture_jax.inference import runs
from gesture_jax.tasks import dynamic_gestures as dg

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CONFIG = os.path.join(REPO, 'experiments', 'dynamic_chalearn.py')
CLASSES = 3
# Shrunk for a test; every other setting is the variant's.
SMALL = [
    '--config.data.num_classes=3', '--config.model.pose_widths=(8,)',
    '--config.model.lstm_widths=(8, 8, 8)', '--config.model.head_width=8',
    '--config.train.batch_size=8', '--config.train.eval_batch_size=8',
    '--config.train.log_every_steps=1'
]


@pytest.fixture(scope='module')
def prepared(static_run, tmp_path_factory):
  root = tmp_path_factory.mktemp('isogd')
  raw, out = str(root / 'raw'), str(root / 'prepared')
  upper_body.generate_dynamic_dataset(raw, subjects=5, classes=CLASSES, videos_per_class=2,
                                      frames=(16, 20), progress=False)
  code = cli_main([
      'prepare', 'synthetic', '--manual-dir', raw, '--static-run', static_run, '--protocol',
      'thesis', '--out', out, '--shards', '1'
  ])
  assert code in (0, None)
  return out


def test_thesis_protocol_folder_records_its_protocol_and_sizes(prepared):
  with open(os.path.join(prepared, 'manifest.json')) as f:
    manifest = json.load(f)
  assert manifest['protocol'] == 'thesis'
  # 30 videos pooled and re-shuffled: round(30 x 6000 / 47930) = 4 validation, 4 test.
  sizes = isogd_layout.thesis_split_sizes(30)
  assert sizes == {'train': 22, 'validation': 4, 'test': 4}
  assert {k: v['num_records'] for k, v in manifest['splits'].items()} == sizes


def _train(variant, prepared, workdir, *extra):
  return cli_main([
      'train-dynamic', '--config', f'{CONFIG}:{variant}', f'--config.data.prepared_dir={prepared}',
      *SMALL, *extra, '--workdir',
      str(workdir)
  ])


def _param_paths(tree, prefix=''):
  for key, value in tree.items():
    if isinstance(value, dict):
      yield from _param_paths(value, f'{prefix}{key}/')
    else:
      yield f'{prefix}{key}'


def test_thesis_variant_trains_its_curriculum_steps(prepared, tmp_path):
  workdir = tmp_path / 'thesis'
  code = _train('thesis', prepared, workdir, '--config.model.hand_widths=(8,)',
                '--config.curriculum.top_k=2', '--config.curriculum.pretrain.epochs=1',
                '--config.phase_order=("head",)', '--config.phases.head.epochs=1')
  assert code in (0, None)
  with open(workdir / 'summary.json') as f:
    summary = json.load(f)
  assert summary['final_step'] == 22 // 8 and summary['num_test'] == 4
  # The top-2 sub-run trained on its records less the 0.2 hold-out, which it validated on.
  with open(workdir / 'pretrain_top2' / 'top_k.json') as f:
    top_k = json.load(f)
  n = sum(top_k['train_counts'])
  assert len(top_k['holdout_records']) == n - int(n * 0.8)
  variables, _ = runs.read_run(str(workdir))
  paths = list(_param_paths(variables['params']))
  assert any('lstm' in p for p in paths) and not any('gru' in p for p in paths), paths


def test_author_script_variant_trains_its_gru_network(prepared, tmp_path):
  workdir = tmp_path / 'author_script'
  code = _train('author_script', prepared, workdir, '--config.model.fusion_widths=(8,)',
                '--config.phases.all.epochs=1')
  assert code in (0, None)
  with open(workdir / 'summary.json') as f:
    summary = json.load(f)
  # One fit of all classes (no top-K run), 22 // 8 steps.
  assert summary['final_step'] == 2 and not os.path.exists(workdir / 'pretrain_top47')
  variables, _ = runs.read_run(str(workdir))
  paths = list(_param_paths(variables['params']))
  assert any('gru' in p for p in paths) and not any('lstm' in p for p in paths), paths
  # The raw hand embeddings: no per-hand Dense, a fusion Dense on the concatenation.
  assert not any('left' in p or 'right' in p for p in paths), paths
  assert np.isfinite(summary['test']['accuracy'])


def test_a_folder_of_another_protocol_is_refused_before_training(prepared, tmp_path, capsys):
  code = _train('official', prepared, tmp_path / 'official')
  assert code == 2
  assert ("config.data.protocol='official' but " in capsys.readouterr().err)
  assert not os.path.exists(tmp_path / 'official' / 'summary.json')


@pytest.mark.parametrize(
    'variant',
    ['thesis', 'official', 'author_script', 'author_script_curriculum', 'quick', 'masked'])
def test_every_variant_is_a_valid_config(variant):
  c = config_lib.load_config(f'{CONFIG}:{variant}', [])
  dg.validate_config(c)
  assert c.data.protocol == {'official': 'official', 'quick': ''}.get(variant, 'thesis')


def test_thesis_pretraining_runs_about_66k_iterations():
  from experiments import dynamic_chalearn as ex  # pylint: disable=import-outside-toplevel
  c = ex.get_config('thesis')
  pre = c.curriculum.pretrain
  # ch. 4.7: the top-47 classes' 12,210 training videos less the 0.2 hold-out, whole batches.
  steps_per_epoch = int(ex.TOP_K_VIDEOS * (1 - pre.validation_split)) // c.train.batch_size
  assert pre.validation_split == 0.2 and steps_per_epoch == 97
  assert pre.epochs * steps_per_epoch == pytest.approx(66_000, rel=0.001)
  # The 249-class training: "by approximately 2700 epochs" (ch. 4.7) over the 4 phases.
  assert c.phase_order == ('head', 'last_lstm', 'lstms', 'all')
  assert sum(c.phases[p].epochs for p in c.phase_order) == 2700
