"""Frames through shared memory between the nodes of one host (SPEC 7).

A 640 x 480 RGB-D frame is 2.15 MB. As a ``Frame`` message it is copied
into the flatbuffer, into nng's message, through the socket, and out again
in every process that receives it: about 3 ms per frame on a 2-core VM,
where pynng alone takes 1 ms to move the bytes. Between processes on one
host the frame source instead writes each frame once into a slot of a
*ring*, a file in ``/dev/shm`` (memory, not disk), and sends a
``FrameRef`` message (about 130 bytes) naming the ring, the slot and the
slot's generation; a reader copies the pixels out of the slot. Frames to
another host still travel as ``Frame`` messages: ``FrameWriter`` and
``FrameReader`` do both, so a node does not care which it gets.

The ring file (little-endian)::

    header    64 bytes  magic b'GJRING01', slots u32, pad u32, slot_bytes u64,
                        token u64 (random: tells rings apart)
    slot i    at 64 + i * (64 + slot_bytes)
      header  64 bytes  generation u64, seq u64, width u32, height u32,
                        has_depth u32
      data    slot_bytes  RGB [H, W, 3] uint8, padded to 64 bytes, then
                        depth [H, W] float32

The protocol, a sequence lock per slot. The writer takes the slots in
turn; for each frame it sets the slot's generation to 0 (being written),
copies the pixels and the sizes, then sets the generation to the ring's
next write count (never 0) and sends the reference. A reader checks that
the slot's generation and sizes are the reference's, copies the pixels out,
and checks the generation again: a slot rewritten meanwhile (the reader
fell ``slots`` frames behind) is not returned but counted as
``overwritten``. The reference reaches the reader through nng after the
writer finished the slot (a socket send and receive order memory between
the processes), so a reader never sees a half-written slot as complete.

Trust. A reference names a file; a reader only opens a file in its own
ring directory whose name matches ``messages.RING_NAME`` and starts with
its run's prefix, without following symbolic links, owned by this user,
whose header is consistent with its size, whose token is the reference's.
Anything else is counted (``FrameReader.stats``) and skipped, as the
transport does with damaged messages.

Lifetime. The source creates its ring on its first frame, sized for it (a
larger frame later makes a new ring), and removes it on exit. A killed
source leaves its file behind; ``remove_rings`` (the supervisor, at start
and stop) removes the files of a run. Space is reserved when the ring is
made (``posix_fallocate``): a full ``/dev/shm`` (Docker's default is 64
MB) is an error there, not a SIGBUS at the first write. With
``frames='auto'`` the node then falls back to ``Frame`` messages and logs
why.

Example::

    from gesture_jax.runtime import frame_ring, messages

    writer = frame_ring.FrameWriter('ring', ring_dir='/dev/shm', run_key='demo')
    buf = writer.encode(messages.FrameMessage(seq, t, rgb, depth))  # a FrameRef message
    reader = frame_ring.FrameReader(ring_dir='/dev/shm', run_key='demo')
    frame = reader.decode(buf)        # a FrameMessage with copies, or None (counted)
    writer.close()                    # removes the ring file
"""

from __future__ import annotations

import errno
import glob
import hashlib
import logging
import math
import mmap
import os
import secrets
import stat
import struct
from typing import Mapping, NamedTuple

import numpy as np

from gesture_jax.runtime import messages

log = logging.getLogger(__name__)

MODES = ('auto', 'ring', 'inline')
MAGIC = b'GJRING01'
FILE_HEADER = struct.Struct('<8sIIQQ')  # magic, slots, pad, slot_bytes, token
SLOT_HEADER = struct.Struct('<QQIII')  # generation, seq, width, height, has_depth
HEADER_BYTES = 64  # each header's room, for alignment
ALIGN = 64
# Slots are sized up to whole 64 KiB, so small size changes reuse the ring.
SLOT_GRANULE = 64 << 10
MAX_SLOTS = 1024
STAT_NAMES = ('inline', 'ring', 'overwritten', 'bad_ref')


