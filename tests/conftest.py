"""Suite-wide settings, applied before any test module imports JAX.

The suite is dominated by XLA compilation (hundreds of small programs, each
run a few times), not by running them. LLVM's backend optimization level 0
compiles the CPU programs much faster and computes the same functions up to
float rounding: the HLO passes, which fix what is computed, still run; code
generation may fuse or order a few operations differently (a few float32
ulps, so tests comparing two programs allow that). Measured on an AMD EPYC,
2 cores: tests/inference/test_export.py 118 s -> 68 s, the whole suite 1094 s
-> 683 s; runtime-bound tests get slower (test_small_cnn.py's training 18 s
-> 34 s). Speed is measured in `benchmarks/`, which run at XLA's default
level. Set GESTURE_JAX_TEST_XLA_OPT to another level (e.g. 3) to run the
suite at it; a level already given in XLA_FLAGS is kept. Child processes of
the tests inherit the setting.
"""

import os
import sys

if 'jax' in sys.modules:  # (A plugin imported JAX first: the flag would not apply.)
  raise RuntimeError('tests/conftest.py must run before JAX is imported')
_LEVEL = os.environ.get('GESTURE_JAX_TEST_XLA_OPT', '0')
_FLAG = f'--xla_backend_optimization_level={_LEVEL}'
if 'xla_backend_optimization_level' not in os.environ.get('XLA_FLAGS', ''):
  os.environ['XLA_FLAGS'] = f"{os.environ.get('XLA_FLAGS', '')} {_FLAG}".strip()

# Session fixtures shared by several folders (a tiny static run, a tiny depth run).
pytest_plugins = ('tests.run_fixtures',)
