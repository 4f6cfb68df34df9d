"""Praxis cognitive assessment gestures (thesis ch. 4.2.2, SPEC 2.2): a configurable reader.

Praxis (Negin et al. 2018) holds Kinect V2 recordings (RGB 960 x 540, depth
512 x 424, 25-joint skeleton) of 29 gestures, 14 of them dynamic, each
performance labelled "correct" or "incorrect" by clinicians. The thesis uses
the 14 dynamic gestures, correct performances only (1,247 videos), doubled
by horizontal mirroring (ch. 4.6.3). Its on-disk layout is not public, so
the reader is configured: a glob finds the samples (videos or folders of
frames), a regular expression with named groups reads subject, gesture,
correctness and side from each relative path, and a template names the
skeleton file (Kinect V2 text, or an OpenPose JSON folder) of each sample:

    >>> cfg = praxis.PraxisConfig(root='/data/praxis', sample_glob='*/*/*/*.avi',
    ...     path_regex=r'(?P<subject>[^/]+)/(?P<gesture>[^/]+)/(?P<correctness>[^/]+)/[^/]+',
    ...     skeleton='kinect_v2', skeleton_path='{rel}_skeleton.txt')
    >>> found = praxis.read_praxis(cfg)      # correct only, mirrored copies: 2 per video
    >>> found.samples[1].mirrored, found.gestures
    (True, ('...', ...))
    >>> pose = praxis.read_skeleton(cfg, found.samples[1]).pose   # [T, 25, 3] BODY_25, mirrored

`mirror_keypoints` / `mirror_hands` / `mirror_frames` are the pure
flips the mirrored copies get. Bad samples (missing frames or skeleton, an
unreadable video or skeleton file, an unknown correctness value) are left
out and reported, never fatal; a bad config key or value is an error that
names it.
"""

from __future__ import annotations

import collections
import dataclasses
import difflib
import glob
import logging
import os
import re
import string
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from gesture_jax.data import isogd, isogd_layout
from gesture_jax.pose import openpose
from gesture_jax.pose import skeleton as skeleton_lib

log = logging.getLogger(__name__)

# ch. 4.2.2: 29 gestures, 15 static and 14 dynamic; the thesis uses the
# dynamic ones. Their names are not in the thesis text (only in the
# confusion matrix of Fig. 4.12); they come from the data (or the config).
NUM_GESTURES = 29
NUM_DYNAMIC_GESTURES = 14
# Kinect V2 colour frames (ch. 4.2.2), the x range mirroring flips.
RGB_WIDTH, RGB_HEIGHT = 960, 540

# Kinect V2 (Kinect for Windows SDK 2.0 `JointType`) order; Left / Right are
# the person's sides.
KINECT_V2_JOINTS = ('SpineBase', 'SpineMid', 'Neck', 'Head', 'ShoulderLeft', 'ElbowLeft',
                    'WristLeft', 'HandLeft', 'ShoulderRight', 'ElbowRight', 'WristRight',
                    'HandRight', 'HipLeft', 'KneeLeft', 'AnkleLeft', 'FootLeft', 'HipRight',
                    'KneeRight', 'AnkleRight', 'FootRight', 'SpineShoulder', 'HandTipLeft',
                    'ThumbLeft', 'HandTipRight', 'ThumbRight')
NUM_KINECT_V2 = len(KINECT_V2_JOINTS)


def _kinect_partner(name: str) -> str:
  for a, b in (('Left', 'Right'), ('Right', 'Left')):
    if name.endswith(a):
      return name[:-len(a)] + b
  return name


# KINECT_V2_MIRROR[i]: the joint i becomes in a mirrored image.
KINECT_V2_MIRROR = tuple(KINECT_V2_JOINTS.index(_kinect_partner(n)) for n in KINECT_V2_JOINTS)
# BODY_25 joint <- Kinect V2 joint. OpenPose's Neck (mid-shoulders) is
# Kinect's SpineShoulder; Kinect has no nose, its Head (head centre) stands
# in; feet are the big toes; eyes, ears, small toes and heels stay missing.
BODY_25_FROM_KINECT_V2 = {
    'Nose': 'Head', 'Neck': 'SpineShoulder', 'RShoulder': 'ShoulderRight', 'RElbow': 'ElbowRight',
    'RWrist': 'WristRight', 'LShoulder': 'ShoulderLeft', 'LElbow': 'ElbowLeft',
    'LWrist': 'WristLeft', 'MidHip': 'SpineBase', 'RHip': 'HipRight', 'RKnee': 'KneeRight',
    'RAnkle': 'AnkleRight', 'LHip': 'HipLeft', 'LKnee': 'KneeLeft', 'LAnkle': 'AnkleLeft',
    'LBigToe': 'FootLeft', 'RBigToe': 'FootRight'
}
# Kinect tracking states: 0 not tracked, 1 inferred, 2 tracked -> confidence.
KINECT_STATE_CONFIDENCE = (0.0, 0.5, 1.0)

