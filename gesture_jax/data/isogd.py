"""ChaLearn IsoGD on-disk formats: list files, split folders, videos, synthetic ground truth.

IsoGD (thesis ch. 4.2.1, SPEC 2.2) holds one RGB (``M_``) and one depth
(``K_``) video per sample, 200 videos per numbered folder, and one list file
per split whose lines read

    train/001/M_00001.avi train/001/K_00001.avi 10

(RGB video, depth video, label; paths relative to the data set root, labels
1-based: 1..249 in IsoGD). The split folders are ``train``, ``valid`` and
``test`` on disk, as in the real data set; Python code says ``train``,
``validation``, ``test`` (`gesture_jax.data.splits.SPLITS`) and
`SPLIT_FOLDERS` maps one to the other.

The synthetic upper-body world (`gesture_jax.data.synthetic.upper_body`)
writes the same layout plus, per video,

    openpose/train/001/M_00001/M_00001_<12 digits>_keypoints.json   OpenPose JSON per frame
    ground_truth/train/001/M_00001.npz                              `GROUND_TRUTH` arrays

and encodes depth in the ``K_`` videos as 8-bit grey (`encode_depth`).
Each format has one writer and one reader here:

    >>> rows = [isogd.ListEntry('train/001/M_00001.avi', 'train/001/K_00001.avi', 10)]
    >>> isogd.write_list_file(isogd.list_path(root, 'train'), rows)
    >>> entries = isogd.read_list_file(isogd.list_path(root, 'train')).entries
    >>> gt = isogd.read_ground_truth(isogd.ground_truth_path(root, entries[0].rgb),
    ...                              keys=('neck_depth', 'wrist_depth'))

Whole data sets (the released layout of the ChaLearn archives, or the flat
one above) are read into samples by `gesture_jax.data.isogd_layout`.

Why one module: like a TFDS builder's module, it holds one data set's
on-disk formats, each with its one writer beside its one reader (lists,
videos, depth encoding, ground truth), so that the synthetic world and the
reader cannot drift apart.
"""

from __future__ import annotations

import io
import os
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from typing import NamedTuple

import cv2
import numpy as np

from gesture_jax import files
from gesture_jax.kinematics import body
from gesture_jax.pose import skeleton

# Python split name -> IsoGD folder (and list-file prefix) name.
SPLIT_FOLDERS = {'train': 'train', 'validation': 'valid', 'test': 'test'}
# IsoGD: train/001 holds M_00001..M_00200, train/002 M_00201.., ...
VIDEOS_PER_FOLDER = 200
# Labels in list files start at 1 (IsoGD); the .npz `label` is 0-based.
LABEL_BASE = 1

# ---------------------------------------------------------------- layout --


def split_folder(split: str) -> str:
  """The on-disk folder of a split: 'validation' -> 'valid'."""
  if split not in SPLIT_FOLDERS:
    raise ValueError(f'unknown split {split!r}; expected one of {tuple(SPLIT_FOLDERS)}')
  return SPLIT_FOLDERS[split]


def list_path(root: str | os.PathLike, split: str) -> str:
  """`root/<folder>_list.txt` of a split ('validation' -> valid_list.txt)."""
  return os.path.join(os.fspath(root), f'{split_folder(split)}_list.txt')


def video_name(index: int) -> tuple[str, str, str]:
  """(folder, M name, K name) of the 1-based video number: ('001', 'M_00001', 'K_00001')."""
  return f'{(index - 1) // VIDEOS_PER_FOLDER + 1:03d}', f'M_{index:05d}', f'K_{index:05d}'


def video_stem(rgb: str) -> str:
  """'train/001/M_00001.avi' -> 'train/001/M_00001' (the key of a video's side files)."""
  return os.path.splitext(rgb)[0]


def openpose_dir(root: str | os.PathLike, rgb: str) -> str:
  """The folder of a video's per-frame OpenPose JSON: `root/openpose/<stem>`."""
  return os.path.join(os.fspath(root), 'openpose', video_stem(rgb))


def ground_truth_path(root: str | os.PathLike, rgb: str) -> str:
  """A video's ground-truth file: `root/ground_truth/<stem>.npz`."""
  return os.path.join(os.fspath(root), 'ground_truth', video_stem(rgb) + '.npz')


# ------------------------------------------------------------- list files --


