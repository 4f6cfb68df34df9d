"""Frame sources for the runtime's source node: video files, webcams, OpenSign RGB-D recordings.

The source node (thesis ch. 3.2.3: the camera process) reads frames from a
``FrameSource`` and offers them to the skeleton extractor. A source returns
one ``Capture`` per ``read`` — RGB, depth in metres when it has depth, and
its own time of the frame when it knows it — and ``None`` at the end of the
stream. ``read`` returns as fast as the frames decode; pacing at ``fps`` is
the node's job.

  * ``VideoFileSource``: a video file through OpenCV (``loop`` rewinds at
    the end). Timestamps are the video position.
  * ``WebcamSource``: an OpenCV camera by device index, with optional
    size and rate requests. A failed grab is retried; the stream ends after
    ``max_failures`` failures in a row.
  * ``OpenSignSource``: a recording of OpenSign ``.bin`` RGB-D frames
    (``data.opensign_io``, the Kinect V2 layout of ch. 3.3.1), one frame per
    file, natural-sorted by name. Depth comes in metres with NaN where the
    sensor gave none; timestamps are the file's index over ``fps``.
    Unreadable files are skipped and counted.

``open_source`` builds one from a config mapping. The synthetic scripted
scene is not a frame source here: it lives in ``runtime.scenario``.

Every source counts its frames in ``stats`` (``'read'``: frames returned,
``'bad'``: frames skipped as unreadable) and is a context manager;
``close`` may be called more than once.

Example::

    from gesture_jax.runtime import sources

    with sources.open_source({'kind': 'opensign', 'path': 'rec/', 'fps': 20.0}) as source:
      while (capture := source.read()) is not None:
        capture.rgb, capture.depth, capture.timestamp   # [H, W, 3] uint8, [H, W] m, s
      source.stats                                      # {'read': 118, 'bad': 2}
"""

from __future__ import annotations

import abc
import logging
import math
import os
import re
import time
from typing import Callable, Mapping, NamedTuple

import cv2
import numpy as np

from gesture_jax.data import opensign_io

log = logging.getLogger(__name__)

# The thesis camera rate, the default of OpenSign recordings (ch. 3.2.3: the
# pipeline ran at 20 Hz).
OPENSIGN_FPS = 20.0
MM_PER_M = 1000.0
# A webcam stream ends after this many failed grabs in a row.
MAX_FAILURES = 10
RETRY_S = 0.01
# Container frame rates outside (0, MAX_FPS) are treated as unknown.
MAX_FPS = 1000.0
KINDS = ('video', 'webcam', 'opensign')
# The config keys of each kind, besides 'kind'.
KEYS = {
    'video': ('path', 'loop'),
    'webcam': ('device', 'width', 'height', 'fps', 'max_failures'),
    'opensign': ('path', 'fps', 'loop'),
}


class Capture(NamedTuple):
  """One frame of a source.

  Attributes:
    rgb: uint8 [H, W, 3], RGB order.
    depth: float32 [H, W] metres aligned with ``rgb``, NaN where invalid;
      None when the source has no depth.
    timestamp: the source's own time of the frame in seconds (video
      position, OpenSign file index / fps), None when it has none.
  """
  rgb: np.ndarray
  depth: np.ndarray | None
  timestamp: float | None


class Closable:
  """``close`` once (``_release``), idempotent; a context manager; ``_check_open`` guards use.

  Shared by the frame sources and the skeleton backends (``runtime.skeletons``).
  """
  _closed = False
  _use = 'use'  # what a call after close was, for the error

  def close(self) -> None:
    """Releases the resources; later calls do nothing."""
    if not self._closed:
      self._closed = True
      self._release()

  def _release(self) -> None:
    """Frees the resources (called once, by ``close``)."""

  def _check_open(self) -> None:
    if self._closed:
      raise RuntimeError(f'{type(self).__name__}: {self._use} after close')

  def __enter__(self):
    return self

  def __exit__(self, *exc_info):
    self.close()


class FrameSource(Closable, abc.ABC):
  """A stream of frames (see the module docstring).

  Attributes:
    fps: the nominal frame rate, None when unknown.
    stats: ``'read'`` frames returned, ``'bad'`` frames skipped as unreadable.
  """
  fps: float | None = None
  _use = 'read'

  def __init__(self):
    self.stats = {'read': 0, 'bad': 0}
    self._closed = False

  @abc.abstractmethod
  def read(self, alloc: Alloc | None = None) -> Capture | None:
    """The next frame; None at the end of the stream.

    Args:
      alloc: ``alloc(height, width, has_depth) -> (rgb, depth)``, the arrays
        to write the frame into (the frame ring's next slot,
        ``frame_ring.FrameWriter.alloc``: the colour conversion and the depth
        scaling write there, with no copy after); the capture's arrays are
        then those. None: new arrays.
    """


