"""Skeleton backends for the runtime's skeleton node: OpenPose replay and a MediaPipe worker.

The skeleton node (thesis ch. 3.2.3: the skeleton extractor) turns each
frame into body and hand keypoints through a ``SkeletonBackend``:
``extract(seq, rgb, depth)`` returns a ``Detection`` — BODY_25 body, the two
hands, the id of the person followed — or ``None`` when nobody is found.
``joint_depth_at`` then reads each joint's depth from the depth image (ch.
3.2.3: the depth at each joint makes the pseudo-3D skeleton).

  * ``OpenPoseReplay``: OpenPose JSON output written beforehand, one file
    per frame, read with ``pose.openpose`` (every naming OpenPose writes,
    old keys, NaN values). Frame ``seq`` is the seq-th file in order
    (``by='index'``) or the file numbered ``seq`` (``by='frame_number'``).
    Several people: the whole folder is tracked when the backend opens
    (``openpose.read_people``: ``pose.tracking``'s ids) and the user is
    followed as ``openpose.read_sequence`` follows them (the largest, most
    confident person over the first 30 frames, or the one given), so the
    replay returns what ``read_sequence`` reads from the folder.
  * ``MediaPipeBackend``: MediaPipe Holistic in a worker process started
    with another venv's python (MediaPipe pins protobuf < 5, which breaks
    orbax), speaking ``pose.mediapipe_worker``'s protocol over its stdin and
    stdout. Every wait has a timeout; a worker that dies is an error naming
    its exit code; ``close`` stops it.

``open_backend`` builds one from a config mapping. Ground-truth skeletons of
the synthetic scripted scene are not a backend here: see ``runtime.scenario``.

Each backend counts in ``stats``: ``'frames'`` (calls to ``extract``),
``'no_person'`` (nobody found) and ``'bad'`` (frames whose input was
unreadable, or on which the detector failed). Backends never raise on a bad
frame in the middle of a stream; they return None and count it.

Why one module: the skeleton node picks one backend by config and calls it
the same way; the backends share the ``Detection`` contract, the counting
and the joint-depth reading, and the MediaPipe backend is mostly the
worker's process management (start, timeouts, exit codes), which no other
module needs.

Example::

    from gesture_jax.runtime import skeletons

    with skeletons.open_backend({'kind': 'openpose', 'path': 'pose/clip'}) as backend:
      detection = backend.extract(seq, rgb, depth)        # Detection or None
      if detection is not None:
        z = skeletons.joint_depth_at(detection.body, depth)   # [25] m, NaN unknown
    backend = skeletons.open_backend({'kind': 'mediapipe', 'python': '.venv-mediapipe/bin/python'})
"""

from __future__ import annotations

import abc
import collections
import logging
import math
import os
import select
import shutil
import signal
import subprocess
import threading
import time
from typing import Mapping, NamedTuple

import numpy as np

import gesture_jax
from gesture_jax.pose import confidence, hands, mediapipe_worker, openpose, skeleton, tracking
from gesture_jax.runtime import sources

log = logging.getLogger(__name__)

# ch. 3.2.2 / SPEC 3: a joint's depth is the mean over a 6x6 patch at it.
DEPTH_WINDOW = hands.WRIST_PATCH
BY = ('index', 'frame_number')
KINDS = ('openpose', 'mediapipe')
# The config keys of each kind, besides 'kind'.
KEYS = {
    'openpose': ('path', 'by', 'loop', 'video', 'person'),
    'mediapipe': ('python', 'fake', 'timeout_s', 'start_timeout_s', 'min_visibility'),
}
WORKER_MODULE = 'gesture_jax.pose.mediapipe_worker'
# MediaPipe's import and model set-up take seconds; one frame, tens of ms.
START_TIMEOUT_S = 60.0
TIMEOUT_S = 5.0
# How long close() waits for the worker at each step (exit request, SIGTERM).
CLOSE_WAIT_S = 2.0
STDERR_TAIL_LINES = 30