def run_key(run_dir: str) -> str:
  """A short key of a run directory: its rings' names start with ``gesture_jax-<key>-``."""
  return hashlib.sha1(os.path.abspath(run_dir).encode()).hexdigest()[:10]


def _prefix(key: str) -> str:
  return f'gesture_jax-{key}-'


def _depth_offset(width: int, height: int) -> int:
  rgb = width * height * 3
  return (rgb + ALIGN - 1) // ALIGN * ALIGN


def frame_bytes(width: int, height: int, has_depth: bool) -> int:
  """The slot bytes a frame needs."""
  return _depth_offset(width, height) + (4 * width * height if has_depth else 0)


def _slot_offset(slot: int, slot_bytes: int) -> int:
  return HEADER_BYTES + slot * (HEADER_BYTES + slot_bytes)


def remove_rings(ring_dir: str, key: str, pid: int | None = None) -> list[str]:
  """Removes a run's ring files (those a killed source left), or one process's; their paths."""
  pattern = _prefix(key) + ('*' if pid is None else f'{int(pid)}-*')
  removed = []
  for path in sorted(glob.glob(os.path.join(glob.escape(ring_dir), pattern))):
    try:
      os.unlink(path)
      removed.append(path)
    except FileNotFoundError:
      pass
  return removed


class Slot(NamedTuple):
  """A frame being written: views of a ring slot's pixels (or, inline, new arrays)."""
  rgb: np.ndarray  # [H, W, 3] uint8, writable
  depth: np.ndarray | None  # [H, W] float32, writable; None without depth
  index: int  # the ring slot; -1 inline
  token: int  # the ring's token; 0 inline


class Ring:
  """The writer's ring: a file of ``slots`` slots of ``slot_bytes`` each, mapped."""

  def __init__(self, path: str, slots: int, slot_bytes: int):
    if not (isinstance(slots, int) and 1 <= slots <= MAX_SLOTS):
      raise ValueError(f'ring slots = {slots!r} must be an integer in [1, {MAX_SLOTS}]')
    self.path, self.name = path, os.path.basename(path)
    self.slots, self.slot_bytes = slots, slot_bytes
    self.token = secrets.randbits(64)
    self.size = _slot_offset(slots, slot_bytes)
    self.writes = 0
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | getattr(os, 'O_NOFOLLOW', 0), 0o600)
    try:
      try:
        os.posix_fallocate(fd, 0, self.size)
      except OSError as e:
        raise OSError(
            e.errno, f'frame ring {path}: cannot reserve {self.size / 2**20:.1f} MiB '
            f'({slots} slots of {slot_bytes / 2**20:.2f} MiB) in {os.path.dirname(path)}: '
            f'{os.strerror(e.errno)}; free space there (Docker: --shm-size), lower '
            'transport.ring_slots, or set transport.frames = "inline"') from None
      flags = mmap.MAP_SHARED | getattr(mmap, 'MAP_POPULATE', 0)
      self._map = mmap.mmap(fd, self.size, flags=flags)
    except BaseException:
      os.close(fd)
      os.unlink(path)
      raise
    os.close(fd)
    FILE_HEADER.pack_into(self._map, 0, MAGIC, slots, 0, slot_bytes, self.token)
    self._refs = messages.FrameRefTemplate(self.name, self.token)

  def claim(self, height: int, width: int, has_depth: bool) -> Slot:
    """The next slot, marked as being written, with writable views of its pixels."""
    if frame_bytes(width, height, has_depth) > self.slot_bytes:
      raise ValueError(f'frame ring {self.path}: a {width} x {height} frame needs '
                       f'{frame_bytes(width, height, has_depth)} bytes, the slots hold '
                       f'{self.slot_bytes}')
    index = self.writes % self.slots
    offset = _slot_offset(index, self.slot_bytes)
    struct.pack_into('<Q', self._map, offset, 0)  # being written
    data = offset + HEADER_BYTES
    rgb = np.frombuffer(self._map, np.uint8, height * width * 3, data).reshape(height, width, 3)
    depth = None
    if has_depth:
      depth = np.frombuffer(self._map, '<f4', height * width,
                            data + _depth_offset(width, height)).reshape(height, width)
    return Slot(rgb, depth, index, self.token)

  def publish(self, slot: Slot, seq: int, timestamp: float) -> bytearray:
    """Completes ``slot`` (the last claimed): its header, then its generation; its FrameRef."""
    if slot.token != self.token or slot.index != self.writes % self.slots:
      raise ValueError('publish takes the slot claimed last from this ring')
    height, width = slot.rgb.shape[:2]
    offset = _slot_offset(slot.index, self.slot_bytes)
    self.writes += 1
    SLOT_HEADER.pack_into(self._map, offset, 0, int(seq), width, height,
                          int(slot.depth is not None))
    struct.pack_into('<Q', self._map, offset, self.writes)  # complete
    return self._refs.encode(int(seq), float(timestamp), width, height, slot.depth is not None,
                             slot.index, self.writes)

  def close(self) -> None:
    """Unmaps and removes the file (a reader's mapping stays valid until it lets go)."""
    try:
      self._map.close()
    except BufferError:  # a view still exported: the mapping goes with it
      pass
    try:
      os.unlink(self.path)
    except FileNotFoundError:
      pass