FRAME_KINDS = ('video', 'images')
SKELETON_FORMATS = ('kinect_v2', 'openpose', 'none')
# Named groups of `path_regex` the reader knows; 'gesture' is required.
REGEX_GROUPS = ('subject', 'gesture', 'correctness', 'side', 'take')
# Fields of `skeleton_path` besides the regex groups.
TEMPLATE_FIELDS = ('rel', 'stem', 'dir')
# Default layout suggestion: <subject>/<gesture>/<correct|incorrect>/<take>.avi
DEFAULT_PATH_REGEX = (r'(?P<subject>[^/]+)/(?P<gesture>[^/]+)/(?P<correctness>[^/]+)/'
                      r'(?P<take>[^/]+)\.avi')
SIDES = {'left': 'right', 'right': 'left', 'l': 'r', 'r': 'l', 'L': 'R', 'R': 'L'}


@dataclasses.dataclass(frozen=True)
class PraxisConfig:
  """Where and how the Praxis files lie (the layout is not public; see datasets/praxis).

  Attributes:
    root: the data set folder.
    sample_glob: glob (relative to root, '**' recursive) of the samples:
      video files (frames='video') or folders of frame images ('images').
    path_regex: regular expression matched against the whole relative path
      ('/' separators) of each sample; named groups: gesture (required),
      subject, correctness, side, take. A path it does not match is not a
      sample (counted in `Report.excluded`).
    frames: 'video' or 'images'.
    image_glob: the frame files inside a sample folder (frames='images'),
      in natural order.
    skeleton: 'kinect_v2' (text file: one line per frame of 25 x (x, y) or
      25 x (x, y, tracking state) colour-pixel values, separated by spaces
      or commas; or .npy [T, 25, 2 | 3]), 'openpose' (a folder of
      `*_keypoints.json`) or 'none'.
    skeleton_path: template (relative to root) of a sample's skeleton file
      or folder: `str.format` fields rel (relative sample path without
      extension), stem (its file name without extension), dir (its folder)
      and the regex groups.
    gestures: the class names in label order; None: the sorted distinct
      gesture values found (after `correct_only`). Samples of other gestures
      (e.g. the 15 static ones) are excluded.
    correct_only: keep only performances rated correct (the thesis).
    correct_values, incorrect_values: correctness group values
      (case-insensitive) meaning correct / incorrect; others are reported.
    mirror: also yield every sample mirrored (flip x, swap left / right
      joints, hands and side): doubled data, as in the thesis (ch. 4.6.3).
    width: frame width in pixels the skeleton's x refers to (mirroring).
    check_videos: 'exists', 'probe' or 'decode' (`isogd.probe_video`) for
      frames='video'.
    check_skeletons: read every skeleton file while listing (bad ones are
      reported then, not at training time).
  """
  root: str
  sample_glob: str = '*/*/*/*.avi'
  path_regex: str = DEFAULT_PATH_REGEX
  frames: str = 'video'
  image_glob: str = '*.png'
  skeleton: str = 'kinect_v2'
  skeleton_path: str = '{rel}_skeleton.txt'
  gestures: tuple[str, ...] | None = None
  correct_only: bool = True
  correct_values: tuple[str, ...] = ('correct', 'c', '1', 'true', 'yes', 'ok')
  incorrect_values: tuple[str, ...] = ('incorrect', 'i', '0', 'false', 'no', 'wrong')
  mirror: bool = True
  width: int = RGB_WIDTH
  check_videos: str = 'exists'
  check_skeletons: bool = True


CONFIG_KEYS = tuple(f.name for f in dataclasses.fields(PraxisConfig))