class Detection(NamedTuple):
  """The person found in one frame.

  Attributes:
    body: float32 [25, 3] BODY_25 (x px, y px, confidence); undetected
      joints are (0, 0, 0), as OpenPose writes them (never NaN).
    left_hand: float32 [21, 3] OpenPose hand points, or None when no point
      of that hand was found.
    right_hand: float32 [21, 3] or None.
    track_id: the id of the person followed (OpenPose replay: the
      tracker's id; MediaPipe, which follows one person: 0); -1 untracked.
  """
  body: np.ndarray
  left_hand: np.ndarray | None
  right_hand: np.ndarray | None
  track_id: int = -1


class SkeletonBackend(sources.Closable, abc.ABC):
  """Frames in, keypoints out (see the module docstring).

  Attributes:
    stats: ``'frames'``, ``'no_person'``, ``'bad'`` counts.
  """

  _use = 'extract'

  def __init__(self):
    self.stats = {'frames': 0, 'no_person': 0, 'bad': 0}
    self._closed = False

  @abc.abstractmethod
  def extract(self, seq: int, rgb: np.ndarray, depth: np.ndarray | None) -> Detection | None:
    """The person in frame ``seq``, or None when nobody is detected.

    Args:
      seq: the frame's sequence number (from 0) in the stream.
      rgb: uint8 [H, W, 3].
      depth: float32 [H, W] metres (NaN invalid), or None.
    """


def _hand_or_none(hand: np.ndarray) -> np.ndarray | None:
  return np.array(hand, np.float32) if np.any(hand != 0) else None


# ----------------------------------------------------------------------------
# Depth at the joints
# ----------------------------------------------------------------------------


def joint_depth_at(body: np.ndarray, depth: np.ndarray | None,
                   window: int = DEPTH_WINDOW) -> np.ndarray:
  """Each joint's depth: the mean of the valid depth in the patch at its pixel (ch. 3.2.2).

  The patch is ``pose.hands.wrist_depth``'s, the one the hand crops use: a
  joint's pixel is its (x, y) rounded half up (column, row), and the
  ``window`` x ``window`` patch starts ``window // 2`` pixels before it (6x6:
  columns x-3 .. x+2), cut at the image border. Valid depth values are
  finite and positive.

  Args:
    body: [25, 3] (x px, y px, confidence); a joint with confidence <= 0,
      at (0, 0) or with a non-finite value is missing.
    depth: [H, W] metres (NaN or <= 0 invalid), or None.
    window: the patch's side in pixels (ch. 3.2.2: 6).

  Returns:
    float32 [25] metres; NaN for a missing joint, a joint whose pixel is
    outside the image, a patch without valid depth, or ``depth`` None.

  Raises:
    ValueError: wrong shapes, or a window that is not a positive integer.
  """
  body = np.asarray(body, np.float64)
  if body.ndim != 2 or body.shape[1] != 3:
    raise ValueError(f'joint_depth_at: body must be [J, 3] (x, y, confidence), got {body.shape}')
  if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1:
    raise ValueError(f'joint_depth_at: window = {window!r} must be a positive integer')
  out = np.full(len(body), np.nan, np.float32)
  if depth is None:
    return out
  depth = np.asarray(depth)
  if depth.ndim != 2:
    raise ValueError(f'joint_depth_at: depth must be [H, W], got {depth.shape}')
  height, width = depth.shape
  x, y, conf = body[:, 0], body[:, 1], body[:, 2]
  with np.errstate(invalid='ignore'):
    detected = np.all(np.isfinite(body), axis=1) & (conf > 0) & ~((x == 0) & (y == 0))
    col = np.floor(np.where(detected, x, -1.0) + 0.5)
    row = np.floor(np.where(detected, y, -1.0) + 0.5)
    inside = detected & (col >= 0) & (col < width) & (row >= 0) & (row < height)
  xy = np.where(inside[:, None], body[:, :2], np.nan)
  mean = hands.wrist_depth(depth, xy, patch=int(window))
  out[inside] = mean[inside]
  return out


# ----------------------------------------------------------------------------
# OpenPose replay
# ----------------------------------------------------------------------------