# alloc(height, width, has_depth) -> (uint8 [H, W, 3], float32 [H, W] or None)
Alloc = Callable[[int, int, bool], tuple]


def _to_rgb(frame: np.ndarray, alloc: Alloc | None = None) -> np.ndarray:
  """OpenCV's BGR (or grey, or BGRA) frame -> uint8 [H, W, 3] RGB (into ``alloc``'s array)."""
  out = None if alloc is None else alloc(frame.shape[0], frame.shape[1], False)[0]
  if frame.ndim == 2:
    code = cv2.COLOR_GRAY2RGB
  elif frame.shape[2] == 4:
    code = cv2.COLOR_BGRA2RGB
  else:
    code = cv2.COLOR_BGR2RGB
  return cv2.cvtColor(frame, code) if out is None else cv2.cvtColor(frame, code, dst=out)


def _capture_fps(capture: cv2.VideoCapture) -> float | None:
  fps = float(capture.get(cv2.CAP_PROP_FPS))
  return fps if math.isfinite(fps) and 0 < fps < MAX_FPS else None


def _check_flag(value, name: str, where: str) -> bool:
  if not isinstance(value, (bool, np.bool_)):
    raise ValueError(f'{where}: {name} = {value!r} must be True or False')
  return bool(value)


def _check_positive(value, name: str, where: str, integer: bool = False):
  """``value`` if it is a finite positive number (an int when ``integer``), or None."""
  if value is None:
    return None
  kinds = (int, np.integer) if integer else (int, float, np.integer, np.floating)
  ok = isinstance(value, kinds) and not isinstance(value, bool)
  if not (ok and math.isfinite(value) and value > 0):
    what = 'a positive integer' if integer else 'a positive number'
    raise ValueError(f'{where}: {name} = {value!r} must be {what}')
  return int(value) if integer else float(value)


# ----------------------------------------------------------------------------
# Video files
# ----------------------------------------------------------------------------


class VideoFileSource(FrameSource):
  """A video file through ``cv2.VideoCapture`` (module docstring).

  Args:
    path: the video file.
    loop: start again from the first frame at the end, instead of ending.

  Raises:
    FileNotFoundError: no such file.
    ValueError: OpenCV cannot open the file or decode its first frame.
  """

  def __init__(self, path, *, loop: bool = False):
    super().__init__()
    self.path = os.fspath(path)
    self.loop = _check_flag(loop, 'loop', self.path)
    if not os.path.isfile(self.path):
      raise FileNotFoundError(f'{self.path}: no such video file')
    self._capture = self._open()
    self.fps = _capture_fps(self._capture)
    # The first frame, decoded by the check in _open, is the first one read.
    self._pending = self._next_frame()
    if self._pending is None:
      self._capture.release()
      raise ValueError(f'{self.path}: no decodable frame (damaged or truncated video)')

  def _open(self) -> cv2.VideoCapture:
    capture = cv2.VideoCapture(self.path)
    if not capture.isOpened():
      capture.release()
      raise ValueError(f'{self.path}: OpenCV cannot open it (not a video, or damaged)')
    return capture

  def _next_frame(self) -> tuple[np.ndarray, float | None] | None:
    """The next decoded (BGR) frame and its timestamp, or None."""
    ok, frame = self._capture.read()
    if not ok or frame is None:
      return None
    position = float(self._capture.get(cv2.CAP_PROP_POS_MSEC))
    timestamp = position / 1000.0 if math.isfinite(position) and position >= 0 else None
    return frame, timestamp

  def read(self, alloc: Alloc | None = None) -> Capture | None:
    self._check_open()
    decoded, self._pending = self._pending, None
    if decoded is None:
      decoded = self._next_frame()
    if decoded is None and self.loop:
      # Reopening rewinds every container; seeking does not.
      self._capture.release()
      self._capture = self._open()
      decoded = self._next_frame()
    if decoded is None:
      return None
    self.stats['read'] += 1
    return Capture(_to_rgb(decoded[0], alloc), None, decoded[1])

  def _release(self) -> None:
    self._capture.release()


# ----------------------------------------------------------------------------
# Webcams
# ----------------------------------------------------------------------------


