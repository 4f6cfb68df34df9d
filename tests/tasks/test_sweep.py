"""Tests of gesture_jax.tasks.sweep and `gesture-jax sweep` (training, world and preparation faked)."""

import csv
import io
import itertools
import json
import logging
import math
import os
import textwrap

import pytest

from gesture_jax import cli
from gesture_jax.config import ConfigError
from gesture_jax.tasks import dynamic_gestures, dynamic_pipeline
from gesture_jax.tasks import sweep

BASE = """\
import ml_collections
from gesture_jax.configs import dynamic_synthetic

SEEDS = (0, 1)
SWEEP = {sweep}


def get_config(arg=None):
  c = dynamic_synthetic.get_config('tiny')
  c.world = ml_collections.ConfigDict(dict(subjects=5, classes=3, videos_per_class=1, seed=0))
  c.prepare = ml_collections.ConfigDict(dict(filter_window=7, scale_normalization=True))
  return c
"""

SETTINGS = [
    {'name': 'both', 'description': 'the base', 'overrides': {}, 'prepare': {}},
    {'name': 'pose', 'description': 'pose only', 'overrides': {'model.streams': ('pose',)}},
    {'name': 'no_filter', 'description': 'K = 1', 'prepare': {'filter_window': 1}},
    {'name': 'same', 'prepare': {'filter_window': 7}, 'overrides': {'model.use_mask': False}},
]


def write_experiment(folder, settings=None) -> str:
  path = os.path.join(folder, 'exp.py')
  with open(path, 'w') as f:
    f.write(BASE.format(sweep=repr(SETTINGS if settings is None else settings)))
  return path


def fake_summary(seed: int, offset: float = 0.0) -> dict:
  return {
      'test': {'accuracy': 0.5 + 0.1 * seed + offset, 'top5_accuracy': 0.9, 'num_examples': 10},
      'validation': {'accuracy': 0.4 + offset}, 'final_step': 100 + seed
  }


class FakeTrainer:
  """Records (setting folder, seed, config) per call; fails where told; writes summary.json."""

  def __init__(self, fail=()):
    self.calls = []
    self.fail = set(fail)

  def __call__(self, config, workdir):
    setting = os.path.basename(os.path.dirname(workdir))
    self.calls.append((setting, config.seed, config))
    if (setting, config.seed) in self.fail:
      raise RuntimeError(f'boom in {setting}')
    summary = fake_summary(config.seed)
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, 'summary.json'), 'w') as f:
      json.dump(summary, f)
    return summary


# ------------------------------------------------------------------------------- aggregation --


def test_mean_std_is_the_sample_std_hand_computed():
  mean, std = sweep.mean_std([0.5, 0.7, 0.9])
  # Deviations -0.2, 0, 0.2: sum of squares 0.08, / (3 - 1) -> 0.04, sqrt -> 0.2.
  assert mean == pytest.approx(0.7) and std == pytest.approx(0.2)
  mean, std = sweep.mean_std([0.6, None, 1.0])  # None (a failed run) is left out.
  assert mean == pytest.approx(0.8) and std == pytest.approx(math.sqrt(0.08))
  assert sweep.mean_std([0.8]) == (0.8, None)
  assert sweep.mean_std([]) == (None, None) == sweep.mean_std([None])


def test_format_mean_std():
  assert sweep.format_mean_std(0.7, 0.2) == '0.700 ± 0.200'
  assert sweep.format_mean_std(0.81249, 0.03351, digits=2) == '0.81 ± 0.03'
  assert sweep.format_mean_std(0.8, None) == '0.800 ± n/a'
  assert sweep.format_mean_std(None, None) == 'n/a'


def test_parse_seeds():
  assert sweep.parse_seeds('0, 1,2') == (0, 1, 2)
  assert sweep.parse_seeds((3,)) == (3,)
  for bad in ('', '0,0', '-1', 'a', (1.5,), (True,)):
    with pytest.raises(ConfigError, match='seeds'):
      sweep.parse_seeds(bad)