class OpenPoseReplay(SkeletonBackend):
  """OpenPose JSON output replayed frame by frame (module docstring).

  The folder is read and tracked once, when the backend opens. A frame
  without a file, with nobody in it, or without the person followed (a
  file of NaN values holds nobody) is None and counted in ``'no_person'``;
  a file that cannot be parsed is None, counted in ``'bad'`` and named in
  one warning.

  Args:
    path: a folder of OpenPose ``*_keypoints.json`` files of one video
      (``openpose.list_frames``).
    by: ``'index'``: frame ``seq`` is the seq-th file in order;
      ``'frame_number'``: the file whose name holds the number ``seq``
      (files without distinct numbers are numbered by position).
    loop: wrap ``seq`` around: modulo the file count (``'index'``) or the
      last frame number + 1 (``'frame_number'``); else frames past the end
      are None.
    video: which video's files to read, for a folder holding several.
    person: whom to follow (``openpose.follow_person``): None for the
      largest, most confident person over the first 30 frames, an index in
      OpenPose's order in the first frame with anyone, or an (x, y) pixel.
    thresholds: per-joint confidence thresholds (``pose.confidence``,
      default OpenPose's display thresholds, as the data preparation uses);
      None keeps every point.

  Raises:
    FileNotFoundError: no such folder.
    ValueError: no keypoint files, files of several videos without
      ``video``, a bad ``by`` or ``person``; each names the folder.
  """

  def __init__(self, path, *, by: str = 'index', loop: bool = False, video: str | None = None,
               person: int | tuple[float, float] | None = None,
               thresholds: confidence.Thresholds | None = confidence.Thresholds()):
    super().__init__()
    self.path = os.fspath(path)
    if by not in BY:
      raise ValueError(f"{self.path}: by = {by!r} must be one of {', '.join(BY)}")
    if not isinstance(loop, (bool, np.bool_)):
      raise ValueError(f'{self.path}: loop = {loop!r} must be True or False')
    if not os.path.isdir(self.path):
      raise FileNotFoundError(f'{self.path}: no such OpenPose output folder')
    self.by, self.loop = by, bool(loop)
    self.files = [p for _, p in openpose.list_frames(self.path, video)]
    people = openpose.read_people(self.path, video, strict=False, thresholds=thresholds)
    try:
      followed = openpose.follow_person(people, person)
    except ValueError as e:
      raise ValueError(f'{self.path}: {e}') from None
    self._pose, self._present = followed.pose, followed.present
    self._left, self._right = followed.hand_left, followed.hand_right
    # The track of each frame: the followed one, or the one it handed over to.
    chain = np.array([followed.track_id, *followed.handed_over_to])
    self._track = np.full(len(self.files), tracking.UNTRACKED, np.int64)
    for t, ids in enumerate(people.track_ids):
      hits = np.asarray(ids)[np.isin(ids, chain)]
      if len(hits):
        self._track[t] = hits[0]
    self._bad = set(people.bad_files)
    self._warned: set[str] = set()
    numbers = [int(n) for n in people.frame_index]
    self._row = {n: t for t, n in enumerate(numbers)}
    self._period = len(numbers) if by == 'index' else max(numbers) + 1

  def _row_of(self, seq: int) -> int | None:
    if self.loop:
      seq %= self._period
    if self.by == 'index':
      return seq if seq < len(self.files) else None
    return self._row.get(seq)

  def extract(self, seq: int, rgb: np.ndarray = None,
              depth: np.ndarray | None = None) -> Detection | None:
    """Frame ``seq``'s followed person (``rgb`` and ``depth`` are not looked at)."""
    self._check_open()
    if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or seq < 0:
      raise ValueError(f'{type(self).__name__}: seq = {seq!r} must be an integer >= 0')
    self.stats['frames'] += 1
    row = self._row_of(int(seq))
    if row is not None and self.files[row] in self._bad:
      self.stats['bad'] += 1
      if self.files[row] not in self._warned:
        self._warned.add(self.files[row])
        try:  # Once per file, for the reason.
          openpose.read_frame(self.files[row])
          reason = f'{self.files[row]}: unreadable when the replay opened'
        except (OSError, ValueError) as e:
          reason = str(e)
        log.warning('skipping frame %d: %s', seq, reason)
      return None
    if row is None or not self._present[row]:
      self.stats['no_person'] += 1
      return None
    return Detection(self._pose[row].copy(), _hand_or_none(self._left[row]),
                     _hand_or_none(self._right[row]), int(self._track[row]))


