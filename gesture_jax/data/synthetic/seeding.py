"""Random number streams of the synthetic worlds: every draw from a pure function of keys.

Each generated item (a subject, a frame, a video's motion, its rendering,
its keypoint noise) draws from its own stream, seeded by the data set seed
and the item's indices. So an item does not change when another one draws
more numbers, when the data set has more subjects, or when workers render
in another order.

    >>> from gesture_jax.data.synthetic import seeding
    >>> rng = seeding.rng(seed, seeding.DYNAMIC_MOTION, subject_index, class_index, video)

The key layout is fixed: changing a stream number changes every data set
generated with it.
"""

from __future__ import annotations

import numpy as np

# Static hand frames (`static_hands`): (seed, stream, subject[, class, frame]).
STATIC_SUBJECT = 0
STATIC_FRAME = 1

# Upper-body videos (`upper_body`): (seed, stream, subject[, class, video]).
(DYNAMIC_SUBJECT, DYNAMIC_MOTION, DYNAMIC_RENDER, DYNAMIC_KEYPOINTS, DYNAMIC_SPLIT) = range(5)


def rng(*keys: int) -> np.random.Generator:
  """A Generator seeded by `np.random.SeedSequence(keys)` (non-negative integers)."""
  return np.random.default_rng(np.random.SeedSequence([int(k) for k in keys]))
