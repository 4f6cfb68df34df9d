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
  * Several people in a sequence: `read_sequence` follows one person
    (`gesture_jax.pose.tracking`: people are linked frame to frame by joint
    distance inside a gate; the person followed is by default the largest,
    most confident one over the first 30 frames, or the one at an index or
    nearest a pixel the caller gives). A frame without that person is
    missing (all zeros), never filled with someone else. `read_people`
    returns everyone with their track ids (the runtime's view).
  * Several people in a single file (`read_frame`): the one with the highest
    summed pose confidence, with that person's hands.
  * No person: all-zero keypoints (everything undetected).
  * Weak points: a point at or below its joint's confidence threshold is
    undetected (`gesture_jax.pose.confidence`, default OpenPose's own
    display thresholds); pass `thresholds=confidence.Thresholds(0, 0)` to
    keep every detected point.

    >>> from gesture_jax.pose import openpose
    >>> openpose.write_frame(dir / openpose.frame_filename('clip', 7), pose)
    >>> pose, hand_left, hand_right = openpose.read_frame(path)  # [25,3], [21,3], [21,3]
    >>> seq = openpose.read_sequence(dir)  # seq.pose: [T, 25, 3], seq.present: [T]
    >>> seq = openpose.read_sequence(dir, person=(640, 360))   # the one nearest that pixel
    >>> crowd = openpose.read_people(dir)  # crowd.pose[t]: [P_t, 25, 3], crowd.track_ids[t]

Why one module: the readers of one file, of everyone in a folder and of one
person through it, and the writers, share the format's key names, its
number parsing and the folder naming rules; `tracking` (which holds the
rules for whom to follow) stays separate and format-free.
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
from gesture_jax.pose import confidence, skeleton, tracking

log = logging.getLogger(__name__)

OPENPOSE_JSON_VERSION = 1.3
FRAME_DIGITS = 12
_KEYPOINTS_SUFFIX = '_keypoints.json'
# `<stem>_keypoints.json`; the stem's trailing digits (if any) are the frame number.
_STEM_RE = re.compile(r'^(?P<prefix>.*?)_?(?P<number>\d+)$')
# Wrappers that write one file per person: `<stem>_keypoints_<person>.json`.
_PERSON_FILE_RE = re.compile(r'^(?P<stem>.*)_keypoints_(?P<person>\d+)\.json$')
# JSON has no NaN or inf; OpenPose (printf) writes `nan`, `-nan`, `inf`, `-inf`.
_NONFINITE_RE = re.compile(r'(?<=[\[,:\s])-?(?:nan|inf(?:inity)?)(?=[\s,\]}])', re.IGNORECASE)


class OpenPoseFormatError(ValueError):
  """An OpenPose JSON file that is malformed or has wrong keypoint counts."""


class OpenPoseSequence(NamedTuple):
  """Keypoints of the one person followed through a video, frames in order.

  Attributes:
    pose: float32 [T, 25, 3] (x, y, confidence), BODY_25 order; zeros where
      the person is absent.
    hand_left: float32 [T, 21, 3].
    hand_right: float32 [T, 21, 3].
    frame_index: int64 [T], the frame numbers of the file names (gaps are
      kept), or positions 0..T-1 when the names carry no distinct numbers.
    video: the prefix of the first file name ('' for webcam output).
    bad_files: files that could not be parsed (only with strict=False; their
      frames are all-zero, i.e. undetected).
    nonfinite_files: files with NaN / inf values (read as undetected points).
    present: bool [T], the followed person is in the frame.
    track_id: the followed track (`read_people`'s ids); -1 when nobody is.
    num_people: int32 [T], people OpenPose listed in each frame.
    handed_over_to: the tracks followed after `track_id` closed, in order
      (`follow_person`'s hand_over).
  """
  pose: np.ndarray
  hand_left: np.ndarray
  hand_right: np.ndarray
  frame_index: np.ndarray
  video: str
  bad_files: tuple[str, ...] = ()
  nonfinite_files: tuple[str, ...] = ()
  present: np.ndarray | None = None
  track_id: int = tracking.UNTRACKED
  num_people: np.ndarray | None = None
  handed_over_to: tuple[int, ...] = ()


class OpenPosePeople(NamedTuple):
  """Every person of every frame of a video, with track ids (`tracking.track_people`).

  Attributes:
    pose: T float32 arrays [P_t, 25, 3], people in OpenPose's order.
    hand_left, hand_right: T float32 arrays [P_t, 21, 3], the same people.
    track_ids: T int arrays [P_t]: one id per person over the video, -1 for
      detections too small to track (fewer than 3 points).
    frame_index, video, bad_files, nonfinite_files: as in OpenPoseSequence.
  """
  pose: list[np.ndarray]
  hand_left: list[np.ndarray]
  hand_right: list[np.ndarray]
  track_ids: list[np.ndarray]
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
  per_person = _PERSON_FILE_RE.match(base)
  if per_person is not None:
    base = per_person.group('stem') + _KEYPOINTS_SUFFIX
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
  pose = np.asarray(pose, np.float32)
  if pose.shape != (skeleton.NUM_BODY_25, 3):
    raise ValueError(f'{path}: pose_keypoints_2d must be [{skeleton.NUM_BODY_25}, 3], '
                     f'got {pose.shape}')
  hands = [None if h is None else np.asarray(h, np.float32)[None] for h in (hand_left, hand_right)]
  any_detected = bool(np.any(pose != 0)) or any(h is not None and np.any(h != 0) for h in hands)
  write_people(path, pose[None][:int(any_detected)],
               *(h if h is None else h[:int(any_detected)] for h in hands))


def write_people(path, pose: np.ndarray, hand_left: np.ndarray | None = None,
                 hand_right: np.ndarray | None = None) -> None:
  """Writes one frame as OpenPose JSON with every person of `pose`, in that order.

  Args:
    path: destination file (use `frame_filename` for the OpenPose name).
    pose: [P, 25, 3] (x, y, confidence), BODY_25 order; P may be 0.
    hand_left: [P, 21, 3] or None (hand detection off: written as []).
    hand_right: [P, 21, 3] or None.

  Raises:
    ValueError: wrong shapes or non-finite values, naming the file.
  """
  path = os.fspath(path)
  pose = np.asarray(pose, np.float32)
  if pose.ndim != 3 or pose.shape[1:] != (skeleton.NUM_BODY_25, 3):
    raise ValueError(f'{path}: pose_keypoints_2d must be [P, {skeleton.NUM_BODY_25}, 3], '
                     f'got {pose.shape}')
  count = len(pose)
  arrays = {
      'pose_keypoints_2d': pose, 'hand_left_keypoints_2d': hand_left,
      'hand_right_keypoints_2d': hand_right
  }
  flat = {}
  for key, values in arrays.items():
    if values is None:
      flat[key] = [[] for _ in range(count)]
      continue
    joints = skeleton.NUM_BODY_25 if key.startswith('pose') else skeleton.NUM_HAND_21
    values = np.asarray(values, np.float32)
    if values.shape != (count, joints, 3):
      raise ValueError(f'{path}: {key} must be [{count}, {joints}, 3] (one per person), '
                       f'got {values.shape}')
    try:
      flat[key] = [_flat(v, key) for v in values]
    except ValueError as e:
      raise ValueError(f'{path}: {e}') from None
  people = [{
      'person_id': [-1],
      'pose_keypoints_2d': flat['pose_keypoints_2d'][i],
      'face_keypoints_2d': [],
      'hand_left_keypoints_2d': flat['hand_left_keypoints_2d'][i],
      'hand_right_keypoints_2d': flat['hand_right_keypoints_2d'][i],
      'pose_keypoints_3d': [],
      'face_keypoints_3d': [],
      'hand_left_keypoints_3d': [],
      'hand_right_keypoints_3d': [],
  } for i in range(count)]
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


class FramePeople(NamedTuple):
  """Every person of one parsed frame, in OpenPose's order.

  Attributes:
    pose: float32 [P, 25, 3]; hand_left, hand_right: float32 [P, 21, 3].
    nonfinite: how many points held NaN or inf (now undetected).
  """
  pose: np.ndarray
  hand_left: np.ndarray
  hand_right: np.ndarray
  nonfinite: int


def parse_people(
    text: str, path: str = '<string>',
    thresholds: confidence.Thresholds | None = confidence.Thresholds()
) -> FramePeople:
  """Every person of an OpenPose JSON text (`path` is only used in error messages).

  Args:
    text: the file's contents.
    path: its name, for errors.
    thresholds: points at or below these confidences become undetected
      (`confidence.drop_weak`); None keeps every point.

  Raises:
    OpenPoseFormatError: malformed JSON, no "people" list, wrong counts.
  """
  try:
    data = json.loads(_NONFINITE_RE.sub('NaN', text))
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise OpenPoseFormatError(f'{path}: malformed JSON: {e}') from None
  if not isinstance(data, dict) or not isinstance(data.get('people'), list):
    raise OpenPoseFormatError(f'{path}: not an OpenPose keypoint file (no "people" list)')
  poses, lefts, rights, nonfinite = [], [], [], 0
  for i, person in enumerate(data['people']):
    if not isinstance(person, dict):
      raise OpenPoseFormatError(f'{path}: people[{i}] is not an object')
    (pose, bad_pose), (left, bad_left), (right, bad_right) = (_pose(person, path),
                                                              _hand(person, 'left', path),
                                                              _hand(person, 'right', path))
    if thresholds is not None:
      pose, left, right = confidence.apply(thresholds, pose, left, right)
    poses.append(pose)
    lefts.append(left)
    rights.append(right)
    nonfinite += bad_pose + bad_left + bad_right

  def stack(arrays, joints):
    return np.stack(arrays) if arrays else np.zeros((0, joints, 3), np.float32)

  return FramePeople(stack(poses, skeleton.NUM_BODY_25), stack(lefts, skeleton.NUM_HAND_21),
                     stack(rights, skeleton.NUM_HAND_21), nonfinite)


def most_confident(people: np.ndarray) -> int:
  """Index of the person [P, 25, 3] with the highest summed pose confidence (-1 if P = 0;
  ties keep the first listed)."""
  if not len(people):
    return -1
  return int(np.argmax(people[:, :, 2].sum(axis=-1)))


def parse_frame_data(
    text: str, path: str = '<string>',
    thresholds: confidence.Thresholds | None = confidence.Thresholds()
) -> FrameData:
  """`parse_frame`, plus the count of points that held NaN or inf (now undetected)."""
  people = parse_people(text, path, thresholds)
  best = most_confident(people.pose)
  if best < 0:
    hand = np.zeros((skeleton.NUM_HAND_21, 3), np.float32)
    return FrameData(np.zeros((skeleton.NUM_BODY_25, 3), np.float32), hand, hand.copy(), 0)
  return FrameData(people.pose[best], people.hand_left[best], people.hand_right[best],
                   people.nonfinite)


def parse_frame(
    text: str, path: str = '<string>',
    thresholds: confidence.Thresholds | None = confidence.Thresholds()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """`read_frame` on JSON text; `path` is only used in error messages."""
  return parse_frame_data(text, path, thresholds)[:3]


def _read_text(path: str) -> str:
  try:
    with open(path, 'rb') as f:
      return f.read().decode('utf-8')
  except UnicodeDecodeError as e:
    raise OpenPoseFormatError(f'{path}: not UTF-8 text: {e}') from None


def frame_files(path) -> list[str]:
  """The files of the frame `path` names: itself, or for `<stem>_keypoints_<N>.json` (one
  file per person, as some OpenPose wrappers write) every `<stem>_keypoints_<M>.json` beside
  it, by person number."""
  path = os.fspath(path)
  match = _PERSON_FILE_RE.match(os.path.basename(path))
  if match is None:
    return [path]
  folder = os.path.dirname(path)
  people = []
  for name in os.listdir(folder or '.'):
    other = _PERSON_FILE_RE.match(name)
    if other is not None and other.group('stem') == match.group('stem'):
      people.append((int(other.group('person')), os.path.join(folder, name)))
  return [p for _, p in sorted(people)]


def read_frame_people(
    path, thresholds: confidence.Thresholds | None = confidence.Thresholds()) -> FramePeople:
  """Every person of one frame (`frame_files`: one file, or one file per person)."""
  found = [parse_people(_read_text(f), f, thresholds) for f in frame_files(path)]
  if len(found) == 1:
    return found[0]
  return FramePeople(
      *(np.concatenate([getattr(p, k)
                        for p in found])
        for k in ('pose', 'hand_left', 'hand_right')), sum(p.nonfinite for p in found))


def read_frame(
    path, thresholds: confidence.Thresholds | None = confidence.Thresholds()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Reads one OpenPose JSON frame.

  Args:
    path: a `*_keypoints.json` file.
    thresholds: points at or below these confidences are undetected
      (`confidence`; default OpenPose's display thresholds); None keeps all.

  Returns:
    pose: float32 [25, 3] (x, y, confidence), BODY_25 order (COCO-18 input
      is converted, MidHip = mean of the hips when both are present).
    hand_left: float32 [21, 3].
    hand_right: float32 [21, 3].
    Undetected points, missing hands and frames without a person are zeros;
    points holding NaN or inf (OpenPose writes `-nan`) are undetected too;
    with several people, the one with the highest summed pose confidence
    (after thresholds).

  Raises:
    OpenPoseFormatError (a ValueError): malformed JSON, a missing "people"
      list, or a wrong keypoint count; the message names the file.
  """
  people = read_frame_people(path, thresholds)
  best = most_confident(people.pose)
  if best < 0:
    hand = np.zeros((skeleton.NUM_HAND_21, 3), np.float32)
    return np.zeros((skeleton.NUM_BODY_25, 3), np.float32), hand, hand.copy()
  return people.pose[best], people.hand_left[best], people.hand_right[best]


def list_frames(directory, video: str | None = None) -> list[tuple[int, str]]:
  """(frame index, path) of the OpenPose files of one sequence in `directory`, in order.

  Every naming OpenPose writes is read (`parse_frame_filename`). One folder
  is one sequence: frames are ordered by their number when every file has
  a distinct one, else by name (natural order: 'img2' before 'img10'), and
  the index is then the position. Files named `<stem>_keypoints_<N>.json`
  (one file per person) are the people of one frame: its entry is the
  lowest N's file, and `read_frame_people` reads them all (`frame_files`).
  A folder of OpenPose *video* output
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
  found, people_of = [], {}
  for name in sorted(os.listdir(directory)):
    parsed = parse_frame_filename(name)
    if parsed is None:
      continue
    per_person = _PERSON_FILE_RE.match(name)
    if per_person is not None:  # one entry per frame: its lowest person number's file
      frame = per_person.group('stem')
      person = int(per_person.group('person'))
      if frame in people_of and people_of[frame][0] < person:
        continue
      if frame in people_of:
        found.remove(people_of[frame][1])
      people_of[frame] = (person, (name, *parsed))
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
  per_person = _PERSON_FILE_RE.match(name)
  stem = per_person.group('stem') if per_person else name[:-len(_KEYPOINTS_SUFFIX)]
  digits = len(stem) - len(stem.rstrip('0123456789'))
  return digits == FRAME_DIGITS


def read_people(directory, video: str | None = None, *, strict: bool = True,
                thresholds: confidence.Thresholds | None = confidence.Thresholds(),
                **track_options) -> OpenPosePeople:
  """Every person of every frame of one sequence, with track ids.

  Args:
    directory: folder of OpenPose `*_keypoints.json` files (`list_frames`).
    video: which video's files to read; None: the folder.
    strict: raise on the first bad file (default); if False, a bad file's
      frame has nobody in it and its path is listed in `bad_files`.
    thresholds: per-joint confidence thresholds (`confidence`); None keeps
      every detected point.
    **track_options: `tracking.track_people` options (gate_px,
      gate_fraction, max_missed, min_joints).

  Returns:
    OpenPosePeople. Points that held NaN or inf are undetected; the files
    that had any are listed in `nonfinite_files` and counted in one warning.

  Raises:
    ValueError: no files or several videos; with strict, any bad file.
  """
  frames = list_frames(directory, video)
  empty_pose = np.zeros((0, skeleton.NUM_BODY_25, 3), np.float32)
  empty_hand = np.zeros((0, skeleton.NUM_HAND_21, 3), np.float32)
  poses, lefts, rights, bad, nonfinite = [], [], [], [], []
  for _, path in frames:
    try:
      people = read_frame_people(path, thresholds)
    except (OpenPoseFormatError, OSError) as e:
      if strict:
        raise OpenPoseFormatError(str(e)) from None
      bad.append(path)
      people = FramePeople(empty_pose, empty_hand, empty_hand, 0)
    poses.append(people.pose)
    lefts.append(people.hand_left)
    rights.append(people.hand_right)
    if people.nonfinite:
      nonfinite.append(path)
  if nonfinite:
    log.warning(
        '%s: %d of %d frames held NaN or inf keypoint values (read as undetected '
        'points), e.g. %s', directory, len(nonfinite), len(frames), nonfinite[0])
  ids = tracking.track_people(poses, **track_options)
  return OpenPosePeople(pose=poses, hand_left=lefts, hand_right=rights, track_ids=ids,
                        frame_index=np.array([index for index, _ in frames],
                                             np.int64), video=parse_frame_filename(frames[0][1])[0],
                        bad_files=tuple(bad), nonfinite_files=tuple(nonfinite))


def follow_person(people: OpenPosePeople, person: int | tuple[float, float] | None = None, *,
                  first_frames: int = 30, hand_over: bool = True) -> OpenPoseSequence:
  """The one person of `people` to follow, as an OpenPoseSequence.

  Args:
    people: `read_people`'s result.
    person: None: the largest, most confident person over the first
      `first_frames` frames with anyone in them (`tracking.select_track`'s
      'largest_confident'); an int: that index in OpenPose's order in the
      first frame with anyone tracked; (x, y): the person whose neck, where
      first seen, is nearest that pixel.
    first_frames: the window of the default rule.
    hand_over: when the person's track closes (missing for longer than the
      tracker's max_missed frames), go on with a track that starts after it
      (`tracking.hand_over_chain`: never one of the people seen beside them).

  Returns:
    OpenPoseSequence; frames without that person are zeros and
    `present` False. With nobody tracked in any frame: all zeros, track -1.
  """
  t = len(people.pose)
  counts = np.array([len(p) for p in people.pose], np.int32)
  common = dict(frame_index=people.frame_index, video=people.video, bad_files=people.bad_files,
                nonfinite_files=people.nonfinite_files, num_people=counts)
  pose = np.zeros((t, skeleton.NUM_BODY_25, 3), np.float32)
  left = np.zeros((t, skeleton.NUM_HAND_21, 3), np.float32)
  right = np.zeros((t, skeleton.NUM_HAND_21, 3), np.float32)
  present = np.zeros(t, bool)
  if not any(np.any(ids >= 0) for ids in people.track_ids):
    return OpenPoseSequence(pose=pose, hand_left=left, hand_right=right, present=present, **common)
  if person is None:
    chosen = tracking.select_track(people.pose, people.track_ids, first_frames=first_frames)
  elif isinstance(person, (int, np.integer)):
    chosen = tracking.select_track(people.pose, people.track_ids, index=int(person))
  else:
    point = tuple(float(v) for v in person)
    if len(point) != 2:
      raise ValueError(f'person must be None, an index or an (x, y) pixel, got {person!r}')
    chosen = tracking.select_track(people.pose, people.track_ids, point=point)
  chain = [chosen]
  if hand_over:
    chain = tracking.hand_over_chain(people.pose, people.track_ids, chosen,
                                     first_frames=first_frames)
  for k in chain:  # the chain's tracks never share a frame
    p, here = tracking.follow(people.pose, k, people.track_ids)
    pose[here] = p[here]
    left[here] = tracking.follow(people.hand_left, k, people.track_ids)[0][here]
    right[here] = tracking.follow(people.hand_right, k, people.track_ids)[0][here]
    present |= here
  return OpenPoseSequence(pose=pose, hand_left=left, hand_right=right, present=present,
                          track_id=int(chosen), handed_over_to=tuple(chain[1:]), **common)


def read_sequence(directory, video: str | None = None, *, strict: bool = True,
                  person: int | tuple[float, float] | None = None,
                  thresholds: confidence.Thresholds | None = confidence.Thresholds(),
                  first_frames: int = 30, hand_over: bool = True,
                  **track_options) -> OpenPoseSequence:
  """Reads one person's keypoints through one sequence.

  `read_people` (every person, tracked), then `follow_person` (the rule
  for which person; frames without them are missing, never someone else).

  Args:
    directory: folder of OpenPose `*_keypoints.json` files.
    video: which video's files to read (see `list_frames`); None: the folder.
    strict: raise on the first bad file (default); if False, a bad file's
      frame is all-zero (undetected) and its path is listed in `bad_files`.
    person: which person (`follow_person`); None: the largest, most
      confident one over the first `first_frames` frames.
    thresholds: per-joint confidence thresholds (`confidence`); None keeps
      every detected point.
    first_frames: the window of the default person rule.
    hand_over: go on with a later track when the person's track closes
      (`follow_person`).
    **track_options: `tracking.track_people` options.

  Returns:
    OpenPoseSequence with pose [T, 25, 3], hand_left / hand_right [T, 21, 3],
    frame_index [T] (the frame numbers, not renumbered: gaps stay visible),
    present [T] and the followed track id.

  Raises:
    ValueError: no files or several videos; with strict, any bad file; a
      `person` index out of range.
  """
  people = read_people(directory, video, strict=strict, thresholds=thresholds, **track_options)
  try:
    return follow_person(people, person, first_frames=first_frames, hand_over=hand_over)
  except ValueError as e:
    raise ValueError(f'{os.fspath(directory)}: {e}') from None
