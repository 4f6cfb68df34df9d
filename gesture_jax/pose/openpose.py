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
import math
import os
import re
from typing import NamedTuple

import numpy as np

from gesture_jax import files
from gesture_jax.pose import skeleton

OPENPOSE_JSON_VERSION = 1.3
FRAME_DIGITS = 12
_FRAME_RE = re.compile(r'^(?P<video>.*)_(?P<frame>\d{12})_keypoints\.json$')


class OpenPoseFormatError(ValueError):
  """An OpenPose JSON file that is malformed or has wrong keypoint counts."""


class OpenPoseSequence(NamedTuple):
  """Keypoints of one video, frames sorted by frame number.

  Attributes:
    pose: float32 [T, 25, 3] (x, y, confidence), BODY_25 order.
    hand_left: float32 [T, 21, 3].
    hand_right: float32 [T, 21, 3].
    frame_index: int64 [T], the 12-digit frame numbers (gaps are kept).
    video: the `<video>` part of the file names.
    bad_files: files that could not be parsed (only with strict=False; their
      frames are all-zero, i.e. undetected).
  """
  pose: np.ndarray
  hand_left: np.ndarray
  hand_right: np.ndarray
  frame_index: np.ndarray
  video: str
  bad_files: tuple[str, ...] = ()


def frame_filename(video: str, index: int) -> str:
  """`<video>_<12-digit index>_keypoints.json`, OpenPose's file name."""
  if index < 0 or index >= 10**FRAME_DIGITS:
    raise ValueError(f'frame index {index} does not fit {FRAME_DIGITS} digits')
  return f'{video}_{index:0{FRAME_DIGITS}d}_keypoints.json'


def parse_frame_filename(name: str) -> tuple[str, int] | None:
  """(video, frame index) of an OpenPose file name, or None if it is not one."""
  match = _FRAME_RE.match(os.path.basename(name))
  if match is None:
    return None
  return match.group('video'), int(match.group('frame'))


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
  if not np.all(np.isfinite(array)):
    raise OpenPoseFormatError(f'{path}: "{key}" holds NaN or inf')
  return array


def _pose(person: dict, path: str) -> np.ndarray:
  values = _keypoints(person, ('pose_keypoints_2d', 'pose_keypoints'), path)
  if not values:
    # Body detection off (--body 0) or key absent: nothing detected.
    return np.zeros((skeleton.NUM_BODY_25, 3), np.float32)
  array = _to_array(values, 'pose_keypoints_2d', path)
  if array.size == 3 * skeleton.NUM_BODY_25:
    return array.reshape(skeleton.NUM_BODY_25, 3).astype(np.float32)
  if array.size == 3 * skeleton.NUM_COCO_18:
    coco = array.reshape(skeleton.NUM_COCO_18, 3)
    return skeleton.coco18_to_body25(coco).astype(np.float32)
  raise OpenPoseFormatError(f'{path}: "pose_keypoints_2d" has {array.size} values; expected '
                            f'{3 * skeleton.NUM_BODY_25} (BODY_25) or {3 * skeleton.NUM_COCO_18} '
                            f'(COCO-18)')


def _hand(person: dict, side: str, path: str) -> np.ndarray:
  key = f'hand_{side}_keypoints_2d'
  values = _keypoints(person, (key, f'hand_{side}_keypoints'), path)
  if not values:
    return np.zeros((skeleton.NUM_HAND_21, 3), np.float32)
  array = _to_array(values, key, path)
  if array.size != 3 * skeleton.NUM_HAND_21:
    raise OpenPoseFormatError(f'{path}: "{key}" has {array.size} values; expected '
                              f'{3 * skeleton.NUM_HAND_21} (21 points)')
  return array.reshape(skeleton.NUM_HAND_21, 3).astype(np.float32)


