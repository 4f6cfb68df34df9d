"""The classifiers' input preprocessing, one function for training and serving.

    >>> x = classifier_inputs(crops_uint8, size=64)     # [N, 64, 64, 3] in [-1, 1]
    >>> logits, out = model.apply(variables, x, train=False)

The training step applies it after augmentation (``data.augment`` returns
float32 in [0, 255]); evaluation and every predictor in
``gesture_jax.inference`` apply it to raw crops. The value range is that of
Keras's ``preprocess_input`` for Inception V3 (x / 127.5 - 1), so weights
imported from Keras see the inputs they were trained on.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def classifier_inputs(images, size: int | None = None) -> jax.Array:
  """Images in [0, 255] -> float32 model inputs in [-1, 1], resized to ``size``.

  Args:
    images: [N, H, W, 3] uint8, or float in [0, 255].
    size: model input side; crops of another size are resized bilinearly
      (None: keep the size).

  Returns:
    float32 [N, size, size, 3].
  """
  x = jnp.asarray(images).astype(jnp.float32)
  if size is not None and x.shape[1:3] != (size, size):
    x = jax.image.resize(x, (x.shape[0], size, size, x.shape[-1]), 'bilinear')
  return x / 127.5 - 1.0
