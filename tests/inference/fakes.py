"""Predictors with hand-made behaviour, for testing the rules around the models.

    >>> clf = fakes.crop_echo_classifier(size=5)      # probs = the crop's pixels
    >>> clf = fakes.constant_classifier(label=3)      # always class 3, certain
    >>> est = fakes.constant_estimators(neck=3.0, left=2.5, right=4.0)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax.inference import depth as depth_lib
from gesture_jax.inference import static as static_lib
from gesture_jax.pose import depth_features

CLASSES = ('A', 'F', 'D', 'L', '7', '5', '2', 'W', 'Y', 'None')


def constant_classifier(label: int = 3, size: int = 8, calls=None,
                        class_names=CLASSES) -> static_lib.StaticClassifier:
  """Says ``label`` with probability 1 for every crop; counts executions in ``calls``."""
  num = len(class_names)

  def jitted(variables, images):
    if calls is not None:
      jax.debug.callback(lambda n: calls.append(int(n)), images.shape[0])
    probs = jnp.broadcast_to(jax.nn.one_hot(variables['label'], num), (images.shape[0], num))
    return jnp.full((images.shape[0],), variables['label'], jnp.int32), probs

  return static_lib.StaticClassifier(class_names=tuple(class_names), input_size=size,
                                     variables={'label': jnp.int32(label)}, jitted=jax.jit(jitted))


def crop_echo_classifier(size: int = 5) -> static_lib.StaticClassifier:
  """Its "probs" are the crop's pixels [S * S * 3] (read the crop back from the outputs)."""
  names = tuple(f'c{i}' for i in range(size * size * 3))

  def jitted(variables, images):
    flat = images.reshape(images.shape[0], -1).astype(jnp.float32) * variables['scale']
    return jnp.zeros((images.shape[0],), jnp.int32), flat

  return static_lib.StaticClassifier(class_names=names, input_size=size,
                                     variables={'scale': jnp.float32(1.0)}, jitted=jax.jit(jitted))


def intensity_classifier(size: int = 4, class_names=CLASSES) -> static_lib.StaticClassifier:
  """Class = round(mean crop intensity / 20): a frame filled with 20 k reads as class k."""
  num = len(class_names)

  def jitted(variables, images):
    k = jnp.clip(jnp.round(images.mean(axis=(1, 2, 3)) / variables['step']), 0, num - 1)
    k = k.astype(jnp.int32)
    return k, jax.nn.one_hot(k, num)

  return static_lib.StaticClassifier(class_names=tuple(class_names), input_size=size,
                                     variables={'step': jnp.float32(20.0)}, jitted=jax.jit(jitted))


def constant_estimators(neck: float = 3.0, left: float = 2.5,
                        right: float = 4.0) -> depth_lib.DepthEstimators:
  """Depth estimators that answer constants (NaN where the anchor joints are missing)."""

  def jitted(variables, keypoints):
    out = []
    for name in depth_features.ESTIMATORS:
      value = jnp.full(keypoints.shape[:1], variables[name], jnp.float32)
      out.append(jnp.where(depth_features.estimable(keypoints, name), value, jnp.nan))
    return tuple(out)

  variables = {'neck': jnp.float32(neck), 'left': jnp.float32(left), 'right': jnp.float32(right)}
  return depth_lib.DepthEstimators(variables=variables, jitted=jax.jit(jitted), scalers={})


def pose(left=((100., 120.), (100., 90.)), right=((40., 120.), (40., 90.)), neck=(70., 60.),
         confidence: float = 0.9) -> np.ndarray:
  """One BODY_25 pose [25, 3]: ((elbow), (wrist)) per arm; None = that arm's joints missing."""
  kp = np.zeros((25, 3), np.float32)
  kp[1] = (*neck, confidence)
  for arm, (e, w) in ((left, (6, 7)), (right, (3, 4))):
    if arm is not None:
      kp[e] = (*arm[0], confidence)
      kp[w] = (*arm[1], confidence)
  return kp