class ListEntry(NamedTuple):
  """One list-file line: RGB video, depth video (relative paths), 1-based label."""
  rgb: str
  depth: str
  label: int


class SkippedLine(NamedTuple):
  """A malformed list-file line: its 1-based number, its text and what is wrong."""
  line_number: int
  text: str
  reason: str


class ListFile(NamedTuple):
  """What `read_list_file` found: the entries and the skipped lines (in order)."""
  entries: list[ListEntry]
  skipped: list[SkippedLine]


def format_list_line(entry: ListEntry) -> str:
  """The on-disk form of one entry, without the newline: 'train/001/M_00001.avi ... 10'."""
  rgb, depth, label = entry
  for what, value in (('rgb', rgb), ('depth', depth)):
    if not isinstance(value, str) or not value or any(c.isspace() for c in value):
      raise ValueError(f'list entry {what} path must be a non-empty string without '
                       f'whitespace, got {value!r}')
  if isinstance(label, bool) or not isinstance(label, (int, np.integer)):
    raise ValueError(f'list entry label must be an integer, got {label!r}')
  return f'{rgb} {depth} {int(label)}'


def _parse_list_line(line: str) -> ListEntry:
  parts = line.split()
  if len(parts) != 3:
    raise ValueError(f'expected "<M video> <K video> <label>", got {line.rstrip()!r}')
  try:
    label = int(parts[2])
  except ValueError:
    raise ValueError(f'label {parts[2]!r} is not an integer') from None
  return ListEntry(parts[0], parts[1], label)


def read_list_file(path: str | os.PathLike, *, on_error: str = 'raise') -> ListFile:
  """Reads an IsoGD list file (blank lines are ignored).

  Args:
    path: the list file, e.g. `list_path(root, 'train')`.
    on_error: 'raise' (a malformed line is an error) or 'skip' (malformed
      lines are left out and returned in `skipped`).

  Returns:
    `ListFile(entries, skipped)`: entries in file order; `skipped` is empty
    with on_error='raise'.

  Raises:
    ValueError: with on_error='raise', the first malformed line, as
      '<path>:<line number>: <problem>'.
    OSError: the file cannot be read.
  """
  if on_error not in ('raise', 'skip'):
    raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
  path = os.fspath(path)
  entries, skipped = [], []
  with open(path, encoding='utf-8', errors='replace') as f:
    for number, line in enumerate(f, 1):
      if not line.strip():
        continue
      try:
        check_text(line)
        entries.append(_parse_list_line(line))
      except ValueError as e:
        if on_error == 'raise':
          raise ValueError(f'{path}:{number}: {e}') from None
        skipped.append(SkippedLine(number, line.rstrip('\n'), str(e)))
  return ListFile(entries, skipped)


def check_text(line: str) -> None:
  """Raises ValueError for a line read with errors='replace' that held bytes other than UTF-8."""
  if '\ufffd' in line:
    raise ValueError(f'bytes that are not UTF-8 text in {line.strip()!r}')


def write_list_file(path: str | os.PathLike, rows: Iterable[Sequence]) -> None:
  """Writes an IsoGD list file atomically, one `format_list_line` per row.

  Args:
    path: destination, e.g. `list_path(root, 'train')`.
    rows: `ListEntry` or (rgb, depth, label) triples.

  Raises:
    ValueError: a path with whitespace or a non-integer label (nothing is
      written).
  """
  text = ''.join(format_list_line(ListEntry(*row)) + '\n' for row in rows)
  with files.atomic_write(path, 'w') as f:
    f.write(text)


# ----------------------------------------------------------------- videos --


