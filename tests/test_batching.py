"""batching: bucket sizes, padding, padded mapping and the bounded program cache."""

import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax import batching


@pytest.mark.parametrize('n, size', [
    (0, 1),
    (1, 1),
    (2, 8),
    (8, 8),
    (9, 12),
    (12, 12),
    (13, 16),
    (16, 16),
    (17, 24),
    (25, 32),
    (33, 48),
    (49, 64),
    (97, 128),
    (769, 1024),
    (1024, 1024),
    (1025, 2048),
    (2048, 2048),
    (2049, 3072),
])
def test_bucket_size_hand_checked(n, size):
  assert batching.bucket_size(n) == size


def test_buckets_pad_by_at_most_a_third():
  sizes = [batching.bucket_size(n) for n in range(1, 3000)]
  for n, size in zip(range(1, 3000), sizes):
    assert size >= n
    if 8 < n <= 1024:
      assert size - n < size / 3, (n, size)  # the padding is under a third of the batch
  assert sorted(set(s for s in sizes if 8 <= s <= 1024)) == [
      8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, 1024
  ]
  assert batching.bucket_size(20, minimum=4, largest=64) == 24
  assert batching.bucket_size(3, minimum=4, largest=64) == 4
  assert batching.bucket_size(100, minimum=4, largest=64) == 128  # multiples of `largest`


def test_pad_to_fills_along_the_axis():
  x = np.arange(6, dtype=np.int64).reshape(2, 3)
  out = batching.pad_to(x, 4, fill=np.array([7.0, 8.0, 9.0]))
  assert out.dtype == np.float32 and out.shape == (4, 3)
  np.testing.assert_array_equal(out, [[0, 1, 2], [3, 4, 5], [7, 8, 9], [7, 8, 9]])
  cols = batching.pad_to(x, 5, fill=-1, axis=1, dtype=np.int32)
  assert cols.dtype == np.int32
  np.testing.assert_array_equal(cols, [[0, 1, 2, -1, -1], [3, 4, 5, -1, -1]])
  np.testing.assert_array_equal(batching.pad_to(x, 2), x)  # already that size
  with pytest.raises(ValueError, match='cannot pad 2 rows down to 1'):
    batching.pad_to(x, 1)


@pytest.mark.parametrize('n', [0, 1, 7, 1500])
def test_map_padded_equals_the_unpadded_function(n):
  rng = np.random.default_rng(n)
  a = rng.normal(size=(n, 3)).astype(np.float32)
  b = rng.integers(-5, 5, (n,)).astype(np.int32)
  seen_rows = []

  def fn(x, k):
    seen_rows.append(len(x))
    return {'sum': jnp.sum(x, axis=-1) * k, 'pair': (x[:, :2] + 1.0, k * 2)}

  got = batching.map_padded(fn, a, b)
  assert got['sum'].shape == (n,) and got['pair'][0].shape == (n, 2)
  assert got['pair'][1].dtype == np.int32
  np.testing.assert_allclose(got['sum'], a.sum(-1) * b, rtol=1e-6)
  np.testing.assert_array_equal(got['pair'][0], a[:, :2] + 1.0)
  np.testing.assert_array_equal(got['pair'][1], b * 2)
  # Each call saw a bucket size: 1500 rows are one full chunk and 476 in a 512 bucket.
  assert seen_rows == {0: [1], 1: [1], 7: [8], 1500: [1024, 512]}[n]


def test_map_padded_rejects_arrays_of_different_lengths():
  with pytest.raises(ValueError, match='different lengths'):
    batching.map_padded(lambda x, y: x, np.zeros(3), np.zeros(4))


def test_compiled_cache_evicts_the_least_recently_used_first():
  traced = []

  def double(x, *, scale):
    traced.append((x.shape, scale))  # runs once per compile (tracing)
    return x * scale

  cache = batching.CompiledCache(max_programs=2)

  def call(rows, scale=2):
    out = cache('double', double, np.ones((rows, 3), np.float32), scale=scale)
    np.testing.assert_array_equal(out, np.full((rows, 3), scale, np.float32))
    assert len(cache) <= cache.max_programs
    return len(traced)

  assert call(1) == 1 and call(2) == 2  # programs for 1 and 2 rows
  assert call(1) == 2  # a hit: 1 is now the most recent
  assert call(3) == 3 and len(cache) == 2  # evicts 2 (least recently used), keeps 1
  assert call(1) == 3  # still there
  assert call(2) == 4  # compiled again: it had been dropped
  assert call(2, scale=3) == 5  # static options are part of the key
  assert traced[-1] == ((2, 3), 3)
  cache.max_programs = 1
  call(4)
  assert len(cache) == 1
  cache.clear()
  assert len(cache) == 0
