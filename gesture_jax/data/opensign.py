"""OpenSign static hand-gesture data set: hand crops from RGB-D `.bin` + OpenPose JSON.

OpenSign (thesis ch. 3.3.1) is a manual download; like every TFDS data set
with a manual step it is read from ``manual_dir``, laid out as::

    manual_dir/
      camera.json                              optional: {"focal_px": ...}
      <subject>/<label>/<name>.bin             one Kinect V2 frame (opensign_io)
      <subject>/<label>/<name>_keypoints.json  OpenPose output for that frame

(`gesture-jax generate static` writes exactly this.) For each frame and each
arm whose forearm points up (ch. 3.3: a low hand is `None` and not
classified), the hand box is found from the elbow->wrist line and the depth
at the wrist (`gesture_jax.pose.hands`), and an upright crop of the colour and
depth images is stored with the label, subject and side.

    >>> builder = opensign.prepare({'config': 'crop64', 'data_dir': data_dir}, manual_dir)
    >>> train = builder.as_data_source()['train']    # no TensorFlow needed

`prepare` checks ``manual_dir`` first (one-line errors), and rebuilds a
prepared set whose source files changed since it was prepared: the relative
paths, sizes and modification times of the frames and ``camera.json``, and
the builder config, are kept in the prepared set's metadata
(`source_fingerprint`) and compared on every call.

Splits are subject-independent (3:1:1 of the subjects, seeded) by default.
``crop224_frame_split`` splits the frames 3:1:1 at random instead (subjects
and recordings leak; original images only). ``crop224_thesis`` is the thesis
protocol (ch. 3.3.1, 3.3.2): the thesis substituted backgrounds offline and
split the 20,950 images (8,646 originals, 12,304 substituted copies) 3:1:1 at
random, so its validation and test sets hold substituted images too. Here
every frame gets ``floor(r)`` substituted copies and a seeded
``(r - floor(r))`` share of the frames one more, r = 12304 / 8646 (so 8,646
frames give exactly 12,304 copies); each hand crop of a frame is written as
the original and as those copies (fixed seed: the same bytes every time,
backgrounds from ``background_dir`` photos or the procedural pool), and the
originals and copies together are split 3:1:1 at random. Frames of one
recording, and the copies of one frame, then fall into different splits:
the accuracy measured on it is optimistic, and a warning says so.

A regular expression over the frames' relative paths (``path_filter``,
`re.search` on ``<subject>/<label>/<name>.bin``) selects recordings, e.g.
the 1.5 m sessions the thesis fine-tuned on; `builder_config` makes a
builder config of its own (a distinct prepared set) for every filter and
background source, and both are in the source fingerprint.

Unreadable or inconsistent frames are skipped and counted; the count and the
reasons are kept in the prepared data set's metadata (`bad_sample_report`).

Why one module: as with TFDS's own data sets (one file per builder), the
builder, its config, the per-frame crop extraction it runs and the checks of
``manual_dir`` and of a prepared set are one data set's code, read
together; the file format is `opensign_io`, the geometry `pose.hands`.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import logging
import os
import re
import shutil
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import cv2
import jax
import numpy as np
import tensorflow_datasets as tfds

from gesture_jax import config as config_lib
from gesture_jax.data import background_photos, image_ops, opensign_io, splits
from gesture_jax.kinematics import camera
from gesture_jax.pose import hands, openpose, skeleton

log = logging.getLogger(__name__)

# ch. 3.2.3: crops are cut only from an elbow and a wrist above this confidence
# (the same constant the frame predictor's `arm_min_confidence` can be set to).
MIN_CONFIDENCE = hands.ARM_CONFIDENCE_THRESHOLD
SIDES = {'right': (skeleton.RELBOW, skeleton.RWRIST), 'left': (skeleton.LELBOW, skeleton.LWRIST)}
# ch. 3.3.1: 12,304 substituted-background images made from 8,646 originals.
THESIS_COPIES_PER_FRAME = 12304 / 8646


@dataclasses.dataclass(frozen=True)
class Frame:
  bin_path: str
  keypoints_path: str
  subject: str
  label: str


def frame_files(manual_dir: str, suffixes: tuple[str, ...] = ('.bin',)):
  """Yields (subject, label, name) of the files `<subject>/<label>/<name>` ending in
  one of `suffixes`, sorted; other files and folders are ignored."""
  for subject in sorted(os.listdir(manual_dir)):
    sdir = os.path.join(manual_dir, subject)
    if not os.path.isdir(sdir):
      continue
    for label in sorted(os.listdir(sdir)):
      ldir = os.path.join(sdir, label)
      if not os.path.isdir(ldir):
        continue
      for name in sorted(os.listdir(ldir)):
        if name.endswith(suffixes):
          yield subject, label, name


def compile_path_filter(path_filter: str, what: str = 'config.data.path_filter') -> re.Pattern:
  """`path_filter` compiled; a bad regular expression is a ConfigError naming it."""
  if not isinstance(path_filter, str):
    raise config_lib.ConfigError(f'{what}={path_filter!r} must be a string (a regular '
                                 'expression, or empty for all recordings)')
  try:
    return re.compile(path_filter)
  except re.error as e:
    raise config_lib.ConfigError(f'{what}={path_filter!r} is not a regular expression: {e}') from e


def selected(rel_path: str, path_filter: str) -> bool:
  """Whether `path_filter` (regex, `re.search`; '' = all) selects a ``/``-separated path."""
  return not path_filter or re.search(path_filter, rel_path) is not None


def find_frames(manual_dir: str, path_filter: str = '',
                what: str = 'config.data.path_filter') -> list[Frame]:
  """Lists `<subject>/<label>/*.bin` frames with their keypoint files, sorted.

  Args:
    manual_dir: the OpenSign-format folder.
    path_filter: a regular expression searched in each frame's relative path
      ``<subject>/<label>/<name>.bin`` (``/``-separated); '' selects all.
    what: how the user named `path_filter`, for the messages.

  Raises:
    FileNotFoundError: no folder, or no frames in it.
    ConfigError: a bad `path_filter`, or one that selects no frame.
  """
  if not os.path.isdir(manual_dir):
    raise FileNotFoundError(f'OpenSign manual_dir does not exist: {manual_dir}')
  compile_path_filter(path_filter, what)
  frames, total = [], 0
  for subject, label, name in frame_files(manual_dir):
    total += 1
    if not selected(f'{subject}/{label}/{name}', path_filter):
      continue
    stem = os.path.join(manual_dir, subject, label, name[:-4])
    frames.append(Frame(stem + '.bin', stem + '_keypoints.json', subject, label))
  if not total:
    raise FileNotFoundError(f'no <subject>/<label>/*.bin frames under {manual_dir}')
  if not frames:
    raise config_lib.ConfigError(f'{what}={path_filter!r} selects none of the {total} frames '
                                 f'(<subject>/<label>/<name>.bin) under {manual_dir}')
  return frames


def read_focal(manual_dir: str) -> float:
  path = os.path.join(manual_dir, 'camera.json')
  if not os.path.exists(path):
    return camera.KINECT_V2_FOCAL_PX  # The recordings' Kinect V2 colour camera.
  with open(path) as f:
    try:
      return float(json.load(f)['focal_px'])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
      raise ValueError(f'{path}: expected JSON with a numeric "focal_px": {e}') from e


# The shared subject split (`gesture_jax.data.splits`), under the name callers use here.
split_subjects = splits.split_subjects

# One frame's two arms go through these per frame on the host: jitted, each
# is one dispatch (eager, their ~10 jnp ops took 70 % of a frame's time).
_hand_is_low = jax.jit(hands.hand_is_low)
_forearm_box = jax.jit(hands.forearm_box)


def extract_hands(rgb: np.ndarray, depth_mm: np.ndarray, pose: np.ndarray, focal_px: float,
                  crop_size: int) -> tuple[list[dict], list[str]]:
  """Upright hand crops for every raised, confidently detected forearm.

  Args:
    rgb: uint8 [H, W, 3]; depth_mm: float32 [H, W] (millimetres, invalid < 1).
    pose: BODY_25 keypoints [25, 3] (x, y, confidence) in the same image.
    focal_px: colour camera focal length in pixels.
    crop_size: output side in pixels.

  Returns:
    (hands, skipped): a dict per usable hand with 'image' uint8 [S, S, 3],
    'depth' float32 [S, S] (metres, 0 = invalid), 'wrist_depth' (metres),
    'side'; and the reasons the other arms were skipped.
  """
  out, skipped = [], []
  for side, (e_idx, w_idx) in SIDES.items():
    elbow, wrist = pose[e_idx], pose[w_idx]
    if min(elbow[2], wrist[2]) <= MIN_CONFIDENCE:
      skipped.append(f'{side}: elbow/wrist not detected confidently')
      continue
    if bool(_hand_is_low(elbow[:2], wrist[:2])):
      skipped.append(f'{side}: hand is low (None rule)')
      continue
    d_mm = hands.wrist_depth(depth_mm, wrist[:2], valid_min=opensign_io.MIN_VALID_DEPTH)
    if not np.isfinite(d_mm) or d_mm <= 0:
      skipped.append(f'{side}: no valid depth at the wrist')
      continue
    center, side_px, angle = (
        np.asarray(v) for v in _forearm_box(elbow[:2], wrist[:2], d_mm / 1000.0, focal_px))
    if side_px < 4:
      skipped.append(f'{side}: hand box too small ({float(side_px):.1f} px)')
      continue
    image = hands.crop_rotated(rgb, center, float(side_px), float(angle), crop_size)
    depth = hands.crop_rotated(depth_mm, center, float(side_px), float(angle), crop_size,
                               interpolation='nearest', border_value=0.0)
    depth = np.where(opensign_io.valid_depth_mask(depth), depth / 1000.0, 0.0).astype(np.float32)
    out.append(
        {'image': image, 'depth': depth, 'wrist_depth': np.float32(d_mm / 1000.0), 'side': side})
  return out, skipped


@dataclasses.dataclass
class OpenSignConfig(tfds.core.BuilderConfig):
  """How hand crops are made from the frames and split.

  Attributes:
    crop_size: output side in pixels.
    split_by: 'subject' (subject-independent 3:1:1) or 'frame' (random 3:1:1
      of the images; subjects and recordings leak).
    split_seed: seeds the split.
    path_filter: regular expression selecting frames by relative path
      (`find_frames`); '' selects all.
    copies_per_frame: offline background-substituted copies per frame (r:
      floor(r) each, one more for a seeded share of the frames; 0 = none; the
      thesis: `THESIS_COPIES_PER_FRAME`). Originals are always kept.
    substitution_seed: seeds which frames get the extra copy and each copy's
      background.
    background_dir, num_backgrounds, background_seed, background_crops: the
      copies' background pool (`background_photos.substitution_pool`).
    mask_tolerance, mask_dilation_px: the hand mask of the copies
      (`image_ops.background_mask`).
  """
  crop_size: int = 224
  split_by: str = 'subject'
  split_seed: int = 0
  path_filter: str = ''
  copies_per_frame: float = 0.0
  substitution_seed: int = 0
  background_dir: str = ''
  num_backgrounds: int = 64
  background_seed: int = 1
  background_crops: int = 1
  mask_tolerance: float = image_ops.BACKGROUND_TOLERANCE
  mask_dilation_px: int = 2


# The fields of `OpenSignConfig` that a prepared set depends on, beyond the
# original three: in the fingerprint (and a custom config's name) only when
# they are not the default, so that sets prepared before they existed stay valid.
SELECTION_FIELDS = ('path_filter',)
SUBSTITUTION_FIELDS = ('copies_per_frame', 'substitution_seed', 'background_dir', 'num_backgrounds',
                       'background_seed', 'background_crops', 'mask_tolerance', 'mask_dilation_px')


class OpenSign(tfds.core.GeneratorBasedBuilder):
  """OpenSign hand crops (RGB + depth), 10 static gestures, 3:1:1 splits."""

  VERSION = tfds.core.Version('1.0.0')
  RELEASE_NOTES = {'1.0.0': 'Hand crops from .bin RGB-D frames and OpenPose keypoints.'}
  BUILDER_CONFIGS = [
      OpenSignConfig(name='crop224', crop_size=224,
                     description='224x224 crops, subject-independent 3:1:1 split.'),
      OpenSignConfig(name='crop64', crop_size=64, description='CPU-sized: 64x64 crops.'),
      OpenSignConfig(
          name='crop224_frame_split', crop_size=224, split_by='frame',
          description='Random 3:1:1 split of the original images (subjects and '
          'recordings leak); not the thesis protocol: see crop224_thesis.'),
      OpenSignConfig(
          name='crop224_thesis', crop_size=224, split_by='frame',
          copies_per_frame=THESIS_COPIES_PER_FRAME,
          description='Thesis protocol (ch. 3.3.1-3.3.2): originals plus offline '
          'background-substituted copies (12304 per 8646 frames), random 3:1:1 split '
          'of all images (recordings and copies leak across splits).'),
      OpenSignConfig(name='crop64_thesis', crop_size=64, split_by='frame',
                     copies_per_frame=THESIS_COPIES_PER_FRAME,
                     description='crop224_thesis at CPU size: 64x64 crops.'),
  ]
  DEFAULT_CONFIG_NAME = 'crop224'
  MANUAL_DOWNLOAD_INSTRUCTIONS = """
  Download OpenSign (thesis ch. 3.3.1) and arrange it as
  <manual_dir>/<subject>/<label>/<name>.bin with the OpenPose output
  <name>_keypoints.json next to each frame (run OpenPose with --write_json on
  the colour images, flipped as opensign_io.read_bin returns them). Put
  {"focal_px": ...} in <manual_dir>/camera.json if your colour camera is not a
  Kinect V2. `gesture-jax generate static --out DIR` writes a synthetic set
  in this layout.
  """

  def _info(self) -> tfds.core.DatasetInfo:
    s = self.builder_config.crop_size
    features = {
        'image': tfds.features.Image(shape=(s, s, 3), encoding_format='png'),
        'depth': tfds.features.Tensor(shape=(s, s), dtype=np.float32),
        'wrist_depth': tfds.features.Scalar(dtype=np.float32),
        'label': tfds.features.ClassLabel(names=opensign_io.CLASSES),
        'subject': tfds.features.Text(),
        'side': tfds.features.ClassLabel(names=('left', 'right')),
        'source': tfds.features.Text(),
    }
    if self.builder_config.copies_per_frame > 0:
      # 0: the original crop; k >= 1: its k-th substituted copy, whose
      # background is pool image `background` (-1 for originals).
      features['copy'] = tfds.features.Scalar(dtype=np.int32)
      features['background'] = tfds.features.Scalar(dtype=np.int32)
    return self.dataset_info_from_configs(
        features=tfds.features.FeaturesDict(features),
        supervised_keys=('image', 'label'),
        metadata=tfds.core.MetadataDict(),
    )

  def _split_generators(self, dl_manager):
    manual_dir = os.fspath(dl_manager.manual_dir)
    cfg = self.builder_config
    frames = find_frames(manual_dir, cfg.path_filter)
    # Taken before reading: a file changed while preparing shows up next time.
    self.info.metadata['source_fingerprint'] = source_fingerprint(manual_dir, cfg)
    unknown = sorted({f.label for f in frames} - set(opensign_io.CLASSES))
    if unknown:
      raise ValueError(f'{manual_dir}: unknown label folders {unknown}; '
                       f'expected {opensign_io.CLASSES}')
    # Per frame, the copies (0 = original) each split holds.
    if cfg.split_by == 'subject':
      assign = split_subjects([f.subject for f in frames], cfg.split_seed)
      units = {k: {i: [0] for i, f in enumerate(frames) if f.subject in v} for k, v in assign.items()}
    elif cfg.split_by == 'frame':
      counts = background_photos.substitution_counts(len(frames), cfg.copies_per_frame,
                                                     cfg.substitution_seed)
      items = [(i, c) for i in range(len(frames)) for c in range(1 + int(counts[i]))]
      units = {}
      for k, idx in splits.split_random(len(items), cfg.split_seed).items():
        units[k] = collections.defaultdict(list)
        for j in sorted(idx):
          units[k][items[j][0]].append(items[j][1])
      log.warning(
          'OpenSign %s: random 3:1:1 split of %d images (%d frames%s): the same subjects, '
          'frames of one recording (near-duplicates, ~20 fps)%s appear in train, validation '
          'and test; accuracy on it is optimistic and not subject-independent.', cfg.name,
          len(items), len(frames),
          f', {len(items) - len(frames)} substituted copies' if cfg.copies_per_frame else '',
          ' and copies of one frame with other backgrounds' if cfg.copies_per_frame else '')
    else:
      raise ValueError(f"split_by must be 'subject' or 'frame', got {cfg.split_by!r}")
    pool = None
    if cfg.copies_per_frame > 0:
      pool = background_photos.substitution_pool(cfg.crop_size, background_dir=cfg.background_dir,
                                                 num_backgrounds=cfg.num_backgrounds,
                                                 seed=cfg.background_seed,
                                                 crops_per_photo=cfg.background_crops)
    self._bad = collections.Counter()
    self._bad_examples: list[str] = []
    focal = read_focal(manual_dir)
    return {
        k:
            self._generate_examples([(frames[i], tuple(c))
                                     for i, c in sorted(v.items())], focal, k, manual_dir, pool)
        for k, v in units.items()
    }

  def _generate_examples(self, frames: Sequence[tuple[Frame, tuple[int, ...]]], focal_px: float,
                         split: str, root: str,
                         pool: np.ndarray | None) -> Iterator[tuple[str, dict]]:
    cfg = self.builder_config
    for frame, copies in frames:
      try:
        rgb, depth = opensign_io.read_bin(frame.bin_path)
        pose, _, _ = openpose.read_frame(frame.keypoints_path)
      except (ValueError, OSError) as e:  # Corrupt/missing: skip and count.
        self._record_bad(split, f'{type(e).__name__}: {e}')
        continue
      found, _ = extract_hands(rgb, depth, pose, focal_px, cfg.crop_size)
      if not found:
        continue  # Both hands low or undetected: nothing to classify (ch. 3.3).
      rel = os.path.relpath(frame.bin_path, root)
      for h in found:
        for copy in copies:
          # TFDS orders examples by a hash of the key: relative to the data
          # root, so the same data gives the same order wherever it lies.
          key = f'{rel}:{h["side"]}' + (f':{copy}' if copy else '')
          image, extra = h['image'], {}
          if pool is not None:
            background = -1
            if copy:
              image, background = background_photos.substituted_copy(h['image'], h['depth'],
                                                                     h['wrist_depth'], pool,
                                                                     key.replace(os.sep, '/'),
                                                                     cfg.substitution_seed,
                                                                     cfg.mask_tolerance,
                                                                     cfg.mask_dilation_px)
            extra = {'copy': copy, 'background': background}
          # Pre-encoded PNG: TFDS encodes arrays with TensorFlow, which we avoid.
          png = cv2.imencode('.png', np.ascontiguousarray(image[..., ::-1]))[1].tobytes()
          yield key, {
              'image': png, 'depth': h['depth'], 'wrist_depth': h['wrist_depth'],
              'label': frame.label, 'subject': frame.subject, 'side': h['side'], 'source': rel,
              **extra
          }
    self._write_bad_report()

  def _record_bad(self, split: str, reason: str) -> None:
    self._bad[split] += 1
    self._bad_examples.append(reason)
    log.warning('OpenSign: skipping bad frame (%s)', reason)

  def _write_bad_report(self) -> None:
    # Saved in the prepared data set's metadata.json; see `bad_sample_report`.
    self.info.metadata['bad_samples'] = {
        'skipped': dict(self._bad), 'total': int(sum(self._bad.values())),
        'reasons': self._bad_examples[:1000]
    }


def bad_sample_report(builder: OpenSign) -> dict:
  """The skipped-frame counts and reasons recorded when the data set was prepared."""
  return dict(builder.info.metadata.get('bad_samples', {'total': 0, 'skipped': {}, 'reasons': []}))


# ------------------------------------------------------------------------------------------------
# Preparing: the manual folder checked, a stale prepared set rebuilt.
# ------------------------------------------------------------------------------------------------

# What a prepared set does when its source files changed since it was prepared.
ON_CHANGE = ('rebuild', 'error')


def check_manual_dir(manual_dir: str, what: str = 'config.data.manual_dir') -> str:
  """Checks that `manual_dir` is a folder with something in it; one-line errors.

  Args:
    manual_dir: the OpenSign-format folder.
    what: how the user named it, for the message.

  Returns:
    `manual_dir`.

  Raises:
    ConfigError: empty, or not a folder.
    FileNotFoundError: no such folder, or an empty one.
  """
  if not manual_dir:
    raise config_lib.ConfigError(f'{what} is empty: point it at OpenSign-format data (or run '
                                 '`gesture-jax generate static --out DIR`)')
  if not os.path.exists(manual_dir):
    raise FileNotFoundError(f'{what}={manual_dir}: no such folder')
  if not os.path.isdir(manual_dir):
    raise config_lib.ConfigError(f'{what}={manual_dir}: is not a folder')
  if not os.listdir(manual_dir):
    raise FileNotFoundError(f'{what}={manual_dir}: the folder is empty (expected '
                            '<subject>/<label>/<name>.bin and <name>_keypoints.json)')
  return manual_dir


CONFIG_NAMES = tuple(c.name for c in OpenSign.BUILDER_CONFIGS)
_DEFAULTS = {f.name: f.default for f in dataclasses.fields(OpenSignConfig)}


def builder_config(name: str, *, path_filter: str = '', background_dir: str = '',
                   num_backgrounds: int = 64, background_seed: int = 1, background_crops: int = 1,
                   mask_tolerance: float = image_ops.BACKGROUND_TOLERANCE,
                   mask_dilation_px: int = 2) -> OpenSignConfig:
  """The builder config `name` with a recording filter and, if it substitutes, a background pool.

  The background settings only matter to configs that write substituted
  copies (``*_thesis``); other configs ignore them. A config that differs
  from the registered one gets a name of its own, ``<name>_<8 hex digits>``
  of the differing settings, so each filter or pool is a prepared set of
  its own next to the others.

  Args:
    name: one of `CONFIG_NAMES`.
    path_filter: see `find_frames`.
    background_dir, num_backgrounds, background_seed, background_crops: see
      `background_photos.substitution_pool` (``background_crops`` is its
      ``crops_per_photo``).
    mask_tolerance, mask_dilation_px: the copies' hand mask.

  Returns:
    An `OpenSignConfig` to pass as ``OpenSign(config=...)``.

  Raises:
    ConfigError: an unknown name or a bad filter.
  """
  registered = {c.name: c for c in OpenSign.BUILDER_CONFIGS}
  if name not in registered:
    raise config_lib.ConfigError(f'config.data.builder_config must be one of {CONFIG_NAMES}, got '
                                 f'{name!r}')
  compile_path_filter(path_filter)
  base = registered[name]
  changes = {'path_filter': path_filter}
  if base.copies_per_frame > 0:
    changes.update(background_dir=os.path.abspath(background_dir) if background_dir else '',
                   background_seed=int(background_seed), mask_tolerance=float(mask_tolerance),
                   mask_dilation_px=int(mask_dilation_px))
    # Photos: every one is used, and `num_backgrounds` is not read; textures: no crops.
    if background_dir:
      changes['background_crops'] = int(background_crops)
    else:
      changes['num_backgrounds'] = int(num_backgrounds)
  changes = {k: v for k, v in changes.items() if v != getattr(base, k)}
  if not changes:
    return base
  digest = hashlib.sha256(json.dumps(changes, sort_keys=True).encode()).hexdigest()[:8]
  return dataclasses.replace(base, name=f'{name}_{digest}', **changes)


def source_fingerprint(manual_dir: str, builder_config: OpenSignConfig) -> dict:
  """What a prepared set was made from: source files (size, mtime) and builder config.

  Returns:
    ``{'config': {...}, 'files': {relative path: [size, mtime_ns]}}`` for
    ``camera.json`` and every ``<subject>/<label>/*.bin`` and
    ``*_keypoints.json`` that the config's ``path_filter`` selects (the files
    `find_frames` and `read_focal` read); for a config that substitutes from
    background photos, also ``<background_dir>/<path>`` for each photo.
  """
  cfg = builder_config
  paths = ['camera.json'] if os.path.isfile(os.path.join(manual_dir, 'camera.json')) else []
  for subject, label, name in frame_files(manual_dir, ('.bin', '_keypoints.json')):
    stem = name[:-len('_keypoints.json')] if name.endswith('_keypoints.json') else name[:-4]
    if selected(f'{subject}/{label}/{stem}.bin', cfg.path_filter):  # A frame's two files.
      paths.append(os.path.join(subject, label, name))
  files = {}
  for path in paths:
    stat = os.stat(os.path.join(manual_dir, path))
    files[path.replace(os.sep, '/')] = [int(stat.st_size), int(stat.st_mtime_ns)]
  config = {
      'name': cfg.name, 'crop_size': cfg.crop_size, 'split_by': cfg.split_by,
      'split_seed': cfg.split_seed, 'version': str(OpenSign.VERSION)
  }
  # New settings only when set: sets prepared before they existed keep their fingerprint.
  fields = SELECTION_FIELDS + (SUBSTITUTION_FIELDS if cfg.copies_per_frame > 0 else ())
  config.update({k: getattr(cfg, k) for k in fields if getattr(cfg, k) != _DEFAULTS[k]})
  if cfg.copies_per_frame > 0 and cfg.background_dir and os.path.isdir(cfg.background_dir):
    for name, stat in background_photos.files_fingerprint(cfg.background_dir).items():
      files[f'<background_dir>/{name}'] = stat
  return {'config': config, 'files': files}


def describe_change(prepared: Mapping | None, current: Mapping) -> str | None:
  """How `current` differs from the fingerprint a set was `prepared` with (None: same)."""
  if not prepared or 'files' not in prepared:
    return 'it records no source fingerprint'
  if dict(prepared['config']) != dict(current['config']):
    return f"the builder config changed from {dict(prepared['config'])} to {current['config']}"
  old, new = prepared['files'], current['files']
  added = sorted(set(new) - set(old))
  removed = sorted(set(old) - set(new))
  changed = sorted(k for k in set(old) & set(new) if list(old[k]) != list(new[k]))
  if not (added or removed or changed):
    return None
  parts = [
      f'{len(names)} files {what} (e.g. {names[0]})' for names, what in ((added, 'added'),
                                                                         (removed, 'removed'),
                                                                         (changed, 'changed'))
      if names
  ]
  return ', '.join(parts)


def prepare(builder_kwargs: Mapping[str, Any], manual_dir: str, on_change: str = 'rebuild',
            what: str = 'config.data.manual_dir') -> OpenSign:
  """The prepared OpenSign set of `manual_dir`: built once, rebuilt when its source changed.

  Args:
    builder_kwargs: `OpenSign` arguments (``config``: a name or a
      `builder_config`, ``data_dir``, ``file_format``, ...).
    manual_dir: the OpenSign-format folder.
    on_change: when the prepared set's source fingerprint differs from the
      folder's: 'rebuild' (delete the prepared version and prepare again,
      with a warning that says why) or 'error'.
    what: how the user named `manual_dir`, for the messages.

  Returns:
    The prepared builder.

  Raises:
    ConfigError, FileNotFoundError: see `check_manual_dir` and `find_frames`
      (a path filter that selects nothing).
    ValueError: the source changed and ``on_change='error'``.
  """
  if on_change not in ON_CHANGE:
    raise ValueError(f'on_change must be one of {ON_CHANGE}, got {on_change!r}')
  check_manual_dir(manual_dir, what)
  builder = OpenSign(**builder_kwargs)
  find_frames(manual_dir, builder.builder_config.path_filter)  # No frame selected: an error now.
  if builder.is_prepared():
    change = describe_change(builder.info.metadata.get('source_fingerprint'),
                             source_fingerprint(manual_dir, builder.builder_config))
    if change and on_change == 'error':
      raise ValueError(f'{builder.data_dir}: was prepared from other source files than '
                       f'{what}={manual_dir} holds now ({change}); delete it to prepare again')
    if change:
      log.warning(
          'OpenSign: the source files under %s changed since %s was prepared (%s): '
          'rebuilding it', manual_dir, builder.data_dir, change)
      shutil.rmtree(os.fspath(builder.data_dir))
      builder = OpenSign(**builder_kwargs)
  builder.download_and_prepare(download_config=tfds.download.DownloadConfig(manual_dir=manual_dir))
  return builder
