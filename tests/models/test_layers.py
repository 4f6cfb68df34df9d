"""The two convolution paths: CPU-tuned im2col matmuls vs XLA's convolution, and the dispatch.

Each case is a (kernel, stride, padding, input channels) combination that
Inception V3 or SmallCNN uses, in float32 and bfloat16 (bf16 inputs with
float32 parameters, as in the models). Both paths are called explicitly, so
the comparison runs on any backend.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.models import cpu_conv, layers

# (kernel_size, strides, padding, C_in): where the models use them.
CONV_CASES = {
    '1x1 same (fused 1x1 units)': ((1, 1), (1, 1), 'SAME', 40),
    '1x1 valid (stem conv_3b_1x1)': ((1, 1), (1, 1), 'VALID', 40),
    '3x3/2 valid, 3 channels (stem conv_1a_3x3)': ((3, 3), (2, 2), 'VALID', 3),
    '3x3/2 valid (mixed3, mixed8 reductions)': ((3, 3), (2, 2), 'VALID', 40),
    '3x3 valid (stem conv_2a, conv_4a)': ((3, 3), (1, 1), 'VALID', 32),
    '3x3 same, 12 channels (SmallCNN after space-to-depth)': ((3, 3), (1, 1), 'SAME', 12),
    '3x3 same (branch3x3dbl, SmallCNN)': ((3, 3), (1, 1), 'SAME', 40),
    '5x5 same (mixed0-2 branch5x5_2)': ((5, 5), (1, 1), 'SAME', 16),
    '1x7 same (mixed4-8)': ((1, 7), (1, 1), 'SAME', 32),
    '7x1 same (mixed4-8)': ((7, 1), (1, 1), 'SAME', 32),
    '1x3 same (mixed9-10)': ((1, 3), (1, 1), 'SAME', 32),
    '3x1 same (mixed9-10)': ((3, 1), (1, 1), 'SAME', 32),
}

# (output, gradients): the largest |difference| relative to the largest
# |reference value| (measured: float32 <= 3.1e-7 everywhere, bf16 outputs
# <= 2.3e-7, bf16 gradients <= 7e-3). float32: the two paths sum the same
# products in another order. bf16 outputs: both multiply bf16 operands (exact
# in float32) and accumulate in float32. bf16 gradients: the CPU path rounds
# the cotangent to bf16 before its matmuls and XLA rounds the kernel gradient
# to bf16, a few bf16 ulps (2**-8 = 0.4%) apart.
TOLERANCE = {jnp.float32: (1e-6, 1e-6), jnp.bfloat16: (1e-6, 1.5e-2)}


def _both_paths(kernel_size, strides, padding, cin, dtype, seed=0):
  """[(y, dx, dkernel)] of cpu_conv.conv2d and layers.xla_conv2d, same inputs and cotangent."""
  rng = np.random.default_rng(seed)
  x = jnp.asarray(rng.normal(size=(2, 9, 9, cin)), dtype)  # odd size: uneven SAME pads
  kernel = jnp.asarray(rng.normal(size=(*kernel_size, cin, 8)) / np.sqrt(cin), jnp.float32)
  results = []
  for conv in (cpu_conv.conv2d, layers.xla_conv2d):
    fn = jax.jit(lambda x, k, conv=conv: conv(x, k, strides, padding, dtype))
    y, vjp = jax.vjp(fn, x, kernel)
    cotangent = jnp.asarray(np.random.default_rng(seed + 1).normal(size=y.shape), y.dtype)
    results.append((y, *vjp(cotangent)))
  return results, (x, kernel)


def _assert_close(actual, reference, tol, what):
  actual, reference = np.asarray(actual, np.float32), np.asarray(reference, np.float32)
  scale = float(np.abs(reference).max())
  assert scale > 0.1, what  # never a comparison of zeros
  err = float(np.abs(actual - reference).max()) / scale
  assert err <= tol, f'{what}: relative error {err:.2e} > {tol:.1e}'


@pytest.mark.parametrize('dtype', [jnp.float32, jnp.bfloat16], ids=['float32', 'bfloat16'])
@pytest.mark.parametrize('case', sorted(CONV_CASES))
def test_cpu_and_xla_paths_agree_in_outputs_and_gradients(case, dtype):
  kernel_size, strides, padding, cin = CONV_CASES[case]
  (tuned, plain), (x, kernel) = _both_paths(kernel_size, strides, padding, cin, dtype)
  expected_hw = {'SAME': -(-9 // strides[0]), 'VALID': (9 - kernel_size[0]) // strides[0] + 1}
  assert plain[0].shape[1] == expected_hw[padding]
  for name, a, b, ref in zip(('output', 'd input', 'd kernel'), tuned, plain,
                             (plain[0], x, kernel)):
    assert a.shape == b.shape and a.dtype == b.dtype, name
    # Outputs are float32 accumulators; gradients come back in their input's dtype.
    assert a.dtype == (jnp.float32 if name == 'output' else ref.dtype), name
    _assert_close(a, b, TOLERANCE[dtype][name != 'output'], name)


@pytest.mark.parametrize(
    'case', ['3x3/2 valid (mixed3, mixed8 reductions)', '3x3 same (branch3x3dbl, SmallCNN)'])
def test_large_patch_bf16_input_gradient_agrees(case, monkeypatch):
  # Patch matrices above MATMUL_DGRAD_MAX_ELEMENTS (the 224x224 stem) take the
  # transposed-convolution input gradient instead of matmul + col2im.
  monkeypatch.setattr(cpu_conv, 'MATMUL_DGRAD_MAX_ELEMENTS', 0)
  (tuned, plain), _ = _both_paths(*CONV_CASES[case], jnp.bfloat16, seed=3)
  for name, a, b in zip(('output', 'd input', 'd kernel'), tuned, plain):
    _assert_close(a, b, TOLERANCE[jnp.bfloat16][name != 'output'], name)


def _primitives(backend, monkeypatch, kernel_size):
  monkeypatch.setattr(jax, 'default_backend', lambda: backend)
  x = jnp.zeros((1, 8, 8, 32), jnp.float32)
  kernel = jnp.zeros((*kernel_size, 32, 4), jnp.float32)
  jaxpr = jax.make_jaxpr(lambda x, k: layers.conv2d(x, k))(x, kernel)
  return {str(e.primitive) for e in jaxpr.jaxpr.eqns}


@pytest.mark.parametrize(
    'backend, kernel_size, present, absent',
    [
        ('cpu', (1, 1), 'dot_general', 'conv_general_dilated'),  # 1x1 as a matmul
        ('cpu', (3, 3), 'custom_vjp_call', 'conv_general_dilated'),  # conv_im2col
        ('gpu', (1, 1), 'conv_general_dilated', 'dot_general'),
        ('gpu', (3, 3), 'conv_general_dilated', 'custom_vjp_call'),
        ('tpu', (3, 3), 'conv_general_dilated', 'custom_vjp_call'),
    ])
def test_conv2d_picks_the_path_by_backend_at_trace_time(backend, kernel_size, present, absent,
                                                        monkeypatch):
  primitives = _primitives(backend, monkeypatch, kernel_size)
  assert any(p.startswith(present) for p in primitives), primitives
  assert not any(p.startswith(absent) for p in primitives), primitives