# ----------------------------------------------------------------------------
# MediaPipe in a worker process
# ----------------------------------------------------------------------------


class _WorkerGone(Exception):
  """The worker closed its end of a pipe."""


class _WorkerTimeout(Exception):
  """The worker did not answer in time."""


def _check_seconds(name: str, value) -> None:
  ok = isinstance(value, (int, float)) and not isinstance(value, bool)
  if not (ok and math.isfinite(value) and value > 0):
    raise ValueError(f'MediaPipeBackend: {name} = {value!r} must be a positive number of seconds')


def _resolve_python(python) -> str:
  """The interpreter's path; FileNotFoundError naming it when there is none."""
  python = os.fspath(python)
  if not python:
    raise FileNotFoundError("MediaPipeBackend: no python given: set 'python' to the mediapipe "
                            "venv's interpreter, e.g. .venv-mediapipe/bin/python (README)")
  if os.sep in python or (os.altsep and os.altsep in python):
    if not os.path.isfile(python):
      raise FileNotFoundError(f"MediaPipeBackend: python {python!r}: no such file (the mediapipe "
                              "venv's interpreter, e.g. .venv-mediapipe/bin/python; README)")
    return python
  found = shutil.which(python)
  if found is None:
    raise FileNotFoundError(f'MediaPipeBackend: python {python!r}: not found on PATH')
  return found


def _worker_env() -> dict[str, str]:
  """The environment of the worker: this one, with gesture_jax's source tree on PYTHONPATH.

  Only a source tree goes on the path; an installed package's folder is the
  site-packages of *this* venv, whose protobuf the mediapipe venv must not
  see (install gesture_jax there with ``pip install --no-deps .`` instead).
  """
  env = dict(os.environ)
  root = os.path.dirname(os.path.dirname(os.path.abspath(gesture_jax.__file__)))
  if os.path.basename(root) not in ('site-packages', 'dist-packages'):
    env['PYTHONPATH'] = os.pathsep.join(p for p in (root, env.get('PYTHONPATH')) if p)
  return env


