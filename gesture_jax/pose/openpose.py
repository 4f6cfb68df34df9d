"""OpenPose per-frame JSON keypoint files: reading and writing (SPEC 2.2).

OpenPose (`--write_json DIR`) writes one file per frame named
`<video>_<12-digit frame number>_keypoints.json`:

    {"version": 1.3,
     "people": [{"person_id": [-1],
                 "pose_keypoints_2d": [x0, y0, c0, x1, y1, c1, ...],
                 "face_keypoints_2d": [],
                 "hand_left_keypoints_2d": [...63 values...],
                 "hand_right_keypoints_2d": [...63 values...],
                 "pose_keypoints_3d": [], "face_keypoints_3d": [],
                 "hand_left_keypoints_3d": [], "hand_right_keypoints_3d": []}]}

`pose_keypoints_2d` has 75 values (BODY_25) or 54 (COCO-18, converted here to
BODY_25 order); each hand has 63 values (21 points) or [] when hand detection
was off. An undetected point is (0, 0, 0). Files from OpenPose <= 1.1 use the
keys without `_2d` (`pose_keypoints`, ...); they are read too.

Choices (SPEC leaves them open):
  * Several people: the person with the highest summed pose confidence is
    returned (the thesis tracks one user, the most visible one), with that
    person's hands.
  * No person: all-zero keypoints (everything undetected).

    >>> from gesture_jax.pose import openpose
    >>> openpose.write_frame(dir / openpose.frame_filename('clip', 7), pose)
    >>> pose, hand_left, hand_right = openpose.read_frame(path)  # [25,3], [21,3], [21,3]
    >>> seq = openpose.read_sequence(dir)  # seq.pose: [T, 25, 3]
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from typing import NamedTuple

import numpy as np

from gesture_jax import files
from gesture_jax.pose import skeleton

log = logging.getLogger(__name__)

OPENPOSE_JSON_VERSION = 1.3
FRAME_DIGITS = 12
_KEYPOINTS_SUFFIX = '_keypoints.json'
# `<stem>_keypoints.json`; the stem's trailing digits (if any) are the frame number.
_STEM_RE = re.compile(r'^(?P<prefix>.*?)_?(?P<number>\d+)$')
# JSON has no NaN or inf; OpenPose (printf) writes `nan`, `-nan`, `inf`, `-inf`.
_NONFINITE_RE = re.compile(r'(?<=[\[,:\s])-?(?:nan|inf(?:inity)?)(?=[\s,\]}])', re.IGNORECASE)


class OpenPoseFormatError(ValueError):
  """An OpenPose JSON file that is malformed or has wrong keypoint counts."""


class OpenPoseSequence(NamedTuple):
  """Keypoints of one video, frames sorted by frame number.

  Attributes:
    pose: float32 [T, 25, 3] (x, y, confidence), BODY_25 order.
    hand_left: float32 [T, 21, 3].
    hand_right: float32 [T, 21, 3].
    frame_index: int64 [T], the frame numbers of the file names (gaps are
      kept), or positions 0..T-1 when the names carry no distinct numbers.
    video: the prefix of the first file name ('' for webcam output).
    bad_files: files that could not be parsed (only with strict=False; their
      frames are all-zero, i.e. undetected).
    nonfinite_files: files with NaN / inf values (read as undetected points).
  """
  pose: np.ndarray
  hand_left: np.ndarray
  hand_right: np.ndarray
  frame_index: np.ndarray
  video: str
  bad_files: tuple[str, ...] = ()
  nonfinite_files: tuple[str, ...] = ()


def frame_filename(video: str, index: int) -> str:
  """`<video>_<12-digit index>_keypoints.json`, OpenPose's file name."""
  if index < 0 or index >= 10**FRAME_DIGITS:
    raise ValueError(f'frame index {index} does not fit {FRAME_DIGITS} digits')
  return f'{video}_{index:0{FRAME_DIGITS}d}_keypoints.json'


def parse_frame_filename(name: str) -> tuple[str, int | None] | None:
  """(prefix, frame number) of an OpenPose file name, or None if it is not one.

  Every `*_keypoints.json` name OpenPose writes is one: video output
  `<video>_<12 digits>` -> (video, number); webcam output `<12 digits>` ->
  ('', number); `--image_dir` output `<image name>` -> the name without its
  trailing digits and those digits as the number, or (name, None) when the
  name does not end in digits.
  """
  base = os.path.basename(name)
  if not base.endswith(_KEYPOINTS_SUFFIX):
    return None
  stem = base[:-len(_KEYPOINTS_SUFFIX)]
  match = _STEM_RE.match(stem)
  if match is None:
    return stem, None
  return match.group('prefix'), int(match.group('number'))


