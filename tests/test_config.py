"""Config loading and --config.key=value overrides."""

import textwrap

import pytest

from gesture_jax import config as config_lib

EXPERIMENT = textwrap.dedent('''
    import ml_collections

    def get_config(arg=None):
      c = ml_collections.ConfigDict()
      c.seed = 0
      c.name = 'full'
      c.train = ml_collections.ConfigDict(dict(batch_size=100, lr=1e-3, augment=True,
                                               size=(224, 224)))
      if arg == 'quick':
        c.name = 'quick'
        c.train.batch_size = 8
      return c
''')


@pytest.fixture
def experiment(tmp_path):
  path = tmp_path / 'exp.py'
  path.write_text(EXPERIMENT)
  return str(path)


def test_arg_selects_variant_and_overrides_parse_by_type(experiment):
  cfg = config_lib.load_config(experiment + ':quick', [
      '--config.train.lr=0.5', 'config.train.augment=false', '--config.name=x y',
      '--config.train.size=(64, 64)', '--config.seed=3'
  ])
  assert cfg.name == 'x y' and cfg.train.batch_size == 8
  assert cfg.train.lr == 0.5 and cfg.train.augment is False
  assert cfg.train.size == (64, 64) and cfg.seed == 3
  assert config_lib.load_config(experiment).train.batch_size == 100


def test_int_override_of_float_becomes_float(experiment):
  cfg = config_lib.load_config(experiment, ['--config.train.lr=1'])
  assert cfg.train.lr == 1.0 and isinstance(cfg.train.lr, float)


@pytest.mark.parametrize('override, match', [
    ('--config.train.bach_size=3',
     r"unknown config key 'train.bach_size' \(did you mean 'train.batch_size'\?\)"),
    ('--config.nope=3', "unknown config key 'nope'"),
    ('--config.train.batch_size=abc', 'config.train.batch_size: cannot parse'),
    ('--config.train.batch_size=1.5', 'expected int'),
    ('--config.train.augment=maybe', 'expected a bool'),
    ('--config.train=3', 'is a group'),
    ('--train.batch_size=3', 'must look like --config.key=value'),
])
def test_bad_overrides_name_the_key(experiment, override, match):
  with pytest.raises(config_lib.ConfigError, match=match):
    config_lib.load_config(experiment, [override])


def test_locked_config_rejects_new_keys(experiment):
  cfg = config_lib.load_config(experiment)
  with pytest.raises(AttributeError):
    cfg.train.new_key = 1


def test_missing_file_and_missing_get_config(tmp_path):
  with pytest.raises(config_lib.ConfigError, match='not found'):
    config_lib.load_config(str(tmp_path / 'none.py'))
  bad = tmp_path / 'bad.py'
  bad.write_text('x = 1\n')
  with pytest.raises(config_lib.ConfigError, match='defines no get_config'):
    config_lib.load_config(str(bad))


def test_check_required_lists_missing(experiment):
  cfg = config_lib.load_config(experiment)
  with pytest.raises(config_lib.ConfigError, match='train.epochs, model'):
    config_lib.check_required(cfg, ['seed', 'train.epochs', 'model'])