def make_config(values: Mapping[str, Any] | PraxisConfig) -> PraxisConfig:
  """A checked `PraxisConfig` from a mapping (dict, ml_collections.ConfigDict) or a config.

  Raises:
    ValueError: an unknown key (the closest valid one is suggested), a
      missing root, or a bad value (`check_config`).
  """
  if isinstance(values, PraxisConfig):
    config = values
  else:
    if hasattr(values, 'to_dict'):
      values = values.to_dict()
    unknown = [k for k in values if k not in CONFIG_KEYS]
    if unknown:
      hints = {k: difflib.get_close_matches(k, CONFIG_KEYS, n=1) for k in unknown}
      hint = '; '.join(
          f'{k!r}' + (f' (did you mean {v[0]!r}?)' if v else '') for k, v in hints.items())
      raise ValueError(f'unknown Praxis config keys: {hint}; valid keys: {CONFIG_KEYS}')
    if 'root' not in values:
      raise ValueError('Praxis config needs root (the data set folder)')
    values = dict(values)
    for key in ('gestures', 'correct_values', 'incorrect_values'):
      if values.get(key) is not None:
        values[key] = tuple(values[key])
    config = PraxisConfig(**values)
  check_config(config)
  return config


def check_config(config: PraxisConfig) -> re.Pattern:
  """Checks a config's values; returns the compiled `path_regex`.

  Raises:
    ValueError: names the bad field and what is wrong.
  """
  if not isinstance(config.root, (str, os.PathLike)) or not os.fspath(config.root):
    raise ValueError(f'Praxis config root must be a folder path, got {config.root!r}')
  if config.frames not in FRAME_KINDS:
    raise ValueError(f'Praxis config frames must be one of {FRAME_KINDS}, got {config.frames!r}')
  if config.skeleton not in SKELETON_FORMATS:
    raise ValueError(f'Praxis config skeleton must be one of {SKELETON_FORMATS}, got '
                     f'{config.skeleton!r}')
  if config.check_videos not in isogd_layout.CHECK_VIDEOS[1:]:
    raise ValueError(
        f'Praxis config check_videos must be one of {isogd_layout.CHECK_VIDEOS[1:]}, got '
        f'{config.check_videos!r}')
  try:
    pattern = re.compile(config.path_regex)
  except (re.error, TypeError) as e:
    raise ValueError(f'Praxis config path_regex {config.path_regex!r} does not compile: '
                     f'{e}') from None
  groups = set(pattern.groupindex)
  if 'gesture' not in groups:
    raise ValueError(
        f'Praxis config path_regex needs a (?P<gesture>...) group, has {sorted(groups)}')
  unknown = sorted(groups - set(REGEX_GROUPS))
  if unknown:
    raise ValueError(f'Praxis config path_regex has unknown groups {unknown}; known: '
                     f'{REGEX_GROUPS}')
  if config.correct_only and 'correctness' not in groups:
    raise ValueError('Praxis config correct_only=True needs a (?P<correctness>...) group in '
                     'path_regex (or set correct_only=False)')
  if config.skeleton != 'none':
    fields = {f for _, f, _, _ in string.Formatter().parse(config.skeleton_path) if f is not None}
    bad = sorted(fields - groups - set(TEMPLATE_FIELDS))
    if bad or not config.skeleton_path:
      raise ValueError(f'Praxis config skeleton_path {config.skeleton_path!r} uses unknown '
                       f'fields {bad}; available: {TEMPLATE_FIELDS} and the regex groups '
                       f'{sorted(groups)}')
  if config.gestures is not None:
    names = tuple(config.gestures)
    if (not names or len(set(names)) != len(names) or
        not all(isinstance(n, str) and n for n in names)):
      raise ValueError(f'Praxis config gestures must be distinct non-empty names, got {names!r}')
  overlap = ({v.lower() for v in config.correct_values} &
             {v.lower() for v in config.incorrect_values})
  if overlap:
    raise ValueError(f'Praxis config values {sorted(overlap)} are both correct and incorrect')
  if isinstance(config.width, bool) or not isinstance(config.width, int) or config.width < 1:
    raise ValueError(f'Praxis config width must be a positive integer, got {config.width!r}')
  return pattern


# ---------------------------------------------------------------- samples --


class PraxisSample(NamedTuple):
  """One Praxis sample (a mirrored copy is a sample of its own).

  Attributes:
    path: the video file or frame folder, relative to root ('/' separators).
    skeleton: its skeleton file or folder relative to root ('' for none).
    label: 0-based index into the gestures.
    gesture: the gesture name (the regex group).
    subject: the subject group ('' without one).
    correct: the performance's rating (None without a correctness group).
    side: the side group, swapped (left <-> right) in a mirrored copy.
    mirrored: this copy is the horizontal mirror of the recording.
    num_frames: frames found (image count, or the video's frame count with
      check_videos='probe' / 'decode'); -1 when not counted.
  """
  path: str
  skeleton: str
  label: int
  gesture: str
  subject: str
  correct: bool | None
  side: str
  mirrored: bool
  num_frames: int