def _natural_key(name: str) -> list:
  """'img2' < 'img10': digit runs compare as numbers."""
  return [int(part) if part.isdigit() else part for part in re.split(r'(\d+)', name)]


def _flat(values, what: str) -> list[float]:
  out = []
  for v in np.asarray(values, np.float32).reshape(-1):
    if not math.isfinite(v):
      raise ValueError(f'{what} has a non-finite value {v}')
    # Shortest decimal that reads back as the same float32: exact round trip
    # without 17-digit noise in the file.
    out.append(float(np.format_float_positional(v, unique=True, trim='-')))
  return out


def write_frame(path, pose: np.ndarray, hand_left: np.ndarray | None = None,
                hand_right: np.ndarray | None = None) -> None:
  """Writes one frame as OpenPose JSON with one person.

  A hand given as None is written as [] (hand detection off), as OpenPose
  does. A frame whose keypoints are all zero is written with `people: []`
  (OpenPose found nobody); it reads back as zeros either way.

  Args:
    path: destination file (use `frame_filename` for the OpenPose name).
    pose: [25, 3] (x, y, confidence), BODY_25 order.
    hand_left: [21, 3] or None.
    hand_right: [21, 3] or None.

  Raises:
    ValueError: wrong shapes or non-finite values, naming the file.
  """
  path = os.fspath(path)
  arrays = {
      'pose_keypoints_2d': (pose, skeleton.NUM_BODY_25),
      'hand_left_keypoints_2d': (hand_left, skeleton.NUM_HAND_21),
      'hand_right_keypoints_2d': (hand_right, skeleton.NUM_HAND_21)
  }
  flat = {}
  any_detected = False
  for key, (values, joints) in arrays.items():
    if values is None:
      flat[key] = []
      continue
    values = np.asarray(values, np.float32)
    if values.shape != (joints, 3):
      raise ValueError(f'{path}: {key} must be [{joints}, 3], got {values.shape}')
    try:
      flat[key] = _flat(values, key)
    except ValueError as e:
      raise ValueError(f'{path}: {e}') from None
    any_detected |= bool(np.any(values != 0))
  people = []
  if any_detected:
    people.append({
        'person_id': [-1],
        'pose_keypoints_2d': flat['pose_keypoints_2d'],
        'face_keypoints_2d': [],
        'hand_left_keypoints_2d': flat['hand_left_keypoints_2d'],
        'hand_right_keypoints_2d': flat['hand_right_keypoints_2d'],
        'pose_keypoints_3d': [],
        'face_keypoints_3d': [],
        'hand_left_keypoints_3d': [],
        'hand_right_keypoints_3d': [],
    })
  text = json.dumps({'version': OPENPOSE_JSON_VERSION, 'people': people}, separators=(',', ':'))
  with files.atomic_write(path) as f:
    f.write(text)


def _keypoints(person: dict, keys: tuple[str, ...], path: str) -> list | None:
  for key in keys:
    if key in person:
      values = person[key]
      if not isinstance(values, list):
        raise OpenPoseFormatError(f'{path}: "{key}" is not a list')
      return values
  return None


def _to_array(values: list, key: str, path: str) -> np.ndarray:
  try:
    array = np.asarray(values, np.float64)
  except (TypeError, ValueError):
    raise OpenPoseFormatError(f'{path}: "{key}" holds non-numeric values') from None
  if array.ndim != 1:
    raise OpenPoseFormatError(f'{path}: "{key}" must be a flat list of numbers')
  return array


def _points(array: np.ndarray, count: int) -> tuple[np.ndarray, int]:
  """[count, 3] float32 points; a point with a NaN or inf value becomes (0, 0, 0)
  (undetected). Returns the points and how many were non-finite."""
  points = array.reshape(count, 3)
  bad = ~np.all(np.isfinite(points), axis=-1)
  points = np.where(bad[:, None], 0.0, points)
  return points.astype(np.float32), int(bad.sum())


