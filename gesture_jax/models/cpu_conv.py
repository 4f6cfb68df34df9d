"""Convolutions tuned for XLA:CPU: im2col matmuls with custom gradients, bf16 on AMX.

On XLA:CPU the train step of the static-gesture CNNs is mostly convolution
gradients (measured on a 2-core AMX Xeon, benchmarks/static_train_step.py),
and XLA's own CPU convolutions are slow there: the weight gradient especially,
and a bf16 convolution is its float32 one plus casts. `conv2d` computes the
same values as ``lax.conv_general_dilated`` (float32: to rounding) another way:

- 1x1 stride-1 convolutions are matmuls, in bf16 through `matmul_bf16`;
- k x k convolutions are im2col + one matmul (`conv_im2col`) whose custom
  gradient is a matmul for the weights and, for small bf16 patch matrices,
  for the inputs too; float32 convolutions with few input channels stay on
  XLA's convolution.

Every bf16 x bf16 -> float32 dot is laid out so that XLA:CPU runs it on
YNNPACK's AMX path (see `_materialize`). `gesture_jax.models.layers.conv2d` picks
this module on the CPU backend and XLA's convolution elsewhere.

    >>> y = conv2d(x, kernel, (2, 2), 'VALID', jnp.bfloat16)  # x [N, H, W, C], kernel HWIO
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp

Dtype = Any


def _materialize(t: jax.Array) -> jax.Array:
  """t, forced into a fresh row-major buffer.

  XLA:CPU runs a bf16 x bf16 -> f32 dot on its YNNPACK (AMX) path only when
  both operands are row-major [M, K] @ [K, N]. A transposed operand is
  otherwise folded into the dot's dimension numbers or layouts, and the dot
  is silently upcast to f32 (3-5x slower) or fails at run time ("Unsupported
  element type for DotThunk"). Flattening behind an optimization barrier
  makes the transpose a real copy.
  """
  return jax.lax.optimization_barrier(t.reshape(-1)).reshape(t.shape)


@jax.custom_vjp
def matmul_bf16(a: jax.Array, b: jax.Array) -> jax.Array:
  """[M, K] @ [K, N] in bf16 with float32 accumulation and output.

  The backward pass uses the same canonical dot form (see `_materialize`).
  """
  return jnp.dot(a.astype(jnp.bfloat16), b.astype(jnp.bfloat16), preferred_element_type=jnp.float32)


def _matmul_bf16_fwd(a, b):
  return matmul_bf16(a, b), (a, b)


def _matmul_bf16_bwd(res, g):
  a_in, b_in = res
  a, b = a_in.astype(jnp.bfloat16), b_in.astype(jnp.bfloat16)
  g = g.astype(jnp.bfloat16)
  da = jnp.dot(g, _materialize(b.T), preferred_element_type=jnp.float32)
  # Transpose whichever of a [M, K] or g [M, N] is smaller.
  if a.shape[1] > g.shape[1]:
    db = _materialize(jnp.dot(_materialize(g.T), a, preferred_element_type=jnp.float32)).T
  else:
    db = jnp.dot(_materialize(a.T), g, preferred_element_type=jnp.float32)
  return da.astype(a_in.dtype), db.astype(b_in.dtype)


matmul_bf16.defvjp(_matmul_bf16_fwd, _matmul_bf16_bwd)


def _same_pads(size: int, k: int, s: int) -> tuple[int, int]:
  """TF/Keras 'SAME' padding (the extra pixel goes after)."""
  out = -(-size // s)
  total = max((out - 1) * s + k - size, 0)
  return total // 2, total - total // 2


def im2col(x: jax.Array, kernel_size: Sequence[int], strides: Sequence[int],
           padding: str) -> jax.Array:
  """Convolution patches: x [N, H, W, C] -> [N, H', W', kh * kw * C].

  The last axis is ordered (kh, kw, C), matching an HWIO kernel reshaped to
  [kh * kw * C, C_out]. Built in two stages (kw shifts, then kh shifts) that
  each stack on a non-minor axis: XLA:CPU fuses those into fast copy loops,
  whereas one concatenate over the minor axis (or over > 8 operands) runs
  unfused, in f32, ~10x slower.
  """
  kh, kw = kernel_size
  sh, sw = strides
  if padding == 'SAME':
    x = jnp.pad(x, ((0, 0), _same_pads(x.shape[1], kh, sh), _same_pads(x.shape[2], kw, sw), (0, 0)))
  n, c = x.shape[0], x.shape[-1]
  ho = (x.shape[1] - kh) // sh + 1
  wo = (x.shape[2] - kw) // sw + 1
  rows = jnp.stack([x[:, :, j:j + (wo - 1) * sw + 1:sw, :] for j in range(kw)], axis=-2)
  patches = jnp.stack([rows[:, i:i + (ho - 1) * sh + 1:sh] for i in range(kh)], axis=-3)
  return patches.reshape(n, ho, wo, kh * kw * c)


def _lax_conv(x, kernel, strides, padding):
  return jax.lax.conv_general_dilated(x, kernel, window_strides=tuple(strides), padding=padding,
                                      dimension_numbers=('NHWC', 'HWIO', 'NHWC'))


def _im2col_matmul(x, kernel, strides, padding, dtype):
  """(y [N, H', W', C_out] float32, patches [M, K]) of the im2col convolution."""
  kh, kw, cin, cout = kernel.shape
  x = x.astype(dtype)
  if x.dtype == jnp.bfloat16:  # XLA:CPU would move bf16 through f32 copies.
    bits = im2col(jax.lax.bitcast_convert_type(x, jnp.uint16), (kh, kw), strides, padding)
    patches = jax.lax.bitcast_convert_type(bits, jnp.bfloat16)
  else:
    patches = im2col(x, (kh, kw), strides, padding)
  n, ho, wo, k = patches.shape
  patches = patches.reshape(n * ho * wo, k)
  y = jnp.dot(patches, kernel.astype(dtype).reshape(k, cout), preferred_element_type=jnp.float32)
  return y.reshape(n, ho, wo, cout), patches


# bf16 input gradients of convolutions whose patch matrix has at most this many
# elements go through a matmul + col2im: 1.5-2.5x faster per layer on the
# Inception 17x17 / 8x8 grids and for strided convolutions; in the whole
# 224x224 train step 7M (all but the stem) beat 2.5M by ~7% and 0 by ~17%.
# The stem's [95k, 288] patch gradients would cost more memory than they save.
MATMUL_DGRAD_MAX_ELEMENTS = 7_000_000


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def conv_im2col(x: jax.Array, kernel: jax.Array, strides: tuple[int, int], padding: str,
                dtype: Dtype) -> jax.Array:
  """k x k convolution as im2col + one matmul, with a matmul weight gradient.

  Forward: patches [M, kh*kw*C_in] @ kernel [kh*kw*C_in, C_out] in `dtype`
  (float32 accumulation). Backward: the input gradient is XLA's transposed
  convolution (no [M, kh*kw*C_in] intermediate) or, for small bf16 patch
  matrices, g @ W^T + col2im; the weight gradient is one matmul
  g^T @ patches, with the patches saved from the forward. On XLA:CPU
  both matmuls run on YNNPACK (AMX for bf16), which makes this 1.3-4x
  faster per layer than ``lax.conv_general_dilated`` and its gradients
  (the weight gradient especially; XLA's bf16 convolution is its float32
  one plus casts).

  Args:
    x: [N, H, W, C_in].
    kernel: [kh, kw, C_in, C_out].
    strides: (sh, sw).
    padding: 'SAME' or 'VALID'.
    dtype: compute dtype (jnp.float32 or jnp.bfloat16).

  Returns:
    [N, H', W', C_out] float32.
  """
  return _im2col_matmul(x, kernel, strides, padding, dtype)[0]


def _conv_im2col_fwd(x, kernel, strides, padding, dtype):
  y, patches = _im2col_matmul(x, kernel, strides, padding, dtype)
  # x's shape and dtype travel as an empty array: residuals must be JAX values
  # (a ShapeDtypeStruct fails in grad-of-jit, where residuals leave the jaxpr).
  return y, (patches, kernel, jnp.zeros((0, *x.shape), x.dtype))


def _conv_im2col_bwd(strides, padding, dtype, res, g):
  patches, kernel_in, x_like = res
  x_aval = jax.ShapeDtypeStruct(x_like.shape[1:], x_like.dtype)
  kh, kw, cin, cout = kernel_in.shape
  kernel = kernel_in.astype(dtype)
  g = g.astype(dtype)
  g2 = g.reshape(-1, cout)
  if dtype == jnp.bfloat16 and patches.size <= MATMUL_DGRAD_MAX_ELEMENTS:
    # Small grids: d(patches) = g @ W^T on AMX, then col2im (the transpose of
    # im2col: shifted adds). XLA's transposed convolution is slow here, and
    # for strides it convolves a zero-dilated gradient.
    d_patches = jnp.dot(g2, _materialize(kernel.reshape(-1, cout).T),
                        preferred_element_type=jnp.float32)
    col2im = jax.linear_transpose(lambda x_: im2col(x_, (kh, kw), strides, padding),
                                  jax.ShapeDtypeStruct(x_aval.shape, jnp.float32))
    dx = col2im(d_patches.reshape(g.shape[:3] + (-1,)))[0]
  else:
    # The convolution is linear in x: its transpose needs only the kernel.
    conv_t = jax.linear_transpose(lambda x_: _lax_conv(x_, kernel, strides, padding),
                                  jax.ShapeDtypeStruct(x_aval.shape, dtype))
    dx = conv_t(g)[0]
  if g2.dtype == jnp.bfloat16:
    # dW^T = g^T @ patches: [C_out, M] @ [M, K], both row-major (see _materialize).
    dw_t = jnp.dot(_materialize(g2.T), patches, preferred_element_type=jnp.float32)
    dw = _materialize(dw_t).T
  else:  # float32 dots take transposed operands at full speed.
    dw = jnp.dot(patches.T, g2, preferred_element_type=jnp.float32)
  dw = dw.reshape(kh, kw, cin, cout)
  return dx.astype(x_aval.dtype), dw.astype(kernel_in.dtype)


conv_im2col.defvjp(_conv_im2col_fwd, _conv_im2col_bwd)

# float32 convolutions with fewer input channels stay on XLA's convolution:
# their patch matrices are narrow and the matmul gains little (measured).
MIN_IM2COL_CHANNELS_F32 = 32


def conv2d(x: jax.Array, kernel: jax.Array, strides: Sequence[int] = (1, 1), padding: str = 'SAME',
           dtype: Dtype = jnp.float32) -> jax.Array:
  """NHWC convolution with an HWIO kernel, computed in `dtype`.

  Same result as ``lax.conv_general_dilated`` (Keras 'same'/'valid'
  padding, float32 accumulation), implemented for speed on XLA:CPU:
  - 1x1 stride-1: a matmul (XLA's 1x1 convolution gradient is ~5x slower),
    for bf16 through `matmul_bf16` (AMX);
  - k x k: `conv_im2col` (bf16 always; float32 from
    MIN_IM2COL_CHANNELS_F32 input channels), else ``lax.conv_general_dilated``.

  Args:
    x: [N, H, W, C_in].
    kernel: [kh, kw, C_in, C_out] (float32 parameters; cast to `dtype`).
    strides: (sh, sw).
    padding: 'SAME' or 'VALID'.
    dtype: compute dtype (jnp.float32 or jnp.bfloat16).

  Returns:
    [N, H', W', C_out] float32 (the accumulator; BatchNorm statistics want it).
  """
  kh, kw, cin, cout = kernel.shape
  strides = tuple(strides)
  is_bf16 = jnp.dtype(dtype) == jnp.bfloat16
  if (kh, kw) == (1, 1) and strides == (1, 1):
    n, h, w, _ = x.shape
    a, b = x.reshape(n * h * w, cin), kernel.reshape(cin, cout)
    y = matmul_bf16(a, b) if is_bf16 else jnp.dot(a.astype(dtype), b.astype(dtype))
    return y.reshape(n, h, w, cout).astype(jnp.float32)
  if is_bf16 or cin >= MIN_IM2COL_CHANNELS_F32:
    return conv_im2col(x, kernel, strides, padding, jnp.dtype(dtype))
  return _lax_conv(x.astype(dtype), kernel.astype(dtype), strides, padding).astype(jnp.float32)
