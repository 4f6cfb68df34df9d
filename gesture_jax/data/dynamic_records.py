"""The on-disk format of prepared dynamic-gesture data: sharded ArrayRecord + JSON side files.

    >>> from gesture_jax.data import dynamic_records as dr
    >>> dr.write_shard(dr.shard_path(out, 'train', 0, 4), records)        # atomic
    >>> manifest = dr.read_manifest(out)
    >>> for batch in dr.batches(out, 'train', batch_size=32, seed=0):
    ...   batch['pose'].shape, batch['mask'].shape                        # [32, 40, 129], [32, 40]
    >>> source = dr.RecordSource(out, 'train')      # random access, for data.pipeline's batching
    >>> len(source), source[[5, 0, 7]]['pose'].shape                     # N, [3, 40, 129]
    >>> index = source.scan()                       # every label, valid-step count, bad records
    >>> pickle.loads(pickle.dumps(source))          # reopens the shards (grain workers)

One folder per prepared data set:

  manifest.json                          FORMAT_VERSION, feature shapes and dtypes,
                                         embedding dim, per-split and per-label counts,
                                         the static / depth runs and config, fps policy
  stats.json                             training-split normalization statistics
                                         (``data.sequences.save_stats``: per feature
                                         name mean, std, min, max over valid steps)
  report.json                            skipped list lines and videos, with reasons
  <split>-<shard:05d>-of-<N:05d>.array_record   the records of one shard
  <split>-<shard:05d>-of-<N:05d>.array_record.done   JSON marker: the shard is complete
                                         (its record count, label counts, skipped videos
                                         and the config fingerprint it was made with)

A shard counts as finished only when its marker exists, names the same
config fingerprint and the shard file is there: the shard is written under
a temporary name and renamed, then the marker is written (also atomically),
so a job killed at any point leaves either a finished shard or one that the
next run redoes. Temporary files (``*.tmp<pid>``) are ignored and replaced.

Records: one per video, ``flax.serialization.msgpack_serialize`` of a flat
mapping (no TensorFlow needed to read it; numpy arrays keep dtype and shape):

  pose       float32 [L, 129]   ``pose.features.dynamic_129`` of the scale-normalized pose
  emb_left   EMB_DTYPE [L, E]   left-hand embedding of the frozen static CNN
  emb_right  EMB_DTYPE [L, E]   right-hand embedding (E = 0: pose-only data)
  hand_label int16 [L, 2]       (left, right) static CNN argmax; -1 where no crop
  mask       bool [L]           the step holds a frame (``data.sequences.pad_or_trim``)
  label      int                0-based class
  subject    int                subject id, -1 if unknown
  video_id   str                e.g. 'train/001/M_00001'
  length     int                true number of frames before pad / trim

L = 40 (ch. 4.4.2). The embeddings are stored as float16 by default: IsoGD
(47,933 videos x 40 steps x 2 x 1024) is ~7.9 GB instead of ~15.7 GB; the
relative rounding error is 2^-11 (~5e-4), far below the effect of the
time-distributed dropout that first reads them (thesis 0.85). The reader
returns them as float32.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import os
import re
import threading
from collections.abc import Iterator, Mapping, Sequence
from typing import NamedTuple

import numpy as np
from flax import serialization

from gesture_jax import files

FORMAT_VERSION = 1
SHARD_SUFFIX = '.array_record'
DONE_SUFFIX = '.done'
MANIFEST = 'manifest.json'
STATS = 'stats.json'
REPORT = 'report.json'
EMB_DTYPE = 'float16'
POSE_DIM = 129
# Array fields and their dtypes (the embedding dtype is the manifest's).
ARRAY_FIELDS = {
    'pose': 'float32', 'emb_left': None, 'emb_right': None, 'hand_label': 'int16', 'mask': 'bool'
}
SCALAR_FIELDS = {'label': int, 'subject': int, 'video_id': str, 'length': int}
SHARD_RE = re.compile(r'^(?P<split>[a-z]+)-(?P<index>\d{5})-of-(?P<num>\d{5})\.array_record$')


class RecordError(ValueError):
  """A record or shard that does not follow the format; the message names the file."""


def shard_name(split: str, index: int, num_shards: int) -> str:
  """'<split>-<index:05d>-of-<num_shards:05d>.array_record'."""
  if not 0 <= index < num_shards:
    raise ValueError(f'shard index {index} outside 0..{num_shards - 1}')
  return f'{split}-{index:05d}-of-{num_shards:05d}{SHARD_SUFFIX}'


def shard_path(folder: str | os.PathLike, split: str, index: int, num_shards: int) -> str:
  return os.path.join(os.fspath(folder), shard_name(split, index, num_shards))


def list_shards(folder: str | os.PathLike, split: str) -> list[str]:
  """The shard files of a split, in shard order (temporary files excluded)."""
  folder = os.fspath(folder)
  found = []
  for name in os.listdir(folder):
    m = SHARD_RE.match(name)
    if m and m.group('split') == split:
      found.append((int(m.group('index')), os.path.join(folder, name)))
  return [p for _, p in sorted(found)]


def check_record(record: Mapping, length: int, emb_dim: int, where: str = 'record') -> None:
  """Raises RecordError unless ``record`` has every field with the format's shapes."""
  missing = [k for k in (*ARRAY_FIELDS, *SCALAR_FIELDS) if k not in record]
  if missing:
    raise RecordError(f'{where}: missing fields {missing}')
  shapes = {
      'pose': (length, POSE_DIM), 'emb_left': (length, emb_dim), 'emb_right': (length, emb_dim),
      'hand_label': (length, 2), 'mask': (length,)
  }
  for key, shape in shapes.items():
    got = np.shape(record[key])
    if got != shape:
      raise RecordError(f'{where}: {key} must be {shape}, got {got}')


