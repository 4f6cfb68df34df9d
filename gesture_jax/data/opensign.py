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

Splits are subject-independent (3:1:1 of the subjects, seeded) by default;
``split_by='frame'`` reproduces the thesis's random 3:1:1 split of images.
Unreadable or inconsistent frames are skipped and counted; the count and the
reasons are kept in the prepared data set's metadata (`bad_sample_report`).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
import shutil
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import cv2
import numpy as np
import tensorflow_datasets as tfds

from gesture_jax import config as config_lib
from gesture_jax.data import opensign_io, splits
from gesture_jax.kinematics import camera
from gesture_jax.pose import hands, openpose, skeleton

log = logging.getLogger(__name__)

# ch. 3.2.3: joints below this confidence are not trusted.
MIN_CONFIDENCE = 0.5
SIDES = {'right': (skeleton.RELBOW, skeleton.RWRIST), 'left': (skeleton.LELBOW, skeleton.LWRIST)}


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


def find_frames(manual_dir: str) -> list[Frame]:
  """Lists `<subject>/<label>/*.bin` frames with their keypoint files, sorted."""
  if not os.path.isdir(manual_dir):
    raise FileNotFoundError(f'OpenSign manual_dir does not exist: {manual_dir}')
  frames = []
  for subject, label, name in frame_files(manual_dir):
    stem = os.path.join(manual_dir, subject, label, name[:-4])
    frames.append(Frame(stem + '.bin', stem + '_keypoints.json', subject, label))
  if not frames:
    raise FileNotFoundError(f'no <subject>/<label>/*.bin frames under {manual_dir}')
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
    if bool(hands.hand_is_low(elbow[:2], wrist[:2])):
      skipped.append(f'{side}: hand is low (None rule)')
      continue
    d_mm = hands.wrist_depth(depth_mm, wrist[:2], valid_min=opensign_io.MIN_VALID_DEPTH)
    if not np.isfinite(d_mm) or d_mm <= 0:
      skipped.append(f'{side}: no valid depth at the wrist')
      continue
    center, side_px, angle = (
        np.asarray(v) for v in hands.forearm_box(elbow[:2], wrist[:2], d_mm / 1000.0, focal_px))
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
  crop_size: int = 224
  split_by: str = 'subject'  # 'subject' (independent) or 'frame' (thesis, leaks subjects)
  split_seed: int = 0