def test_prepared_name():
  base = {'filter_window': 7, 'scale_normalization': True}
  assert sweep.prepared_name(base, base) == 'base'
  assert sweep.prepared_name({**base, 'filter_window': 1}, base) == 'filter_window=1'
  assert (sweep.prepared_name({'filter_window': 1, 'scale_normalization': False},
                              base) == 'filter_window=1,scale_normalization=False')


# ----------------------------------------------------------------------------------- the plan --


def test_plan_expands_settings_by_seeds_into_folders(tmp_path):
  out = str(tmp_path / 'out')
  plan = sweep.plan_sweep(write_experiment(str(tmp_path)), out)
  assert plan.seeds == (0, 1)
  assert [(r.setting, r.seed) for r in plan.runs
         ] == [(s, k) for s in ('both', 'pose', 'no_filter', 'same') for k in (0, 1)]
  assert [r.workdir for r in plan.runs[:2]] == [f'{out}/both/seed0', f'{out}/both/seed1']
  base, no_filter = f'{out}/prepared/base', f'{out}/prepared/filter_window=1'
  # 'same' sets the base's filter window: it shares the base folder.
  assert plan.prepared == {
      base: {'filter_window': 7, 'scale_normalization': True},
      no_filter: {'filter_window': 1, 'scale_normalization': True}
  }
  folders = {(r.setting, r.seed): r.config.data.prepared_dir for r in plan.runs}
  assert folders[('no_filter', 1)] == no_filter and folders[('same', 0)] == base
  by = {(r.setting, r.seed): r.config for r in plan.runs}
  assert by[('pose', 1)].seed == 1 and tuple(by[('pose', 1)].model.streams) == ('pose',)
  assert tuple(by[('both', 0)].model.streams) == ('pose', 'left', 'right')
  assert by[('same', 0)].model.use_mask is False and by[('both', 0)].model.use_mask is True
  assert 'world' not in by[('both', 0)] and 'prepare' not in by[('both', 0)]
  assert plan.world == {'subjects': 5, 'classes': 3, 'videos_per_class': 1, 'seed': 0}
  assert not os.path.exists(out)  # Planning writes nothing.


def test_plan_only_and_seeds(tmp_path):
  plan = sweep.plan_sweep(write_experiment(str(tmp_path)), str(tmp_path / 'o'), seeds='4',
                          only=['no_filter', 'both'])
  assert [(r.setting, r.seed) for r in plan.runs] == [('both', 4), ('no_filter', 4)]
  assert [s.name for s in plan.settings] == ['both', 'no_filter']
  with pytest.raises(ConfigError, match=r"--only \['nope'\]"):
    sweep.plan_sweep(write_experiment(str(tmp_path)), str(tmp_path / 'o'), only=['nope'])


@pytest.mark.parametrize('bad, match', [
    ({'name': 'bad', 'overrides': {'model.nope': 1}}, r"setting 'bad': unknown config key"),
    ({'name': 'bad', 'overrides': {'model.use_mask': 'yes'}}, r"setting 'bad': .*use_mask"),
    ({'name': 'bad', 'overrides': {'model.streams':
        ('right', 'pose')}}, r"setting 'bad': config.model.streams"),
    ({'name': 'bad', 'prepare': {'filter_window': 2}}, r"setting 'bad': prepare options"),
    ({'name': 'bad', 'prepare': {'window': 3}}, r"setting 'bad': unknown prepare options"),
    ({'name': 'bad', 'overrides': {'prepare.filter_window': 1}}, r"setting 'bad'.*'prepare'"),
    ({'name': 'bad/x'}, 'folder name'),
    ({'name': 'both'}, r"names \['both'\] more than once"),
    ({'name': 'bad', 'seeds': 3}, r"unknown keys \['seeds'\]"),
])
def test_a_bad_setting_fails_before_anything_runs(tmp_path, monkeypatch, bad, match):
  trainer = FakeTrainer()
  monkeypatch.setattr(dynamic_gestures, 'train_dynamic', trainer)
  world_calls = []
  monkeypatch.setattr(dynamic_pipeline, 'synthetic_world', lambda *a, **k: world_calls.append(a))
  path = write_experiment(str(tmp_path), [SETTINGS[0], bad])
  with pytest.raises(ConfigError, match=match):
    sweep.plan_sweep(path, str(tmp_path / 'out'))
  # The command line: exit status 2 and one line, before any world, data or training.
  out = str(tmp_path / 'cli_out')
  assert cli.main(['sweep', path, '--out', out, '--static-run', str(tmp_path)]) == 2
  assert trainer.calls == [] and world_calls == [] and not os.path.exists(out)