class MediaPipeBackend(SkeletonBackend):
  """MediaPipe Holistic in a worker process of another venv (module docstring).

  The worker (``python -m gesture_jax.pose.mediapipe_worker``) gets one
  request per frame and answers with the keypoints
  (``pose.mediapipe_worker``'s protocol). Its stderr is kept (the last
  ``STDERR_TAIL_LINES`` lines, for error messages) and logged at debug
  level. A frame on which the detector fails is None, counted in ``'bad'``
  (the first such failure is logged as a warning). The worker exits when
  its stdin closes, so it does not outlive this process.

  Args:
    python: the interpreter of the venv with mediapipe (a path, or a name
      on PATH), e.g. ``.venv-mediapipe/bin/python``.
    fake: run the worker's deterministic fake detector (``--fake``: no
      mediapipe needed; for tests).
    timeout_s: the longest wait for one frame's reply.
    start_timeout_s: the longest wait for the worker to be ready (importing
      mediapipe and building the model take seconds).
    min_visibility: BlazePose landmarks below this visibility are undetected.

  Raises:
    FileNotFoundError: ``python`` does not exist.
    RuntimeError: the worker exited before it was ready (e.g. mediapipe is
      not installed for that python); the message holds its stderr's tail.
    TimeoutError: the worker was not ready within ``start_timeout_s``.
  """

  def __init__(self, python, *, fake: bool = False, timeout_s: float = TIMEOUT_S,
               start_timeout_s: float = START_TIMEOUT_S, min_visibility: float = 0.5):
    super().__init__()
    for name, value in (('timeout_s', timeout_s), ('start_timeout_s', start_timeout_s)):
      _check_seconds(name, value)
    if not isinstance(fake, (bool, np.bool_)):
      raise ValueError(f'MediaPipeBackend: fake = {fake!r} must be True or False')
    self.python = _resolve_python(python)
    self.timeout_s = float(timeout_s)
    args = ['--fake'] if fake else ['--min-visibility', repr(float(min_visibility))]
    self._stderr_tail: collections.deque[str] = collections.deque(maxlen=STDERR_TAIL_LINES)
    self._warned_error = False
    try:
      self._process = subprocess.Popen([self.python, '-m', WORKER_MODULE, *args],
                                       stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                       stderr=subprocess.PIPE, bufsize=0, env=_worker_env())
    except OSError as e:
      raise FileNotFoundError(f'MediaPipeBackend: cannot run python {self.python!r}: {e}') from None
    self._stderr_thread = threading.Thread(target=self._drain_stderr, daemon=True,
                                           name='mediapipe-worker-stderr')
    self._stderr_thread.start()
    self._stdin = self._process.stdin.fileno()
    self._stdout = self._process.stdout.fileno()
    os.set_blocking(self._stdin, False)
    os.set_blocking(self._stdout, False)
    try:
      flags, payload = self._receive(0, time.monotonic() + start_timeout_s)
      if not flags & mediapipe_worker.READY:
        raise RuntimeError(f'MediaPipeBackend: the worker sent flags {flags} instead of ready')
    except _WorkerGone:
      code = self._stop('gone')
      tail = self._tail()
      hint = ''
      if "No module named 'mediapipe'" in tail:
        hint = (f' (mediapipe is not installed for {self.python}: give the python of its own '
                'venv, README: pip install mediapipe==0.10.14)')
      raise RuntimeError(f'MediaPipeBackend: the worker ({self.python} -m {WORKER_MODULE}) '
                         f'{self._exit_text(code)} before it was ready{hint}; its stderr '
                         f'ended with:\n{tail}') from None
    except _WorkerTimeout:
      self._stop('kill')
      raise TimeoutError(f'MediaPipeBackend: the worker ({self.python}) was not ready within '
                         f'start_timeout_s = {start_timeout_s} s; stopped it. Its stderr ended '
                         f'with:\n{self._tail()}') from None
    except BaseException:
      self._stop('kill')
      raise
    self.description = payload.decode('utf-8', 'replace')
    log.info('MediaPipeBackend: worker %d ready (%s)', self._process.pid, self.description)

  @property
  def pid(self) -> int:
    """The worker's process id."""
    return self._process.pid

  @property
  def exit_code(self) -> int | None:
    """The worker's exit status (negative: killed by that signal); None while it runs."""
    return self._process.poll()

  # -- plumbing ----------------------------------------------------------

  def _drain_stderr(self) -> None:
    for line in iter(self._process.stderr.readline, b''):
      text = line.decode('utf-8', 'replace').rstrip('\n')
      self._stderr_tail.append(text)
      log.debug('mediapipe worker: %s', text)

  def _tail(self) -> str:
    self._stderr_thread.join(timeout=1.0)
    return '\n'.join(self._stderr_tail) or '(nothing)'

  def _write_all(self, data, deadline: float) -> None:
    view = memoryview(data).cast('B')
    while len(view):
      remaining = deadline - time.monotonic()
      if remaining <= 0:
        raise _WorkerTimeout()
      _, ready, _ = select.select([], [self._stdin], [], remaining)
      if not ready:
        continue
      try:
        written = os.write(self._stdin, view)
      except BlockingIOError:
        continue
      except (BrokenPipeError, ConnectionResetError):
        raise _WorkerGone() from None
      view = view[written:]

  def _read_exact(self, size: int, deadline: float) -> bytes:
    chunks, left = [], size
    while left:
      remaining = deadline - time.monotonic()
      if remaining <= 0:
        raise _WorkerTimeout()
      ready, _, _ = select.select([self._stdout], [], [], remaining)
      if not ready:
        continue
      try:
        chunk = os.read(self._stdout, left)
      except BlockingIOError:
        continue
      if not chunk:
        raise _WorkerGone()
      chunks.append(chunk)
      left -= len(chunk)
    return b''.join(chunks)

  def _receive(self, seq: int, deadline: float) -> tuple[int, bytes]:
    """(flags, payload) of the next reply, which must be for ``seq``."""
    header = self._read_exact(mediapipe_worker.REPLY.size, deadline)
    magic, got, flags, size = mediapipe_worker.REPLY.unpack(header)
    limit = max(mediapipe_worker.KEYPOINTS * mediapipe_worker.KEYPOINT_DTYPE.itemsize,
                mediapipe_worker.MAX_MESSAGE_BYTES)
    if magic != mediapipe_worker.REPLY_MAGIC or got != seq or size > limit:
      self._stop('kill')
      raise RuntimeError(f'MediaPipeBackend: the worker\'s reply is out of step (header '
                         f'{header!r}, expected {mediapipe_worker.REPLY_MAGIC!r}, seq {seq}, '
                         f'at most {limit} bytes); stopped it')
    return flags, self._read_exact(size, deadline)

  def _stop(self, how: str) -> int:
    """Stops the worker and returns its exit code.

    ``how``: ``'close'`` asks it to exit, then sends SIGTERM and SIGKILL
    if it does not; ``'gone'`` (it closed its end of a pipe) waits for it to
    exit, then sends SIGKILL; ``'kill'`` (its state is unknown) sends
    SIGKILL at once.
    """
    process = self._process
    if how == 'close' and process.poll() is None:
      try:
        self._write_all(mediapipe_worker.REQUEST.pack(mediapipe_worker.REQUEST_MAGIC, 0, 0, 0),
                        time.monotonic() + CLOSE_WAIT_S)
      except (_WorkerGone, _WorkerTimeout, OSError):
        pass
    for stream in (process.stdin, process.stdout):
      try:
        stream.close()
      except OSError:
        pass
    steps = {
        'close': ((None, CLOSE_WAIT_S), (signal.SIGTERM, CLOSE_WAIT_S)),
        'gone': ((None, CLOSE_WAIT_S),),
        'kill': (),
    }[how]
    for sig, wait in (*steps, (signal.SIGKILL, None)):
      if sig is not None and process.poll() is None:
        process.send_signal(sig)
      try:
        process.wait(timeout=wait)
        break
      except subprocess.TimeoutExpired:
        continue
    self._stderr_thread.join(timeout=1.0)
    process.stderr.close()
    return process.returncode

  def _exit_text(self, code: int) -> str:
    if code < 0:
      try:
        return f'was killed by signal {-code} ({signal.Signals(-code).name})'
      except ValueError:
        return f'was killed by signal {-code}'
    return f'exited with code {code}'

  def _died(self, seq: int) -> RuntimeError:
    code = self._stop('gone')
    return RuntimeError(f'MediaPipeBackend: the worker ({self.python}, pid {self.pid}) '
                        f'{self._exit_text(code)} during frame {seq}; its stderr ended with:\n'
                        f'{self._tail()}')

  # -- the backend -------------------------------------------------------

  def extract(self, seq: int, rgb: np.ndarray, depth: np.ndarray | None = None) -> Detection | None:
    """Frame ``seq``'s person from the worker (``depth`` is not looked at).

    Raises:
      ValueError: ``rgb`` is not uint8 [H, W, 3] or ``seq`` not an integer >= 0.
      RuntimeError: the worker died (naming its exit code) or is not running.
      TimeoutError: no reply within ``timeout_s``; the worker is stopped
        (its state is unknown) and later calls raise RuntimeError.
    """
    self._check_open()
    if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or seq < 0:
      raise ValueError(f'MediaPipeBackend: seq = {seq!r} must be an integer >= 0')
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or not (
        0 < rgb.shape[0] <= mediapipe_worker.MAX_SIDE and
        0 < rgb.shape[1] <= mediapipe_worker.MAX_SIDE):
      raise ValueError(f'MediaPipeBackend: rgb must be uint8 [H, W, 3] with 1 <= H, W <= '
                       f'{mediapipe_worker.MAX_SIDE}, got {rgb.dtype} {rgb.shape}')
    if self._process.returncode is not None or self._process.stdin.closed:
      raise RuntimeError(f'MediaPipeBackend: the worker is not running (exit code '
                         f'{self._process.returncode}; stopped after an earlier error)')
    seq = int(seq)
    height, width = rgb.shape[:2]
    self.stats['frames'] += 1
    deadline = time.monotonic() + self.timeout_s
    try:
      self._write_all(
          mediapipe_worker.REQUEST.pack(mediapipe_worker.REQUEST_MAGIC, seq, height, width),
          deadline)
      self._write_all(np.ascontiguousarray(rgb), deadline)
      flags, payload = self._receive(seq, deadline)
    except _WorkerGone:
      raise self._died(seq) from None
    except _WorkerTimeout:
      self._stop('kill')
      raise TimeoutError(f'MediaPipeBackend: no reply from the worker for frame {seq} within '
                         f'timeout_s = {self.timeout_s} s; stopped it') from None
    if flags & mediapipe_worker.ERROR:
      self.stats['bad'] += 1
      if not self._warned_error:
        self._warned_error = True
        log.warning(
            'MediaPipeBackend: the detector failed on frame %d (later failures are '
            'only counted): %s', seq, payload.decode('utf-8', 'replace'))
      return None
    expected = mediapipe_worker.KEYPOINTS * mediapipe_worker.KEYPOINT_DTYPE.itemsize
    if len(payload) != expected:
      self._stop('kill')
      raise RuntimeError(f'MediaPipeBackend: a reply of {len(payload)} bytes, expected '
                         f'{expected}; stopped the worker')
    if not flags & mediapipe_worker.BODY:
      self.stats['no_person'] += 1
      return None
    values = np.frombuffer(payload, mediapipe_worker.KEYPOINT_DTYPE).astype(np.float32)
    body = values[:skeleton.NUM_BODY_25 * 3].reshape(skeleton.NUM_BODY_25, 3)
    hands = values[skeleton.NUM_BODY_25 * 3:].reshape(2, skeleton.NUM_HAND_21, 3)
    return Detection(body, hands[0] if flags & mediapipe_worker.LEFT_HAND else None,
                     hands[1] if flags & mediapipe_worker.RIGHT_HAND else None, 0)

  def _release(self) -> None:
    if self._process.returncode is None:
      self._stop('close')


