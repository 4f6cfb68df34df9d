"""Tests for the procedural background textures (scene walls and the substitution pool)."""

import itertools

import numpy as np
import pytest

from gesture_jax.data import backgrounds


def test_backgrounds_deterministic_and_varied():
  a = backgrounds.make_background(np.random.default_rng(4), 48, 64)
  b = backgrounds.make_background(np.random.default_rng(4), 48, 64)
  assert a.dtype == np.uint8 and a.shape == (48, 64, 3)
  np.testing.assert_array_equal(a, b)
  for kind in backgrounds.KINDS:
    image = backgrounds.make_background(np.random.default_rng(1), 48, 64, kind=kind)
    assert image.shape == (48, 64, 3)
    assert image.std() > 2.0, kind  # a texture, not a flat colour
  pool = backgrounds.background_pool(seed=2, n=6, height=32, width=40)
  assert pool.shape == (6, 32, 40, 3) and pool.dtype == np.uint8
  np.testing.assert_array_equal(backgrounds.background_pool(2, 3, 32, 40), pool[:3])
  flat = pool.reshape(6, -1).astype(float)
  assert min(np.abs(p - q).mean() for p, q in itertools.combinations(flat, 2)) > 5
  with pytest.raises(ValueError, match='unknown background kind'):
    backgrounds.make_background(np.random.default_rng(0), 8, 8, kind='marble')