class Report(NamedTuple):
  """What `read_praxis` left out.

  Attributes:
    bad: `isogd_layout.Problem`s (file and reason): missing or unreadable
      frames or skeleton, an unknown correctness value.
    excluded: {reason: count} of paths that are not samples by the config
      (no regex match, rated incorrect, not a configured gesture).
  """
  bad: list[isogd_layout.Problem]
  excluded: dict[str, int]


class PraxisSamples(NamedTuple):
  """`read_praxis`' result: samples (a recording, then its mirror), gesture names, report."""
  samples: list[PraxisSample]
  gestures: tuple[str, ...]
  report: Report


def _natural_key(name: str) -> list:
  return [int(t) if t.isdigit() else t for t in re.split(r'(\d+)', name)]


def _frame_files(folder: str, image_glob: str) -> list[str]:
  names = [p for p in glob.glob(os.path.join(folder, image_glob)) if os.path.isfile(p)]
  return sorted(names, key=lambda p: _natural_key(os.path.basename(p)))


def _check_frames(config: PraxisConfig, path: str) -> tuple[int, str]:
  """(frame count or -1, '' or the problem) of a sample's frames."""
  if config.frames == 'images':
    count = len(_frame_files(path, config.image_glob))
    return (count, '') if count else (-1, f'no {config.image_glob} frames in the folder')
  if os.path.getsize(path) == 0:
    return -1, 'empty video file (0 bytes)'
  if config.check_videos == 'exists':
    return -1, ''
  try:
    return isogd.probe_video(path, decode=config.check_videos == 'decode').frames, ''
  except (isogd.VideoError, OSError) as e:
    return -1, str(e)


def read_praxis(config: PraxisConfig | Mapping[str, Any]) -> PraxisSamples:
  """Lists the Praxis samples a config describes.

  Paths found by `sample_glob` are matched by `path_regex`; kept are those
  rated correct (with `correct_only`) of the configured gestures, whose
  frames and skeleton exist and read. With `mirror`, every kept recording is
  followed by its mirrored copy. Labels index `gestures` (or the sorted
  gestures found; a warning when they are not the thesis's 14).

  Args:
    config: a `PraxisConfig` or a mapping of its fields (`make_config`).

  Returns:
    PraxisSamples(samples, gestures, report), samples in sorted path order.

  Raises:
    ValueError: a bad config (`make_config`).
    FileNotFoundError: root is not a folder.
  """
  config = make_config(config)
  pattern = check_config(config)
  root = os.fspath(config.root)
  if not os.path.isdir(root):
    raise FileNotFoundError(f'{root}: Praxis root is not a folder')
  want_dir = config.frames == 'images'
  paths = sorted(glob.glob(os.path.join(root, config.sample_glob), recursive=True))
  correct_values = {v.lower() for v in config.correct_values}
  incorrect_values = {v.lower() for v in config.incorrect_values}
  bad, excluded = [], collections.Counter()
  found = []
  for path in paths:
    if os.path.isdir(path) != want_dir:
      continue
    rel = os.path.relpath(path, root).replace(os.sep, '/')
    match = pattern.fullmatch(rel)
    if match is None:
      excluded['path does not match path_regex'] += 1
      continue
    groups = {k: v or '' for k, v in match.groupdict().items()}
    correct = None
    if 'correctness' in groups:
      value = groups['correctness'].lower()
      if value in correct_values:
        correct = True
      elif value in incorrect_values:
        correct = False
      else:
        bad.append(
            isogd_layout.Problem(
                path, 0, f'correctness {groups["correctness"]!r} is in neither '
                f'correct_values {config.correct_values} nor incorrect_values '
                f'{config.incorrect_values}'))
        continue
    if config.correct_only and not correct:
      excluded['rated incorrect'] += 1
      continue
    if config.gestures is not None and groups['gesture'] not in config.gestures:
      excluded['not a configured gesture'] += 1
      continue
    num_frames, problem = _check_frames(config, path)
    if problem:
      bad.append(isogd_layout.Problem(path, 0, problem))
      continue
    skeleton_rel = ''
    if config.skeleton != 'none':
      stem, _ = os.path.splitext(rel) if not want_dir else (rel, '')
      fields = {**groups, 'rel': stem, 'stem': os.path.basename(stem), 'dir': os.path.dirname(rel)}
      skeleton_rel = os.path.normpath(config.skeleton_path.format(**fields)).replace(os.sep, '/')
      skeleton_abs = os.path.join(root, skeleton_rel)
      if not os.path.exists(skeleton_abs):
        bad.append(isogd_layout.Problem(path, 0, f'skeleton {skeleton_abs} does not exist'))
        continue
      if config.check_skeletons:
        try:
          _read_raw_skeleton(config, skeleton_abs)
        except (ValueError, OSError) as e:
          bad.append(isogd_layout.Problem(path, 0, f'unreadable skeleton: {e}'))
          continue
    found.append((rel, skeleton_rel, groups, correct, num_frames))
  gestures = (tuple(config.gestures) if config.gestures is not None else tuple(
      sorted({g['gesture'] for _, _, g, _, _ in found})))
  if config.gestures is None and len(gestures) != NUM_DYNAMIC_GESTURES:
    log.warning('Praxis: %d gestures found in %s (the thesis uses the %d dynamic ones): %s',
                len(gestures), root, NUM_DYNAMIC_GESTURES, gestures)
  samples = []
  for rel, skeleton_rel, groups, correct, num_frames in found:
    sample = PraxisSample(rel, skeleton_rel, gestures.index(groups['gesture']), groups['gesture'],
                          groups.get('subject', ''), correct, groups.get('side', ''), False,
                          num_frames)
    samples.append(sample)
    if config.mirror:
      samples.append(sample._replace(mirrored=True, side=SIDES.get(sample.side, sample.side)))
  return PraxisSamples(samples, gestures, Report(bad, dict(excluded)))