# ----------------------------------------------------------------------------
# From a config
# ----------------------------------------------------------------------------


def open_backend(config: Mapping) -> SkeletonBackend:
  """A skeleton backend from a config mapping.

  Keys: ``'kind'``, one of ``KINDS``, and that kind's ``KEYS``:

    * ``'openpose'``: ``path`` (required), ``by``, ``loop``, ``video``,
      ``person`` (``OpenPoseReplay``).
    * ``'mediapipe'``: ``python`` (required), ``fake``, ``timeout_s``,
      ``start_timeout_s``, ``min_visibility`` (``MediaPipeBackend``).

  Keys of the other kind are ignored, so one flat config can hold both.
  Ground-truth skeletons of the synthetic scene come from
  ``runtime.scenario``, not from here.

  Raises:
    ValueError: a missing or unknown kind, a key of no kind (naming it and
      listing the valid ones), a missing required key; and the errors of
      the backend's constructor.
  """
  kind, settings = sources.split_config(
      config, 'skeleton', KINDS, KEYS,
      ' (ground-truth skeletons of the synthetic scene come from runtime.scenario)')
  required = KEYS[kind][0]
  if required not in settings:
    raise ValueError(f"skeleton config: kind {kind!r} needs {required!r}")
  first = settings.pop(required)
  if kind == 'openpose':
    if isinstance(settings.get('person'), list):
      settings['person'] = tuple(settings['person'])
    return OpenPoseReplay(first, **settings)
  return MediaPipeBackend(first, **settings)
