"""Batch buckets for jitted host-side wrappers: round up, pad, run, trim.

    >>> size = bucket_size(37)                 # 48: one program serves 33..48
    >>> x = pad_to(frames, size)               # [48, ...], padded rows = fill
    >>> out = cache('fit', fit_fn, x, mode='upper')[:37]
    >>> y = map_padded(predict, inputs)        # any N through a few programs

A jitted function compiles once per input shape. Wrappers that take a
user's batch of any size round it up to a *bucket* (powers of two and 1.5
times them, so at most a third of a batch is padding), pad on the host (one
dispatch, not dozens of small device ops) and trim the result.

`CompiledCache` keeps a bounded number of ahead-of-time compiled programs.
JAX's own caches keep every program of a long-lived `jax.jit`, and on CPU
each program holds many memory mappings (XLA's JIT maps each kernel's code
and data apart: ~1,500 for a 3D-pose fit program). Linux allows 65,530
mappings per process by default (vm.max_map_count), so a job that meets
many shapes and options would otherwise die inside LLVM with "Cannot
allocate memory". A program dropped from the cache is freed, and compiles
again when needed.
"""

from __future__ import annotations

import collections
import functools
from collections.abc import Callable

import jax
import numpy as np

LARGEST_BUCKET = 1024


def bucket_size(n: int, minimum: int = 8, largest: int = LARGEST_BUCKET) -> int:
  """`n` rounded up to 1, then `minimum`, ..., 12, 16, 24, 32, 48, ... `largest`.

  1 stays 1 (a single frame: latency). Up to `largest` the buckets are powers
  of two and 1.5 times them; beyond it, multiples of `largest`.
  """
  if n <= 1:
    return 1
  if n <= largest:
    power = max(minimum, 1 << (n - 1).bit_length())
    three_quarters = power * 3 // 4
    return three_quarters if n <= three_quarters and power > minimum else power
  return -(-n // largest) * largest


def pad_to(x, size: int, fill=0.0, axis: int = 0, dtype=np.float32) -> np.ndarray:
  """`x` as `dtype`, padded with `fill` (broadcast) to `size` along `axis`."""
  x = np.asarray(x, dtype)
  if x.shape[axis] > size:
    raise ValueError(f'cannot pad {x.shape[axis]} rows down to {size}')
  shape = list(x.shape)
  shape[axis] = size
  out = np.empty(shape, dtype)
  out[...] = fill
  out[(slice(None),) * axis + (slice(0, x.shape[axis]),)] = x
  return out


def map_padded(fn: Callable, *arrays, chunk: int = LARGEST_BUCKET):
  """``fn(*arrays)`` row-wise through bucket-padded chunks; results as numpy.

  Every array is split into chunks of at most `chunk` rows, each padded with
  zeros to its bucket size (so `fn` compiles for a few shapes only), and the
  padded rows are dropped from each output leaf. N = 0 gives empty outputs
  of the right trailing shape.
  """
  n = len(arrays[0])
  if any(len(a) != n for a in arrays):
    raise ValueError(f'map_padded: arrays have different lengths {[len(a) for a in arrays]}')
  outs = []
  for start in range(0, max(n, 1), chunk):
    parts = [np.asarray(a[start:start + chunk]) for a in arrays]
    m = len(parts[0])
    size = bucket_size(max(m, 1), largest=chunk)
    parts = [pad_to(p, size, 0, dtype=p.dtype) for p in parts]
    outs.append(jax.tree.map(lambda o, m=m: np.asarray(o)[:m], fn(*parts)))
  return jax.tree.map(lambda *o: np.concatenate(o), *outs)


class CompiledCache:
  """A bounded LRU of ahead-of-time compiled programs, keyed by name, shapes and options.

    >>> cache = CompiledCache(max_programs=24)
    >>> out = cache('evaluate', evaluate_fn, keypoints, angles, mode='upper')

  Each program is compiled from a fresh wrapper of the function, so that
  JAX's own caches (which live as long as the wrapper) do not keep it: the
  programs this drops are really freed.
  """

  def __init__(self, max_programs: int = 24, compiler_options: Callable[[], dict] | None = None):
    self.max_programs = max_programs
    self._compiler_options = compiler_options or dict
    self._programs: collections.OrderedDict = collections.OrderedDict()

  def __len__(self) -> int:
    return len(self._programs)

  def clear(self) -> None:
    self._programs.clear()

  def __call__(self, name: str, fn: Callable, *args, **static):
    """``fn(*args, **static)`` through the cache; `static` are static arguments."""
    leaves, treedef = jax.tree.flatten(args)
    key = (name, treedef,
           tuple((tuple(np.shape(x)), np.result_type(getattr(x, 'dtype', x))) for x in leaves),
           tuple(sorted(static.items())))
    program = self._programs.pop(key, None)
    if program is None:
      jitted = jax.jit(functools.partial(fn), static_argnames=tuple(static),
                       compiler_options=self._compiler_options())
      program = jitted.lower(*args, **static).compile()
    self._programs[key] = program  # Most recently used last.
    while len(self._programs) > max(int(self.max_programs), 1):
      self._programs.popitem(last=False)
    return program(*args)
