"""Per-joint confidence thresholds: below its threshold a keypoint is missing.

OpenPose reports a confidence for every point and writes weak guesses too
(a hand hidden behind the body still gets 21 points, at confidence ~0.1).
One rule, applied where keypoints enter the framework (the OpenPose reader,
the data set readers, `gesture-jax pose3d`), makes a weak point missing
*everywhere* downstream: a point whose confidence is at or below its joint's
threshold becomes OpenPose's undetected (0, 0, 0), so skeleton filtering
treats it as a gap (it copies the previous value, SPEC 4), the features
see it as missing, a hand box whose 21 points are all weak falls back to
the forearm rule (`focus.hand_box`), and the 3D fit gives it weight 0.

    >>> from gesture_jax.pose import confidence
    >>> th = confidence.Thresholds()                          # the defaults below
    >>> th = confidence.from_config({'body': 0.1, 'body_joints': {'RWrist': 0.3}})
    >>> pose = confidence.drop_weak(pose, th.body)            # [..., 25, 3], np or jnp
    >>> pose, left, right = confidence.apply(th, pose, left, right)

Defaults (`DEFAULT_BODY`, `DEFAULT_HAND`) are OpenPose's own display
thresholds (`--render_threshold` 0.05 for the body, `--hand_render_threshold`
0.2 for hands, openpose/include/openpose/flags.hpp): what OpenPose itself
draws is what we keep. Stricter, purpose-specific rules stay where they
belong: the static hand crops need elbow and wrist above 0.5 (ch. 3.2.3,
`hands.DEPTH_CONFIDENCE_THRESHOLD`, used by `data.opensign` and the frame
predictor), on top of these.

The comparison is `confidence > threshold` keeps a point (the thesis's
"c_i > 0.5"), so a threshold of 0 drops only points of confidence 0.
Config (`from_config`, e.g. ``config.data.confidence``) takes ``body`` and
``hand`` (one threshold for all joints) and ``body_joints`` /
``hand_joints`` (per-joint overrides by BODY_25 / hand name:
`skeleton.BODY_25`, `skeleton.HAND_21`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from gesture_jax.pose import skeleton

# openpose/include/openpose/flags.hpp: --render_threshold, --hand_render_threshold.
DEFAULT_BODY = 0.05
DEFAULT_HAND = 0.2
CONFIG_KEYS = ('body', 'hand', 'body_joints', 'hand_joints')


class Thresholds(NamedTuple):
  """Per-joint thresholds; a point is kept when its confidence is above its joint's.

  Attributes:
    body: float32 [25] (BODY_25 order) or a scalar for all joints.
    hand: float32 [21] (`skeleton.HAND_21` order) or a scalar.
  """
  body: np.ndarray | float = DEFAULT_BODY
  hand: np.ndarray | float = DEFAULT_HAND


def _namespace(x):
  return np if isinstance(x, np.ndarray) else jnp


def drop_weak(keypoints, threshold):
  """Keypoints with every point at or below its threshold set to (0, 0, 0).

  Args:
    keypoints: [..., J, 3] (x, y, confidence), numpy or jax (jit/vmap-able).
    threshold: scalar or [J]; NaN confidences count as weak.

  Returns:
    The same shape and dtype (numpy in, numpy out).
  """
  xp = _namespace(keypoints)
  threshold = xp.asarray(threshold, keypoints.dtype)
  if threshold.ndim and threshold.shape != keypoints.shape[-2:-1]:
    raise ValueError(f'threshold of shape {threshold.shape} for keypoints {keypoints.shape}')
  keep = keypoints[..., 2] > threshold  # NaN > t is False
  return xp.where(keep[..., None], keypoints, xp.zeros_like(keypoints))


def apply(thresholds: Thresholds, pose, hand_left=None, hand_right=None):
  """`drop_weak` on a body [..., 25, 3] and, if given, both hands [..., 21, 3].

  Returns:
    pose alone when no hands are given, else (pose, hand_left, hand_right).
  """
  pose = drop_weak(pose, thresholds.body)
  if hand_left is None and hand_right is None:
    return pose
  return (pose, None if hand_left is None else drop_weak(hand_left, thresholds.hand),
          None if hand_right is None else drop_weak(hand_right, thresholds.hand))


def _threshold(value, what: str) -> float:
  try:
    value = float(value)
  except (TypeError, ValueError):
    raise ValueError(f'{what} must be a number in [0, 1], got {value!r}') from None
  if not 0.0 <= value <= 1.0:  # NaN fails too
    raise ValueError(f'{what} must be in [0, 1], got {value}')
  return value


def _per_joint(default, overrides, names, what: str) -> np.ndarray:
  out = np.full(len(names), _threshold(default, what), np.float32)
  for name, value in dict(overrides or {}).items():
    if name not in names:
      raise ValueError(f'{what}_joints: unknown joint {name!r}; expected one of {list(names)}')
    out[names.index(name)] = _threshold(value, f'{what}_joints.{name}')
  return out


def from_config(config: Mapping | None, where: str = 'confidence') -> Thresholds:
  """Thresholds from a config mapping (module docstring); None: the defaults.

  Args:
    config: a dict / ConfigDict with any of `CONFIG_KEYS`.
    where: the config path, for error messages (e.g. 'config.data.confidence').

  Raises:
    ValueError: an unknown key, an unknown joint name or a value outside [0, 1].
  """
  config = dict(config or {})
  unknown = sorted(set(config) - set(CONFIG_KEYS))
  if unknown:
    raise ValueError(f'{where}: unknown key(s) {unknown}; expected some of {list(CONFIG_KEYS)}')
  try:
    body = _per_joint(config.get('body', DEFAULT_BODY), config.get('body_joints'), skeleton.BODY_25,
                      'body')
    hand = _per_joint(config.get('hand', DEFAULT_HAND), config.get('hand_joints'), skeleton.HAND_21,
                      'hand')
  except ValueError as e:
    raise ValueError(f'{where}.{e}') from None
  return Thresholds(body=body, hand=hand)


def default_config() -> dict:
  """The config entries with their default values (for `base_config`s)."""
  return {'body': DEFAULT_BODY, 'hand': DEFAULT_HAND, 'body_joints': {}, 'hand_joints': {}}