def write_video(path: str | os.PathLike, frames: np.ndarray, fps: float) -> None:
  """Writes uint8 frames [T, H, W, 3] (RGB) or [T, H, W] (grey) as an MJPG .avi, atomically."""
  path = os.fspath(path)
  frames = np.asarray(frames)
  if frames.dtype != np.uint8 or frames.ndim not in (3, 4) or len(frames) == 0:
    raise ValueError(f'{path}: frames must be uint8 [T, H, W(, 3)] with T >= 1, '
                     f'got {frames.dtype} {frames.shape}')
  height, width = frames.shape[1:3]
  fourcc = cv2.VideoWriter_fourcc(*'MJPG')
  # FFmpeg picks the container from the file name: the temporary name keeps
  # the extension.
  with files.atomic_path(path, keep_extension=True) as tmp:
    # FFmpeg takes grey frames as one channel (cheaper and less lossy);
    # readers get three equal channels back, as from IsoGD's K videos.
    # OpenCV's own MJPEG writer (always built in) is the fallback, with BGR
    # frames.
    grey_input = frames.ndim == 3
    writer = cv2.VideoWriter(tmp, cv2.CAP_FFMPEG, fourcc, float(fps), (width, height),
                             not grey_input)
    if not writer.isOpened():
      grey_input = False
      writer = cv2.VideoWriter(tmp, cv2.CAP_OPENCV_MJPEG, fourcc, float(fps), (width, height), True)
    try:
      if not writer.isOpened():
        raise RuntimeError(f'{path}: OpenCV cannot open an MJPG video writer')
      for frame in frames:
        if frame.ndim == 3:
          frame = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
        elif not grey_input:
          frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        writer.write(frame)
    finally:
      writer.release()


# 8-bit depth encoding of the synthetic K_*.avi: 25 mm per grey level from
# 0.5 m (255) to 6.85 m (1); 0 = no reading.
DEPTH_NEAR_M = 0.5
DEPTH_STEP_M = 0.025
DEPTH_FAR_M = DEPTH_NEAR_M + 254 * DEPTH_STEP_M  # 6.85 m, grey level 1
DEPTH_FORMULA = ('grey = 255 - round((depth_m - near_m) / step_m), clipped to 1..255; '
                 '0 = no reading')


def encode_depth(depth_m) -> np.ndarray:
  """Depth in metres -> 8-bit grey of a synthetic K_*.avi (`DEPTH_FORMULA`).

  Args:
    depth_m: [...] metres; 0, negative, NaN and inf are "no reading".

  Returns:
    uint8 [...]: 1..255, 0 where there is no reading.
  """
  depth_m = np.asarray(depth_m, np.float32)
  valid = np.isfinite(depth_m) & (depth_m > 0)
  level = 255.0 - np.round((np.where(valid, depth_m, DEPTH_FAR_M) - DEPTH_NEAR_M) / DEPTH_STEP_M)
  return np.where(valid, np.clip(level, 1, 255), 0).astype(np.uint8)


def decode_depth(grey) -> np.ndarray:
  """8-bit grey of a synthetic K_*.avi -> depth in metres (NaN where 0 = no reading).

  Args:
    grey: [...] grey levels (any integer or float dtype).

  Returns:
    float32 [...] metres.
  """
  grey = np.asarray(grey).astype(np.float32)
  return np.where(grey > 0, DEPTH_NEAR_M + (255.0 - grey) * DEPTH_STEP_M, np.nan)


# ------------------------------------------------------------ ground truth --


class Field(NamedTuple):
  """One array of a ground-truth file.

  Attributes:
    shape: its shape; 'T' is the number of frames of the video.
    dtype: numpy dtype name, or 'str' for a unicode string (array).
    doc: what it holds.
  """
  shape: tuple
  dtype: str
  doc: str


_J, _A, _H = body.NUM_KEYPOINTS, body.NUM_ANGLES, skeleton.NUM_HAND_21
# Head points: head centre, REye, LEye, REar, LEar.
HEAD_POINTS = 5