class OpenSign(tfds.core.GeneratorBasedBuilder):
  """OpenSign hand crops (RGB + depth), 10 static gestures, 3:1:1 splits."""

  VERSION = tfds.core.Version('1.0.0')
  RELEASE_NOTES = {'1.0.0': 'Hand crops from .bin RGB-D frames and OpenPose keypoints.'}
  BUILDER_CONFIGS = [
      OpenSignConfig(name='crop224', crop_size=224, description='Thesis set-up: 224x224 crops.'),
      OpenSignConfig(name='crop64', crop_size=64, description='CPU-sized: 64x64 crops.'),
      OpenSignConfig(name='crop224_frame_split', crop_size=224, split_by='frame',
                     description='Thesis protocol: random 3:1:1 of images (subjects leak).'),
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
    return self.dataset_info_from_configs(
        features=tfds.features.FeaturesDict({
            'image': tfds.features.Image(shape=(s, s, 3), encoding_format='png'),
            'depth': tfds.features.Tensor(shape=(s, s), dtype=np.float32),
            'wrist_depth': tfds.features.Scalar(dtype=np.float32),
            'label': tfds.features.ClassLabel(names=opensign_io.CLASSES),
            'subject': tfds.features.Text(),
            'side': tfds.features.ClassLabel(names=('left', 'right')),
            'source': tfds.features.Text(),
        }),
        supervised_keys=('image', 'label'),
        metadata=tfds.core.MetadataDict(),
    )

  def _split_generators(self, dl_manager):
    manual_dir = os.fspath(dl_manager.manual_dir)
    frames = find_frames(manual_dir)
    # Taken before reading: a file changed while preparing shows up next time.
    self.info.metadata['source_fingerprint'] = source_fingerprint(manual_dir, self.builder_config)
    unknown = sorted({f.label for f in frames} - set(opensign_io.CLASSES))
    if unknown:
      raise ValueError(f'{manual_dir}: unknown label folders {unknown}; '
                       f'expected {opensign_io.CLASSES}')
    cfg = self.builder_config
    if cfg.split_by == 'subject':
      assign = split_subjects([f.subject for f in frames], cfg.split_seed)
      splits = {k: [f for f in frames if f.subject in v] for k, v in assign.items()}
    elif cfg.split_by == 'frame':
      order = np.random.default_rng(cfg.split_seed).permutation(len(frames))
      n_tr, n_va = round(len(frames) * 0.6), round(len(frames) * 0.2)
      idx = {
          'train': order[:n_tr], 'validation': order[n_tr:n_tr + n_va], 'test': order[n_tr + n_va:]
      }
      splits = {k: [frames[i] for i in sorted(v)] for k, v in idx.items()}
      log.warning('OpenSign split_by=frame: the same subjects appear in train and test '
                  '(the thesis protocol); accuracy is not subject-independent.')
    else:
      raise ValueError(f"split_by must be 'subject' or 'frame', got {cfg.split_by!r}")
    self._bad = collections.Counter()
    self._bad_examples: list[str] = []
    focal = read_focal(manual_dir)
    return {k: self._generate_examples(v, focal, k, manual_dir) for k, v in splits.items()}

  def _generate_examples(self, frames: Sequence[Frame], focal_px: float, split: str,
                         root: str) -> Iterator[tuple[str, dict]]:
    size = self.builder_config.crop_size
    for frame in frames:
      try:
        rgb, depth = opensign_io.read_bin(frame.bin_path)
        pose, _, _ = openpose.read_frame(frame.keypoints_path)
      except (ValueError, OSError) as e:  # Corrupt/missing: skip and count.
        self._record_bad(split, f'{type(e).__name__}: {e}')
        continue
      found, _ = extract_hands(rgb, depth, pose, focal_px, size)
      if not found:
        continue  # Both hands low or undetected: nothing to classify (ch. 3.3).
      for h in found:
        # TFDS orders examples by a hash of the key: relative to the data
        # root, so the same data gives the same order wherever it lies.
        key = f'{os.path.relpath(frame.bin_path, root)}:{h["side"]}'
        # Pre-encoded PNG: TFDS encodes arrays with TensorFlow, which we avoid.
        png = cv2.imencode('.png', np.ascontiguousarray(h['image'][..., ::-1]))[1].tobytes()
        yield key, {
            'image':
                png, 'depth':
                    h['depth'], 'wrist_depth':
                        h['wrist_depth'], 'label':
                            frame.label, 'subject':
                                frame.subject, 'side':
                                    h['side'],
            'source':
                os.path.relpath(frame.bin_path,
                                os.path.dirname(os.path.dirname(os.path.dirname(frame.bin_path))))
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


def source_fingerprint(manual_dir: str, builder_config: OpenSignConfig) -> dict:
  """What a prepared set was made from: source files (size, mtime) and builder config.

  Returns:
    ``{'config': {...}, 'files': {relative path: [size, mtime_ns]}}`` for
    ``camera.json`` and every ``<subject>/<label>/*.bin`` and
    ``*_keypoints.json`` (the files `find_frames` and `read_focal` read).
  """
  paths = ['camera.json'] if os.path.isfile(os.path.join(manual_dir, 'camera.json')) else []
  paths += [
      os.path.join(subject, label, name)
      for subject, label, name in frame_files(manual_dir, ('.bin', '_keypoints.json'))
  ]
  files = {}
  for path in paths:
    stat = os.stat(os.path.join(manual_dir, path))
    files[path.replace(os.sep, '/')] = [int(stat.st_size), int(stat.st_mtime_ns)]
  config = {
      'name': builder_config.name, 'crop_size': builder_config.crop_size,
      'split_by': builder_config.split_by, 'split_seed': builder_config.split_seed,
      'version': str(OpenSign.VERSION)
  }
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
    builder_kwargs: `OpenSign` arguments (``config``, ``data_dir``,
      ``file_format``, ...).
    manual_dir: the OpenSign-format folder.
    on_change: when the prepared set's source fingerprint differs from the
      folder's: 'rebuild' (delete the prepared version and prepare again,
      with a warning that says why) or 'error'.
    what: how the user named `manual_dir`, for the messages.

  Returns:
    The prepared builder.

  Raises:
    ConfigError, FileNotFoundError: see `check_manual_dir`.
    ValueError: the source changed and ``on_change='error'``.
  """
  if on_change not in ON_CHANGE:
    raise ValueError(f'on_change must be one of {ON_CHANGE}, got {on_change!r}')
  check_manual_dir(manual_dir, what)
  builder = OpenSign(**builder_kwargs)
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
