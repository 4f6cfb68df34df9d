"""Frame tables: per-frame keypoints with depth ground truth, the depth estimators' data.

    >>> skips = collections.Counter()
    >>> table = read_synthetic('data/dynamic', 'train', skips=skips)   # IsoGD-layout world
    >>> table = read_opensign('/data/opensign', skips=skips)           # RGB-D .bin frames
    >>> splits = split_by_subject(table, {'train': [...], 'validation': [...], 'test': [...]})

A frame table is a dict of numpy arrays with one row per frame::

    pose [N, 25, 3]  hand_left, hand_right [N, 21, 3]   filtered keypoints
    neck_depth [N]   wrist_depth [N, 2] (left, right)   metres, NaN = unknown
    hand_boxes [N, 2, 4] (cx, cy, side_px, angle)       NaN = not given
    focal_px [N]     subject [N] (str)   video [N] (str)

- Synthetic world (``gesture_jax.data.synthetic.upper_body``): list files,
  OpenPose JSON and ground-truth ``.npz`` per video; the keypoints are
  filtered per video (eqs. 4.1-4.2) as at run time.
- OpenSign (thesis's source): per-frame ``.bin`` depth + OpenPose JSON; the
  depth at the neck / wrist pixel is the median of the valid values in a
  small patch (robust to the Kinect's flying pixels at the body outline).
  Single frames are not filtered.

Unreadable or inconsistent files are skipped and counted by reason in the
``skips`` Counter (the first of each reason is logged with its file name).
"""

from __future__ import annotations

import collections
import logging
import math
import os
from collections.abc import Mapping, Sequence

import numpy as np

from gesture_jax import batching
from gesture_jax.data import isogd
from gesture_jax.pose import confidence, filtering, openpose, skeleton

log = logging.getLogger(__name__)

# Depth patch for OpenSign: median of the valid values in this square
# (odd, centred at the joint pixel).
DEPTH_PATCH = 5

TABLE_KEYS = ('pose', 'hand_left', 'hand_right', 'neck_depth', 'wrist_depth', 'hand_boxes',
              'focal_px', 'subject', 'video')
GT_KEYS = ('neck_depth', 'wrist_depth', 'hand_boxes', 'focal_px', 'subject')


def empty_table() -> dict[str, np.ndarray]:
  return {
      'pose': np.zeros((0, 25, 3), np.float32), 'hand_left': np.zeros((0, 21, 3), np.float32),
      'hand_right': np.zeros((0, 21, 3), np.float32), 'neck_depth': np.zeros(
          (0,), np.float32), 'wrist_depth': np.zeros((0, 2), np.float32), 'hand_boxes': np.zeros(
              (0, 2, 4), np.float32), 'focal_px': np.zeros((0,), np.float32), 'subject': np.zeros(
                  (0,), str), 'video': np.zeros((0,), str)
  }


