"""Small-array math for the pose fit's inner loops, cheaper than the jnp forms on CPU.

    >>> from gesture_jax.kinematics import fastmath
    >>> fastmath.atan2(y, x)                      # jnp.arctan2 to within 5e-7 rad
    >>> fastmath.matmul(fastmath.rotation(2, yaw), fastmath.rotation(0, lean))  # [..., 3, 3]
    >>> fastmath.solve_2x2(a, b)                  # jnp.linalg.solve for [..., 2, 2]
    >>> fastmath.smallest_two(costs)              # argsort(costs)[..., :2] without a sort

The closed-form starts and the objective run, vmapped, on arrays of a few
elements per frame. There XLA:CPU's transcendental functions (17-25 ns per
element for arctan2 / arcsin / arccos against ~1 ns for a multiply), batched
dot calls, gathers and sorts cost far more than the arithmetic they do; the
functions here do the same work with adds, multiplies and selects that fuse
with their neighbours. Each is tested against its jnp counterpart
(tests/kinematics/test_fastmath.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_TAN_PI_8 = 0.41421356237309503


def atan2(y, x):
  """arctan2(y, x) to within 5e-7 rad from adds, multiplies and one division.

  The Cephes atanf polynomial on [0, tan(pi/8)] after octant reduction.
  atan2(0, 0) = 0; signed zeros are not told apart (+-pi for y = -0.0 and
  x < 0 comes out as +pi).

  Args:
    y, x: arrays of any broadcastable shapes.

  Returns:
    The angle in [-pi, pi], of the broadcast shape.
  """
  ax, ay = jnp.abs(x), jnp.abs(y)
  hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
  a = lo / jnp.where(hi > 0, hi, 1.0)  # [0, 1]
  big = a > _TAN_PI_8
  z = jnp.where(big, (a - 1.0) / (a + 1.0), a)
  z2 = z * z
  r = (((
      (8.05374449538e-2 * z2 - 1.38776856032e-1) * z2 + 1.99777106478e-1) * z2 - 3.33329491539e-1) *
       z2 * z + z)
  r = jnp.where(big, r + 0.25 * jnp.pi, r)
  r = jnp.where(ay > ax, 0.5 * jnp.pi - r, r)
  r = jnp.where(x < 0, jnp.pi - r, r)
  return jnp.where(y < 0, -r, r)


def arccos(v):
  """arccos of v clipped to [-1, 1], through `atan2` (to within 1e-6 rad)."""
  v = jnp.clip(v, -1.0, 1.0)
  return atan2(jnp.sqrt(jnp.maximum(1.0 - v * v, 0.0)), v)


def rotation(axis: int, a):
  """[..., 3, 3] rotations by angles a [...] (radians, right-handed) about axis 0, 1 or 2."""
  c, s = jnp.cos(a), jnp.sin(a)
  o, z = jnp.ones_like(a), jnp.zeros_like(a)
  rows = {
      0: ((o, z, z), (z, c, -s), (z, s, c)), 1: ((c, z, s), (z, o, z), (-s, z, c)),
      2: ((c, -s, z), (s, c, z), (z, z, o))
  }[axis]
  return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def rotate(axis: int, c, s, v):
  """`rotation(axis, a) @ v` given c = cos a and s = sin a, without trigonometry.

  Args:
    axis: 0, 1 or 2.
    c, s: [...] cosine and sine, broadcast against v's leading shape.
    v: [..., 3] vectors.

  Returns:
    [..., 3] rotated vectors (the broadcast leading shape).
  """
  shape = jnp.broadcast_shapes(c.shape, v.shape[:-1])
  x, y, z = (jnp.broadcast_to(v[..., i], shape) for i in range(3))
  if axis == 0:
    out = (x, c * y - s * z, s * y + c * z)
  elif axis == 1:
    out = (c * x + s * z, y, -s * x + c * z)
  else:
    out = (c * x - s * y, s * x + c * y, z)
  return jnp.stack(out, axis=-1)


def transpose(m):
  """Matrices [..., N, M] -> [..., M, N]."""
  return jnp.swapaxes(m, -1, -2)


def matvec(m, v):
  """m @ v for matrices [..., N, M] and vectors [..., M] (broadcast), as a broadcast sum."""
  return jnp.sum(m * v[..., None, :], axis=-1)


def matmul(a, b):
  """a @ b for [..., N, K] and [..., K, M] matrices as broadcast sums (elementwise
  work that fuses with its neighbours, instead of batched dot calls under vmap)."""
  return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def solve_2x2(a, b):
  """x with a x = b for a [..., 2, 2] and b [..., 2] (Cramer's rule).

  A determinant below 1e-12 in magnitude is replaced by 1e-12: a singular
  system gives a large but finite x, never NaN or inf.
  """
  det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
  det = jnp.where(jnp.abs(det) > 1e-12, det, 1e-12)
  return jnp.stack([
      a[..., 1, 1] * b[..., 0] - a[..., 0, 1] * b[..., 1],
      a[..., 0, 0] * b[..., 1] - a[..., 1, 0] * b[..., 0]
  ], axis=-1) / det[..., None]


def unit(v):
  """v [..., N] scaled to unit length (a zero vector stays zero)."""
  return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True) + 1e-12)


def take(x, indices, axis: int = 0):
  """x at static `indices` along `axis` (jnp.take), as slices + stack.

  Inside the vmapped solver loop this is much cheaper on CPU than a gather
  (and, measured, than slicing runs of consecutive indices at once).
  """
  axis = axis % x.ndim
  return jnp.stack([jax.lax.index_in_dim(x, i, axis, keepdims=False) for i in indices], axis=axis)


def smallest_two(values):
  """Indices [..., 2] of the two smallest of values [..., N] (first on ties).

  Equal to `jnp.argsort(values, stable=True)[..., :2]`, from two argmins: a
  sort of a few values per frame costs microseconds under vmap on CPU, an
  argmin tens of nanoseconds.
  """
  first = jnp.argmin(values, axis=-1)
  n = values.shape[-1]
  masked = jnp.where(jnp.arange(n) == first[..., None], jnp.inf, values)
  return jnp.stack([first, jnp.argmin(masked, axis=-1)], axis=-1)


def rank_order(values):
  """Stable argsort of a short vector [N] by counting: order[k] = index of the
  k-th smallest (no sort: see `smallest_two`)."""
  n = values.shape[-1]
  i = jnp.arange(n)
  before = (values[None, :] < values[:, None]) | ((values[None, :] == values[:, None]) &
                                                  (i[None, :] < i[:, None]))
  rank = jnp.sum(before, axis=-1)  # rank of each value
  return jnp.argmax(rank[None, :] == i[:, None], axis=-1)