class WebcamSource(FrameSource):
  """A camera through ``cv2.VideoCapture(device)`` (module docstring).

  Args:
    device: the camera index (``/dev/video<device>`` on Linux) or a device path.
    width, height, fps: requested capture size and rate (the camera may
      pick the nearest it supports); None leaves the camera's default.
    max_failures: failed grabs in a row that end the stream; each failure
      counts in ``stats['bad']``.

  Raises:
    OSError: OpenCV cannot open the camera.
  """

  def __init__(self, device: int | str = 0, *, width: int | None = None, height: int | None = None,
               fps: float | None = None, max_failures: int = MAX_FAILURES):
    super().__init__()
    where = f'webcam {device!r}'
    if isinstance(device, bool) or not isinstance(device, (int, np.integer, str)):
      raise ValueError(f'{where}: device must be a camera index or a device path')
    self.device = int(device) if isinstance(device, (int, np.integer)) else device
    width = _check_positive(width, 'width', where, integer=True)
    height = _check_positive(height, 'height', where, integer=True)
    fps = _check_positive(fps, 'fps', where)
    self.max_failures = _check_positive(max_failures, 'max_failures', where, integer=True)
    self._capture = cv2.VideoCapture(self.device)
    if not self._capture.isOpened():
      self._capture.release()
      raise OSError(f'{where}: OpenCV cannot open the camera (no such device, in use by another '
                    'program, or no permission)')
    for prop, value in ((cv2.CAP_PROP_FRAME_WIDTH, width), (cv2.CAP_PROP_FRAME_HEIGHT, height),
                        (cv2.CAP_PROP_FPS, fps)):
      if value is not None:
        self._capture.set(prop, value)
    self.fps = _capture_fps(self._capture) or fps

  def read(self, alloc: Alloc | None = None) -> Capture | None:
    self._check_open()
    for failures in range(1, self.max_failures + 1):
      ok, frame = self._capture.read()
      if ok and frame is not None:
        self.stats['read'] += 1
        return Capture(_to_rgb(frame, alloc), None, None)
      self.stats['bad'] += 1
      if failures < self.max_failures:
        time.sleep(RETRY_S)
    log.warning('webcam %r: %d failed grabs in a row; ending the stream', self.device,
                self.max_failures)
    return None

  def _release(self) -> None:
    self._capture.release()


# ----------------------------------------------------------------------------
# OpenSign recordings
# ----------------------------------------------------------------------------


def _natural_key(name: str) -> list:
  """'frame2' < 'frame10': digit runs compare as numbers."""
  return [int(part) if part.isdigit() else part for part in re.split(r'(\d+)', name)]