def _pose(person: dict, path: str) -> tuple[np.ndarray, int]:
  values = _keypoints(person, ('pose_keypoints_2d', 'pose_keypoints'), path)
  if not values:
    # Body detection off (--body 0) or key absent: nothing detected.
    return np.zeros((skeleton.NUM_BODY_25, 3), np.float32), 0
  array = _to_array(values, 'pose_keypoints_2d', path)
  if array.size == 3 * skeleton.NUM_BODY_25:
    return _points(array, skeleton.NUM_BODY_25)
  if array.size == 3 * skeleton.NUM_COCO_18:
    coco, bad = _points(array, skeleton.NUM_COCO_18)
    return skeleton.coco18_to_body25(coco).astype(np.float32), bad
  raise OpenPoseFormatError(f'{path}: "pose_keypoints_2d" has {array.size} values; expected '
                            f'{3 * skeleton.NUM_BODY_25} (BODY_25) or {3 * skeleton.NUM_COCO_18} '
                            f'(COCO-18)')


def _hand(person: dict, side: str, path: str) -> tuple[np.ndarray, int]:
  key = f'hand_{side}_keypoints_2d'
  values = _keypoints(person, (key, f'hand_{side}_keypoints'), path)
  if not values:
    return np.zeros((skeleton.NUM_HAND_21, 3), np.float32), 0
  array = _to_array(values, key, path)
  if array.size != 3 * skeleton.NUM_HAND_21:
    raise OpenPoseFormatError(f'{path}: "{key}" has {array.size} values; expected '
                              f'{3 * skeleton.NUM_HAND_21} (21 points)')
  return _points(array, skeleton.NUM_HAND_21)


class FrameData(NamedTuple):
  """One parsed frame: the chosen person's keypoints and how many points were NaN / inf."""
  pose: np.ndarray
  hand_left: np.ndarray
  hand_right: np.ndarray
  nonfinite: int


def parse_frame_data(text: str, path: str = '<string>') -> FrameData:
  """`parse_frame`, plus the count of points that held NaN or inf (now undetected)."""
  try:
    data = json.loads(_NONFINITE_RE.sub('NaN', text))
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise OpenPoseFormatError(f'{path}: malformed JSON: {e}') from None
  if not isinstance(data, dict) or not isinstance(data.get('people'), list):
    raise OpenPoseFormatError(f'{path}: not an OpenPose keypoint file (no "people" list)')
  best = None
  for i, person in enumerate(data['people']):
    if not isinstance(person, dict):
      raise OpenPoseFormatError(f'{path}: people[{i}] is not an object')
    (pose, bad_pose), (left, bad_left), (right, bad_right) = (_pose(person, path),
                                                              _hand(person, 'left', path),
                                                              _hand(person, 'right', path))
    score = float(pose[:, 2].sum())
    # Strictly greater: ties keep the first person listed.
    if best is None or score > best[0]:
      best = (score, FrameData(pose, left, right, bad_pose + bad_left + bad_right))
  if best is None:
    hand = np.zeros((skeleton.NUM_HAND_21, 3), np.float32)
    return FrameData(np.zeros((skeleton.NUM_BODY_25, 3), np.float32), hand, hand.copy(), 0)
  return best[1]


def parse_frame(text: str, path: str = '<string>') -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """`read_frame` on JSON text; `path` is only used in error messages."""
  return parse_frame_data(text, path)[:3]


def _read_text(path: str) -> str:
  try:
    with open(path, 'rb') as f:
      return f.read().decode('utf-8')
  except UnicodeDecodeError as e:
    raise OpenPoseFormatError(f'{path}: not UTF-8 text: {e}') from None


