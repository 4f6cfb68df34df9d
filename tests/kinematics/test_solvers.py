"""solvers.levenberg_marquardt with box bounds, against SciPy's bounded solvers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from gesture_jax.kinematics import solvers


def _bounded_lm(residual, x0, lo, hi, **kw):
  run = jax.jit(lambda x: solvers.levenberg_marquardt(residual, x, lower=lo, upper=hi,
                                                      max_iterations=200, ftol=1e-10, **kw))
  return run(jnp.asarray(x0, jnp.float32))


def test_bounded_linear_least_squares_matches_scipy():
  """min |A x - b|^2 in a box whose unconstrained minimum is outside it: the
  solution sits on some bounds (projected Newton must hold them there and
  solve for the rest), as scipy.optimize.lsq_linear finds."""
  rng = np.random.default_rng(0)
  for trial in range(4):
    a = rng.normal(size=(12, 5))
    b = rng.normal(size=12) * 3.0
    lo, hi = -0.3 * np.ones(5), np.array([0.2, 0.5, 1.0, 0.1, 0.3])
    want = scipy.optimize.lsq_linear(a, b, bounds=(lo, hi), tol=1e-12).x
    free = np.linalg.lstsq(a, b, rcond=None)[0]
    assert np.any((free < lo) | (free > hi)), 'the test needs active bounds'
    a32, b32 = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    res = _bounded_lm(lambda x: a32 @ x - b32, np.zeros(5), jnp.asarray(lo, jnp.float32),
                      jnp.asarray(hi, jnp.float32))
    x = np.asarray(res.x)
    assert np.all(x >= lo.astype(np.float32)) and np.all(x <= hi.astype(np.float32)), trial
    # The same bounds active, exactly; the rest as close as a float32 cost
    # tells (the cost is flat to float32 precision within ~1e-3 of it).
    on_lo, on_hi = np.isclose(want, lo, atol=1e-7), np.isclose(want, hi, atol=1e-7)
    assert on_lo.any() or on_hi.any()
    np.testing.assert_array_equal(x[on_lo], lo[on_lo].astype(np.float32))
    np.testing.assert_array_equal(x[on_hi], hi[on_hi].astype(np.float32))
    np.testing.assert_allclose(x, want, atol=2e-3, err_msg=f'trial {trial}')
    np.testing.assert_allclose(float(res.cost), 0.5 * np.sum((a @ want - b)**2), rtol=1e-5)
    assert bool(res.converged)


def test_bounded_nonlinear_matches_scipy_trf():
  """A Rosenbrock-like residual with the minimum (1, 1) cut off by the box."""

  def residual(x):
    return jnp.stack([10.0 * (x[1] - x[0]**2), 1.0 - x[0], 0.5 * (x[2] - 2.0)])

  def residual_np(x):
    return np.array([10.0 * (x[1] - x[0]**2), 1.0 - x[0], 0.5 * (x[2] - 2.0)])

  lo, hi = np.array([-2.0, -1.0, -1.0]), np.array([0.8, 2.0, 1.5])
  want = scipy.optimize.least_squares(residual_np, np.zeros(3), bounds=(lo, hi), method='trf',
                                      xtol=1e-12, ftol=1e-12, gtol=1e-12).x
  res = _bounded_lm(residual, np.array([-1.5, 1.5, 0.0]), jnp.asarray(lo, jnp.float32),
                    jnp.asarray(hi, jnp.float32))
  np.testing.assert_allclose(np.asarray(res.x), want, atol=1e-4)
  assert float(res.x[0]) == pytest.approx(0.8) and float(res.x[2]) == pytest.approx(1.5)


def test_bounds_clip_the_start_and_unbounded_is_unchanged():
  a = jnp.asarray(np.random.default_rng(1).normal(size=(6, 3)), jnp.float32)
  b = jnp.ones(6, jnp.float32)
  fn = lambda x: a @ x - b  # noqa: E731
  inf = jnp.full(3, jnp.inf, jnp.float32)
  free = jax.jit(lambda x: solvers.levenberg_marquardt(fn, x, max_iterations=200, ftol=1e-10))(
      jnp.full(3, 5.0))
  wide = _bounded_lm(fn, np.full(3, 5.0), -inf, inf)  # infinite bounds = none
  np.testing.assert_allclose(np.asarray(wide.x), np.asarray(free.x), atol=1e-5)
  # A start outside the box is moved into it before the first step.
  res = jax.jit(lambda x: solvers.levenberg_marquardt(fn, x, lower=jnp.zeros(3), upper=jnp.ones(3),
                                                      max_iterations=0))(jnp.full(3, 7.0))
  np.testing.assert_array_equal(np.asarray(res.x), np.ones(3))