def encode_record(record: Mapping, emb_dtype: str = EMB_DTYPE) -> bytes:
  """One record as msgpack bytes (arrays cast to the format's dtypes)."""
  out = {}
  for key, dtype in ARRAY_FIELDS.items():
    out[key] = np.ascontiguousarray(np.asarray(record[key], dtype or emb_dtype))
  for key, kind in SCALAR_FIELDS.items():
    out[key] = kind(record[key])
  return serialization.msgpack_serialize(out)


def decode_record(data: bytes, where: str = 'record') -> dict:
  """msgpack bytes -> the record (embeddings as float32)."""
  try:
    record = serialization.msgpack_restore(data)
  except Exception as e:  # msgpack raises several types for damaged bytes.
    raise RecordError(f'{where}: undecodable record ({type(e).__name__}: {e})') from None
  if not isinstance(record, dict):
    raise RecordError(f'{where}: a record must be a mapping, got {type(record).__name__}')
  for key in ('emb_left', 'emb_right'):
    if key in record:
      record[key] = np.asarray(record[key], np.float32)
  return record


def write_shard(path: str | os.PathLike, records: Sequence[Mapping],
                emb_dtype: str = EMB_DTYPE) -> None:
  """Writes records to one ArrayRecord shard under a temporary name, then renames it."""
  from array_record.python import array_record_module
  payloads = [encode_record(r, emb_dtype) for r in records]
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  try:
    with files.atomic_path(path) as tmp:
      writer = array_record_module.ArrayRecordWriter(tmp, 'group_size:1')
      try:
        for p in payloads:
          writer.write(p)
      finally:
        writer.close()
  except RuntimeError as e:  # ArrayRecord's C++ reports a failed write (a full disk) as one
    number = next((n for n in errno.errorcode if os.strerror(n) in str(e)), None)
    if number is None:
      raise
    raise OSError(number, f'{path}: cannot write the shard: {os.strerror(number)}') from None


def read_shard(path: str | os.PathLike) -> list[dict]:
  """All records of one shard, in order.

  Raises:
    FileNotFoundError: no such shard.
    RecordError: a damaged shard or record.
  """
  from array_record.python import array_record_module
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{path}: no such shard')
  try:
    reader = array_record_module.ArrayRecordReader(path)
  except Exception as e:  # the C++ reader raises RuntimeError / ValueError.
    raise RecordError(f'{path}: not a readable ArrayRecord file ({e})') from None
  try:
    payloads = reader.read_all() if reader.num_records() else []
  finally:
    reader.close()
  return [decode_record(p, f'{path}[{i}]') for i, p in enumerate(payloads)]


def done_path(shard: str) -> str:
  return shard + DONE_SUFFIX


def file_digest(path: str | os.PathLike) -> str:
  """The sha256 hex digest of a file's bytes (read in 4 MiB pieces)."""
  digest = hashlib.sha256()
  with open(path, 'rb') as f:
    for block in iter(lambda: f.read(1 << 22), b''):
      digest.update(block)
  return digest.hexdigest()


def shard_checksum(path: str | os.PathLike, num_records: int) -> dict:
  """What the manifest records of a shard: its record count, size and sha256."""
  return {
      'num_records': int(num_records), 'bytes': os.path.getsize(path), 'sha256': file_digest(path)
  }


