"""Input and target scalers fitted on the training split, saved with the model.

    >>> inputs = Standardizer.fit(train_x)                 # [N, D]
    >>> target = TargetScaler.fit(train_depth, 'log_depth')
    >>> z = inputs.transform(x); depth = target.decode(model_output)
    >>> save_scalers('run/neck/scalers.json', inputs, target, estimator='neck')
    >>> inputs, target = load_scalers('run/neck/scalers.json')

Both are frozen dataclasses of constants, so ``transform`` / ``decode`` work
on numpy arrays and inside jitted functions alike. Statistics come from the
training split only; the JSON form goes into every checkpoint's metadata, so
inference needs nothing but the run directory.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import files

TARGET_TRANSFORMS = ('depth', 'log_depth')
# A feature whose training std is below this is constant (e.g. an angle that
# is always 0): it is centred but not scaled.
MIN_STD = 1e-6


@dataclasses.dataclass(frozen=True)
class Standardizer:
  """Per-feature ``(x - mean) / std`` with training-split statistics.

  Constant features (std < MIN_STD) keep std 1.
  """

  mean: np.ndarray
  std: np.ndarray

  @classmethod
  def fit(cls, x) -> Standardizer:
    """x: [N, D] finite training features."""
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or len(x) == 0:
      raise ValueError(f'Standardizer.fit: need [N, D] with N > 0, got {x.shape}')
    if not np.all(np.isfinite(x)):
      raise ValueError('Standardizer.fit: features contain NaN/inf')
    std = x.std(axis=0)
    return cls(
        x.mean(axis=0).astype(np.float32),
        np.where(std < MIN_STD, 1.0, std).astype(np.float32))

  def transform(self, x):
    return (x - self.mean) / self.std

  def inverse(self, z):
    return z * self.std + self.mean

  def to_json(self) -> dict:
    return {'mean': [float(v) for v in self.mean], 'std': [float(v) for v in self.std]}

  @classmethod
  def from_json(cls, d: Mapping) -> Standardizer:
    mean, std = np.asarray(d['mean'], np.float32), np.asarray(d['std'], np.float32)
    if mean.shape != std.shape or mean.ndim != 1 or not np.all(std > 0):
      raise ValueError(f'bad Standardizer JSON: mean {mean.shape}, std {std.shape} '
                       '(need equal 1-D shapes and std > 0)')
    return cls(mean, std)


@dataclasses.dataclass(frozen=True)
class TargetScaler:
  """Depth (metres) <-> standardized regression target.

  ``transform`` 'depth': z = (d - mean) / std; 'log_depth': z = (log d -
  mean) / std, i.e. the squared error weighs relative errors alike at 1.5
  and 5 m (the metric that matters for the box size, side ~ 1 / depth).
  """

  transform: str
  mean: float
  std: float

  @classmethod
  def fit(cls, depth, transform: str = 'log_depth') -> TargetScaler:
    if transform not in TARGET_TRANSFORMS:
      raise ValueError(f'target transform must be one of {TARGET_TRANSFORMS}, got {transform!r}')
    depth = np.asarray(depth, np.float64)
    if depth.ndim != 1 or len(depth) == 0 or not np.all(np.isfinite(depth) & (depth > 0)):
      raise ValueError('TargetScaler.fit: need [N] finite positive depths, N > 0')
    t = np.log(depth) if transform == 'log_depth' else depth
    std = float(t.std())
    return cls(transform, float(t.mean()), std if std >= MIN_STD else 1.0)

  def encode(self, depth):
    xp = jnp if isinstance(depth, jax.Array) else np
    t = xp.log(depth) if self.transform == 'log_depth' else depth
    return (t - self.mean) / self.std

  def decode(self, z):
    xp = jnp if isinstance(z, jax.Array) else np
    t = z * self.std + self.mean
    return xp.exp(t) if self.transform == 'log_depth' else t

  def to_json(self) -> dict:
    return {'transform': self.transform, 'mean': self.mean, 'std': self.std}

  @classmethod
  def from_json(cls, d: Mapping) -> TargetScaler:
    if d.get('transform') not in TARGET_TRANSFORMS or not float(d['std']) > 0:
      raise ValueError(f'bad TargetScaler JSON: {dict(d)}')
    return cls(str(d['transform']), float(d['mean']), float(d['std']))


def scalers_record(inputs: Standardizer, target: TargetScaler, **info) -> dict:
  """The JSON form of a scaler pair, with extra facts (e.g. estimator, feature)."""
  return {**info, 'input': inputs.to_json(), 'target': target.to_json()}


def save_scalers(path: str, inputs: Standardizer, target: TargetScaler, **info) -> None:
  """Writes ``scalers_record(inputs, target, **info)`` as JSON (atomically)."""
  files.write_json(path, scalers_record(inputs, target, **info), indent=1)


def load_scalers(source: str | Mapping) -> tuple[Standardizer, TargetScaler]:
  """Reads a ``save_scalers`` file, or the same record from checkpoint metadata."""
  if isinstance(source, Mapping):
    record = source
  else:
    try:
      with open(source) as f:
        record = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
      raise ValueError(f'{source}: cannot read scalers ({e})') from None
  try:
    return Standardizer.from_json(record['input']), TargetScaler.from_json(record['target'])
  except KeyError as e:
    raise ValueError(f'{source if isinstance(source, str) else "scalers"}: lacks key {e}') from None
