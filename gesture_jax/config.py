"""Experiment configs: `<file>.py:get_config(arg)` plus overrides.

An experiment is a Python file with ``get_config(arg: str | None) ->
ml_collections.ConfigDict``. The part after ``:`` in the spec is passed as
``arg`` (e.g. ``quick`` selects the CPU-sized variant). Command-line overrides
``--config.train.batch_size=32`` replace existing values; an unknown key is an
error that names it (and suggests the closest existing key).

    >>> cfg = load_config('static_synthetic:quick',      # built in (gesture_jax/configs)
    ...                   ['--config.train.batch_size=32'])
    >>> cfg.train.batch_size
    32
"""

from __future__ import annotations

import ast
import difflib
import importlib.util
import os
from collections.abc import Iterable, Sequence
from typing import Any

import ml_collections

from gesture_jax import configs


class ConfigError(ValueError):
  """A config file, override or key is invalid."""


def _import_file(path: str):
  if not os.path.isfile(path):
    raise ConfigError(f'config file not found: {path}')
  name = 'gesture_jax_experiment_' + os.path.splitext(os.path.basename(path))[0]
  spec = importlib.util.spec_from_file_location(name, path)
  module = importlib.util.module_from_spec(spec)
  try:
    spec.loader.exec_module(module)
  except Exception as e:  # Surface the file name with the original error.
    raise ConfigError(f'could not import config file {path}: {e!r}') from e
  if not hasattr(module, 'get_config'):
    raise ConfigError(f'config file {path} defines no get_config(arg)')
  return module


def packaged_experiments() -> list[str]:
  """Names of the experiment configs that ship inside the package (``gesture_jax/configs``)."""
  folder = os.path.dirname(configs.__file__)
  return sorted(
      os.path.splitext(f)[0]
      for f in os.listdir(folder)
      if f.endswith('.py') and not f.startswith('_'))


def resolve_experiment(spec: str) -> tuple[str, str | None]:
  """Splits 'path.py:arg'; a bare name (no folder) that is not a file is a packaged config.

  Returns:
    (path of the config file, arg or None).

  Raises:
    ConfigError: neither a file nor a packaged config (the message lists the
      packaged ones).
  """
  path, _, arg = spec.partition(':')
  if not path:
    raise ConfigError(f'empty config name in {spec!r}')
  if not path.endswith('.py'):
    path = path + '.py'
  if not os.path.isfile(path) and os.path.dirname(path) == '':
    packaged = os.path.join(os.path.dirname(configs.__file__), path)
    if os.path.isfile(packaged):
      return packaged, (arg or None)
    raise ConfigError(f'config file not found: {path} (built-in configs: '
                      f'{", ".join(packaged_experiments())}; or give a path to a .py file)')
  return path, (arg or None)


def load_config(spec: str, overrides: Sequence[str] = ()) -> ml_collections.ConfigDict:
  """Loads `path.py[:arg]`, applies `--config.key=value` overrides, locks it.

  Args:
    spec: 'experiments/static_opensign.py:quick' (a path; '.py' may be
      omitted), or a bare built-in name such as 'static_synthetic:quick'
      (``gesture_jax/configs``).
    overrides: strings 'config.a.b=value' or '--config.a.b=value'.

  Returns:
    The locked ConfigDict (adding new keys raises).
  """
  path, arg = resolve_experiment(spec)
  module = _import_file(path)
  try:
    config = module.get_config(arg)
  except (ValueError, KeyError, TypeError) as e:  # e.g. an unknown variant after ':'.
    raise ConfigError(f'{path}: get_config({arg!r}): {e}') from e
  if not isinstance(config, ml_collections.ConfigDict):
    raise ConfigError(f'{path}: get_config({arg!r}) must return a ConfigDict, '
                      f'got {type(config).__name__}')
  apply_overrides(config, overrides)
  config.lock()
  return config


def flatten_keys(config: ml_collections.ConfigDict, prefix: str = '') -> list[str]:
  keys = []
  for k, v in config.items():
    full = f'{prefix}{k}'
    keys.append(full)
    if isinstance(v, ml_collections.ConfigDict):
      keys.extend(flatten_keys(v, full + '.'))
  return keys


def _parse_value(text: str, old: Any, key: str) -> Any:
  if isinstance(old, str) or old is None:
    try:
      value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
      return text  # Bare strings need no quotes on the command line.
    if isinstance(old, str) and not isinstance(value, str):
      return text  # e.g. --config.name=123 keeps the string '123'.
    return value
  if isinstance(old, bool):
    lowered = text.lower()
    if lowered in ('true', '1', 'yes'):
      return True
    if lowered in ('false', '0', 'no'):
      return False
    raise ConfigError(f'config.{key}: expected a bool, got {text!r}')
  try:
    value = ast.literal_eval(text)
  except (ValueError, SyntaxError) as e:
    raise ConfigError(f'config.{key}: cannot parse {text!r} as {type(old).__name__}') from e
  if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
    value = float(value)
  if isinstance(old, (list, tuple)) and isinstance(value, (list, tuple)):
    return type(old)(value)
  if type(value) is not type(old):
    raise ConfigError(f'config.{key}: expected {type(old).__name__}, got {text!r}')
  return value


def apply_overrides(config: ml_collections.ConfigDict, overrides: Iterable[str]) -> None:
  """Applies 'config.a.b=value' strings in place; unknown keys raise."""
  known = flatten_keys(config)
  for item in overrides:
    text = item[2:] if item.startswith('--') else item
    if not text.startswith('config.') or '=' not in text:
      raise ConfigError(f'override must look like --config.key=value, got {item!r}')
    key, _, raw = text[len('config.'):].partition('=')
    if key not in known:
      hint = difflib.get_close_matches(key, known, n=1)
      extra = f" (did you mean '{hint[0]}'?)" if hint else ''
      raise ConfigError(f"unknown config key '{key}'{extra}")
    *parents, leaf = key.split('.')
    node = config
    for p in parents:
      node = node[p]
    old = node[leaf]
    if isinstance(old, ml_collections.ConfigDict):
      raise ConfigError(f"config.{key} is a group; override its fields instead")
    node[leaf] = _parse_value(raw, old, key)


def check_required(config: ml_collections.ConfigDict, required: Iterable[str]) -> None:
  """Raises ConfigError naming every missing dotted key (jaxline-style)."""
  known = set(flatten_keys(config))
  missing = [k for k in required if k not in known]
  if missing:
    raise ConfigError(f'config is missing required keys: {", ".join(missing)}')