def shard_problem(path: str | os.PathLike, recorded: Mapping) -> str:
  """'' when the shard at `path` is the one `recorded` (`shard_checksum`) describes, else how not.

  A record without a checksum (written before checksums were) accepts any file.
  """
  if not os.path.isfile(path):
    return 'missing'
  if 'sha256' not in recorded:
    return ''
  size = os.path.getsize(path)
  if size != int(recorded['bytes']):
    return f'{size} bytes, {recorded["bytes"]} when it was written'
  if file_digest(path) != recorded['sha256']:
    return 'its bytes differ from its checksum'
  return ''


class DamagedShard(NamedTuple):
  path: str
  problem: str
  num_records: int  # what it held when it was written


def check_shards(folder: str | os.PathLike, split: str, manifest: Mapping) -> list[DamagedShard]:
  """The shards of `split` that are not as the manifest records them (missing, resized, altered).

  A manifest without shard checksums (a folder prepared before they were
  written) checks nothing.
  """
  recorded = manifest.get('splits', {}).get(split, {}).get('checksums') or {}
  damaged = []
  for name, want in sorted(recorded.items()):
    path = os.path.join(os.fspath(folder), name)
    problem = shard_problem(path, want)
    if problem:
      damaged.append(DamagedShard(path, problem, int(want.get('num_records', 0))))
  return damaged


def write_done(shard: str, info: Mapping) -> None:
  """The shard's completion marker (after the shard itself is in place)."""
  files.write_json(done_path(shard), dict(info), indent=None)


def read_done(shard: str) -> dict | None:
  """The marker of a finished shard, or None (no marker, no shard, or an unreadable marker)."""
  marker = done_path(shard)
  if not (os.path.isfile(marker) and os.path.isfile(shard)):
    return None
  try:
    with open(marker) as f:
      info = json.load(f)
  except (OSError, json.JSONDecodeError):
    return None
  return info if isinstance(info, dict) else None


def write_manifest(folder: str | os.PathLike, manifest: Mapping) -> None:
  files.write_json(os.path.join(os.fspath(folder), MANIFEST), dict(manifest))


def read_manifest(folder: str | os.PathLike) -> dict:
  """The manifest of a prepared folder.

  Raises:
    FileNotFoundError: no manifest (not a prepared folder, or preparation unfinished).
    ValueError: another format version, or not JSON.
  """
  path = os.path.join(os.fspath(folder), MANIFEST)
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{path}: no manifest (not a prepared data set, or unfinished)')
  try:
    with open(path) as f:
      manifest = json.load(f)
  except json.JSONDecodeError as e:
    raise ValueError(f'{path}: not JSON ({e})') from None
  if manifest.get('format_version') != FORMAT_VERSION:
    raise ValueError(f'{path}: format version {manifest.get("format_version")!r}, this reader '
                     f'reads {FORMAT_VERSION}')
  return manifest


def iterate_records(folder: str | os.PathLike, split: str) -> Iterator[dict]:
  """The records of a split, shard by shard, in order."""
  for shard in list_shards(folder, split):
    yield from read_shard(shard)


def stack_records(records: Sequence[Mapping]) -> dict[str, np.ndarray]:
  """[B] records -> {field: [B, ...] numpy array} (video_id as a str array)."""
  out = {k: np.stack([np.asarray(r[k]) for r in records]) for k in ARRAY_FIELDS}
  for k in SCALAR_FIELDS:
    out[k] = np.asarray([r[k] for r in records])
  return out


def read_split(folder: str | os.PathLike, split: str) -> dict[str, np.ndarray]:
  """Every record of a split stacked (``stack_records``); fits small sets in memory."""
  records = list(iterate_records(folder, split))
  if not records:
    raise ValueError(f'{os.fspath(folder)}: no records of split {split!r}')
  return stack_records(records)


def batches(folder: str | os.PathLike, split: str, batch_size: int, *, seed: int | None = None,
            drop_remainder: bool = False) -> Iterator[dict[str, np.ndarray]]:
  """Numpy batches of a split for the training loop (one pass).

  Args:
    folder: the prepared folder.
    split: 'train', 'validation' or 'test'.
    batch_size: records per batch.
    seed: None keeps the stored order; an int shuffles the shard order and
      the records inside a window of two shards (deterministic per seed).
    drop_remainder: drop the last, smaller batch.

  Yields:
    ``stack_records`` dicts of ``batch_size`` records.
  """
  shards = list_shards(folder, split)
  rng = None if seed is None else np.random.default_rng(seed)
  if rng is not None:
    shards = [shards[i] for i in rng.permutation(len(shards))]
  pending: list[dict] = []
  for k, shard in enumerate(shards):
    pending.extend(read_shard(shard))
    if rng is not None and (k % 2 == 1 or k == len(shards) - 1):
      pending = [pending[i] for i in rng.permutation(len(pending))]
    while len(pending) >= batch_size and (rng is None or k % 2 == 1 or k == len(shards) - 1):
      yield stack_records(pending[:batch_size])
      pending = pending[batch_size:]
  if pending and not drop_remainder:
    yield stack_records(pending)