# The ground-truth .npz of one synthetic video: one .npy per key, written
# with fixed zip timestamps (`write_ground_truth`). Camera frame: x right,
# y down, z forward (metres); keypoints in `body.KEYPOINT_NAMES` order;
# (left, right) pairs in that order.
GROUND_TRUTH = {
    'joints3d':
        Field(('T', _J, 3), 'float32', 'model keypoints, camera frame, metres'),
    'joints2d':
        Field(('T', _J, 2), 'float32', 'clean projected keypoints, pixels'),
    'neck_depth':
        Field(('T',), 'float32', 'joints3d[:, Neck, 2]'),
    'wrist_depth':
        Field(('T', 2), 'float32', '(left, right) camera z of the wrists'),
    'hand_boxes':
        Field(('T', 2, 4), 'float32',
              '(left, right) x (cx, cy, side_px, angle_rad): centre = mean of the '
              '21 true hand joints (eq. 4.4), side = focal_px x 0.25 m / wrist '
              'depth (SPEC 3), angle = atan2 of wrist - elbow in the image '
              '(`hands.forearm_box` convention)'),
    'angles':
        Field(('T', _A), 'float32', 'joint angles of the body model (Table 5.1)'),
    'subject':
        Field((), 'int64', 'subject index'),
    'label':
        Field((), 'int64', 'class label, 0-based (list files: label + 1)'),
    'label_name':
        Field((), 'str', 'class name (classes.txt)'),
    'fps':
        Field((), 'float64', 'frame rate'),
    'focal_px':
        Field((), 'float64', 'focal length, pixels'),
    'handedness':
        Field((), 'str', "the gesturing hand, 'left' or 'right'"),
    'hand_joints2d':
        Field(('T', 2, _H, 2), 'float32', '(left, right) true hand joints, pixels'),
    'hand_shape':
        Field(('T', 2), 'str', "(left, right) OpenSign label each hand shows, 'None' when relaxed"),
    'head3d':
        Field(('T', HEAD_POINTS, 3), 'float32', 'head points, camera frame'),
    'head2d':
        Field(('T', HEAD_POINTS, 2), 'float32', 'head points, pixels'),
    'camera_K':
        Field((3, 3), 'float32', 'intrinsics'),
    'camera_R':
        Field((3, 3), 'float32', 'rotation body -> camera (P_cam = R P + t)'),
    'camera_t':
        Field((3,), 'float32', 'translation body -> camera, metres'),
    'height_m':
        Field((), 'float64', "the subject's stature"),
    'keypoint_jitter_px':
        Field((), 'float64', 'sigma of the OpenPose JSON pixel jitter'),
    'envelope':
        Field(('T',), 'float32', '0 rest .. 1 gesturing'),
}


class GroundTruthError(ValueError):
  """A ground-truth file that does not match `GROUND_TRUTH`; the message names the file."""


def _check_field(path: str, key: str, value: np.ndarray, frames: dict) -> None:
  """Checks one array's kind and shape; `frames` remembers T from the first per-frame key."""
  field = GROUND_TRUTH[key]
  if field.dtype == 'str':
    ok = value.dtype.kind == 'U'
  else:
    ok = value.dtype.kind in 'biuf'
  if not ok:
    raise GroundTruthError(f'{path}: {key} must be {field.dtype}, got {value.dtype}')
  if len(value.shape) != len(field.shape):
    raise GroundTruthError(f'{path}: {key} must have shape {field.shape}, got {value.shape}')
  for want, got in zip(field.shape, value.shape):
    if want == 'T':
      if 'T' not in frames:
        frames['T'], frames['key'] = got, key
      elif got != frames['T']:
        raise GroundTruthError(f'{path}: {key} has {got} frames, {frames["key"]} has '
                               f'{frames["T"]}')
    elif want != got:
      raise GroundTruthError(f'{path}: {key} must have shape {field.shape}, got {value.shape}')


def write_ground_truth(path: str | os.PathLike, arrays: Mapping[str, np.ndarray]) -> None:
  """Writes one video's ground truth as .npz, atomically and byte-reproducibly.

  Numeric arrays are cast to their `GROUND_TRUTH` dtype. The zip members are
  written in sorted key order, uncompressed, with a fixed timestamp, so the
  same arrays always give the same bytes.

  Args:
    path: destination, e.g. `ground_truth_path(root, 'train/001/M_00001.avi')`.
    arrays: every key of `GROUND_TRUTH`, shaped as listed there.

  Raises:
    GroundTruthError (a ValueError): a missing or unknown key, or a wrong
      kind or shape; nothing is written.
  """
  path = os.fspath(path)
  missing = sorted(set(GROUND_TRUTH) - set(arrays))
  unknown = sorted(set(arrays) - set(GROUND_TRUTH))
  if missing or unknown:
    raise GroundTruthError(f'{path}: ground truth lacks keys {missing} / has unknown keys '
                           f'{unknown}')
  frames: dict = {}
  checked = {}
  for key in sorted(arrays):
    dtype = GROUND_TRUTH[key].dtype
    value = np.asanyarray(arrays[key])
    if dtype != 'str' and value.dtype.kind in 'biuf':
      value = np.asarray(value, dtype)
    _check_field(path, key, value, frames)
    checked[key] = value
  with files.atomic_path(path) as tmp:
    with zipfile.ZipFile(tmp, 'w', zipfile.ZIP_STORED) as zf:
      for key, value in checked.items():
        buf = io.BytesIO()
        np.lib.format.write_array(buf, value, allow_pickle=False)
        info = zipfile.ZipInfo(f'{key}.npy', date_time=(1980, 1, 1, 0, 0, 0))
        info.external_attr = 0o644 << 16
        zf.writestr(info, buf.getvalue())


