"""The depth estimators f_n, f_l, f_r of a ``train-depth`` run, as one predictor.

    >>> from gesture_jax.inference import load_depth_estimators
    >>> estimate = load_depth_estimators('checkpoints/depth')
    >>> neck, left, right = estimate(body25)     # [N, 25 | 8, 2 | 3] pixels -> 3 x float32 [N] m
    >>> neck, left, right = estimate.jitted(estimate.variables, body25_f32)   # pure form

Thesis ch. 4.3.1-4.3.2: the augmented pose features
(``pose.depth_features.estimator_features``), the training split's input and
target scalers (saved in each estimator's checkpoint metadata) and the three
9-layer MLPs run inside one jitted function. The keypoints are pixels of the
camera the estimators were trained for.

Missing joints are OpenPose's (0, 0, 0), NaN / inf or a negative confidence;
an output is NaN where a joint it is anchored on is missing (the Neck; the
Neck and that wrist). Inputs are checked and normalized on the host
(``inference.inputs.keypoint_batch``): the jitted form takes float32
[N, 25, 3] with missing joints zeroed. Any N runs through a few compiled
programs; N = 0 gives three empty arrays without running the models.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import batching
from gesture_jax.inference import inputs, runs
from gesture_jax.pose import depth_features

ESTIMATORS = depth_features.ESTIMATORS  # Also the run's sub-folders.
CHUNK = 1024


@dataclasses.dataclass(frozen=True)
class DepthEstimators:
  """BODY_25 keypoints -> (neck, left wrist, right wrist) depth in metres.

  Attributes:
    variables: {'neck', 'left', 'right': {'params': ...}} (on device).
    jitted: the pure jitted form ``(variables, keypoints float32 [N, 25, 3])
      -> (neck [N], left [N], right [N])``; missing joints must be zeros.
    scalers: {name: (Standardizer, TargetScaler)}, the saved scalers.
  """
  variables: Any
  jitted: Callable
  scalers: Mapping[str, tuple[Any, Any]]

  def __call__(self, keypoints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Estimates depths.

    Args:
      keypoints: numpy or jax array [N, 25 | 8, 2 | 3] BODY_25 or UPPER_8
        (x, y[, confidence]) pixels; NaN / (0, 0) / negative confidence = missing.

    Returns:
      (neck, left_wrist, right_wrist) float32 [N] metres, numpy; NaN where
      the joints an estimate is anchored on are missing.
    """
    x = inputs.keypoint_batch(keypoints)
    if len(x) == 0:
      return tuple(np.zeros((0,), np.float32) for _ in ESTIMATORS)
    return tuple(batching.map_padded(functools.partial(self.jitted, self.variables), x,
                                     chunk=CHUNK))


def estimate(models: Mapping, scalers: Mapping, variables, keypoints):
  """Pure forward pass of the three estimators: [N, 25, 3] -> 3 x [N] metres."""
  return tuple(
      depth_features.apply_estimator(models[n], variables[n], *scalers[n], n, keypoints)
      for n in ESTIMATORS)


def load_depth_estimators(run_dir: str, which: str = 'best') -> DepthEstimators:
  """The estimators of a ``gesture-jax train-depth`` run (``neck/``, ``left/``, ``right/``).

  Args:
    run_dir: the run folder.
    which: 'best' (lowest validation loss) or 'latest' checkpoints.

  Returns:
    A ``DepthEstimators`` predictor.

  Raises:
    FileNotFoundError: no such folder, or an estimator folder is missing
      ('not a depth run').
    ValueError: a damaged checkpoint or one without estimator metadata.
  """
  from gesture_jax.data import scalers as scalers_lib
  from gesture_jax.models import depth_mlp
  if not os.path.isdir(run_dir):
    raise FileNotFoundError(f'{run_dir}: no such run folder')
  variables, models, scalers = {}, {}, {}
  for name in ESTIMATORS:
    directory = os.path.join(run_dir, name)
    if not os.path.isdir(directory):
      raise FileNotFoundError(f'{run_dir}: no {name}/ estimator folder (not a depth run)')
    v, meta = runs.read_run(directory, which)
    info = meta.get('depth_estimator')
    if not isinstance(info, Mapping) or info.get('estimator') != name:
      raise ValueError(f'{directory}: checkpoint metadata lacks depth_estimator={name!r}; '
                       'not a depth-estimator run')
    try:
      models[name] = depth_mlp.DepthMLP(widths=tuple(int(w) for w in info['model']['widths']),
                                        dropout_rate=float(info['model']['dropout_rate']))
    except (KeyError, TypeError, ValueError) as e:
      raise ValueError(f'{directory}: bad model record in depth_estimator ({e!r})') from None
    scalers[name] = scalers_lib.load_scalers(info)
    features = jnp.zeros((1, depth_features.FEATURE_DIM[name]), jnp.float32)
    expected = jax.eval_shape(models[name].init, jax.random.PRNGKey(0), features)
    variables[name] = runs.fit_to_model(directory, {'params': v['params']}, expected)
  return DepthEstimators(variables=jax.device_put(variables),
                         jitted=jax.jit(functools.partial(estimate, models,
                                                          scalers)), scalers=scalers)