def depth_to_metres(depth_mm: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
  """OpenSign depth in millimetres -> float32 metres, NaN where invalid (``valid_depth_mask``).

  Args:
    depth_mm: [H, W] millimetres; < 1 mm, NaN and +-inf are invalid.
    out: float32 [H, W] to write into; None: a new array.

  Returns:
    float32 [H, W] metres (``out`` when given).
  """
  depth_mm = np.asarray(depth_mm, np.float32)
  valid = opensign_io.valid_depth_mask(depth_mm)
  if out is None:
    out = np.empty(depth_mm.shape, np.float32)
  np.divide(depth_mm, np.float32(MM_PER_M), out=out)
  out[~valid] = np.nan
  return out


class OpenSignSource(FrameSource):
  """An OpenSign RGB-D recording: a folder of ``.bin`` frames, or one ``.bin`` (module docstring).

  A file that ``opensign_io.read_bin`` cannot read is skipped, counted in
  ``stats['bad']`` and named in one warning; a recording none of whose
  files can be read is an error once the last one has been tried.

  Args:
    path: a folder of ``.bin`` files (natural-sorted by name: ``2.bin``
      before ``10.bin``) or a single ``.bin``.
    fps: the recording's frame rate; frame i's timestamp is i / fps (i is
      the file's position in the recording, so a skipped file leaves a gap).
    loop: start again from the first file at the end, instead of ending
      (timestamps start again at 0).

  Raises:
    FileNotFoundError: no such path, or a folder without ``.bin`` files.
    ValueError: a file that is not a ``.bin``; from ``read``, when every
      file of the recording is unreadable.
  """

  def __init__(self, path, *, fps: float = OPENSIGN_FPS, loop: bool = False):
    super().__init__()
    self.path = os.fspath(path)
    self.fps = _check_positive(fps, 'fps', self.path)
    self.loop = _check_flag(loop, 'loop', self.path)
    if os.path.isdir(self.path):
      names = sorted((n for n in os.listdir(self.path) if n.lower().endswith('.bin')),
                     key=_natural_key)
      if not names:
        raise FileNotFoundError(f'{self.path}: no .bin frames in this folder')
      self.files = [os.path.join(self.path, n) for n in names]
    elif os.path.isfile(self.path):
      if not self.path.lower().endswith('.bin'):
        raise ValueError(f'{self.path}: not an OpenSign .bin frame (expected a .bin file or a '
                         'folder of them)')
      self.files = [self.path]
    else:
      raise FileNotFoundError(f'{self.path}: no such OpenSign recording (.bin file or folder)')
    self._next = 0
    self._warned: set[str] = set()

  def read(self, alloc: Alloc | None = None) -> Capture | None:
    self._check_open()
    while True:
      if self._next == len(self.files):
        if self.stats['read'] == 0:
          raise ValueError(f'{self.path}: none of its {len(self.files)} .bin frames could be read '
                           f'(see the warnings for each)')
        if not self.loop:
          return None
        self._next = 0
      index, path = self._next, self.files[self._next]
      self._next += 1
      try:
        rgb, depth_mm = opensign_io.read_bin(path)
      except (opensign_io.BinFormatError, OSError) as e:
        self.stats['bad'] += 1
        if path not in self._warned:
          self._warned.add(path)
          log.warning('skipping the unreadable OpenSign frame %s: %s', path, e)
        continue
      self.stats['read'] += 1
      if alloc is None:
        return Capture(rgb, depth_to_metres(depth_mm), index / self.fps)
      rgb_out, depth_out = alloc(rgb.shape[0], rgb.shape[1], True)
      np.copyto(rgb_out, rgb)
      return Capture(rgb_out, depth_to_metres(depth_mm, depth_out), index / self.fps)


# ----------------------------------------------------------------------------
# From a config
# ----------------------------------------------------------------------------


def open_source(config: Mapping) -> FrameSource:
  """A frame source from a config mapping.

  Keys: ``'kind'``, one of ``KINDS``, and that kind's ``KEYS``:

    * ``'video'``: ``path``, ``loop`` (default False).
    * ``'webcam'``: ``device`` (default 0), ``width``, ``height``, ``fps``
      (requests), ``max_failures``.
    * ``'opensign'``: ``path``, ``fps`` (default 20.0), ``loop``.

  Keys of the other kinds are ignored, so one flat config can hold the
  settings of every kind. The synthetic scripted scene is not built here:
  see ``runtime.scenario``.

  Raises:
    ValueError: a missing or unknown kind, a key of no kind (naming it and
      listing the valid ones), or a missing ``path``; and the errors of the
      source's constructor.
  """
  kind, settings = split_config(
      config, 'source', KINDS, KEYS, ' (the synthetic scene is not a frame source: it lives in '
      'runtime.scenario)')
  if kind == 'webcam':
    return WebcamSource(settings.pop('device', 0), **settings)
  if 'path' not in settings:
    raise ValueError(f"source config: kind {kind!r} needs 'path'")
  path = settings.pop('path')
  if kind == 'video':
    return VideoFileSource(path, **settings)
  return OpenSignSource(path, **settings)


def split_config(config: Mapping, what: str, kinds: tuple[str, ...], keys: Mapping[str, tuple],
                 synthetic_hint: str) -> tuple[str, dict]:
  """Checks a ``{'kind': ..., <settings>}`` config and keeps the settings of its kind.

  Shared by ``open_source`` and ``skeletons.open_backend``.

  Args:
    config: the mapping (a dict or an ml_collections ConfigDict).
    what: its name in error messages ('source', 'skeleton').
    kinds: the valid kinds.
    keys: {kind: its setting keys}; a key of another kind is dropped.
    synthetic_hint: appended to the error for kind 'synthetic' (where it lives).

  Returns:
    (kind, {key: value} of that kind's keys present in ``config``).

  Raises:
    ValueError: a missing or unknown kind, or a key of no kind (listing the
      valid ones).
  """
  config = dict(config)
  kind = config.pop('kind', None)
  if kind not in kinds:
    hint = synthetic_hint if kind == 'synthetic' else ''
    raise ValueError(f"{what} config: kind = {kind!r} is not one of {', '.join(kinds)}{hint}")
  known = {key for kind_keys in keys.values() for key in kind_keys}
  unknown = sorted(set(config) - known)
  if unknown:
    valid = '; '.join(f"{k}: {', '.join(v)}" for k, v in keys.items())
    raise ValueError(f"{what} config: unknown key(s) {', '.join(map(repr, unknown))} (valid: "
                     f"kind, and per kind {valid})")
  return kind, {key: value for key, value in config.items() if key in keys[kind]}