# The numeric fields a training batch needs (video_id is a str, subject and
# length are bookkeeping; hand_label is the static CNN's per-frame output).
TRAIN_FIELDS = ('pose', 'emb_left', 'emb_right', 'mask', 'label')
# ArrayRecord reader options for random access (array_record's documented setting).
RANDOM_ACCESS_OPTIONS = 'readahead_buffer_size:0,max_parallelism:0'


@dataclasses.dataclass(frozen=True)
class SplitIndex:
  """What one pass over a split's records found (`RecordSource.scan`).

  Attributes:
    labels: int64 [N] label of every record (-1 where the record is bad).
    valid_steps: number of valid (mask) steps over the good records.
    bad: (index, message) of every record that cannot be used.
  """
  labels: np.ndarray
  valid_steps: int
  bad: tuple[tuple[int, str], ...] = ()

  @property
  def good(self) -> np.ndarray:
    """Indices of the usable records."""
    return np.flatnonzero(self.labels >= 0)


class RecordSource:
  """Random access to one split's records across its shards, read on demand.

  ``len(source)`` and ``source[indices] -> {field: [B, ...] numpy array}``,
  as `gesture_jax.data.pipeline` batches them: each call reads just the
  requested records through ArrayRecord's random-access reader (one reader
  per shard, opened here and kept), so a split of any size (IsoGD: ~8 GB)
  is never loaded into memory. Embeddings come back as float32.

  Args:
    folder: the prepared folder.
    split: 'train', 'validation' or 'test'.
    fields: record fields to return (numeric ones; default `TRAIN_FIELDS`).
    length: the steps per record (default: the manifest's, else 40).
    emb_dim: the embedding width (default: the manifest's).
    shards: the shard files to read (default: every shard of `split`).
    cache_bytes: when the split's decoded records fit in this many bytes
      (float32 pose and embeddings), each is kept in memory after its first
      read, so later epochs skip reading and decoding (the demo's 288
      training videos: ~100 MB); 0 (default) or a larger split: read on demand.

  Raises:
    FileNotFoundError: the folder has no shard of `split`.
    RecordError: a shard that ArrayRecord cannot open (the message names it).
  """

  def __init__(self, folder: str | os.PathLike, split: str, fields: Sequence[str] = TRAIN_FIELDS,
               length: int | None = None, emb_dim: int | None = None, cache_bytes: int = 0,
               shards: Sequence[str] | None = None):
    from array_record.python import array_record_module
    self.folder, self.split = os.fspath(folder), split
    unknown = sorted(set(fields) - set(ARRAY_FIELDS) - set(SCALAR_FIELDS))
    if unknown:
      raise ValueError(f'RecordSource: unknown fields {unknown}; records have '
                       f'{sorted((*ARRAY_FIELDS, *SCALAR_FIELDS))}')
    self.fields = tuple(fields)
    self.shards = list_shards(self.folder, split) if shards is None else list(shards)
    self.skipped_shards: list[dict] = []  # damaged shards left out (the caller's note)
    if not self.shards:
      raise FileNotFoundError(f'{self.folder}: no {split!r} shards ({split}-*-of-*{SHARD_SUFFIX})')
    if length is None or emb_dim is None:
      try:
        manifest = read_manifest(self.folder)
      except FileNotFoundError:
        manifest = {}
      length = int(manifest.get('length', 40)) if length is None else length
      emb_dim = int(manifest.get('embedding_dim', 0)) if emb_dim is None else emb_dim
    self.length, self.emb_dim = int(length), int(emb_dim)
    self._cache_bytes = int(cache_bytes)
    self._readers, counts = [], []
    for shard in self.shards:
      try:
        reader = array_record_module.ArrayRecordReader(shard, RANDOM_ACCESS_OPTIONS)
      except Exception as e:  # the C++ reader raises RuntimeError / ValueError.
        self.close()
        raise RecordError(f'{shard}: not a readable ArrayRecord file ({e})') from None
      self._readers.append(reader)
      counts.append(reader.num_records())
    self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    self._lock = threading.Lock()  # The pipeline's prefetch thread and the host share readers.
    record_bytes = 4 * self.length * (POSE_DIM + 2 * self.emb_dim + 2) + 256
    self._cache = {} if len(self) * record_bytes <= cache_bytes else None

  def __len__(self) -> int:
    return int(self.offsets[-1])

  def where(self, index: int) -> str:
    """'<shard path>[<record in shard>]' of a global record index (for messages)."""
    shard, local = self._locate(np.asarray([index]))
    return f'{self.shards[int(shard[0])]}[{int(local[0])}]'

  def _locate(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if indices.size and (indices.min() < 0 or indices.max() >= len(self)):
      raise IndexError(f'{self.folder} {self.split}: record indices must be in 0..{len(self) - 1}, '
                       f'got {indices.min()}..{indices.max()}')
    shard = np.searchsorted(self.offsets, indices, side='right') - 1
    return shard, indices - self.offsets[shard]

  def read(self, indices) -> list[dict]:
    """The decoded records at `indices` (global, any order, repeats allowed), checked."""
    indices = np.asarray(indices, np.int64).reshape(-1)
    shard, local = self._locate(indices)
    out: list[dict | None] = [None] * len(indices)
    with self._lock:
      cache = self._cache
      if cache is not None:
        for row, i in enumerate(indices.tolist()):
          out[row] = cache.get(i)
      for s in np.unique(shard):
        rows = np.flatnonzero(shard == s)
        if cache is not None:
          rows = rows[[out[r] is None for r in rows]]
          if not len(rows):
            continue
        payloads = self._readers[s].read([int(i) for i in local[rows]])
        for row, payload in zip(rows, payloads):
          where = f'{self.shards[s]}[{int(local[row])}]'
          record = decode_record(payload, where)
          check_record(record, self.length, self.emb_dim, where)
          out[row] = record
          if cache is not None:
            cache[int(indices[row])] = record
    return out

  def __getitem__(self, indices) -> dict[str, np.ndarray]:
    records = self.read(indices)
    out = {}
    for key in self.fields:
      if key in ARRAY_FIELDS:
        out[key] = np.stack([np.asarray(r[key]) for r in records])
      else:
        out[key] = np.asarray([r[key] for r in records])
    return out

  def scan(self, chunk: int = 256) -> SplitIndex:
    """One pass over every record: labels, valid steps and the bad records.

    A record that cannot be decoded, has the wrong shapes, a non-finite
    feature or an empty mask is bad: it is listed (with the file and the
    problem) and gets label -1, so a long training run can skip it.

    Args:
      chunk: records read per call.

    Returns:
      The `SplitIndex`.
    """
    labels = np.full(len(self), -1, np.int64)
    bad, valid_steps = [], 0
    for start in range(0, len(self), chunk):
      idx = np.arange(start, min(start + chunk, len(self)))
      try:
        records = self.read(idx)
      except RecordError:  # Find the bad ones one by one.
        records = []
        for i in idx:
          try:
            records.extend(self.read([i]))
          except RecordError as e:
            records.append(None)
            bad.append((int(i), str(e)))
      for i, record in zip(idx, records):
        if record is None:
          continue
        problem = _record_problem(record)
        if problem:
          bad.append((int(i), f'{self.where(int(i))}: {problem}'))
          continue
        labels[i] = int(record['label'])
        valid_steps += int(np.sum(record['mask']))
    return SplitIndex(labels, valid_steps, tuple(sorted(bad)))

  def __getstate__(self):  # For worker processes (data.pipeline): each opens its own readers.
    return {
        'folder': self.folder, 'split': self.split, 'fields': self.fields, 'length': self.length,
        'emb_dim': self.emb_dim, 'cache_bytes': self._cache_bytes
    }

  def __setstate__(self, state):
    self.__init__(**state)

  def close(self) -> None:
    for reader in getattr(self, '_readers', ()):
      reader.close()
    self._readers = []

  def __del__(self):
    try:
      self.close()
    except Exception:  # pylint: disable=broad-except  (a reader of a damaged file, at exit)
      pass


def _record_problem(record: Mapping) -> str:
  """'' for a usable record, else what is wrong with it."""
  if int(record['label']) < 0:
    return f'negative label {int(record["label"])}'
  if not np.any(record['mask']):
    return 'empty sequence (no valid step)'
  for key in ('pose', 'emb_left', 'emb_right'):
    if not np.all(np.isfinite(record[key])):
      return f'{key} has NaN/inf values'
  return ''
