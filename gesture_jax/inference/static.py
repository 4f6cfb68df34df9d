"""The static hand-gesture classifier of a run folder, as a predictor for robot code.

    >>> from gesture_jax.inference import load_static_classifier
    >>> classify = load_static_classifier('checkpoints/demo')
    >>> labels, probs = classify(crops)        # uint8 [N, H, W, 3] -> int32 [N], float32 [N, C]
    >>> classify.class_names[labels[0]]
    'L'
    >>> labels, probs = classify.jitted(classify.variables, crops_64)   # the pure jitted form

Crops are upright hand boxes (``pose.hands.crop_rotated``, or the
frame-level predictor's own crops) of any size: they are resized to the
model's input size inside the jitted function, by the same
``models.preprocessing.classifier_inputs`` the training step uses. Inputs
are checked on the host first (``inference.inputs.image_batch``: uint8, or
integer / float in [0, 255]; [0, 1] floats, NaN and out-of-range values are
one-line errors). Any N runs through a few compiled programs (batches are
padded to ``batching.bucket_size``); N = 0 gives empty outputs without
running the model.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import batching
from gesture_jax.inference import inputs, runs

# Rows per padded chunk: 256 crops of 224 x 224 are ~150 MB of float32.
CHUNK = 256


@dataclasses.dataclass(frozen=True)
class StaticClassifier:
  """Hand crops -> gesture labels.

  Attributes:
    class_names: the C label names, in logit order.
    input_size: the model's input side S (crops are resized to S x S).
    variables: the model variables (on device).
    jitted: the pure jitted form ``(variables, images [N, H, W, 3] uint8 or
      float32 in [0, 255]) -> (labels int32 [N], probs float32 [N, C])``,
      for embedding in other jitted code or ``jax.export``.
  """
  class_names: tuple[str, ...]
  input_size: int
  variables: Any
  jitted: Callable

  @property
  def num_classes(self) -> int:
    return len(self.class_names)

  def __call__(self, images) -> tuple[np.ndarray, np.ndarray]:
    """Classifies hand crops.

    Args:
      images: numpy or jax array [N, H, W, 3] RGB, uint8 (or integer / float
        in [0, 255]).

    Returns:
      (labels int32 [N] indices into ``class_names``, probs float32 [N, C]
      softmax), numpy arrays.
    """
    x = inputs.image_batch(images, 'images')
    if len(x) == 0:
      return np.zeros((0,), np.int32), np.zeros((0, self.num_classes), np.float32)
    return batching.map_padded(functools.partial(self.jitted, self.variables), x, chunk=CHUNK)


def classify(model, input_size: int, variables, images):
  """Pure classifier forward pass: [N, H, W, 3] in [0, 255] -> (labels [N], probs [N, C])."""
  from gesture_jax.models import preprocessing
  logits, _ = model.apply(variables, preprocessing.classifier_inputs(images, input_size),
                          train=False)
  probs = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
  return jnp.argmax(probs, axis=-1).astype(jnp.int32), probs


def load_static_classifier(run_dir: str, which: str = 'best') -> StaticClassifier:
  """The classifier of a static-gesture run folder (``gesture-jax train`` / ``demo``).

  Args:
    run_dir: the run folder (``best/`` and ``checkpoints/`` orbax series).
    which: 'best' (best validation checkpoint) or 'latest'.

  Returns:
    A ``StaticClassifier``.

  Raises:
    FileNotFoundError: no such folder / no checkpoint.
    ValueError: a damaged checkpoint, or one that is not a static run or
      does not fit its model record (one line, naming the folder).
  """
  from gesture_jax.models import classifier
  variables, meta = runs.read_run(run_dir, which)
  lacking = [k for k in ('class_names', 'input_size', 'model') if k not in meta]
  if lacking:
    raise ValueError(f'{run_dir}: checkpoint metadata lacks {", ".join(lacking)}; '
                     'not a static-gesture run')
  class_names = tuple(str(c) for c in meta['class_names'])
  size = int(meta['input_size'])
  try:
    model = classifier.build_classifier(meta['model'], len(class_names))
  except (KeyError, TypeError, ValueError) as e:
    raise ValueError(f'{run_dir}: bad model record in the checkpoint metadata ({e})') from None
  expected = jax.eval_shape(model.init, jax.random.PRNGKey(0),
                            jnp.zeros((1, size, size, 3), jnp.float32))
  variables = runs.fit_to_model(run_dir, variables, expected)
  return StaticClassifier(class_names=class_names, input_size=size,
                          variables=jax.device_put(variables),
                          jitted=jax.jit(functools.partial(classify, model, size)))
