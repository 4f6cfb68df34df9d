"""fastmath against its jnp counterparts, on random and edge-case inputs.

Tolerances are those each function's docstring promises (float32 inputs,
references in float64 where jnp's own float32 result would add its error).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from gesture_jax.kinematics import fastmath

F32 = jnp.float32


def angle_diff(a, b):
  """|a - b| on the circle (+-pi are the same angle)."""
  d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
  return np.minimum(d, np.abs(d - 2 * np.pi))


# ----------------------------------------------------------------- atan2 --


def test_atan2_matches_arctan2_on_random_points_of_any_scale():
  rng = np.random.default_rng(0)
  y, x = rng.normal(size=(2, 20000))
  scale = 10.0**rng.uniform(-6, 6, y.shape)  # the ratio matters, not the size
  y32, x32 = (np.float32(a * scale) for a in (y, x))
  got = fastmath.atan2(jnp.asarray(y32), jnp.asarray(x32))
  assert angle_diff(got, np.arctan2(y32.astype(np.float64), x32.astype(np.float64))).max() < 5e-7
  assert angle_diff(got, jnp.arctan2(y32, x32)).max() < 5e-7


@pytest.mark.parametrize(
    'y, x, want',
    [
        (0.0, 1.0, 0.0),
        (1.0, 0.0, np.pi / 2),
        (0.0, -1.0, np.pi),
        (-1.0, 0.0, -np.pi / 2),
        (1.0, 1.0, np.pi / 4),
        (1.0, -1.0, 3 * np.pi / 4),
        (-1.0, -1.0, -3 * np.pi / 4),
        (-1.0, 1.0, -np.pi / 4),
        (0.0, 0.0, 0.0),  # as jnp.arctan2
        (0.41421356, 1.0, np.pi / 8),
        (1.0, 0.41421356, 3 * np.pi / 8),  # octant edges
        (-0.41421356, -1.0, -7 * np.pi / 8),
        (1e-30, -1.0, np.pi),
        (-1e-30, -1.0, -np.pi),
        (3e38, 1e-38, np.pi / 2),
    ])
def test_atan2_axes_quadrants_and_octant_edges(y, x, want):
  got = float(fastmath.atan2(F32(y), F32(x)))
  assert abs(got - want) < 5e-7
  assert abs(got - float(jnp.arctan2(F32(y), F32(x)))) < 5e-7


def test_atan2_does_not_tell_signed_zeros_apart():
  # jnp.arctan2(-0.0, -1) is -pi; the fast form (documented) gives +pi.
  assert float(fastmath.atan2(F32(-0.0), F32(-1.0))) == pytest.approx(np.pi, abs=1e-6)
  assert float(fastmath.atan2(F32(-0.0), F32(0.0))) == 0.0


def test_atan2_broadcasts_under_jit_and_vmap():
  y = jnp.linspace(-2.0, 2.0, 5)[:, None]
  x = jnp.linspace(-1.0, 3.0, 4)[None, :]
  got = jax.jit(jax.vmap(fastmath.atan2, in_axes=(0, None)))(y, x)
  assert got.shape == (5, 1, 4)
  np.testing.assert_allclose(got[:, 0], jnp.arctan2(y, x), atol=5e-7)


# ---------------------------------------------------------------- arccos --


def test_arccos_matches_on_a_grid_and_next_to_plus_minus_one():
  grid = np.linspace(-1.0, 1.0, 40001, dtype=np.float32)
  ulps = np.float32(1) - np.arange(4000, dtype=np.float32) * np.float32(2**-24)
  for v in (grid, ulps, -ulps):
    got = fastmath.arccos(jnp.asarray(v))
    np.testing.assert_allclose(got, np.arccos(v.astype(np.float64)), atol=1e-6, rtol=0)
    np.testing.assert_allclose(got, jnp.arccos(v), atol=1e-6, rtol=0)


def test_arccos_exact_points_and_clipping():
  v = jnp.asarray([1.0, -1.0, 0.0, 0.5, -0.5, 1.5, -7.0], F32)
  want = [0.0, np.pi, np.pi / 2, np.pi / 3, 2 * np.pi / 3, 0.0, np.pi]  # outside: clipped
  np.testing.assert_allclose(fastmath.arccos(v), want, atol=1e-6)
  assert float(fastmath.arccos(F32(1.0))) == 0.0


# ------------------------------------------------------------- rotations --


def skew(axis, a):
  k = np.zeros((3, 3))
  i, j = [(1, 2), (2, 0), (0, 1)][axis]
  k[j, i], k[i, j] = a, -a  # the generator of a right-handed turn about `axis`
  return k


@pytest.mark.parametrize('axis', [0, 1, 2])
def test_rotation_is_the_matrix_exponential_of_its_generator(axis):
  angles = np.random.default_rng(axis).uniform(-4, 4, 16)
  got = np.asarray(fastmath.rotation(axis, jnp.asarray(angles, F32)))
  want = np.stack([scipy.linalg.expm(skew(axis, a)) for a in angles])  # float64
  np.testing.assert_allclose(got, want, atol=2e-6)
  np.testing.assert_allclose(got @ np.swapaxes(got, -1, -2), np.broadcast_to(np.eye(3), got.shape),
                             atol=1e-6)
  np.testing.assert_allclose(np.linalg.det(got), 1.0, atol=1e-6)


def test_rotation_turns_right_handed():
  quarter = F32(np.pi / 2)
  e = np.eye(3, dtype=np.float32)
  # A quarter turn about z takes x to y, about x takes y to z, about y takes z to x.
  for axis, src, dst in ((2, 0, 1), (0, 1, 2), (1, 2, 0)):
    np.testing.assert_allclose(fastmath.rotation(axis, quarter) @ e[src], e[dst], atol=1e-7)


@pytest.mark.parametrize('axis', [0, 1, 2])
def test_rotate_equals_the_rotation_matrix_times_the_vector(axis):
  rng = np.random.default_rng(10 + axis)
  a = jnp.asarray(rng.uniform(-4, 4, (6, 1)), F32)  # broadcast against v
  v = jnp.asarray(rng.normal(size=(6, 5, 3)), F32)
  got = fastmath.rotate(axis, jnp.cos(a), jnp.sin(a), v)
  want = jnp.einsum('nij,nkj->nki', fastmath.rotation(axis, a[:, 0]), v)
  assert got.shape == (6, 5, 3)
  np.testing.assert_allclose(got, want, atol=1e-6)


# ------------------------------------------------------- matrix products --


def test_matvec_matmul_and_transpose_match_jnp():
  rng = np.random.default_rng(2)
  a = jnp.asarray(rng.normal(size=(4, 1, 2, 3)), F32)
  b = jnp.asarray(rng.normal(size=(5, 3, 4)), F32)  # broadcasts to [4, 5, ...]
  v = jnp.asarray(rng.normal(size=(5, 3)), F32)
  np.testing.assert_allclose(fastmath.matmul(a, b), jnp.matmul(a, b), atol=1e-5)
  np.testing.assert_allclose(fastmath.matvec(a, v), jnp.einsum('...ij,...j->...i', a, v), atol=1e-5)
  np.testing.assert_array_equal(fastmath.transpose(a), jnp.swapaxes(a, -1, -2))
  # Hand-checked 2x2.
  m = jnp.asarray([[1.0, 2.0], [3.0, 4.0]])
  np.testing.assert_array_equal(fastmath.matmul(m, m), [[7.0, 10.0], [15.0, 22.0]])
  np.testing.assert_array_equal(fastmath.matvec(m, jnp.asarray([1.0, -1.0])), [-1.0, -1.0])


def test_solve_2x2_matches_linalg_solve():
  rng = np.random.default_rng(3)
  a = rng.normal(size=(2000, 2, 2))
  a = a[np.linalg.cond(a) < 20][:500]  # well conditioned: float32 is enough
  b = rng.normal(size=(len(a), 2))
  got = fastmath.solve_2x2(jnp.asarray(a, F32), jnp.asarray(b, F32))
  want = jnp.linalg.solve(jnp.asarray(a, F32), jnp.asarray(b, F32)[..., None])[..., 0]
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.einsum('nij,nj->ni', a, np.asarray(got, np.float64)), b, atol=1e-5)
  np.testing.assert_allclose(
      fastmath.solve_2x2(jnp.asarray([[2.0, 1.0], [1.0, 3.0]]), jnp.asarray([3.0, 5.0])),
      [0.8, 1.4], rtol=1e-6)


def test_solve_2x2_stays_finite_on_singular_systems():
  singular = jnp.asarray([[[1.0, 2.0], [2.0, 4.0]], [[0.0, 0.0], [0.0, 0.0]]])
  got = np.asarray(fastmath.solve_2x2(singular, jnp.ones((2, 2))))
  assert np.all(np.isfinite(got))


def test_unit_matches_division_by_the_norm_and_keeps_zero():
  v = jnp.asarray(np.random.default_rng(4).normal(size=(100, 3)), F32)
  np.testing.assert_allclose(fastmath.unit(v), v / jnp.linalg.norm(v, axis=-1, keepdims=True),
                             rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(fastmath.unit(jnp.asarray([3.0, 0.0, -4.0])), [0.6, 0.0, -0.8],
                             rtol=1e-6)
  np.testing.assert_array_equal(fastmath.unit(jnp.zeros(3)), 0.0)


# ------------------------------------------------------ gathers and sorts --


@pytest.mark.parametrize('axis', [0, 1, -1])
def test_take_matches_jnp_take(axis):
  x = jnp.arange(4 * 5 * 6, dtype=F32).reshape(4, 5, 6)
  indices = (3, 0, 0, 2)  # repeats and any order
  np.testing.assert_array_equal(fastmath.take(x, indices, axis),
                                jnp.take(x, jnp.asarray(indices), axis=axis))


def test_smallest_two_and_rank_order_match_stable_argsort():
  rng = np.random.default_rng(1)
  for _ in range(50):
    v = rng.integers(0, 4, 8).astype(np.float32)  # with ties
    np.testing.assert_array_equal(fastmath.smallest_two(jnp.asarray(v)),
                                  np.argsort(v, kind='stable')[:2])
    np.testing.assert_array_equal(fastmath.rank_order(jnp.asarray(v)), np.argsort(v, kind='stable'))
  v = rng.normal(size=(3, 5, 8)).astype(np.float32)
  np.testing.assert_array_equal(fastmath.smallest_two(jnp.asarray(v)), np.argsort(v, -1)[..., :2])
  with_inf = np.array([np.inf, 2.0, np.inf, -1.0], np.float32)
  np.testing.assert_array_equal(fastmath.rank_order(jnp.asarray(with_inf)), [3, 1, 0, 2])
  np.testing.assert_array_equal(fastmath.smallest_two(jnp.asarray(with_inf)), [3, 1])