def parse_frame(text: str, path: str = '<string>') -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """`read_frame` on JSON text; `path` is only used in error messages."""
  try:
    data = json.loads(text)
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise OpenPoseFormatError(f'{path}: malformed JSON: {e}') from None
  if not isinstance(data, dict) or not isinstance(data.get('people'), list):
    raise OpenPoseFormatError(f'{path}: not an OpenPose keypoint file (no "people" list)')
  best = None
  for i, person in enumerate(data['people']):
    if not isinstance(person, dict):
      raise OpenPoseFormatError(f'{path}: people[{i}] is not an object')
    pose = _pose(person, path)
    hands = (_hand(person, 'left', path), _hand(person, 'right', path))
    score = float(pose[:, 2].sum())
    # Strictly greater: ties keep the first person listed.
    if best is None or score > best[0]:
      best = (score, pose, *hands)
  if best is None:
    return (np.zeros(
        (skeleton.NUM_BODY_25, 3), np.float32), np.zeros(
            (skeleton.NUM_HAND_21, 3), np.float32), np.zeros((skeleton.NUM_HAND_21, 3), np.float32))
  return best[1], best[2], best[3]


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
    with several people, the one with the highest summed pose confidence.

  Raises:
    OpenPoseFormatError (a ValueError): malformed JSON, a missing "people"
      list, or a wrong keypoint count; the message names the file.
  """
  path = os.fspath(path)
  try:
    with open(path, 'rb') as f:
      text = f.read().decode('utf-8')
  except UnicodeDecodeError as e:
    raise OpenPoseFormatError(f'{path}: not UTF-8 text: {e}') from None
  return parse_frame(text, path)


def list_frames(directory, video: str | None = None) -> list[tuple[int, str]]:
  """(frame index, path) of the OpenPose files in `directory`, sorted by index.

  Args:
    directory: folder with `<video>_<12 digits>_keypoints.json` files.
    video: only files of this video; None requires a single video.

  Raises:
    ValueError: no matching files, or several videos and `video` is None.
  """
  directory = os.fspath(directory)
  found = {}
  for name in os.listdir(directory):
    parsed = parse_frame_filename(name)
    if parsed is None:
      continue
    name_video, index = parsed
    if video is not None and name_video != video:
      continue
    found.setdefault(name_video, []).append((index, os.path.join(directory, name)))
  if not found:
    which = f' of video "{video}"' if video is not None else ''
    raise ValueError(f'{directory}: no OpenPose files{which} '
                     f'(<video>_<12 digits>_keypoints.json)')
  if len(found) > 1:
    raise ValueError(f'{directory}: files of several videos '
                     f'{sorted(found)}; pass video=...')
  return sorted(next(iter(found.values())))


def read_sequence(directory, video: str | None = None, *, strict: bool = True) -> OpenPoseSequence:
  """Reads all frames of one video, sorted by the 12-digit frame number.

  Args:
    directory: folder with `<video>_<12 digits>_keypoints.json` files.
    video: which video's files to read; None requires a single video.
    strict: raise on the first bad file (default); if False, a bad file's
      frame is all-zero (undetected) and its path is listed in `bad_files`.

  Returns:
    OpenPoseSequence with pose [T, 25, 3], hand_left / hand_right [T, 21, 3],
    frame_index [T] (not renumbered: gaps stay visible).

  Raises:
    ValueError: empty directory or several videos; with strict, any bad file.
  """
  frames = list_frames(directory, video)
  t = len(frames)
  pose = np.zeros((t, skeleton.NUM_BODY_25, 3), np.float32)
  hand_left = np.zeros((t, skeleton.NUM_HAND_21, 3), np.float32)
  hand_right = np.zeros((t, skeleton.NUM_HAND_21, 3), np.float32)
  bad = []
  for i, (_, path) in enumerate(frames):
    try:
      pose[i], hand_left[i], hand_right[i] = read_frame(path)
    except OpenPoseFormatError:
      if strict:
        raise
      bad.append(path)
  name = parse_frame_filename(frames[0][1])[0]
  return OpenPoseSequence(pose=pose, hand_left=hand_left, hand_right=hand_right,
                          frame_index=np.array([index for index, _ in frames],
                                               np.int64), video=name, bad_files=tuple(bad))