def concat_tables(tables: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
  tables = [t for t in tables if len(t['pose'])]
  if not tables:
    return empty_table()
  return {k: np.concatenate([np.asarray(t[k]) for t in tables]) for k in TABLE_KEYS}


def valid_depth(d) -> np.ndarray:
  """bool: finite and positive depth values."""
  d = np.asarray(d, np.float64)
  return np.isfinite(d) & (d > 0)


def _filter_videos(videos: list[dict], window: int, chunk: int = 256) -> None:
  """Filters pose and hands of each video in place (eqs. 4.1-4.2).

  Joints are filtered independently, so the body and both hands of up to
  `chunk` videos go through one ``filtering.filter_padded`` call: the
  videos padded to a length bucket and the video axis to a batch bucket,
  so that a few programs serve every length (a program per length,
  compiled in ~0.4 s each, was most of the time of a split).
  """
  if window <= 1:
    return
  keys = ('pose', 'hand_left', 'hand_right')
  for start in range(0, len(videos), chunk):
    group = videos[start:start + chunk]
    lengths = np.array([len(v['pose']) for v in group])
    t_pad = batching.bucket_size(max(int(lengths.max()), 1))
    stacked = np.stack(
        [batching.pad_to(np.concatenate([v[k] for k in keys], axis=-2), t_pad) for v in group])
    size = batching.bucket_size(len(group))
    out = np.asarray(
        filtering.filter_padded(batching.pad_to(stacked, size),
                                batching.pad_to(lengths, size, dtype=np.int32), window))
    bounds = np.cumsum([0] + [group[0][k].shape[-2] for k in keys])
    for v, o, t in zip(group, out, lengths):
      for k, a, b in zip(keys, bounds[:-1], bounds[1:]):
        v[k] = o[:t, a:b, :]


def read_synthetic(
    root: str, split: str, filter_window: int = filtering.DEFAULT_WINDOW,
    skips: collections.Counter | None = None, *,
    thresholds: confidence.Thresholds = confidence.Thresholds()) -> dict[str, np.ndarray]:
  """Frame table of one split of the synthetic upper-body world.

  Args:
    root: the generator's output directory (``{split}_list.txt``,
      ``openpose/``, ``ground_truth/``).
    split: 'train', 'validation' or 'test' (``valid_list.txt`` on disk).
    filter_window: skeleton filter window K (odd; 1 = no filtering).
    skips: Counter that receives the reasons for skipped videos/frames.
    thresholds: per-joint confidence thresholds (``pose.confidence``): weaker
      points are missing before filtering.

  Returns:
    The frame table (see the module docstring).

  Raises:
    FileNotFoundError: no list file for the split. Malformed list lines,
      videos with a missing or malformed ground-truth file, missing or unreadable keypoints, or frame
      numbers past the ground truth are skipped and counted in ``skips``
      (with the first offending file named in the log).
  """
  skips = collections.Counter() if skips is None else skips
  list_path = isogd.list_path(root, split)
  if not os.path.exists(list_path):
    raise FileNotFoundError(f'synthetic data: no list file {list_path} (is {root} the output '
                            'of gesture_jax.data.synthetic.upper_body?)')
  listing = isogd.read_list_file(list_path, on_error='skip')
  for bad in listing.skipped:
    count_skip(skips, 'bad_list_line', f'{list_path}:{bad.line_number}: {bad.reason}')
  videos = []
  for entry in listing.entries:
    stem = isogd.video_stem(entry.rgb)  # train/001/M_00001
    kp_dir = isogd.openpose_dir(root, entry.rgb)
    gt_path = isogd.ground_truth_path(root, entry.rgb)
    if not os.path.exists(gt_path):
      count_skip(skips, 'missing_ground_truth', f'{gt_path}: ground-truth file not found')
      continue
    try:
      gt = isogd.read_ground_truth(gt_path, keys=GT_KEYS)
    except isogd.GroundTruthError as e:
      count_skip(skips, 'bad_ground_truth', str(e))
      continue
    t_gt = len(gt['neck_depth'])
    try:
      seq = openpose.read_sequence(kp_dir, strict=False, thresholds=thresholds)
    except (OSError, ValueError) as e:
      count_skip(skips, 'missing_keypoints', f'{kp_dir}: {e}')
      continue
    if seq.bad_files:
      skips['bad_keypoint_files'] += len(seq.bad_files)
    idx = seq.frame_index
    if len(idx) and (idx.min() < 0 or idx.max() >= t_gt):
      count_skip(
          skips, 'frame_mismatch', f'{kp_dir}: frame numbers {idx.min()}..{idx.max()} '
          f'outside the {t_gt} ground-truth frames of {gt_path}')
      continue
    t = len(idx)
    videos.append({
        'pose': seq.pose, 'hand_left': seq.hand_left, 'hand_right': seq.hand_right,
        'neck_depth': gt['neck_depth']
                      [idx].astype(np.float32), 'wrist_depth': gt['wrist_depth']
                                                               [idx].astype(np.float32),
        'hand_boxes': gt['hand_boxes']
                      [idx].astype(np.float32), 'focal_px': np.full(t, float(gt['focal_px']),
                                                                    np.float32),
        'subject': np.full(t, str(gt['subject'])), 'video': np.full(t, stem)
    })
  _filter_videos(videos, int(filter_window))
  return concat_tables(videos)


def count_skip(skips: collections.Counter, reason: str, message: str) -> None:
  """Counts a skipped item under ``reason``; logs the first one of each reason."""
  if not skips[reason]:
    log.warning('skipping (%s): %s', reason, message)
  skips[reason] += 1


def patch_median_depth(depth: np.ndarray, xy, patch: int = DEPTH_PATCH) -> np.ndarray:
  """Median of the valid depth values (finite, > 0) in a ``patch`` square at ``xy``.

  Args:
    depth: [H, W] depth map (any unit; 0, negatives, NaN, inf are invalid).
    xy: [..., 2] pixel coordinates (x, y); the window is centred on the
      rounded pixel (odd ``patch``) and clipped at the image border.
    patch: odd window side.

  Returns:
    float64 [...]: the median, NaN where the window holds no valid value or
    ``xy`` is non-finite.
  """
  depth = np.asarray(depth, np.float64)
  if depth.ndim != 2:
    raise ValueError(f'patch_median_depth: depth must be [H, W], got {depth.shape}')
  if patch < 1 or patch % 2 == 0:
    raise ValueError(f'patch_median_depth: patch must be a positive odd int, got {patch}')
  xy = np.asarray(xy, np.float64)
  flat = xy.reshape(-1, 2)
  out = np.full(len(flat), np.nan)
  h, w = depth.shape
  r = patch // 2
  for i, (x, y) in enumerate(flat):
    if not (np.isfinite(x) and np.isfinite(y)):
      continue
    cx, cy = int(math.floor(x + 0.5)), int(math.floor(y + 0.5))
    window = depth[max(cy - r, 0):max(cy + r + 1, 0), max(cx - r, 0):max(cx + r + 1, 0)]
    values = window[np.isfinite(window) & (window > 0)]
    if values.size:
      out[i] = np.median(values)
  return out.reshape(xy.shape[:-1])


def read_opensign(
    manual_dir: str, patch: int = DEPTH_PATCH, min_confidence: float = 0.0,
    skips: collections.Counter | None = None, *,
    thresholds: confidence.Thresholds = confidence.Thresholds()) -> dict[str, np.ndarray]:
  """Frame table of OpenSign-format RGB-D frames (``.bin`` + OpenPose JSON).

  The depth of the Neck and of each wrist is the median of the valid values
  in a ``patch`` square at the joint (metres; the ``.bin`` depth is mm). A
  joint that is undetected (or at most ``min_confidence``) gets NaN. Frames
  with no valid depth at any of the three joints, or with an unreadable
  ``.bin`` / JSON, are skipped and counted in ``skips``. ``hand_boxes`` is
  NaN: the evaluation's reference box uses the measured wrist depth.
  """
  from gesture_jax.data import opensign, opensign_io  # TFDS import: only when needed.
  skips = collections.Counter() if skips is None else skips
  focal = opensign.read_focal(manual_dir)
  rows = []
  joints = np.array([skeleton.NECK, skeleton.LWRIST, skeleton.RWRIST])
  for frame in opensign.find_frames(manual_dir):
    if not os.path.exists(frame.keypoints_path):
      count_skip(skips, 'missing_keypoints', f'{frame.keypoints_path}: not found')
      continue
    try:
      pose, hand_left, hand_right = openpose.read_frame(frame.keypoints_path, thresholds)
    except ValueError as e:
      count_skip(skips, 'bad_keypoints', str(e))
      continue
    try:
      _, depth_mm = opensign_io.read_bin(frame.bin_path)
    except (ValueError, OSError) as e:
      count_skip(skips, 'bad_bin', str(e))
      continue
    ok = skeleton.present_mask(pose[joints]) & (pose[joints, 2] > min_confidence)
    xy = np.where(ok[:, None], pose[joints, :2], np.nan)
    d = patch_median_depth(depth_mm, xy, patch) / 1000.0
    if not np.any(valid_depth(d)):
      count_skip(skips, 'no_valid_depth', f'{frame.bin_path}: no valid depth at the neck or wrists')
      continue
    rows.append({
        'pose': pose[None], 'hand_left': hand_left[None], 'hand_right': hand_right[None],
        'neck_depth': np.float32([d[0]]), 'wrist_depth': np.float32([[d[1], d[2]]]),
        'hand_boxes': np.full((1, 2, 4), np.nan, np.float32), 'focal_px': np.float32([focal]),
        'subject': np.array([frame.subject]), 'video': np.array([os.path.dirname(frame.bin_path)])
    })
  return concat_tables(rows)


def split_by_subject(table: Mapping[str, np.ndarray],
                     assignment: Mapping[str, Sequence[str]]) -> dict[str, dict[str, np.ndarray]]:
  """{split: sub-table} of the rows whose subject is listed under that split."""
  return {
      split: {k: v[np.isin(table['subject'], list(subjects))] for k, v in table.items()}
      for split, subjects in assignment.items()
  }