# ----------------------------------------------------------------------------------- the runs --


def test_run_all_skips_finished_runs_and_goes_on_after_a_failure(tmp_path, monkeypatch, caplog):
  plan = sweep.plan_sweep(write_experiment(str(tmp_path)), str(tmp_path / 'out'),
                          only=['both', 'pose'])
  # both/seed0 finished earlier (with its timing); both/seed1 has only the engine's first
  # summary (no top-5): unfinished, so it runs again.
  done = plan.runs[0].workdir
  os.makedirs(done)
  with open(os.path.join(done, 'summary.json'), 'w') as f:
    json.dump(fake_summary(0, offset=0.3), f)
  with open(os.path.join(done, sweep.TIMING_FILE), 'w') as f:
    json.dump({'seconds': 12.0}, f)
  os.makedirs(plan.runs[1].workdir)
  with open(os.path.join(plan.runs[1].workdir, 'summary.json'), 'w') as f:
    json.dump({'test': {'accuracy': 0.1}}, f)
  trainer = FakeTrainer(fail={('pose', 0)})
  monkeypatch.setattr(dynamic_gestures, 'train_dynamic', trainer)
  clock = itertools.count(0.0, 10.0)  # Each run takes 10 s.
  seen = []
  with caplog.at_level(logging.INFO, logger=sweep.__name__):
    rows = sweep.run_all(plan, on_row=lambda r: seen.append(len(r)), clock=lambda: next(clock))
  assert [(s, k) for s, k, _ in trainer.calls] == [('both', 1), ('pose', 0), ('pose', 1)]
  assert trainer.calls[1][2].data.prepared_dir == plan.runs[2].config.data.prepared_dir
  assert [r['status'] for r in rows] == ['reused', 'trained', 'failed', 'trained']
  assert rows[0]['test_accuracy'] == pytest.approx(0.8) and rows[0]['seconds'] == 12.0
  assert rows[1] == {
      'setting': 'both', 'seed': 1, 'status': 'trained', 'test_accuracy': pytest.approx(0.6),
      'test_top5_accuracy': 0.9, 'validation_accuracy': pytest.approx(0.4), 'steps': 101,
      'seconds': 10.0, 'error': ''
  }
  assert rows[2]['test_accuracy'] is None and rows[2]['error'] == 'RuntimeError: boom in pose'
  assert seen == [1, 2, 3, 4]
  lines = [r.getMessage() for r in caplog.records]
  assert any('[2/4] both seed 1: test accuracy 0.6000' in m and '2 to go, ETA 20 s' in m
             for m in lines), lines
  assert any('[3/4] pose seed 0: failed' in m and '1 to go, ETA 10 s' in m for m in lines)
  assert any('[1/4] both seed 0: finished before' in m for m in lines)
  # The timing of a trained run is kept for the next resume.
  with open(os.path.join(plan.runs[1].workdir, sweep.TIMING_FILE)) as f:
    assert json.load(f) == {'seconds': 10.0}