class _Closing:
  """A context manager that calls ``close`` on exit."""

  def close(self) -> None:
    raise NotImplementedError

  def __enter__(self):
    return self

  def __exit__(self, *exc_info) -> None:
    self.close()


class FrameWriter(_Closing):
  """Encodes the source's frames: into its ring (a ``FrameRef`` message) or inline (``Frame``).

  Args:
    mode: 'ring', 'inline', or 'auto' (the ring, falling back to inline
      when it cannot be made; logged).
    ring_dir: where ring files live (a tmpfs: ``/dev/shm``).
    run_key: the run's key (``run_key(run_dir)``), the start of the names.
    slots: frames the ring holds: how far a reader may fall behind.
  """

  def __init__(self, mode: str = 'auto', *, ring_dir: str = '/dev/shm', run_key: str = 'run',
               slots: int = 8):
    if mode not in MODES:
      raise ValueError(f'frames = {mode!r} must be one of {MODES}')
    self.mode, self.ring_dir, self.slots = mode, ring_dir, slots
    self._prefix = _prefix(run_key)
    self._made = 0
    self.ring: Ring | None = None
    self.claimed: Slot | None = None  # claimed, not yet published
    self.inline = mode == 'inline'
    if mode == 'auto' and not os.path.isdir(ring_dir):
      log.warning('frames: no ring directory %s; frames travel inline', ring_dir)
      self.inline = True

  @classmethod
  def for_run(cls, config, run_dir: str) -> FrameWriter:
    """From a ``transport.TransportConfig`` (frames, ring_dir, ring_slots; remote: inline)."""
    mode = 'inline' if config.allow_remote and config.frames == 'auto' else config.frames
    return cls(mode, ring_dir=config.ring_dir, run_key=run_key(run_dir), slots=config.ring_slots)

  def claim(self, height: int, width: int, has_depth: bool) -> Slot:
    """Room for the next frame, to capture or render into; then ``publish`` it.

    Through the ring, views of the next slot (no copy later); inline, new
    arrays. The slot is rewritten ``slots`` frames later: do not keep it.
    """
    if not (isinstance(height, (int, np.integer)) and isinstance(width, (int, np.integer)) and
            height > 0 and width > 0):
      raise ValueError(f'frame: size {width!r} x {height!r} must be positive integers')
    height, width = int(height), int(width)
    self.claimed = None
    if not self.inline:
      need = frame_bytes(width, height, has_depth)
      if (self.ring is not None and need <= self.ring.slot_bytes) or self._new_ring(need):
        self.claimed = self.ring.claim(height, width, has_depth)
    if self.claimed is None:
      depth = np.empty((height, width), np.float32) if has_depth else None
      self.claimed = Slot(np.empty((height, width, 3), np.uint8), depth, -1, 0)
    return self.claimed

  def alloc(self, height: int, width: int, has_depth: bool) -> tuple:
    """``claim``'s arrays, ``(rgb, depth)``: a frame source's ``read(alloc=...)``."""
    slot = self.claim(height, width, has_depth)
    return slot.rgb, slot.depth

  def publish(self, seq: int, timestamp: float, slot: Slot | None = None) -> bytearray:
    """The message of a claimed frame (default the last): a FrameRef to its slot, or a Frame."""
    slot = self.claimed if slot is None else slot
    if slot is None:
      raise ValueError('publish: no frame was claimed')
    if not (isinstance(seq, (int, np.integer)) and 0 <= seq < 1 << 64):
      raise ValueError(f'frame: seq = {seq!r} must be an integer in [0, 2^64)')
    if not (isinstance(timestamp, (int, float, np.floating)) and math.isfinite(timestamp)):
      raise ValueError(f'frame: timestamp = {timestamp!r} must be a finite number')
    self.claimed = None
    if slot.index < 0:
      return messages.encode(messages.FrameMessage(seq, timestamp, slot.rgb, slot.depth))
    return self.ring.publish(slot, seq, timestamp)

  def encode(self, frame: messages.FrameMessage) -> bytearray:
    """A frame's message: copied into the ring (a FrameRef), or a Frame message."""
    if self.inline:
      return messages.encode(frame)
    rgb = np.asarray(frame.rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or 0 in rgb.shape:
      raise ValueError(f'frame: rgb must be [H, W, 3] uint8 (H, W > 0), got {rgb.dtype} '
                       f'{rgb.shape}')
    height, width = rgb.shape[:2]
    depth = None if frame.depth is None else np.asarray(frame.depth)
    if depth is not None and depth.shape != (height, width):
      raise ValueError(f'frame: depth must have shape {(height, width)}, got {depth.shape}')
    slot = self.claim(height, width, depth is not None)
    np.copyto(slot.rgb, rgb)
    if depth is not None:
      np.copyto(slot.depth, depth, casting='same_kind')
    return self.publish(frame.seq, frame.timestamp)

  def _new_ring(self, need: int) -> bool:
    if self.ring is not None:
      self.ring.close()
      self.ring = None
    slot_bytes = max(1, -(-need // SLOT_GRANULE)) * SLOT_GRANULE
    name = f'{self._prefix}{os.getpid()}-{self._made}-{secrets.token_hex(4)}'
    path = os.path.join(self.ring_dir, name)
    self._made += 1
    try:
      self.ring = Ring(path, self.slots, slot_bytes)
    except OSError as e:
      if self.mode == 'ring':
        raise
      log.warning('frames: %s; frames travel inline', e.strerror or e)
      self.inline = True
      return False
    log.info('frames: ring %s, %d slots of %.2f MiB', path, self.slots, slot_bytes / 2**20)
    return True

  def close(self) -> None:
    if self.ring is not None:
      self.ring.close()
      self.ring = None


class _Mapped:
  """A reader's read-only mapping of a ring, checked against its header."""

  def __init__(self, path: str, token: int):
    fd = os.open(path, os.O_RDONLY | getattr(os, 'O_NOFOLLOW', 0))
    try:
      st = os.fstat(fd)
      if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid():
        raise ValueError(f'{path} is not a regular file of this user')
      if st.st_size < HEADER_BYTES:
        raise ValueError(f'{path}: {st.st_size} bytes, shorter than the ring header')
      self._map = mmap.mmap(fd, st.st_size, prot=mmap.PROT_READ)
    finally:
      os.close(fd)
    magic, slots, _, slot_bytes, found = FILE_HEADER.unpack_from(self._map, 0)
    if magic != MAGIC:
      self.close()
      raise ValueError(f'{path}: magic {magic!r} is not {MAGIC!r}')
    if not 1 <= slots <= MAX_SLOTS or _slot_offset(slots, slot_bytes) != st.st_size:
      self.close()
      raise ValueError(f'{path}: {slots} slots of {slot_bytes} bytes do not fill its '
                       f'{st.st_size} bytes')
    if found != token:
      self.close()
      raise ValueError(
          f'{path}: token {found:#x} is not the reference\'s {token:#x} (a newer ring)')
    self.path, self.slots, self.slot_bytes, self.token = path, slots, slot_bytes, token

  def generation(self, offset: int) -> int:
    return struct.unpack_from('<Q', self._map, offset)[0]

  def read(self, ref: messages.FrameRefMessage, copy: bool) -> messages.FrameMessage | None:
    """The slot's frame (copies, or read-only views), or None when it no longer holds ``ref``'s."""
    offset = _slot_offset(ref.slot, self.slot_bytes)
    header = SLOT_HEADER.unpack_from(self._map, offset)
    if header != (ref.generation, ref.seq, ref.width, ref.height, int(ref.has_depth)):
      return None
    data = offset + HEADER_BYTES
    count = ref.width * ref.height
    rgb = np.frombuffer(self._map, np.uint8, 3 * count, data).reshape(ref.height, ref.width, 3)
    depth = None
    if ref.has_depth:
      depth = np.frombuffer(self._map, '<f4', count,
                            data + _depth_offset(ref.width, ref.height)).reshape(
                                ref.height, ref.width)
    if copy:
      rgb = rgb.copy()
      depth = None if depth is None else depth.astype(np.float32)
      if not self.intact(ref):  # rewritten while copying
        return None
    return messages.FrameMessage(ref.seq, ref.timestamp, rgb, depth)

  def intact(self, ref: messages.FrameRefMessage) -> bool:
    return self.generation(_slot_offset(ref.slot, self.slot_bytes)) == ref.generation

  def close(self) -> None:
    try:
      self._map.close()
    except BufferError:
      pass


class FrameReader(_Closing):
  """Decodes frame buffers, ``Frame`` (inline) or ``FrameRef`` (read from the ring).

  Args:
    ring_dir: the ring directory (the writer's).
    run_key: the run's key; a reference to another run's ring is refused.

  Attributes:
    stats: ``inline`` and ``ring`` frames decoded, ``overwritten`` (the
      slot was rewritten before it was read), ``bad_ref`` (a reference to
      no usable ring; the last reason is ``last_error``).
  """

  def __init__(self, *, ring_dir: str = '/dev/shm', run_key: str = 'run'):
    self.ring_dir, self._prefix = ring_dir, _prefix(run_key)
    self.stats = dict.fromkeys(STAT_NAMES, 0)
    self.last_error = ''
    self._mapped: _Mapped | None = None

  @classmethod
  def for_run(cls, config, run_dir: str) -> FrameReader:
    return cls(ring_dir=config.ring_dir, run_key=run_key(run_dir))

  def decode(self, buf) -> messages.FrameMessage | None:
    """The frame of a verified ``frame`` or ``frame_ref`` buffer; None (counted) if unreadable.

    Raises:
      ValueError: ``buf`` is neither kind, or is malformed (as
        ``messages.decode``).
    """
    kind = messages.identify(buf)
    if kind == 'frame':
      self.stats['inline'] += 1
      return messages.decode(buf, 'frame')
    if kind != 'frame_ref':
      raise ValueError(f'a {kind} message is not a frame')
    return self.read(messages.decode(buf, 'frame_ref'))

  def read(self, ref: messages.FrameRefMessage, copy: bool = True) -> messages.FrameMessage | None:
    """The frame of a reference: copies (or read-only views), or None (counted)."""
    mapped = self._map_for(ref)
    if mapped is None:
      return None
    if ref.slot >= mapped.slots or frame_bytes(ref.width, ref.height,
                                               ref.has_depth) > mapped.slot_bytes:
      return self._bad(f'{mapped.path}: slot {ref.slot} of a {ref.width} x {ref.height} frame '
                       f'does not fit its {mapped.slots} slots of {mapped.slot_bytes} bytes')
    frame = mapped.read(ref, copy)
    if frame is None:
      self.stats['overwritten'] += 1
      return None
    self.stats['ring'] += 1
    return frame

  def view(self, buf, message=None):
    """Like ``decode`` but without copying: the frame as read-only views of its slot, and its ref.

    The views stay valid until the source rewrites the slot, ``slots``
    frames later; check ``intact(ref)`` after using them (a Frame message
    has ref None and stays intact).

    Args:
      buf: a verified ``frame`` or ``frame_ref`` buffer.
      message: its decoded message, when the receiver has it
        (``transport.FrameClient.message``): not decoded again.

    Returns:
      ``(FrameMessage or None, FrameRefMessage or None)``.
    """
    if message is None:
      kind = messages.identify(buf)
      if kind != 'frame_ref':
        return self.decode(buf), None
      message = messages.decode(buf, 'frame_ref')
    if isinstance(message, messages.FrameMessage):
      self.stats['inline'] += 1
      return message, None
    return self.read(message, copy=False), message

  def intact(self, ref: messages.FrameRefMessage | None) -> bool:
    """Whether the slot of ``ref`` (from ``view``) still holds its frame; counted if not."""
    if ref is None:
      return True
    mapped = self._mapped
    ok = mapped is not None and mapped.token == ref.token and mapped.intact(ref)
    if not ok:
      self.stats['overwritten'] += 1
      self.stats['ring'] -= 1
    return ok

  def _map_for(self, ref: messages.FrameRefMessage) -> _Mapped | None:
    current = self._mapped
    path = os.path.join(self.ring_dir, ref.ring)
    if current is not None and current.path == path and current.token == ref.token:
      return current
    if not ref.ring.startswith(self._prefix):
      return self._bad(f'ring {ref.ring!r} is not this run\'s (names start {self._prefix!r})')
    try:
      mapped = _Mapped(path, ref.token)
    except FileNotFoundError:
      return self._bad(f'ring {path} does not exist (its source stopped?)')
    except OSError as e:
      reason = 'a symbolic link' if e.errno == errno.ELOOP else os.strerror(e.errno)
      return self._bad(f'ring {path}: {reason}')
    except ValueError as e:
      return self._bad(str(e))
    if current is not None:
      current.close()
    self._mapped = mapped
    return mapped

  def _bad(self, reason: str) -> None:
    if reason != self.last_error:
      log.warning('frames: %s', reason)
    self.stats['bad_ref'] += 1
    self.last_error = reason
    return None

  def close(self) -> None:
    if self._mapped is not None:
      self._mapped.close()
      self._mapped = None


def check_settings(mapping: Mapping) -> None:
  """Raises ValueError for bad ``frames`` / ``ring_slots`` / ``ring_dir`` transport settings."""
  mode = mapping.get('frames', 'auto')
  if mode not in MODES:
    raise ValueError(f'transport.frames = {mode!r} must be one of {MODES}')
  slots = mapping.get('ring_slots', 8)
  if not (isinstance(slots, int) and not isinstance(slots, bool) and 2 <= slots <= MAX_SLOTS):
    raise ValueError(f'transport.ring_slots = {slots!r} must be an integer in [2, {MAX_SLOTS}]')
  ring_dir = mapping.get('ring_dir', '/dev/shm')
  if not isinstance(ring_dir, str) or not ring_dir:
    raise ValueError(f'transport.ring_dir = {ring_dir!r} must be a directory path')
  if mode == 'ring' and not os.path.isdir(ring_dir):
    raise ValueError(f'transport.frames = "ring", but transport.ring_dir {ring_dir} is not a '
                     'directory')
