"""Depth estimators f_n, f_l, f_r: neck and wrist depth from 2D pose (ch. 4.3.1-4.3.2).

    >>> config = load_config('experiments/depth_estimators.py:quick',
    ...                      ['--config.data.dir=data/upper_body'])
    >>> summary = train_depth_estimators(config, 'checkpoints/depth')
    >>> summary['neck']['mean_relative_error'], summary['box_iou']['median']
    >>> predict = gesture_jax.inference.load_depth_estimators('checkpoints/depth')
    >>> neck, left, right = predict(body25)            # [N, 25, 3] -> 3 x [N] metres

Three 9-layer MLPs (``models.depth_mlp.DepthMLP``) regress, per frame,
the depth of the Neck from the 97-component upper-body vector
(``features.upper_body_97``), and the depth of each wrist from that side's
54-component vector (``features.hand_54``). At run time they replace the
depth sensor: the neck depth scale-normalizes the pose (``focus.normalize_scale``),
the wrist depths size the hand crops (``focus.hand_box``).

Data (``read_synthetic`` / ``read_opensign``) become a *frame table*: a dict
of numpy arrays with one row per frame::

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

A frame gives an example for an estimator when the joints it is anchored on
are detected (``REQUIRED_JOINTS``) and its target depth is valid; the others
are skipped and counted (``summary.json`` lists the counts). The loaded
predictor returns NaN where the required joints are missing, which
``focus.hand_box`` and ``focus.normalize_scale`` read as "depth unknown".

Training augments in keypoint space inside the jitted step
(``augment_pose``): a random apparent-size change s with the target depth
divided by s (what moving the person does under weak perspective), pixel
jitter, and mirrored frames (``mirror_pose``: f_l also learns from mirrored
right arms). Without the size change the MLP learns who and what it sees in
the few training videos rather than how big the person looks.

Inputs and targets are standardized with training-split statistics
(``Standardizer``, ``TargetScaler``), saved with every checkpoint (its meta
JSON) and as ``scalers.json`` next to it. Each estimator is one run of the
shared engine (``train.loop``) with a squared-error ``Task.loss_fn``, in
``<run_dir>/{neck,left,right}``. Evaluation on the held-out subjects writes
``<run_dir>/summary.json`` (mean relative depth errors, hand-box IoU of the
box from the predicted vs the true depth), a scatter and an error histogram
PNG per estimator.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import logging
import math
import os
import zipfile
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from gesture_jax import plots as plots_lib
from gesture_jax.data import pipeline
from gesture_jax.models import depth_mlp
from gesture_jax.pose import features, filtering, focus, hands, openpose, skeleton
from gesture_jax.train import loop

log = logging.getLogger(__name__)

ESTIMATORS = ('neck', 'left', 'right')
FEATURE_DIM = {'neck': 97, 'left': 54, 'right': 54}
FEATURE_NAME = {'neck': 'upper_body_97', 'left': 'hand_54_left', 'right': 'hand_54_right'}
# BODY_25 / UPPER_8 joints an estimate is anchored on: every feature is
# relative to the Neck, and a wrist's depth needs the wrist.
REQUIRED_JOINTS = {'neck': (skeleton.NECK,), 'left': (skeleton.NECK, skeleton.LWRIST),
                   'right': (skeleton.NECK, skeleton.RWRIST)}
SIDE_INDEX = {'left': 0, 'right': 1}  # in wrist_depth / hand_boxes
TARGET_TRANSFORMS = ('depth', 'log_depth')
# Depth patch for OpenSign: median of the valid values in this square
# (odd, centred at the joint pixel).
DEPTH_PATCH = 5
# A feature whose training std is below this is constant (e.g. an angle that
# is always 0): it is centred but not scaled.
MIN_STD = 1e-6
# Host-side batch functions run on fixed-size zero-padded row chunks, so each
# compiles once whatever the split sizes (XLA compiles per shape).
_CHUNK = 4096
# ch. 4.3.1 / 4.3.2: thesis MSE of f_n, f_l, f_r (on normalized depth).
THESIS_MSE = {'neck': 8.34e-4, 'left': 4.50e-4, 'right': 6.83e-4}
# Acceptance on held-out synthetic subjects (issue 4, item 7).
ACCEPTANCE = {'neck_mean_relative_error': 0.05, 'wrist_mean_relative_error': 0.08,
              'box_iou_median': 0.7}
_SPLITS = {'train': 'train', 'valid': 'validation', 'test': 'test'}


def _chunked(fn, *arrays, chunk: int = _CHUNK):
  """``fn(*arrays)`` over row chunks of ``chunk`` rows (the last zero-padded), as numpy."""
  n = len(arrays[0])
  outs = []
  for start in range(0, max(n, 1), chunk):
    part = [np.asarray(a[start:start + chunk]) for a in arrays]
    m = len(part[0])
    part = [np.concatenate([p, np.zeros((chunk - m,) + p.shape[1:], p.dtype)]) for p in part]
    outs.append(jax.tree.map(lambda o, m=m: np.asarray(o)[:m], fn(*part)))
  return jax.tree.map(lambda *o: np.concatenate(o), *outs)


# ---------------------------------------------------------------------------
# Scalers
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Standardizer:
  """Per-feature ``(x - mean) / std`` with training-split statistics.

  Works on numpy and jax arrays (``transform`` is jit-able: mean and std are
  constants). Constant features (std < MIN_STD) keep std 1.
  """
  mean: np.ndarray
  std: np.ndarray

  @classmethod
  def fit(cls, x) -> 'Standardizer':
    """x: [N, D] finite training features."""
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or len(x) == 0:
      raise ValueError(f'Standardizer.fit: need [N, D] with N > 0, got {x.shape}')
    if not np.all(np.isfinite(x)):
      raise ValueError('Standardizer.fit: features contain NaN/inf')
    std = x.std(axis=0)
    return cls(x.mean(axis=0).astype(np.float32),
               np.where(std < MIN_STD, 1.0, std).astype(np.float32))

  def transform(self, x):
    return (x - self.mean) / self.std

  def inverse(self, z):
    return z * self.std + self.mean

  def to_json(self) -> dict:
    return {'mean': [float(v) for v in self.mean], 'std': [float(v) for v in self.std]}

  @classmethod
  def from_json(cls, d: Mapping) -> 'Standardizer':
    mean, std = np.asarray(d['mean'], np.float32), np.asarray(d['std'], np.float32)
    if mean.shape != std.shape or mean.ndim != 1 or not np.all(std > 0):
      raise ValueError(f'bad Standardizer JSON: mean {mean.shape}, std {std.shape} '
                       '(need equal 1-D shapes and std > 0)')
    return cls(mean, std)


@dataclasses.dataclass(frozen=True)
class TargetScaler:
  """Depth (metres) <-> standardized regression target.

  ``transform`` 'depth': z = (d - mean) / std; 'log_depth': z = (log d -
  mean) / std, i.e. the squared error weighs relative errors alike at 1.5
  and 5 m (the metric that matters for the box size, side ~ 1 / depth).
  """
  transform: str
  mean: float
  std: float

  @classmethod
  def fit(cls, depth, transform: str = 'log_depth') -> 'TargetScaler':
    if transform not in TARGET_TRANSFORMS:
      raise ValueError(f'target transform must be one of {TARGET_TRANSFORMS}, got {transform!r}')
    depth = np.asarray(depth, np.float64)
    if depth.ndim != 1 or len(depth) == 0 or not np.all(np.isfinite(depth) & (depth > 0)):
      raise ValueError('TargetScaler.fit: need [N] finite positive depths, N > 0')
    t = np.log(depth) if transform == 'log_depth' else depth
    std = float(t.std())
    return cls(transform, float(t.mean()), std if std >= MIN_STD else 1.0)

  def encode(self, depth):
    xp = jnp if isinstance(depth, jax.Array) else np
    t = xp.log(depth) if self.transform == 'log_depth' else depth
    return (t - self.mean) / self.std

  def decode(self, z):
    xp = jnp if isinstance(z, jax.Array) else np
    t = z * self.std + self.mean
    return xp.exp(t) if self.transform == 'log_depth' else t

  def to_json(self) -> dict:
    return {'transform': self.transform, 'mean': self.mean, 'std': self.std}

  @classmethod
  def from_json(cls, d: Mapping) -> 'TargetScaler':
    if d.get('transform') not in TARGET_TRANSFORMS or not float(d['std']) > 0:
      raise ValueError(f'bad TargetScaler JSON: {dict(d)}')
    return cls(str(d['transform']), float(d['mean']), float(d['std']))


def save_scalers(path: str, inputs: Standardizer, target: TargetScaler, name: str) -> None:
  """Writes ``{'estimator', 'feature', 'input', 'target'}`` as JSON (atomically)."""
  record = {'estimator': name, 'feature': FEATURE_NAME[name], 'input': inputs.to_json(),
            'target': target.to_json()}
  tmp = path + '.tmp'
  with open(tmp, 'w') as f:
    json.dump(record, f, indent=1)
  os.replace(tmp, path)


def load_scalers(path: str) -> tuple[Standardizer, TargetScaler]:
  """Reads a ``save_scalers`` file (or the equivalent checkpoint meta dict)."""
  if isinstance(path, Mapping):
    record = path
  else:
    with open(path) as f:
      record = json.load(f)
  return Standardizer.from_json(record['input']), TargetScaler.from_json(record['target'])


# ---------------------------------------------------------------------------
# Features and the per-estimator forward pass (pure)
# ---------------------------------------------------------------------------


def estimator_features(pose, name: str):
  """[..., D] augmented pose vector of estimator ``name`` from [..., 8|25, C] keypoints."""
  if name == 'neck':
    return features.upper_body_97(pose)
  if name in SIDE_INDEX:
    return features.hand_54(pose, name)
  raise ValueError(f'estimator must be one of {ESTIMATORS}, got {name!r}')


def estimable(pose, name: str):
  """bool [...]: the joints estimator ``name`` is anchored on are detected."""
  present = skeleton.present_mask(pose)
  return jnp.all(present[..., list(REQUIRED_JOINTS[name])], axis=-1)


def apply_estimator(model, variables, inputs: Standardizer, target: TargetScaler, name: str,
                    pose):
  """Depth [...] in metres from keypoints [..., 8|25, C] (NaN where not estimable).

  features -> standardize -> MLP -> de-standardize, pure and jit-able.
  """
  x = inputs.transform(estimator_features(pose, name))
  z, _ = model.apply(variables, x, train=False)
  depth = target.decode(z)
  return jnp.where(estimable(pose, name), depth, jnp.nan)


# ---------------------------------------------------------------------------
# Hand-box IoU (rotated squares)
# ---------------------------------------------------------------------------


def box_corners(box) -> np.ndarray:
  """[..., 4, 2] corners (counter-clockwise in x-right/y-down pixels) of
  square boxes (cx, cy, side, angle) [..., 4]; angle in radians."""
  box = np.asarray(box, np.float64)
  c, s = np.cos(box[..., 3]), np.sin(box[..., 3])
  half = 0.5 * box[..., 2]
  u = np.stack([c, s], -1) * half[..., None]      # along the angle
  v = np.stack([-s, c], -1) * half[..., None]     # perpendicular
  centre = box[..., :2]
  return np.stack([centre - u - v, centre + u - v, centre + u + v, centre - u + v], axis=-2)


def _polygon_area(poly: np.ndarray) -> float:
  if len(poly) < 3:
    return 0.0
  x, y = poly[:, 0], poly[:, 1]
  return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _clip(subject: np.ndarray, clipper: np.ndarray) -> np.ndarray:
  """Sutherland-Hodgman: the part of convex ``subject`` inside convex ``clipper``."""
  # Orient the clipper so that "inside" is the left of each edge.
  if _signed_area(clipper) < 0:
    clipper = clipper[::-1]
  out = subject
  for i in range(len(clipper)):
    if len(out) == 0:
      break
    a, b = clipper[i], clipper[(i + 1) % len(clipper)]
    edge = b - a
    side = edge[0] * (out[:, 1] - a[1]) - edge[1] * (out[:, 0] - a[0])  # >= 0: inside
    new = []
    for j in range(len(out)):
      p, q = out[j], out[(j + 1) % len(out)]
      sp, sq = side[j], side[(j + 1) % len(out)]
      if sp >= 0:
        new.append(p)
      if (sp >= 0) != (sq >= 0):
        new.append(p + (q - p) * (sp / (sp - sq)))
    out = np.asarray(new).reshape(-1, 2)
  return out


def _signed_area(poly):
  x, y = poly[:, 0], poly[:, 1]
  return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def rotated_box_iou(box_a, box_b) -> np.ndarray:
  """Intersection over union of rotated square boxes (polygon clipping).

  Args:
    box_a, box_b: [..., 4] (cx, cy, side_px, angle_rad), broadcast.

  Returns:
    float64 [...] in [0, 1]; 0 where either box is invalid (non-finite or
    side <= 0).
  """
  a, b = np.broadcast_arrays(np.asarray(box_a, np.float64), np.asarray(box_b, np.float64))
  if a.shape[-1:] != (4,):
    raise ValueError(f'rotated_box_iou: boxes must be [..., 4] (cx, cy, side, angle), '
                     f'got {a.shape}')
  lead = a.shape[:-1]
  a, b = a.reshape(-1, 4), b.reshape(-1, 4)
  out = np.zeros(len(a))
  ok = np.all(np.isfinite(a), -1) & np.all(np.isfinite(b), -1) & (a[:, 2] > 0) & (b[:, 2] > 0)
  ca, cb = box_corners(np.where(ok[:, None], a, 1.0)), box_corners(np.where(ok[:, None], b, 1.0))
  for i in np.flatnonzero(ok):
    inter = _polygon_area(_clip(ca[i], cb[i]))
    union = a[i, 2] ** 2 + b[i, 2] ** 2 - inter
    out[i] = min(max(inter / union, 0.0), 1.0) if union > 0 else 0.0
  return out.reshape(lead)


# ---------------------------------------------------------------------------
# Readers -> frame tables
# ---------------------------------------------------------------------------

_TABLE_KEYS = ('pose', 'hand_left', 'hand_right', 'neck_depth', 'wrist_depth', 'hand_boxes',
               'focal_px', 'subject', 'video')
_GT_KEYS = ('neck_depth', 'wrist_depth', 'hand_boxes', 'focal_px', 'subject')


def empty_table() -> dict[str, np.ndarray]:
  return {'pose': np.zeros((0, 25, 3), np.float32),
          'hand_left': np.zeros((0, 21, 3), np.float32),
          'hand_right': np.zeros((0, 21, 3), np.float32),
          'neck_depth': np.zeros((0,), np.float32), 'wrist_depth': np.zeros((0, 2), np.float32),
          'hand_boxes': np.zeros((0, 2, 4), np.float32), 'focal_px': np.zeros((0,), np.float32),
          'subject': np.zeros((0,), str), 'video': np.zeros((0,), str)}


def concat_tables(tables: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
  tables = [t for t in tables if len(t['pose'])]
  if not tables:
    return empty_table()
  return {k: np.concatenate([np.asarray(t[k]) for t in tables]) for k in _TABLE_KEYS}


def _valid_depth(d):
  d = np.asarray(d, np.float64)
  return np.isfinite(d) & (d > 0)


def _filter_videos(videos: list[dict], window: int) -> None:
  """Filters pose and hands of each video in place (eqs. 4.1-4.2).

  Joints are filtered independently, so the body and both hands of all
  videos of one length go through one ``filter_sequence`` call, the video
  axis zero-padded to a power of two (all-missing videos: few compiles).
  """
  if window <= 1:
    return
  keys = ('pose', 'hand_left', 'hand_right')
  by_len = collections.defaultdict(list)
  for v in videos:
    by_len[len(v['pose'])].append(v)
  for group in by_len.values():
    stacked = np.stack([np.concatenate([v[k] for k in keys], axis=-2) for v in group])
    padded = max(8, 1 << (len(group) - 1).bit_length())
    stacked = np.concatenate([stacked, np.zeros((padded - len(group),) + stacked.shape[1:],
                                                stacked.dtype)])
    out = np.asarray(filtering.filter_sequence(stacked, window))
    bounds = np.cumsum([0] + [group[0][k].shape[-2] for k in keys])
    for v, o in zip(group, out):
      for k, a, b in zip(keys, bounds[:-1], bounds[1:]):
        v[k] = o[..., a:b, :]


def read_list_file(path: str) -> list[tuple[str, int]]:
  """IsoGD-style list: ``(M video path relative to the root, label)`` per line."""
  entries = []
  with open(path) as f:
    for n, line in enumerate(f, 1):
      parts = line.split()
      if not parts:
        continue
      if len(parts) != 3:
        raise ValueError(f'{path}:{n}: expected "<M video> <K video> <label>", got {line!r}')
      try:
        entries.append((parts[0], int(parts[2])))
      except ValueError:
        raise ValueError(f'{path}:{n}: label {parts[2]!r} is not an integer') from None
  return entries


def read_synthetic(root: str, split: str, filter_window: int = filtering.DEFAULT_WINDOW,
                   skips: collections.Counter | None = None) -> dict[str, np.ndarray]:
  """Frame table of one split of the synthetic upper-body world.

  Args:
    root: the generator's output directory (``{split}_list.txt``,
      ``openpose/``, ``ground_truth/``).
    split: 'train', 'valid' or 'test' (the list-file names).
    filter_window: skeleton filter window K (odd; 1 = no filtering).
    skips: Counter that receives the reasons for skipped videos/frames.

  Returns:
    The frame table (see the module docstring).

  Raises:
    FileNotFoundError: no list file for the split. Videos with a missing or
      malformed ground-truth file, missing or unreadable keypoints, or frame
      numbers past the ground truth are skipped and counted in ``skips``
      (with the first offending file named in the log).
  """
  skips = collections.Counter() if skips is None else skips
  list_path = os.path.join(root, f'{split}_list.txt')
  if not os.path.exists(list_path):
    raise FileNotFoundError(f'synthetic data: no list file {list_path} (is {root} the output '
                            'of gesture_jax.data.synthetic.upper_body?)')
  videos = []
  for rel, _ in read_list_file(list_path):
    stem = os.path.splitext(rel)[0]                      # train/001/M_00001
    kp_dir = os.path.join(root, 'openpose', stem)
    gt_path = os.path.join(root, 'ground_truth', stem + '.npz')
    if not os.path.exists(gt_path):
      _skip(skips, 'missing_ground_truth', f'{gt_path}: ground-truth file not found')
      continue
    try:
      with np.load(gt_path, allow_pickle=False) as z:
        missing = [k for k in _GT_KEYS if k not in z.files]
        if missing:
          raise ValueError(f'lacks keys {missing}')
        gt = {k: np.asarray(z[k]) for k in _GT_KEYS}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
      _skip(skips, 'bad_ground_truth', f'{gt_path}: {e}')
      continue
    t_gt = len(gt['neck_depth'])
    if gt['wrist_depth'].shape != (t_gt, 2) or gt['hand_boxes'].shape != (t_gt, 2, 4):
      _skip(skips, 'bad_ground_truth',
            f'{gt_path}: shapes neck_depth {gt["neck_depth"].shape}, wrist_depth '
            f'{gt["wrist_depth"].shape}, hand_boxes {gt["hand_boxes"].shape} disagree')
      continue
    try:
      seq = openpose.read_sequence(kp_dir, strict=False)
    except (OSError, ValueError) as e:
      _skip(skips, 'missing_keypoints', f'{kp_dir}: {e}')
      continue
    if seq.bad_files:
      skips['bad_keypoint_files'] += len(seq.bad_files)
    idx = seq.frame_index
    if len(idx) and (idx.min() < 0 or idx.max() >= t_gt):
      _skip(skips, 'frame_mismatch', f'{kp_dir}: frame numbers {idx.min()}..{idx.max()} '
            f'outside the {t_gt} ground-truth frames of {gt_path}')
      continue
    t = len(idx)
    videos.append({
        'pose': seq.pose, 'hand_left': seq.hand_left, 'hand_right': seq.hand_right,
        'neck_depth': gt['neck_depth'][idx].astype(np.float32),
        'wrist_depth': gt['wrist_depth'][idx].astype(np.float32),
        'hand_boxes': gt['hand_boxes'][idx].astype(np.float32),
        'focal_px': np.full(t, float(gt['focal_px']), np.float32),
        'subject': np.full(t, str(gt['subject'])), 'video': np.full(t, stem)})
  _filter_videos(videos, int(filter_window))
  return concat_tables(videos)


def _skip(skips, reason, message):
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


def read_opensign(manual_dir: str, patch: int = DEPTH_PATCH, min_confidence: float = 0.0,
                  skips: collections.Counter | None = None) -> dict[str, np.ndarray]:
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
      _skip(skips, 'missing_keypoints', f'{frame.keypoints_path}: not found')
      continue
    try:
      pose, hand_left, hand_right = openpose.read_frame(frame.keypoints_path)
    except ValueError as e:
      _skip(skips, 'bad_keypoints', str(e))
      continue
    try:
      _, depth_mm = opensign_io.read_bin(frame.bin_path)
    except (ValueError, OSError) as e:
      _skip(skips, 'bad_bin', str(e))
      continue
    ok = skeleton.present_mask(pose[joints]) & (pose[joints, 2] > min_confidence)
    xy = np.where(ok[:, None], pose[joints, :2], np.nan)
    d = patch_median_depth(depth_mm, xy, patch) / 1000.0
    if not np.any(_valid_depth(d)):
      _skip(skips, 'no_valid_depth', f'{frame.bin_path}: no valid depth at the neck or wrists')
      continue
    rows.append({'pose': pose[None], 'hand_left': hand_left[None], 'hand_right': hand_right[None],
                 'neck_depth': np.float32([d[0]]), 'wrist_depth': np.float32([[d[1], d[2]]]),
                 'hand_boxes': np.full((1, 2, 4), np.nan, np.float32),
                 'focal_px': np.float32([focal]), 'subject': np.array([frame.subject]),
                 'video': np.array([os.path.dirname(frame.bin_path)])})
  return concat_tables(rows)


def split_by_subject(table: Mapping[str, np.ndarray], assignment: Mapping[str, Sequence[str]]
                     ) -> dict[str, dict[str, np.ndarray]]:
  """{split: sub-table} of the rows whose subject is listed under that split."""
  return {split: {k: v[np.isin(table['subject'], list(subjects))] for k, v in table.items()}
          for split, subjects in assignment.items()}


# ---------------------------------------------------------------------------
# Examples per estimator
# ---------------------------------------------------------------------------


def estimator_examples(table: Mapping[str, np.ndarray], name: str,
                       skips: collections.Counter | None = None) -> dict:
  """Features, target depth and table row of every usable frame for ``name``.

  Returns:
    {'pose': float32 [M, 8, 3] UPPER_8 keypoints, 'x': float32 [M, D] their
    features, 'y': float32 [M] metres, 'row': int [M]}; frames whose
    required joints are missing ('<name>_joint_missing') or whose target is
    invalid ('<name>_no_depth') are counted in ``skips``.
  """
  skips = collections.Counter() if skips is None else skips
  pose = np.asarray(table['pose'], np.float32)
  target = (table['neck_depth'] if name == 'neck'
            else table['wrist_depth'][:, SIDE_INDEX[name]]).astype(np.float32)
  has_joints = _chunked(lambda p: estimable(p, name), pose)
  has_depth = _valid_depth(target)
  skips[f'{name}_joint_missing'] += int(np.sum(~has_joints))
  skips[f'{name}_no_depth'] += int(np.sum(has_joints & ~has_depth))
  rows = np.flatnonzero(has_joints & has_depth)
  x = _chunked(lambda p: estimator_features(p, name), pose[rows])
  if not np.all(np.isfinite(x)):
    raise FloatingPointError(f'{name}: non-finite features (a bug in gesture_jax.pose.features)')
  return {'pose': pose[rows, :8], 'x': x.astype(np.float32), 'y': target[rows], 'row': rows}


def mirror_pose(pose):
  """The horizontally mirrored UPPER_8 / BODY_25 pose: x -> -x, left and right swapped.

  The features are translation invariant, so no image width is needed;
  ``hand_54(mirror_pose(p), 'left') == hand_54(p, 'right') * MIRROR_SIGN_54``.
  """
  pose = np.asarray(pose)
  mirror = skeleton.UPPER_8_MIRROR if pose.shape[-2] == 8 else skeleton.BODY_25_MIRROR
  return skeleton.mirror_keypoints(pose, 1, mirror)


def training_examples(table: Mapping[str, np.ndarray], name: str, mirror: bool,
                      skips: collections.Counter | None = None) -> dict:
  """``estimator_examples``, plus mirrored copies when ``mirror`` (training data only).

  A mirrored frame is the same person at the same depth with left and right
  swapped: for the neck every frame is used twice; f_l also learns from
  mirrored right arms (target: the right wrist's depth) and f_r from
  mirrored left arms. Mirrored examples have row -1.
  """
  ex = estimator_examples(table, name, skips)
  if not mirror:
    return ex
  source = estimator_examples(table, name if name == 'neck' else
                              ('right' if name == 'left' else 'left'))
  pose = mirror_pose(source['pose'])
  x = _chunked(lambda p: estimator_features(p, name), pose)
  return {'pose': np.concatenate([ex['pose'], pose]), 'x': np.concatenate([ex['x'], x]),
          'y': np.concatenate([ex['y'], source['y']]),
          'row': np.concatenate([ex['row'], np.full(len(pose), -1)])}


# ---------------------------------------------------------------------------
# Training (one engine run per estimator)
# ---------------------------------------------------------------------------


def squared_error(pred, target):
  """Per-example squared error [N] (the engine's ``Task.loss_fn``)."""
  return jnp.square(pred - target)


def augment_pose(key, pose, depth, scale: float, jitter_px: float):
  """Random apparent-size change and pixel jitter of a batch of poses.

  Scaling the 2D pose by s is what moving the person from depth d to d / s
  does to it (weak perspective), so the target becomes d / s. Each video of
  the training set is seen at one depth and nearly one scale; without this,
  the MLP can tell the depth from who and what it sees instead of from how
  big it is, and does not generalize to new subjects.

  Args:
    key: PRNG key.
    pose: [B, J, C] keypoints; missing joints stay (0, 0, 0).
    depth: [B] target depths.
    scale: s is log-uniform in [1 / (1 + scale), 1 + scale] (0: off).
    jitter_px: std of added Gaussian pixel noise (0: off).

  Returns:
    (pose [B, J, C], depth [B]).
  """
  k_scale, k_jitter = jax.random.split(key)
  present = skeleton.present_mask(pose)
  bound = math.log1p(scale)
  s = jnp.exp(jax.random.uniform(k_scale, depth.shape, minval=-bound, maxval=bound))
  xy = pose[..., :2] * s[:, None, None]
  if jitter_px:
    xy = xy + jitter_px * jax.random.normal(k_jitter, xy.shape)
  pose = jnp.where(present[..., None], jnp.concatenate([xy, pose[..., 2:]], axis=-1), 0.0)
  return pose, depth / s


def make_preprocess(name: str, target_transform: str, scale: float = 0.0,
                    jitter_px: float = 0.0):
  """(key, batch, consts, train) -> (standardized features, standardized target).

  The features are computed in the jitted step from the batch's UPPER_8
  keypoints, after ``augment_pose`` when training.
  """
  encode = TargetScaler(target_transform, 0.0, 1.0).encode  # Statistics come from consts.

  def preprocess(key, batch, consts, train):
    pose, depth = jnp.asarray(batch['pose']), jnp.asarray(batch['y'])
    if train and (scale or jitter_px):
      pose, depth = augment_pose(key, pose, depth, scale, jitter_px)
    x = (estimator_features(pose, name) - consts['x_mean']) / consts['x_std']
    return x, (encode(depth) - consts['y_mean']) / consts['y_std']

  return preprocess


def build_model(config: ml_collections.ConfigDict) -> depth_mlp.DepthMLP:
  return depth_mlp.DepthMLP(widths=tuple(int(w) for w in config.model.widths),
                            dropout_rate=float(config.model.dropout_rate))


def build_task(config: ml_collections.ConfigDict, name: str, examples: Mapping[str, dict]
               ) -> tuple[loop.Task, Standardizer, TargetScaler]:
  """The engine Task of estimator ``name`` and its training-split scalers."""
  for split in ('train', 'validation'):
    if split not in examples or len(examples[split]['y']) == 0:
      raise ValueError(f'depth estimator {name!r}: the {split} split has no usable frames '
                       '(check the data source and the skip counts)')
  inputs = Standardizer.fit(examples['train']['x'])
  target = TargetScaler.fit(examples['train']['y'], config.model.target_transform)
  splits = {s: pipeline.ArraySource({'pose': e['pose'], 'y': e['y']})
            for s, e in examples.items() if len(e['y'])}
  consts = {'x_mean': inputs.mean, 'x_std': inputs.std, 'y_mean': np.float32(target.mean),
            'y_std': np.float32(target.std)}
  meta = {'depth_estimator': {
      'estimator': name, 'feature': FEATURE_NAME[name], 'input': inputs.to_json(),
      'target': target.to_json(), 'required_joints': list(REQUIRED_JOINTS[name]),
      'model': {'widths': [int(w) for w in config.model.widths],
                'dropout_rate': float(config.model.dropout_rate)},
      'num_train': int(len(examples['train']['y']))}}
  model = build_model(config)
  aug = config.augment
  preprocess = make_preprocess(name, target.transform, float(aug.scale), float(aug.jitter_px))
  task = loop.Task(model=model, splits=splits, preprocess=preprocess, class_names=(), consts=consts,
                   init_variables=functools.partial(depth_mlp.host_init, model),
                   meta=meta, loss_fn=squared_error)
  return task, inputs, target


def train_estimator(config: ml_collections.ConfigDict, workdir: str, name: str,
                    examples: Mapping[str, dict], **kwargs) -> dict:
  """Trains one estimator with the shared engine (resumes from ``workdir``)."""
  task, inputs, target = build_task(config, name, examples)
  os.makedirs(workdir, exist_ok=True)
  save_scalers(os.path.join(workdir, 'scalers.json'), inputs, target, name)
  log.info('depth estimator %s: %s examples', name, {k: len(v) for k, v in task.splits.items()})
  return loop.train_and_evaluate(config, workdir, task, **kwargs)


# ---------------------------------------------------------------------------
# Data loading for a config
# ---------------------------------------------------------------------------


def load_frames(config: ml_collections.ConfigDict, run_dir: str,
                skips: collections.Counter) -> dict[str, dict[str, np.ndarray]]:
  """{'train', 'validation', 'test'} frame tables of ``config.data`` (cached in run_dir)."""
  data = config.data
  cache = os.path.join(run_dir, 'frames')
  names = ('train', 'validation', 'test')
  if all(os.path.exists(os.path.join(cache, f'{s}.npz')) for s in names):
    with open(os.path.join(cache, 'skips.json')) as f:
      skips.update(json.load(f))
    out = {}
    for s in names:
      with np.load(os.path.join(cache, f'{s}.npz')) as z:
        out[s] = {k: z[k] for k in _TABLE_KEYS}
    return out
  if data.source == 'synthetic':
    root = data.dir or os.path.join(run_dir, 'data', 'synthetic')
    if not data.dir and not os.path.exists(os.path.join(root, 'test_list.txt')):
      generate_synthetic(config, root)
    tables = {_SPLITS[s]: read_synthetic(root, s, int(data.filter_window), skips)
              for s in ('train', 'valid', 'test')}
  elif data.source == 'opensign':
    from gesture_jax.data import opensign
    if not data.dir:
      raise ValueError("config.data.dir is empty: point it at OpenSign-format frames "
                       "(<subject>/<label>/*.bin + *_keypoints.json)")
    table = read_opensign(data.dir, int(data.depth_patch), float(data.min_confidence), skips)
    if len(table['pose']) == 0:
      raise ValueError(f'{data.dir}: no usable OpenSign frames (skips: {dict(skips)})')
    tables = split_by_subject(table, opensign.split_subjects(table['subject'],
                                                             int(data.split_seed)))
  else:
    raise ValueError(f"config.data.source must be 'synthetic' or 'opensign', got {data.source!r}")
  os.makedirs(cache, exist_ok=True)
  for s, t in tables.items():
    tmp = os.path.join(cache, f'{s}.tmp.npz')
    np.savez(tmp, **t)
    os.replace(tmp, os.path.join(cache, f'{s}.npz'))
  with open(os.path.join(cache, 'skips.json'), 'w') as f:
    json.dump(dict(skips), f)
  return tables


def generate_synthetic(config: ml_collections.ConfigDict, root: str) -> None:
  """Writes the synthetic upper-body world of ``config.data.generate`` to ``root``."""
  from gesture_jax.data.synthetic import upper_body  # The generator; imported on demand.
  g = config.data.generate
  log.info('generating the synthetic upper-body world in %s (%s)', root, g.to_dict())
  upper_body.generate_dynamic_dataset(root, subjects=int(g.subjects), classes=int(g.classes),
                                      videos_per_class=int(g.videos_per_class), seed=int(g.seed),
                                      num_workers=int(g.num_workers), progress=False,
                                      overwrite=True)


# ---------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------


def depth_errors(pred, true, baseline: float | None = None,
                 normalizer: tuple[float, float] | None = None, subject=None) -> dict:
  """Relative / absolute error statistics of depth predictions (metres).

  With ``subject`` [N], also per subject: the bias (mean signed relative
  error) and the mean relative error once each subject's own median ratio
  pred / true is divided out. From 2D pose alone a person's depth is only
  known up to their size (a tall person far away looks like a short one
  nearby; ch. 4.3.1 says as much), so the per-subject bias is the part no
  pose feature can remove, the rest is per-frame error.
  """
  pred, true = np.asarray(pred, np.float64), np.asarray(true, np.float64)
  ok = np.isfinite(pred)
  rel = np.abs(pred[ok] - true[ok]) / true[ok]
  out = {'num_examples': int(len(true)), 'num_predicted': int(ok.sum()),
         'mean_relative_error': float(rel.mean()) if rel.size else math.nan,
         'median_relative_error': float(np.median(rel)) if rel.size else math.nan,
         'p90_relative_error': float(np.percentile(rel, 90)) if rel.size else math.nan,
         'rmse_m': float(np.sqrt(np.mean((pred[ok] - true[ok]) ** 2))) if rel.size else math.nan}
  if baseline is not None and len(true):
    out['baseline_mean_relative_error'] = float(np.mean(np.abs(baseline - true) / true))
  if normalizer is not None and rel.size:
    lo, hi = normalizer  # Thesis-comparable MSE of min-max normalized depth.
    scale = max(hi - lo, 1e-9)
    out['mse_normalized'] = float(np.mean(((pred[ok] - true[ok]) / scale) ** 2))
  if subject is not None and rel.size:
    subject = np.asarray(subject)[ok]
    ratio = pred[ok] / true[ok]
    per, rescaled = {}, np.empty_like(ratio)
    for name in sorted(set(subject.tolist())):
      m = subject == name
      rescaled[m] = np.abs(ratio[m] / np.median(ratio[m]) - 1.0)
      per[str(name)] = {'bias': float(np.mean(ratio[m] - 1.0)),
                        'mean_relative_error': float(np.mean(np.abs(ratio[m] - 1.0))),
                        'num_examples': int(m.sum())}
    out['per_subject'] = per
    out['mean_relative_error_subject_scale_removed'] = float(rescaled.mean())
  return out


def predicted_boxes(table: Mapping[str, np.ndarray], rows: np.ndarray, side: str, depth,
                    hand_extent_m: float = hands.HAND_EXTENT_M) -> np.ndarray:
  """[M, 4] (cx, cy, side_px, angle) of ``focus.hand_box`` at the given wrist depths."""
  hand = table['hand_left' if side == 'left' else 'hand_right'][rows]
  box = _chunked(lambda h, p, d, f: focus.hand_box(h, p, side, d, f, hand_extent_m),
                 hand, table['pose'][rows], np.asarray(depth, np.float32),
                 table['focal_px'][rows])
  out = np.concatenate([box.center, box.side[:, None], box.angle[:, None]], axis=-1)
  return np.where(box.valid[:, None], out, np.nan)


def evaluate_tables(predict, tables: Mapping[str, Mapping[str, np.ndarray]], run_dir: str,
                    hand_extent_m: float = hands.HAND_EXTENT_M, split: str = 'test',
                    plots: bool = True) -> dict:
  """Depth errors and hand-box IoU of ``predict`` on ``tables[split]``; writes PNGs.

  Args:
    predict: ``inference.load_depth_estimators`` output.
    tables: frame tables; 'train' gives the predict-the-mean baseline and the
      normalization range of ``mse_normalized``.
    run_dir: where the PNGs go.
    hand_extent_m: physical hand box side (must match the data's boxes).
    split: the evaluated split.

  Returns:
    {'neck', 'left', 'right': depth_errors, 'wrist_mean_relative_error',
    'box_iou': {...}} for the split.
  """
  test, train = tables[split], tables['train']
  out = {}
  if len(test['pose']) == 0:
    raise ValueError(f'the {split} split has no frames')
  neck, left, right = _chunked(predict, test['pose'])
  preds = {'neck': neck, 'left': left, 'right': right}
  ious, ious_true, rel_wrist = [], [], []
  for name in ESTIMATORS:
    ex = estimator_examples(test, name)
    tr = estimator_examples(train, name)
    rows, true = ex['row'], ex['y']
    pred = preds[name][rows]
    base = float(np.mean(tr['y'])) if len(tr['y']) else None
    rng = (float(tr['y'].min()), float(tr['y'].max())) if len(tr['y']) else None
    out[name] = depth_errors(pred, true, baseline=base, normalizer=rng,
                             subject=test['subject'][rows])
    if name != 'neck':
      ok = np.isfinite(pred)
      rel_wrist.append(np.abs(pred[ok] - true[ok]) / true[ok])
      gt = test['hand_boxes'][rows, SIDE_INDEX[name]].astype(np.float64)
      box_true = predicted_boxes(test, rows, name, true, hand_extent_m)
      # Without ground-truth boxes (OpenSign) the reference is the box at the measured depth.
      ref = np.where(np.all(np.isfinite(gt), -1, keepdims=True), gt, box_true)
      iou = rotated_box_iou(predicted_boxes(test, rows, name, pred, hand_extent_m), ref)
      iou_true = rotated_box_iou(box_true, ref)
      out[name]['box_iou_median'] = float(np.median(iou)) if iou.size else math.nan
      ious.append(iou)
      ious_true.append(iou_true)
    if plots:
      plots_lib.save_depth_plots(pred, true, name, run_dir, split)
  rel_wrist = np.concatenate(rel_wrist)
  out['wrist_mean_relative_error'] = float(rel_wrist.mean()) if rel_wrist.size else math.nan
  iou, iou_true = np.concatenate(ious), np.concatenate(ious_true)
  out['box_iou'] = {
      'median': float(np.median(iou)) if iou.size else math.nan,
      'mean': float(np.mean(iou)) if iou.size else math.nan,
      'fraction_above_0.5': float(np.mean(iou > 0.5)) if iou.size else math.nan,
      # Same pipeline with the true wrist depth: what the box centre and angle
      # alone cost (an upper bound for any depth estimator).
      'median_with_true_depth': float(np.median(iou_true)) if iou.size else math.nan,
      'num_boxes': int(iou.size)}
  return out


def acceptance(summary: Mapping) -> dict:
  """The issue's targets against a summary: {'name': (value, threshold, ok)}."""
  values = {'neck_mean_relative_error': summary['neck']['mean_relative_error'],
            'wrist_mean_relative_error': summary['wrist_mean_relative_error'],
            'box_iou_median': summary['box_iou']['median']}
  out = {}
  for k, v in values.items():
    limit = ACCEPTANCE[k]
    ok = (v >= limit) if k == 'box_iou_median' else (v <= limit)
    out[k] = {'value': v, 'threshold': limit, 'ok': bool(ok)}
  return out


# ---------------------------------------------------------------------------
# The whole job
# ---------------------------------------------------------------------------


def train_depth_estimators(config: ml_collections.ConfigDict, run_dir: str, **kwargs) -> dict:
  """Reads the data, trains f_n, f_l, f_r, evaluates on the test subjects.

  Re-running with the same ``run_dir`` resumes (cached frame tables, engine
  checkpoints). Returns the summary (also ``run_dir/summary.json``).
  """
  from gesture_jax import inference
  os.makedirs(run_dir, exist_ok=True)
  with open(os.path.join(run_dir, 'config.json'), 'w') as f:
    f.write(config.to_json_best_effort(indent=2))
  skips = collections.Counter()
  tables = load_frames(config, run_dir, skips)
  log.info('frames per split: %s', {k: len(v['pose']) for k, v in tables.items()})
  engine = {}
  for name in config.estimators:
    if name not in ESTIMATORS:
      raise ValueError(f'config.estimators: unknown estimator {name!r} (valid: {ESTIMATORS})')
    example_skips = collections.Counter()
    examples = {s: training_examples(t, name, bool(config.augment.mirror) and s == 'train',
                                     example_skips) for s, t in tables.items()}
    s = train_estimator(config, os.path.join(run_dir, name), name, examples, **kwargs)
    engine[name] = {'best_step': s['best_step'], 'final_step': s['final_step'],
                    'validation_loss': s.get('validation', {}).get('loss'),
                    'test_loss': s.get('test', {}).get('loss'),
                    'num_examples': {k: len(v['y']) for k, v in examples.items()},
                    'skipped': dict(example_skips)}
  summary = {'run_dir': os.path.abspath(run_dir), 'source': config.data.source,
             'frames': {k: int(len(v['pose'])) for k, v in tables.items()},
             'subjects': {k: sorted(set(v['subject'].tolist())) for k, v in tables.items()},
             'skipped': dict(skips), 'engine': engine}
  if tuple(config.estimators) == ESTIMATORS:
    predict = inference.load_depth_estimators(run_dir)
    summary['validation'] = evaluate_tables(predict, tables, run_dir,
                                            float(config.eval.hand_extent_m), 'validation',
                                            plots=False)
    test = evaluate_tables(predict, tables, run_dir, float(config.eval.hand_extent_m), 'test')
    summary.update(test)
    summary['acceptance'] = acceptance(test)
    summary['thesis_mse_normalized'] = THESIS_MSE
  with open(os.path.join(run_dir, 'summary.json'), 'w') as f:
    json.dump(summary, f, indent=2)
  return summary


def base_config() -> ml_collections.ConfigDict:
  """Every key the depth-estimator job reads (engine keys included)."""
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.estimators = ESTIMATORS
  c.data = ml_collections.ConfigDict(dict(
      source='synthetic',     # 'synthetic' (generator output) | 'opensign' (manual_dir).
      dir='',                 # Data root; '' with 'synthetic' generates into the run dir.
      filter_window=filtering.DEFAULT_WINDOW,  # ch. 4.3.1 K = 7; 1 = off (synthetic).
      depth_patch=DEPTH_PATCH,  # OpenSign: median over this square at the joint.
      min_confidence=0.0,     # OpenSign: joints at or below this have no depth.
      split_seed=0,           # OpenSign: subject split 3:1:1.
      generate=ml_collections.ConfigDict(dict(  # Synthetic world when dir is ''.
          subjects=20, classes=12, videos_per_class=2, seed=0, num_workers=1)),
  ))
  c.model = ml_collections.ConfigDict(dict(
      widths=depth_mlp.DEFAULT_WIDTHS, dropout_rate=0.0,
      target_transform='log_depth'))  # 'depth' | 'log_depth' (TargetScaler).
  c.augment = ml_collections.ConfigDict(dict(
      scale=0.25,             # Apparent size x log-uniform [1/1.25, 1.25], depth / s.
      jitter_px=0.5,          # Extra Gaussian keypoint noise (pixels).
      mirror=True))           # Train on mirrored frames too (other arm for f_l / f_r).
  c.train = ml_collections.ConfigDict(dict(
      batch_size=256, eval_batch_size=1024, log_every_steps=100, checkpoint_every_steps=0,
      label_smoothing=0.0))
  c.optim = ml_collections.ConfigDict(dict(
      name='adam', learning_rate=1e-3, schedule='cosine', decay=0.0, warmup_steps=100,
      final_lr_fraction=0.01, momentum=0.9, grad_clip_norm=1.0))
  c.phase_order = ('all',)
  c.phases = ml_collections.ConfigDict({'all': dict(epochs=60, rules=(('.*', True),))})
  c.checkpoint = ml_collections.ConfigDict(dict(keep=2, best_metric='val/loss', best_mode='min'))
  c.eval = ml_collections.ConfigDict(dict(hand_extent_m=hands.HAND_EXTENT_M))
  return c
