"""The compute dtype of a model config: 'auto' picks bfloat16 only where it is fast.

    >>> from gesture_jax import precision
    >>> precision.compute_dtype('auto')               # from jax's backend and /proc/cpuinfo
    dtype('float32')                                  # e.g. on an AVX2-only AMD EPYC
    >>> precision.compute_dtype('auto', backend='cpu', cpu_flags={'avx512f', 'amx_bf16'})
    dtype(bfloat16)

On CPUs, bfloat16 matmuls pay off only with hardware bf16 dot products (Intel
AMX-BF16 or AVX512-BF16): on an AVX2-only AMD EPYC, XLA:CPU converts bf16 to
float32 around every product and the Inception V3 train step (224, batch 8)
ran at 3.77 img/s in bf16 vs 4.66 in float32; on a 2-core Xeon with AMX the
SmallCNN step was ~35% faster in bf16 with the same accuracy. GPUs and TPUs
have bf16 units, so 'auto' is bfloat16 there. Parameters stay float32
whatever the compute dtype.

`compute_dtype` logs each distinct choice once per process, with its reason.
The CPU flags can be passed in (tests, or a choice for another machine);
otherwise they are read from ``/proc/cpuinfo`` (no such file, e.g. macOS:
no bf16 flags, float32).
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Iterable

import jax
import jax.numpy as jnp

from gesture_jax.config import ConfigError

log = logging.getLogger(__name__)

CHOICES = ('auto', 'float32', 'bfloat16')
# /proc/cpuinfo flags of hardware bfloat16 dot products (either one suffices).
BF16_CPU_FLAGS = ('amx_bf16', 'avx512_bf16')
CPUINFO_PATH = '/proc/cpuinfo'


def parse_cpu_flags(cpuinfo: str) -> frozenset[str]:
  """The feature flags of a ``/proc/cpuinfo`` text (x86 ``flags``, Arm ``Features``).

  Args:
    cpuinfo: the file's text (every processor block lists the same flags).

  Returns:
    The set of flags; empty when the text has no flags line.
  """
  flags = set()
  for line in cpuinfo.splitlines():
    name, sep, value = line.partition(':')
    if sep and name.strip() in ('flags', 'Features'):
      flags.update(value.split())
  return frozenset(flags)


def parse_cpu_model(cpuinfo: str) -> str:
  """The CPU's model name in a ``/proc/cpuinfo`` text ('' when none is given)."""
  for line in cpuinfo.splitlines():
    name, sep, value = line.partition(':')
    if sep and name.strip() in ('model name', 'Model', 'Hardware', 'cpu model'):
      return value.strip()
  return ''


def read_cpuinfo(path: str = CPUINFO_PATH) -> str:
  """The text of `path` ('' when it cannot be read: not Linux, or no access)."""
  try:
    with open(path, encoding='utf-8', errors='replace') as f:
      return f.read()
  except OSError:
    return ''


def cpu_model() -> str:
  """This machine's CPU model name (``platform.processor()`` where /proc/cpuinfo names none)."""
  import platform
  return parse_cpu_model(read_cpuinfo()) or platform.processor() or 'unknown CPU'


def choose(requested: str, *, backend: str, cpu_flags: Iterable[str] = (),
           key: str = 'model.dtype') -> tuple[jnp.dtype, str]:
  """Resolves a config's dtype string; pure (no I/O, no logging).

  Args:
    requested: 'auto', 'float32' or 'bfloat16'.
    backend: ``jax.default_backend()`` ('cpu', 'gpu', 'tpu', ...).
    cpu_flags: the CPU's feature flags (read for 'auto' on 'cpu' only).
    key: the config key, for the error message.

  Returns:
    (dtype, reason): reason is one line saying why.

  Raises:
    ConfigError: `requested` is not one of CHOICES (a ValueError; the message
      names `key`).
  """
  if not isinstance(requested, str) or requested not in CHOICES:
    raise ConfigError(f'config.{key}={requested!r} must be one of {CHOICES} '
                      "('auto': bfloat16 where the hardware has bf16 matmuls, else float32)")
  if requested != 'auto':
    return jnp.dtype(requested), f'config.{key}={requested!r}'
  if backend != 'cpu':
    return jnp.dtype(jnp.bfloat16), f"'auto' on the {backend} backend (bf16 matmul units)"
  found = sorted(set(BF16_CPU_FLAGS) & set(cpu_flags))
  if found:
    return jnp.dtype(jnp.bfloat16), f"'auto' on a CPU with {', '.join(found)}"
  return jnp.dtype(jnp.float32), (f"'auto' on a CPU without {' or '.join(BF16_CPU_FLAGS)} "
                                  '(bf16 would be emulated through float32: slower)')


@functools.lru_cache(maxsize=None)
def _log_once(key: str, requested: str, dtype: str, reason: str) -> None:
  """Logs one choice; the cache makes repeats (same choice, same reason) silent."""
  log.info('compute dtype %s for config.%s: %s', dtype, key, reason)


def compute_dtype(requested: str, *, key: str = 'model.dtype', backend: str | None = None,
                  cpu_flags: Iterable[str] | None = None) -> jnp.dtype:
  """The compute dtype of a config value, logged once per distinct choice.

  Args:
    requested: 'auto', 'float32' or 'bfloat16' (e.g. ``config.model.dtype``).
    key: the config key, for the log line and the error message.
    backend: default ``jax.default_backend()``.
    cpu_flags: default: the flags in ``/proc/cpuinfo`` (read only for 'auto'
      on the CPU backend).

  Returns:
    jnp.dtype float32 or bfloat16.

  Raises:
    ConfigError: `requested` is not one of CHOICES (a ValueError).
  """
  if backend is None:
    backend = jax.default_backend()
  if cpu_flags is None:
    cpu_flags = (parse_cpu_flags(read_cpuinfo()) if requested == 'auto' and backend == 'cpu' else
                 ())
  dtype, reason = choose(requested, backend=backend, cpu_flags=cpu_flags, key=key)
  _log_once(key, str(requested), dtype.name, reason)
  return dtype
