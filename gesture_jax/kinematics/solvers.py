"""Small nonlinear least-squares solvers for one problem at a time.

Both take a residual function `r(x) -> [M]` of parameters `x [P]` and
minimize cost(x) = 0.5 * sum(r(x)**2); batch them with `jax.vmap`
(Levenberg-Marquardt) or `jax.lax.map` (BFGS, see `bfgs`).

    >>> from gesture_jax.kinematics import solvers
    >>> result = solvers.levenberg_marquardt(residual_fn, x0, max_iterations=50)
    >>> result.x, result.cost, result.iterations, result.converged

`levenberg_marquardt` is Gauss-Newton with adaptive damping (Nielsen's
update, Madsen, Nielsen & Tingleff, "Methods for non-linear least squares
problems", 2004, alg. 3.16), optionally within box bounds (projected
Newton steps); the Jacobian comes from forward-mode autodiff (P is small)
or from the caller. The loop is a
`lax.while_loop` with a fixed iteration budget, so it traces once and vmaps
(under vmap every problem runs until the slowest stops; finished ones keep
their state).

`bfgs` wraps `jax.scipy.optimize.minimize(method='BFGS')` on the same cost.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.optimize  # noqa: F401  (jax.scipy.optimize is not imported by jax)


class SolverResult(NamedTuple):
  """Outcome of one solve.

  Attributes:
    x: [P] final parameters.
    cost: [] 0.5 * sum(r(x)**2) at x.
    iterations: [] int32, iterations used (Jacobian evaluations for LM,
      BFGS iterations for BFGS).
    converged: [] bool, a tolerance was met before the iteration budget.
  """
  x: jnp.ndarray
  cost: jnp.ndarray
  iterations: jnp.ndarray
  converged: jnp.ndarray


def _value_and_jacobian(fn, x):
  """(r(x) [M], J [M, P]) by forward mode: one batched jvp, P tangents."""
  eye = jnp.eye(x.shape[-1], dtype=x.dtype)
  r, jac = jax.vmap(lambda v: jax.jvp(fn, (x,), (v,)), out_axes=(None, 1))(eye)
  return r, jac


def _normal_equations(jac, r):
  """J^T J [P, P] and J^T r [P], from one transposed J (XLA:CPU fuses J's
  whole computation into each transposed copy: one copy, not two, measured
  ~10 % less time per LM iteration of the pose fit)."""
  jt = jnp.swapaxes(jac, -1, -2)
  return jt @ jac, jt @ r


class _LMState(NamedTuple):
  x: jnp.ndarray
  jtj: jnp.ndarray
  g: jnp.ndarray
  cost: jnp.ndarray
  damping: jnp.ndarray
  nu: jnp.ndarray
  iteration: jnp.ndarray
  done: jnp.ndarray
  converged: jnp.ndarray


def levenberg_marquardt(residual_fn: Callable, x0, *, max_iterations=50, ftol: float = 1e-4,
                        xtol: float = 1e-6, gtol: float = 1e-12, atol: float = 0.0,
                        initial_damping: float = 1e-2, scaling: str = 'levenberg',
                        max_step: float | None = None, lower=None, upper=None,
                        value_and_jacobian: Callable | None = None) -> SolverResult:
  """Minimizes 0.5 ||r(x)||^2 by Levenberg-Marquardt.

  Args:
    residual_fn: x [P] -> r [M], differentiable (forward mode).
    x0: [P] start.
    max_iterations: budget of iterations (each: one solve of the damped
      normal equations and one residual + Jacobian evaluation); may be traced.
    ftol: stop when an accepted step lowers the cost by less than
      ftol * cost (relative) -- "no more progress".
    xtol: stop when the step is shorter than xtol * (|x| + xtol).
    gtol: stop when max |J^T r| <= gtol (a stationary point).
    atol: stop when the cost is <= atol (an exact fit; 0 = never).
    initial_damping: tau of Nielsen's initial damping tau * max diag(J^T J).
    scaling: 'levenberg' damps every parameter alike (mu I; best here: the
      parameters share units, and the problem has near-null directions,
      e.g. an upper arm's own rotation while the elbow is straight, that
      Marquardt's diag(J^T J) barely damps, so its first steps overshoot) or
      'marquardt' (mu diag(J^T J)).
    max_step: optional cap on max |step| (a crude trust region: keeps
      periodic parametrizations from jumping across periods).
    lower, upper: optional box bounds [P] (or scalars; +-inf for none). The
      start is clipped into the box, and each step is a projected Newton
      step (Bertsekas, "Projected Newton methods for optimization problems
      with simple constraints", 1982): parameters on a bound whose gradient
      points out of the box are held there, the damped system is solved
      for the rest, and the step is clipped to the box. Results lie in the
      box exactly.
    value_and_jacobian: optional x -> (r [M], J [M, P]) (an analytic
      Jacobian); default forward-mode autodiff of `residual_fn`.

  Returns:
    SolverResult; `converged` is False only when the budget ran out.
  """
  x0 = jnp.asarray(x0)
  if value_and_jacobian is None:
    value_and_jacobian = functools.partial(_value_and_jacobian, residual_fn)
  if scaling not in ('levenberg', 'marquardt'):
    raise ValueError(f"scaling must be 'levenberg' or 'marquardt', got {scaling!r}")

  def evaluate(x):
    # The normal equations' J^T J and J^T r are all the loop needs of J.
    r, jac = value_and_jacobian(x)
    return (r,) + _normal_equations(jac, r)

  bounded = lower is not None or upper is not None
  if bounded:
    lo = jnp.broadcast_to(-jnp.inf if lower is None else jnp.asarray(lower, x0.dtype), x0.shape)
    hi = jnp.broadcast_to(jnp.inf if upper is None else jnp.asarray(upper, x0.dtype), x0.shape)
    x0 = jnp.clip(x0, lo, hi)
  r0, jtj0, g0 = evaluate(x0)
  cost0 = 0.5 * jnp.sum(r0 * r0)
  damping0 = initial_damping * jnp.maximum(jnp.max(jnp.diag(jtj0)), 1e-12)
  grad_small = (jnp.max(jnp.abs(g0)) <= gtol) | (cost0 <= atol)
  state = _LMState(x=x0, jtj=jtj0, g=g0, cost=cost0, damping=damping0,
                   nu=jnp.asarray(2.0, x0.dtype), iteration=jnp.asarray(0, jnp.int32),
                   done=grad_small, converged=grad_small)

  def cond(s):
    return (~s.done) & (s.iteration < max_iterations)

  def body(s):
    jtj, g = s.jtj, s.g
    diag = jnp.diag(jtj)
    if scaling == 'marquardt':
      # Marquardt's diag(J^T J) with a floor, so that parameters the data
      # does not see still get damped and the system stays regular.
      scale = jnp.maximum(diag, 1e-6 * jnp.maximum(jnp.max(diag), 1e-12))
    else:
      scale = jnp.ones_like(diag)
    a = jtj + s.damping * jnp.diag(scale)
    if bounded:
      # Projected Newton (Bertsekas 1982): a parameter on its bound whose
      # gradient pushes outwards is held there (its row and column of the
      # system become the identity's); the rest of the step is clipped.
      held = ((s.x <= lo) & (g > 0)) | ((s.x >= hi) & (g < 0))
      free = ~held
      a = jnp.where(free[:, None] & free[None, :], a, jnp.diag(held.astype(a.dtype)))
      g_solve = jnp.where(held, 0.0, g)
    else:
      g_solve = g
    step = -jax.scipy.linalg.solve(a, g_solve, assume_a='pos')
    step = jnp.where(jnp.all(jnp.isfinite(step)), step, jnp.zeros_like(step))
    if max_step is not None:
      step = step * jnp.minimum(1.0, max_step / jnp.maximum(jnp.max(jnp.abs(step)), 1e-30))
    x_new = s.x + step
    if bounded:
      x_new = jnp.clip(x_new, lo, hi)
      step = x_new - s.x
    r_new, jtj_new, g_new = evaluate(x_new)
    cost_new = 0.5 * jnp.sum(r_new * r_new)
    cost_new = jnp.where(jnp.isfinite(cost_new), cost_new, jnp.inf)
    # Gain ratio: actual / predicted decrease of the Gauss-Newton model.
    predicted = -jnp.dot(step, g) - 0.5 * jnp.dot(step, jtj @ step)
    actual = s.cost - cost_new
    rho = actual / jnp.maximum(predicted, 1e-30)
    accept = (actual > 0) & (predicted > 0)
    damping = jnp.where(accept, s.damping * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0)**3),
                        s.damping * s.nu)
    nu = jnp.where(accept, 2.0, 2.0 * s.nu)
    small_step = jnp.linalg.norm(step) <= xtol * (jnp.linalg.norm(s.x) + xtol)
    no_progress = accept & (actual <= ftol * s.cost)
    x = jnp.where(accept, x_new, s.x)
    jtj = jnp.where(accept, jtj_new, s.jtj)
    g = jnp.where(accept, g_new, s.g)
    cost = jnp.where(accept, cost_new, s.cost)
    grad_small = (jnp.max(jnp.abs(g)) <= gtol) | (cost <= atol)
    stop = small_step | no_progress | grad_small | (damping > 1e16)
    return _LMState(x=x, jtj=jtj, g=g, cost=cost, damping=damping, nu=nu, iteration=s.iteration + 1,
                    done=stop, converged=stop)

  state = jax.lax.while_loop(cond, body, state)
  return SolverResult(x=state.x, cost=state.cost, iterations=state.iteration,
                      converged=state.converged)


def bfgs(residual_fn: Callable, x0, *, max_iterations=100, gtol: float = 1e-6,
         value_and_jacobian: Callable | None = None) -> SolverResult:
  """Minimizes 0.5 ||r(x)||^2 with `jax.scipy.optimize.minimize` (BFGS).

  Batch it with `jax.lax.map`, not vmap: under vmap every problem keeps
  iterating (line searches included) until the slowest one converges, which
  measured ~10x slower than mapping.

  Args:
    residual_fn: x [P] -> r [M]; scale r to order 1e-3..1 (e.g. pixels /
      focal length), or the line search misjudges the curvature.
    x0: [P] start.
    max_iterations: BFGS iteration budget (may be traced).
    gtol: gradient-norm tolerance.
    value_and_jacobian: optional x -> (r, J); then the gradient J^T r comes
      from it (a custom VJP) instead of reverse-mode autodiff, which keeps
      the compiled line search small.

  Returns:
    SolverResult (`iterations` = BFGS iterations).
  """
  if value_and_jacobian is None:

    def cost(x):
      r = residual_fn(x)
      return 0.5 * jnp.sum(r * r)
  else:

    @jax.custom_vjp
    def cost(x):
      r = residual_fn(x)
      return 0.5 * jnp.sum(r * r)

    def cost_fwd(x):
      r, jac = value_and_jacobian(x)
      return 0.5 * jnp.sum(r * r), jac.T @ r

    def cost_bwd(grad, ct):
      return (ct * grad,)

    cost.defvjp(cost_fwd, cost_bwd)

  res = jax.scipy.optimize.minimize(cost, jnp.asarray(x0), method='BFGS', tol=gtol,
                                    options={'maxiter': max_iterations})
  x = jnp.where(jnp.all(jnp.isfinite(res.x)), res.x, x0)
  c = cost(x)
  return SolverResult(x=x, cost=c, iterations=res.nit.astype(jnp.int32),
                      converged=res.success & jnp.isfinite(c))