def read_frame(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Reads one OpenPose JSON frame.

  Args:
    path: a `*_keypoints.json` file.

  Returns:
    pose: float32 [25, 3] (x, y, confidence), BODY_25 order (COCO-18 input
      is converted, MidHip = mean of the hips when both are present).
    hand_left: float32 [21, 3].
    hand_right: float32 [21, 3].
    Undetected points, missing hands and frames without a person are zeros;
    points holding NaN or inf (OpenPose writes `-nan`) are undetected too;
    with several people, the one with the highest summed pose confidence.

  Raises:
    OpenPoseFormatError (a ValueError): malformed JSON, a missing "people"
      list, or a wrong keypoint count; the message names the file.
  """
  path = os.fspath(path)
  return parse_frame(_read_text(path), path)


def list_frames(directory, video: str | None = None) -> list[tuple[int, str]]:
  """(frame index, path) of the OpenPose files of one sequence in `directory`, in order.

  Every naming OpenPose writes is read (`parse_frame_filename`). One folder
  is one sequence: frames are ordered by their number when every file has
  a distinct one, else by name (natural order: 'img2' before 'img10'), and
  the index is then the position. A folder of OpenPose *video* output
  (`<video>_<12 digits>`) for several videos needs `video`.

  Args:
    directory: the folder.
    video: read only this video's files: those whose prefix is `video`, or
      (when none is) whose name starts with it. None: all files.

  Raises:
    ValueError: no keypoint files (or none of `video`), or several videos'
      output and `video` is None; the message names the folder.
  """
  directory = os.fspath(directory)
  if not os.path.isdir(directory):
    raise ValueError(f'{directory}: no such folder')
  found = []
  for name in os.listdir(directory):
    parsed = parse_frame_filename(name)
    if parsed is not None:
      found.append((name, *parsed))
  if video is not None:
    exact = [f for f in found if f[1] == video]
    found = exact or [f for f in found if f[0].startswith(video)]
  if not found:
    which = f' of video "{video}"' if video is not None else ''
    raise ValueError(f'{directory}: no OpenPose files{which} (*_keypoints.json)')
  videos = sorted(
      {prefix for name, prefix, number in found if number is not None and _is_video_frame(name)})
  if len(videos) > 1:
    which = '' if video is None else f' match video="{video}"'
    raise ValueError(f'{directory}: files of several videos {videos}{which}; pass video=... '
                     'naming one')
  numbers = [number for _, _, number in found]
  if None not in numbers and len(set(numbers)) == len(numbers):
    return sorted((number, os.path.join(directory, name)) for name, _, number in found)
  ordered = sorted(found, key=lambda f: _natural_key(f[0]))
  return [(i, os.path.join(directory, name)) for i, (name, _, _) in enumerate(ordered)]


def _is_video_frame(name: str) -> bool:
  """OpenPose's video naming: the stem ends in exactly 12 digits."""
  stem = name[:-len(_KEYPOINTS_SUFFIX)]
  digits = len(stem) - len(stem.rstrip('0123456789'))
  return digits == FRAME_DIGITS


def read_sequence(directory, video: str | None = None, *, strict: bool = True) -> OpenPoseSequence:
  """Reads all frames of one sequence (see `list_frames` for naming and order).

  Args:
    directory: folder of OpenPose `*_keypoints.json` files.
    video: which video's files to read (see `list_frames`); None: the folder.
    strict: raise on the first bad file (default); if False, a bad file's
      frame is all-zero (undetected) and its path is listed in `bad_files`.

  Returns:
    OpenPoseSequence with pose [T, 25, 3], hand_left / hand_right [T, 21, 3],
    frame_index [T] (the frame numbers, not renumbered: gaps stay visible).
    Points that held NaN or inf are undetected; the files that had any are
    listed in `nonfinite_files` and counted in one warning.

  Raises:
    ValueError: no files or several videos; with strict, any bad file.
  """
  frames = list_frames(directory, video)
  t = len(frames)
  pose = np.zeros((t, skeleton.NUM_BODY_25, 3), np.float32)
  hand_left = np.zeros((t, skeleton.NUM_HAND_21, 3), np.float32)
  hand_right = np.zeros((t, skeleton.NUM_HAND_21, 3), np.float32)
  bad, nonfinite = [], []
  for i, (_, path) in enumerate(frames):
    try:
      data = parse_frame_data(_read_text(path), path)
    except (OpenPoseFormatError, OSError) as e:
      if strict:
        raise OpenPoseFormatError(str(e)) from None
      bad.append(path)
      continue
    pose[i], hand_left[i], hand_right[i] = data.pose, data.hand_left, data.hand_right
    if data.nonfinite:
      nonfinite.append(path)
  if nonfinite:
    log.warning(
        '%s: %d of %d frames held NaN or inf keypoint values (read as undetected '
        'points), e.g. %s', directory, len(nonfinite), t, nonfinite[0])
  prefix = parse_frame_filename(frames[0][1])[0]
  return OpenPoseSequence(pose=pose, hand_left=hand_left, hand_right=hand_right,
                          frame_index=np.array([index for index, _ in frames], np.int64),
                          video=prefix, bad_files=tuple(bad), nonfinite_files=tuple(nonfinite))
