"""Early stopping on a validation metric, checked at every validation (each epoch end).

    >>> rule = early_stopping.from_config(config)      # None when off (patience 0)
    >>> state = early_stopping.initial_state()
    >>> state = early_stopping.update(rule, state, {'val/accuracy': 0.91}, 'top4', step=800)
    >>> state['stopped_at']                            # None, or the step training stopped at

Config ``train.early_stopping`` (all keys optional; missing = off):
  ``patience``: validations in a row without improvement after which training
    stops (0 = never);
  ``min_delta``: an improvement must beat the best value by more than this;
  ``monitor``: 'val/accuracy' (default) or 'val/loss';
  ``mode``: 'max' (default) or 'min';
  ``phases``: the phases whose validations count (names from ``phase_order``;
    empty = all). The validations of other phases leave the state as it is.

Semantics (as Keras ``EarlyStopping`` with ``restore_best_weights``): the
first counted validation sets the best value; each later one either improves
on it (the count of bad validations resets) or adds one to the count; at
``patience`` training stops at once, and the remaining steps of the phase and
all later phases are skipped. The weights that are evaluated and exported
are the best checkpoint by ``checkpoint.best_metric`` (the loop keeps that
series whatever happens), not the last ones, so set ``checkpoint.best_metric``
to the monitored metric. The state is a JSON dict saved in every checkpoint,
so a resumed run continues the count, and a stopped run stays stopped.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import ml_collections

from gesture_jax import config as config_lib

# The validation metrics the training loop writes.
MONITORS = ('val/accuracy', 'val/loss')
DEFAULTS = dict(patience=0, min_delta=0.0, monitor='val/accuracy', mode='max', phases=())


@dataclasses.dataclass(frozen=True)
class EarlyStopping:
  """When to stop; see the module docstring."""

  patience: int
  min_delta: float = 0.0
  monitor: str = 'val/accuracy'
  mode: str = 'max'
  phases: tuple[str, ...] = ()

  def counts(self, phase: str) -> bool:
    """Whether validations in `phase` count."""
    return not self.phases or phase in self.phases

  def improves(self, value: float, best: float | None) -> bool:
    """Whether `value` beats `best` (None: nothing yet) by more than `min_delta`."""
    if best is None:
      return True
    if self.mode == 'max':
      return value > best + self.min_delta
    return value < best - self.min_delta


def initial_state() -> dict:
  """No validation seen: ``{'best', 'best_step', 'bad_evaluations', 'stopped_at'}``."""
  return {'best': None, 'best_step': None, 'bad_evaluations': 0, 'stopped_at': None}


def update(rule: EarlyStopping | None, state: Mapping, metrics: Mapping[str, float], phase: str,
           step: int) -> dict:
  """The state after one validation; pure.

  Args:
    rule: the settings, or None (off: the state is returned as it is).
    state: from `initial_state` or the previous call.
    metrics: the validation's metrics (holds ``rule.monitor``).
    phase: the phase the validation ran in.
    step: the global step of the validation.

  Returns:
    The new state; ``stopped_at`` is `step` when training should stop now.
  """
  state = dict(state)
  if rule is None or state['stopped_at'] is not None or not rule.counts(phase):
    return state
  if rule.monitor not in metrics:
    raise KeyError(f'config.train.early_stopping.monitor={rule.monitor!r} is not among the '
                   f'validation metrics {sorted(metrics)}')
  value = float(metrics[rule.monitor])
  if rule.improves(value, state['best']):
    state.update(best=value, best_step=int(step), bad_evaluations=0)
  else:
    state['bad_evaluations'] += 1
    if state['bad_evaluations'] >= rule.patience:
      state['stopped_at'] = int(step)
  return state


def from_config(config: ml_collections.ConfigDict) -> EarlyStopping | None:
  """``config.train.early_stopping`` as an `EarlyStopping`, or None when off."""
  values = {**DEFAULTS, **dict(config.train.get('early_stopping', None) or {})}
  if not values['patience']:
    return None
  return EarlyStopping(patience=int(values['patience']), min_delta=float(values['min_delta']),
                       monitor=values['monitor'], mode=values['mode'],
                       phases=tuple(values['phases']))


def validate_config(config: ml_collections.ConfigDict, phase_order: Sequence[str]) -> None:
  """Checks ``config.train.early_stopping``; one-line errors naming the key.

  Raises:
    ConfigError: an unknown key or a bad value.
  """
  node = config.train.get('early_stopping', None)
  if node is None:
    return
  if not isinstance(node, (Mapping, ml_collections.ConfigDict)):
    raise config_lib.ConfigError(f'config.train.early_stopping={node!r} must be a dict with '
                                 f'keys {sorted(DEFAULTS)}')
  unknown = sorted(set(node.keys()) - set(DEFAULTS))
  if unknown:
    raise config_lib.ConfigError(f'config.train.early_stopping has unknown keys {unknown}; '
                                 f'valid: {sorted(DEFAULTS)}')
  values = {**DEFAULTS, **dict(node)}
  where = 'config.train.early_stopping'
  patience = values['patience']
  if isinstance(patience, bool) or not isinstance(patience, int) or patience < 0:
    raise config_lib.ConfigError(f'{where}.patience={patience!r} must be an integer >= 0 '
                                 '(validations without improvement; 0 = off)')
  delta = values['min_delta']
  if isinstance(delta,
                bool) or not isinstance(delta,
                                        (int, float)) or not (math.isfinite(delta) and delta >= 0):
    raise config_lib.ConfigError(f'{where}.min_delta={delta!r} must be a finite number >= 0')
  if values['monitor'] not in MONITORS:
    raise config_lib.ConfigError(f'{where}.monitor must be one of {MONITORS}, got '
                                 f'{values["monitor"]!r}')
  if values['mode'] not in ('max', 'min'):
    raise config_lib.ConfigError(f"{where}.mode must be 'max' or 'min', got {values['mode']!r}")
  phases = values['phases']
  if isinstance(phases, str) or not isinstance(phases, (tuple, list)):
    raise config_lib.ConfigError(f'{where}.phases={phases!r} must be a sequence of phase names '
                                 '(empty: all phases)')
  missing = [p for p in phases if p not in tuple(phase_order)]
  if missing:
    raise config_lib.ConfigError(f'{where}.phases names {missing} that are not in '
                                 f'config.phase_order {tuple(phase_order)}')
