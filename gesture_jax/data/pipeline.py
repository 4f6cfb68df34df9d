"""Deterministic, resumable batching over random-access sources.

A *source* is anything with ``len(source)`` and ``source[indices] -> dict of
numpy arrays`` stacked over `indices` (`ArraySource` for in-memory arrays,
`TfdsSource` for a TFDS ``as_data_source()`` split). The order of epoch `e`
is a permutation drawn from ``(seed, e)`` alone, so the batch at any global
step can be recomputed after a restart without replaying the run:

    >>> source = ArraySource({'image': images, 'label': labels})
    >>> for batch in iterate_batches(source, 32, seed=0, epoch=3, start_batch=5):
    ...   ...
    >>> cached = load_into_memory(TfdsSource(split, keys), max_bytes=512 << 20)

`load_into_memory` decodes a small source once (None if it would not fit).

Training reads the batches of a range of global steps, across epochs, with
`iterate_steps`: prepared by one thread of the training process, or by
``workers`` grain worker processes (``grain.MapDataset(...).mp_prefetch``)
when decoding on the host (PNG images, ArrayRecord records) would make the
step wait. Both give the same batches in the same order, because a batch is
a pure function of (source, seed, step); a source given to workers must be
picklable (each worker opens its own readers)::

    >>> for batch in iterate_steps(source, 32, seed=0, start=120, stop=480, workers=4):
    ...   ...
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence

import numpy as np


class ArraySource:
  """In-memory arrays with a common leading axis."""

  def __init__(self, arrays: Mapping[str, np.ndarray]):
    sizes = {k: len(v) for k, v in arrays.items()}
    if len(set(sizes.values())) != 1:
      raise ValueError(f'arrays have different lengths: {sizes}')
    self.arrays = dict(arrays)
    self._len = next(iter(sizes.values()))

  def __len__(self) -> int:
    return self._len

  def __getitem__(self, indices) -> dict[str, np.ndarray]:
    indices = np.asarray(indices)
    return {k: v[indices] for k, v in self.arrays.items()}


class TfdsSource:
  """Wraps a TFDS ``ArrayRecordDataSource`` split: stacks selected features.

  Args:
    data_source: e.g. ``builder.as_data_source()['train']``.
    keys: feature names to keep (others are dropped before stacking).
    transform: optional per-example function applied before stacking.
  """

  def __init__(self, data_source, keys: Sequence[str],
               transform: Callable[[dict], dict] | None = None):
    self.data_source = data_source
    self.keys = tuple(keys)
    self.transform = transform

  def __len__(self) -> int:
    return len(self.data_source)

  def __getstate__(self):
    # For worker processes: the prepared folder and split, reopened there with
    # ``tfds.builder_from_directory`` (pickling the data source itself would
    # re-create its builder, and TFDS refuses a second custom config of a name).
    return {
        'data_dir': self.data_source.dataset_info.data_dir, 'split': str(self.data_source.split),
        'keys': self.keys, 'transform': self.transform
    }

  def __setstate__(self, state):
    import tensorflow_datasets as tfds
    builder = tfds.builder_from_directory(state['data_dir'])
    self.__init__(builder.as_data_source(split=state['split']), state['keys'], state['transform'])

  def __getitem__(self, indices) -> dict[str, np.ndarray]:
    examples = self.data_source.__getitems__([int(i) for i in np.asarray(indices)])
    if self.transform is not None:
      examples = [self.transform(e) for e in examples]
    return {k: np.stack([np.asarray(e[k]) for e in examples]) for k in self.keys}


def load_into_memory(source, chunk_size: int = 256,
                     max_bytes: int | None = None) -> ArraySource | None:
  """Every example of `source`, decoded once into an `ArraySource` (same arrays, same order).

  A TFDS source decodes its images (PNG) on every read: for a small data set
  read many times over (the demo: 30 epochs + 30 validations), decoding once
  saves host CPU that the train step, on the same cores, wants.

  Args:
    source: ``len(source)`` and ``source[indices] -> dict of stacked arrays``.
    chunk_size: examples read at a time.
    max_bytes: give up (return None) if the decoded arrays would be larger,
      judged from the first chunk; None = no limit.

  Returns:
    The `ArraySource`, or None when it would exceed `max_bytes`.
  """
  n = len(source)
  if n == 0:
    raise ValueError('cannot load an empty data source into memory')
  chunks = []
  for start in range(0, n, chunk_size):
    chunk = source[np.arange(start, min(start + chunk_size, n))]
    if not chunks and max_bytes is not None:
      per_example = sum(np.asarray(v).nbytes for v in chunk.values()) / len(chunk[next(
          iter(chunk))])
      if per_example * n > max_bytes:
        return None
    chunks.append(chunk)
  return ArraySource({k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]})


def epoch_order(num_examples: int, seed: int, epoch: int, shuffle: bool = True) -> np.ndarray:
  """The example order of one epoch, a pure function of (seed, epoch)."""
  if not shuffle:
    return np.arange(num_examples)
  return np.random.default_rng([seed, epoch]).permutation(num_examples)


def num_batches(num_examples: int, batch_size: int, drop_remainder: bool = True) -> int:
  """Batches per epoch (the last partial one dropped, or counted)."""
  if (isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or
      batch_size < 1):
    raise ValueError(f'batch_size must be an integer >= 1, got {batch_size!r}')
  return num_examples // batch_size if drop_remainder else -(-num_examples // batch_size)


def iterate_batches(source, batch_size: int, *, seed: int = 0, epoch: int = 0, start_batch: int = 0,
                    shuffle: bool = True, drop_remainder: bool = True, prefetch: int = 2,
                    rows: slice | None = None) -> Iterator[dict[str, np.ndarray]]:
  """Yields the batches of one epoch from `start_batch` on, prefetched in a thread.

  With ``drop_remainder=False`` the last batch is padded to `batch_size` by
  repeating index 0 and carries a ``'valid'`` bool mask (all batches do).
  ``rows`` keeps those rows of each batch, and only they are read from
  ``source`` (one process's part of a global batch:
  ``train.distributed.local_rows``); the batches are still chosen from the
  whole set, so every process agrees on them.
  """
  n = len(source)
  if n == 0:
    raise ValueError('cannot iterate over an empty data source')
  count = num_batches(n, batch_size, drop_remainder)
  order = epoch_order(n, seed, epoch, shuffle)

  def make(b):
    idx = order[b * batch_size:(b + 1) * batch_size]
    valid = np.ones(batch_size, bool)
    if len(idx) < batch_size:
      valid[len(idx):] = False
      idx = np.concatenate([idx, np.zeros(batch_size - len(idx), idx.dtype)])
    if rows is not None:
      idx, valid = idx[rows], valid[rows]
    batch = source[idx]
    if not drop_remainder:
      batch['valid'] = valid
    return batch

  return _prefetched(make, range(start_batch, count), prefetch)


class StepBatches:
  """The training batch of a global step: ``StepBatches(...)(step) -> dict``.

  Step ``s`` is batch ``s % steps_per_epoch`` of epoch ``s // steps_per_epoch``
  in `epoch_order` (the last partial batch of an epoch is dropped), so it is
  the batch that `iterate_batches` yields there. A picklable callable, for
  grain's worker processes; each keeps the order of its current epoch.
  """

  def __init__(self, source, batch_size: int, seed: int, shuffle: bool = True,
               rows: slice | None = None):
    self.source, self.batch_size, self.seed = source, int(batch_size), int(seed)
    self.shuffle, self.rows = shuffle, rows
    self.steps_per_epoch = num_batches(len(source), batch_size)
    if self.steps_per_epoch == 0:
      raise ValueError(f'batch_size={batch_size} is larger than the data source '
                       f'({len(source)} examples)')
    self._order = (-1, None)

  def __call__(self, step) -> dict[str, np.ndarray]:
    epoch, b = divmod(int(step), self.steps_per_epoch)
    if self._order[0] != epoch:
      self._order = (epoch, epoch_order(len(self.source), self.seed, epoch, self.shuffle))
    idx = self._order[1][b * self.batch_size:(b + 1) * self.batch_size]
    return self.source[idx if self.rows is None else idx[self.rows]]

  def __getstate__(self):
    return dict(self.__dict__, _order=(-1, None))  # The order is recomputed, not shipped.


def iterate_steps(source, batch_size: int, *, seed: int = 0, start: int = 0, stop: int,
                  shuffle: bool = True, rows: slice | None = None, prefetch: int = 2,
                  workers: int = 0) -> Iterator[dict[str, np.ndarray]]:
  """Yields the training batches of global steps ``start .. stop - 1``, across epochs.

  Args:
    source: ``len(source)`` and ``source[indices] -> dict of stacked arrays``.
    batch_size: rows per batch (this process's rows with `rows`).
    seed, shuffle: the epochs' orders (`epoch_order`).
    start, stop: the global steps (``StepBatches``).
    rows: this process's rows of each global batch (see `iterate_batches`).
    prefetch: batches prepared ahead (per worker, with workers).
    workers: 0 = one thread of this process prepares them; N > 0 = N grain
      worker processes (``source`` must be picklable), for sources that
      decode on read. The batches are the same either way.

  Raises:
    ValueError: an empty source, a batch larger than it, or workers < 0.
  """
  if len(source) == 0:
    raise ValueError('cannot iterate over an empty data source')
  if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 0:
    raise ValueError(f'workers must be an integer >= 0, got {workers!r}')
  make = StepBatches(source, batch_size, seed, shuffle, rows)
  if workers == 0 or stop <= start:
    return _prefetched(make, range(start, stop), prefetch)
  import grain  # Only the worker-process path needs it.
  # One thread a worker (grain's default is 16, reading 500 elements ahead):
  # the parallelism is the processes, and a batch is already many examples.
  read = grain.ReadOptions(num_threads=1, prefetch_buffer_size=max(1, prefetch))
  dataset = grain.MapDataset.range(start, stop).map(make).to_iter_dataset(read).mp_prefetch(
      grain.MultiprocessingOptions(num_workers=int(workers),
                                   per_worker_buffer_size=max(1, prefetch)))
  return _from_workers(iter(dataset))


def _from_workers(iterator) -> Iterator[dict[str, np.ndarray]]:
  """grain's batches as plain arrays; the workers stop when the consumer does.

  grain hands each array over in a shared-memory block that it frees when
  the array is collected; a copy (milliseconds for a batch) makes the
  batch's lifetime the caller's alone.
  """
  try:
    for batch in iterator:
      yield {k: np.array(v) for k, v in batch.items()}
  finally:
    iterator.close()


def _prefetched(make: Callable[[int], dict], indices: range,
                prefetch: int) -> Iterator[dict[str, np.ndarray]]:
  """``make(i)`` for each of `indices`, computed `prefetch` ahead in a thread (0: inline)."""
  if prefetch <= 0:
    for i in indices:
      yield make(i)
    return

  q: queue.Queue = queue.Queue(maxsize=prefetch)
  stop = threading.Event()
  sentinel = object()

  def worker():
    try:
      for i in indices:
        if stop.is_set():
          return
        q.put(make(i))
      q.put(sentinel)
    except BaseException as e:  # Re-raised in the consumer with its traceback.
      q.put(e)

  thread = threading.Thread(target=worker, daemon=True)
  thread.start()
  try:
    while True:
      item = q.get()
      if item is sentinel:
        return
      if isinstance(item, BaseException):
        raise item
      yield item
  finally:
    stop.set()
    while thread.is_alive():  # Drain so the worker can exit.
      try:
        q.get(timeout=0.1)
      except queue.Empty:
        pass