def test_a_folder_of_another_config_is_an_error_before_any_run(tmp_path, monkeypatch):
  plan = sweep.plan_sweep(write_experiment(str(tmp_path)), str(tmp_path / 'out'), only=['pose'])
  trainer = FakeTrainer()
  monkeypatch.setattr(dynamic_gestures, 'train_dynamic', trainer)
  for run in plan.runs:  # Both folders hold their own config: fine.
    os.makedirs(run.workdir)
    with open(os.path.join(run.workdir, 'config.json'), 'w') as f:
      f.write(run.config.to_json_best_effort())
  assert len(sweep.run_all(plan)) == 2 and len(trainer.calls) == 2
  stale = json.loads(plan.runs[1].config.to_json_best_effort())
  stale['model']['use_mask'] = False
  stale['phases']['all']['epochs'] = 99
  with open(os.path.join(plan.runs[1].workdir, 'config.json'), 'w') as f:
    json.dump(stale, f)
  with pytest.raises(
      FileExistsError, match=r"pose/seed1 holds a run of another config .*"
      r"\['model.use_mask', 'phases.all.epochs'\]"):
    sweep.run_all(plan)
  assert len(trainer.calls) == 2


def test_tables_hand_computed(tmp_path):
  settings = (sweep.Setting('a', 'first'), sweep.Setting('b', 'second'), sweep.Setting('c', ''))
  rows = [
      {
          'setting': 'b', 'seed': 0, 'status': 'trained', 'test_accuracy': 0.5,
          'test_top5_accuracy': 1.0, 'validation_accuracy': 0.25, 'steps': 10, 'seconds': 4.0,
          'error': ''
      },
      {
          'setting': 'a', 'seed': 0, 'status': 'trained', 'test_accuracy': 0.5,
          'test_top5_accuracy': 0.75, 'validation_accuracy': 0.5, 'steps': 10, 'seconds': 3.0,
          'error': ''
      },
      {
          'setting': 'a', 'seed': 1, 'status': 'reused', 'test_accuracy': 0.75,
          'test_top5_accuracy': 1.0, 'validation_accuracy': 0.5, 'steps': 12, 'seconds': None,
          'error': ''
      },
      {
          'setting': 'b', 'seed': 1, 'status': 'failed', 'test_accuracy': None,
          'test_top5_accuracy': None, 'validation_accuracy': None, 'steps': None, 'seconds': 1.0,
          'error': 'RuntimeError: x, y'
      },
  ]
  text = sweep.markdown_text(rows, settings, (0, 1), 'T')
  lines = text.splitlines()
  assert lines[0] == '# T'
  body = [line for line in lines if line.startswith('| ') and not line.startswith('| setting')]
  # a: test (0.5, 0.75) -> mean 0.625, std sqrt(2 * 0.125^2 / 1) = 0.1768; top-5 (0.75, 1.0);
  # validation 0.5 twice -> std 0; steps mean 11; seconds: only one known (3).
  assert body == [
      '| a | first | 0.625 ± 0.177 | 0.875 ± 0.177 | 0.500 ± 0.000 | 11 | 3 | 2/2 |',
      '| b | second | 0.500 ± n/a | 1.000 ± n/a | 0.250 ± n/a | 10 | 4 | 1/2 (FAILED: seed 1) |',
      '| c |  | n/a | n/a | n/a | n/a | n/a | 0/0 |',
  ]
  parsed = list(csv.DictReader(io.StringIO(sweep.csv_text(rows))))
  assert list(parsed[0]) == list(sweep.CSV_FIELDS)
  assert [(p['setting'], p['seed'], p['status']) for p in parsed] == [('b', '0', 'trained'),
                                                                      ('a', '0', 'trained'),
                                                                      ('a', '1', 'reused'),
                                                                      ('b', '1', 'failed')]
  assert parsed[2]['seconds'] == '' and parsed[3]['test_accuracy'] == ''
  assert parsed[3]['error'] == 'RuntimeError: x, y' and float(parsed[0]['test_accuracy']) == 0.5