# --------------------------------------------------------------- skeletons --


def kinect_v2_to_body25(joints):
  """Kinect V2 joints [..., 25, C] -> BODY_25 slots [..., 25, C] (`BODY_25_FROM_KINECT_V2`).

  Slots without a Kinect joint (eyes, ears, small toes, heels) are all-zero,
  OpenPose's "not detected".
  """
  joints = np.asarray(joints)
  out = np.zeros(joints.shape[:-2] + (skeleton_lib.NUM_BODY_25, joints.shape[-1]), joints.dtype)
  for name, kinect in BODY_25_FROM_KINECT_V2.items():
    out[..., skeleton_lib.BODY_25.index(name), :] = joints[..., KINECT_V2_JOINTS.index(kinect), :]
  return out


def read_kinect_v2(path: str | os.PathLike) -> np.ndarray:
  """Reads a Kinect V2 skeleton file into float32 [T, 25, 3] (x, y, confidence), Kinect order.

  Text: one line per frame, 50 values (x, y) or 75 (x, y, tracking state
  0 / 1 / 2) separated by spaces, tabs or commas; '#' starts a comment.
  .npy: [T, 25, 2] or [T, 25, 3] with the same meaning. Confidence is 1
  without states, else `KINECT_STATE_CONFIDENCE`; not-tracked joints are
  (0, 0, 0).

  Raises:
    ValueError: a malformed line (named by file and line), a wrong shape,
      NaN / inf, an unknown tracking state, or no frames.
    OSError: the file cannot be read.
  """
  path = os.fspath(path)
  if path.endswith('.npy'):
    try:
      values = np.load(path, allow_pickle=False)
    except (ValueError, EOFError) as e:
      raise ValueError(f'{path}: not a readable .npy ({e})') from None
    if values.ndim != 3 or values.shape[1:] not in ((NUM_KINECT_V2, 2), (NUM_KINECT_V2, 3)):
      raise ValueError(f'{path}: expected [T, 25, 2 | 3], got {values.shape}')
    values = values.astype(np.float64)
  else:
    rows = []
    with open(path) as f:
      for number, line in enumerate(f, 1):
        line = line.split('#', 1)[0].replace(',', ' ').split()
        if not line:
          continue
        try:
          row = [float(v) for v in line]
        except ValueError:
          raise ValueError(
              f'{path}:{number}: non-numeric value in {" ".join(line)[:60]!r}') from None
        if len(row) not in (2 * NUM_KINECT_V2, 3 * NUM_KINECT_V2):
          raise ValueError(f'{path}:{number}: expected {2 * NUM_KINECT_V2} or '
                           f'{3 * NUM_KINECT_V2} values, got {len(row)}')
        if rows and len(row) != len(rows[0]):
          raise ValueError(f'{path}:{number}: {len(row)} values, earlier lines have '
                           f'{len(rows[0])}')
        rows.append(row)
    if not rows:
      raise ValueError(f'{path}: no frames')
    values = np.asarray(rows).reshape(len(rows), NUM_KINECT_V2, -1)
  if len(values) == 0:
    raise ValueError(f'{path}: no frames')
  if not np.all(np.isfinite(values)):
    raise ValueError(f'{path}: NaN or inf values')
  if values.shape[-1] == 2:
    confidence = np.ones(values.shape[:2])
  else:
    states = values[..., 2]
    if not np.all(np.isin(states, (0, 1, 2))):
      raise ValueError(f'{path}: tracking states must be 0, 1 or 2, got '
                       f'{sorted(set(np.unique(states)) - {0, 1, 2})[:5]}')
    confidence = np.asarray(KINECT_STATE_CONFIDENCE)[states.astype(int)]
  out = np.concatenate([values[..., :2], confidence[..., None]], axis=-1).astype(np.float32)
  return np.where((confidence > 0)[..., None], out, 0).astype(np.float32)