def read_ground_truth(path: str | os.PathLike,
                      keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
  """Reads (some of) one video's ground-truth arrays and checks them against `GROUND_TRUTH`.

  Args:
    path: the .npz file.
    keys: the keys to read (default: all of `GROUND_TRUTH`); other arrays in
      the file are ignored.

  Returns:
    {key: array} for `keys`; 0-d arrays for the scalars. Per-frame arrays
    share their first dimension T.

  Raises:
    GroundTruthError (a ValueError): not an .npz, a missing key, a wrong
      kind or shape, or per-frame arrays whose frame counts disagree.
    FileNotFoundError: no such file.
  """
  path = os.fspath(path)
  keys = tuple(GROUND_TRUTH) if keys is None else tuple(keys)
  unknown = [k for k in keys if k not in GROUND_TRUTH]
  if unknown:
    raise ValueError(f'unknown ground-truth keys {unknown}; expected some of '
                     f'{tuple(GROUND_TRUTH)}')
  try:
    archive = np.load(path, allow_pickle=False)
  except FileNotFoundError:
    raise
  except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
    raise GroundTruthError(f'{path}: not a readable ground-truth .npz ({e})') from None
  if not isinstance(archive, np.lib.npyio.NpzFile):
    raise GroundTruthError(f'{path}: holds a single array, not a ground-truth .npz')
  with archive:
    missing = [k for k in keys if k not in archive.files]
    if missing:
      raise GroundTruthError(f'{path}: ground truth lacks keys {missing}')
    try:
      out = {k: np.asarray(archive[k]) for k in keys}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
      raise GroundTruthError(f'{path}: damaged ground-truth .npz ({e})') from None
  frames: dict = {}
  for key in keys:
    _check_field(path, key, out[key], frames)
  return out


# ------------------------------------------------------------------ videos --


class VideoInfo(NamedTuple):
  """What `probe_video` read from a video container.

  Attributes:
    frames: number of frames (the container's count, or the decoded count).
    fps: frame rate stored in the container.
    width, height: frame size in pixels (of the first decoded frame).
  """
  frames: int
  fps: float
  width: int
  height: int


class VideoError(ValueError):
  """An empty, damaged or undecodable video; the message names the file."""


def probe_video(path: str | os.PathLike, *, decode: bool = False) -> VideoInfo:
  """Opens a video with OpenCV and reads its frame count, frame rate and size.

  The first frame is always decoded (a file whose header opens but whose
  frames do not is an error). IsoGD's AVIs carry their frame rate (10 fps)
  and frame count in the container.

  Args:
    path: the video file.
    decode: decode every frame and return the decoded count (exact, and
      finds truncated files; slower) instead of the container's count.

  Returns:
    VideoInfo(frames, fps, width, height).

  Raises:
    FileNotFoundError: no such file.
    VideoError (a ValueError): an empty file, a file OpenCV cannot open or
      decode, or one without a frame rate; the message names the file.
  """
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{path}: no such video file')
  if os.path.getsize(path) == 0:
    raise VideoError(f'{path}: empty video file (0 bytes)')
  capture = cv2.VideoCapture(path)
  try:
    if not capture.isOpened():
      raise VideoError(f'{path}: OpenCV cannot open it (not a video, or damaged)')
    ok, frame = capture.read()
    if not ok or frame is None:
      raise VideoError(f'{path}: no decodable frame (damaged or truncated video)')
    fps = float(capture.get(cv2.CAP_PROP_FPS))
    if not np.isfinite(fps) or fps <= 0:
      raise VideoError(f'{path}: the container holds no frame rate (got {fps})')
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    if decode or count <= 0:
      count = 1
      while capture.grab():
        count += 1
    height, width = frame.shape[:2]
    return VideoInfo(count, fps, int(width), int(height))
  finally:
    capture.release()