def test_cli_sweep_end_to_end_resumes(tmp_path, monkeypatch, capsys):
  world_calls, prepare_calls, validated = [], [], []
  monkeypatch.setattr(dynamic_pipeline, 'synthetic_world', lambda out, **kw: world_calls.append(
      (out, kw)) or out)
  monkeypatch.setattr(dynamic_pipeline, 'prepare_synthetic',
                      lambda world, out, **kw: prepare_calls.append((out, kw)) or {})
  monkeypatch.setattr(dynamic_gestures, 'validate', lambda c, w: validated.append(w))
  trainer = FakeTrainer(fail={('pose', 1)})
  monkeypatch.setattr(dynamic_gestures, 'train_dynamic', trainer)
  path, out, static = write_experiment(str(tmp_path)), str(tmp_path / 'out'), str(tmp_path)
  argv = ['sweep', path, '--out', out, '--static-run', static, '--only', 'pose', 'no_filter']
  assert cli.main(argv) == 0
  assert len(trainer.calls) == 4 and len(world_calls) == 1 and len(validated) == 2
  assert world_calls[0][1]['subjects'] == 5
  assert sorted(os.path.basename(o) for o, _ in prepare_calls) == ['base', 'filter_window=1']
  assert all(kw['static_run'] == static for _, kw in prepare_calls)
  printed = capsys.readouterr().out
  assert '| pose | pose only | 0.500 ± n/a |' in printed and 'FAILED: seed 1' in printed
  assert '1 failed run(s): pose seed 1' in printed
  for ext in ('csv', 'md', 'png'):
    assert os.path.getsize(os.path.join(out, f'results.{ext}')) > 0
  with open(os.path.join(out, 'results.csv')) as f:
    parsed = list(csv.DictReader(f))
  assert [(p['setting'], p['seed'], p['status']) for p in parsed] == [('pose', '0', 'trained'),
                                                                      ('pose', '1', 'failed'),
                                                                      ('no_filter', '0', 'trained'),
                                                                      ('no_filter', '1', 'trained')]
  # A second run only retries the failed run.
  trainer.fail = set()
  assert cli.main(argv) == 0
  assert [(s, k) for s, k, _ in trainer.calls[4:]] == [('pose', 1)]
  with open(os.path.join(out, 'results.md')) as f:
    assert '| pose | pose only | 0.550 ± 0.071 |' in f.read()


def test_ablation_experiment_declares_the_issue_settings():
  path = os.path.join(os.path.dirname(__file__), '..', '..', 'experiments', 'ablation_dynamic.py')
  plan = sweep.plan_sweep(path, '/nonexistent/out')
  names = [s.name for s in plan.settings]
  assert names == [
      'pose+hands', 'pose', 'hands', 'no_filter', 'no_scale_norm', 'no_mask', 'bfloat16'
  ]
  assert plan.seeds == (0, 1, 2) and len(plan.runs) == 21
  by = {r.setting: r.config for r in plan.runs if r.seed == 0}
  assert tuple(by['hands'].model.streams) == ('left', 'right')
  assert by['pose+hands'].model.dtype == 'float32' and by['bfloat16'].model.dtype == 'bfloat16'
  assert by['no_mask'].model.use_mask is False and by['pose+hands'].model.use_mask is True
  options = {os.path.basename(k): v for k, v in plan.prepared.items()}
  assert options == {
      'base': {'filter_window': 7, 'scale_normalization': True},
      'filter_window=1': {'filter_window': 1, 'scale_normalization': True},
      'scale_normalization=False': {'filter_window': 7, 'scale_normalization': False}
  }


def test_bad_sweep_files(tmp_path):
  with pytest.raises(ConfigError, match='sweep file not found'):
    sweep.read_declaration(str(tmp_path / 'missing.py'))
  path = tmp_path / 'empty.py'
  path.write_text(textwrap.dedent('SWEEP = []\ndef get_config(arg=None):\n  return None\n'))
  with pytest.raises(ConfigError, match='declares no SWEEP'):
    sweep.read_declaration(str(path))