class Skeleton(NamedTuple):
  """One sample's keypoints: pose [T, 25, 3] BODY_25, hands [T, 21, 3] or None (Kinect)."""
  pose: np.ndarray
  hand_left: np.ndarray | None
  hand_right: np.ndarray | None


def _read_raw_skeleton(config: PraxisConfig, path: str) -> Skeleton:
  if config.skeleton == 'kinect_v2':
    return Skeleton(kinect_v2_to_body25(read_kinect_v2(path)), None, None)
  sequence = openpose.read_sequence(path, strict=True)
  return Skeleton(sequence.pose, sequence.hand_left, sequence.hand_right)


def read_skeleton(config: PraxisConfig | Mapping[str, Any], sample: PraxisSample) -> Skeleton:
  """A sample's skeleton in BODY_25 order, mirrored for a mirrored sample.

  Args:
    config: the config the sample was listed with.
    sample: from `read_praxis`.

  Returns:
    Skeleton(pose [T, 25, 3] (x, y, confidence), hand_left, hand_right
    [T, 21, 3] for OpenPose, None for Kinect V2).

  Raises:
    ValueError: no skeleton configured, or a bad file (named).
    OSError: the file cannot be read.
  """
  config = make_config(config)
  if config.skeleton == 'none' or not sample.skeleton:
    raise ValueError(f'{sample.path}: no skeleton configured')
  found = _read_raw_skeleton(config, os.path.join(os.fspath(config.root), sample.skeleton))
  if not sample.mirrored:
    return found
  pose = mirror_keypoints(found.pose, config.width)
  if found.hand_left is None:
    return Skeleton(pose, None, None)
  return Skeleton(pose, *mirror_hands(found.hand_left, found.hand_right, config.width))


def frame_paths(config: PraxisConfig | Mapping[str, Any], sample: PraxisSample) -> list[str]:
  """The frame images of a sample (frames='images'), in natural order."""
  config = make_config(config)
  if config.frames != 'images':
    raise ValueError(f'{sample.path}: frames are a video, not images')
  return _frame_files(os.path.join(os.fspath(config.root), sample.path), config.image_glob)


# -------------------------------------------------------------- mirroring --


def mirror_keypoints(body25, width: int):
  """BODY_25 keypoints of the horizontally mirrored frame.

  x -> (width - 1) - x and every left joint swapped with its right partner
  (`skeleton.BODY_25_MIRROR`); missing joints stay (0, 0, 0). Mirroring
  twice is the identity. Works on numpy and jax arrays (jit / vmap-able).

  Args:
    body25: [..., T, 25, 3] (x, y, confidence).
    width: frame width in pixels.

  Returns:
    [..., T, 25, 3].
  """
  return skeleton_lib.mirror_keypoints(body25, width, skeleton_lib.BODY_25_MIRROR)


def mirror_hands(hand_left, hand_right, width: int):
  """(left, right) hands [..., 21, 3] of the mirrored frame: the right hand, flipped, is the left.

  The 21 hand points keep their order (a hand's mirror is the other hand).
  """
  return (skeleton_lib.mirror_keypoints(hand_right,
                                        width), skeleton_lib.mirror_keypoints(hand_left, width))


def mirror_frames(frames):
  """Frames [..., H, W, C] flipped left-right (the image of `mirror_keypoints`)."""
  return frames[..., ::-1, :]
