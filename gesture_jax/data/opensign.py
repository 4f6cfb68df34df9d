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

    >>> builder = opensign.OpenSign(config='crop64', data_dir=data_dir)
    >>> builder.download_and_prepare(download_config=tfds.download.DownloadConfig(
    ...     manual_dir=manual_dir))
    >>> train = builder.as_data_source()['train']    # no TensorFlow needed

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
from collections.abc import Iterator, Sequence

import cv2
import numpy as np
import tensorflow_datasets as tfds

from gesture_jax.data import opensign_io
from gesture_jax.pose import hands, openpose, skeleton

log = logging.getLogger(__name__)

# SPEC 2.1 / ch. 3.3: 9 ASL letters/numbers + None, in this label order.
CLASSES = ('A', 'F', 'D', 'L', '7', '5', '2', 'W', 'Y', 'None')
# libfreenect2's default Kinect V2 colour intrinsics (fx for 1920x1080).
KINECT_V2_COLOR_FOCAL_PX = 1081.37
# ch. 3.2.3: joints below this confidence are not trusted.
MIN_CONFIDENCE = 0.5
SIDES = {'right': (skeleton.RELBOW, skeleton.RWRIST), 'left': (skeleton.LELBOW, skeleton.LWRIST)}


@dataclasses.dataclass(frozen=True)
class Frame:
  bin_path: str
  keypoints_path: str
  subject: str
  label: str


def find_frames(manual_dir: str) -> list[Frame]:
  """Lists `<subject>/<label>/*.bin` frames with their keypoint files, sorted."""
  if not os.path.isdir(manual_dir):
    raise FileNotFoundError(f'OpenSign manual_dir does not exist: {manual_dir}')
  frames = []
  for subject in sorted(os.listdir(manual_dir)):
    sdir = os.path.join(manual_dir, subject)
    if not os.path.isdir(sdir):
      continue
    for label in sorted(os.listdir(sdir)):
      ldir = os.path.join(sdir, label)
      if not os.path.isdir(ldir):
        continue
      for name in sorted(os.listdir(ldir)):
        if name.endswith('.bin'):
          stem = os.path.join(ldir, name[:-4])
          frames.append(Frame(stem + '.bin', stem + '_keypoints.json', subject, label))
  if not frames:
    raise FileNotFoundError(f'no <subject>/<label>/*.bin frames under {manual_dir}')
  return frames


def read_focal(manual_dir: str) -> float:
  path = os.path.join(manual_dir, 'camera.json')
  if not os.path.exists(path):
    return KINECT_V2_COLOR_FOCAL_PX
  with open(path) as f:
    try:
      return float(json.load(f)['focal_px'])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
      raise ValueError(f'{path}: expected JSON with a numeric "focal_px": {e}') from e


def split_subjects(subjects: Sequence[str], seed: int = 0,
                   ratios: tuple[int, int, int] = (3, 1, 1)) -> dict[str, list[str]]:
  """Assigns whole subjects to train/validation/test in `ratios` (SPEC 3: 3:1:1)."""
  subjects = sorted(set(subjects))
  if len(subjects) < 3:
    raise ValueError(f'need >= 3 subjects for a subject-independent split, got {subjects}')
  order = list(np.random.default_rng(seed).permutation(subjects))
  total = sum(ratios)
  n_val = max(1, round(len(order) * ratios[1] / total))
  n_test = max(1, round(len(order) * ratios[2] / total))
  n_train = len(order) - n_val - n_test
  return {'train': sorted(order[:n_train]), 'validation': sorted(order[n_train:n_train + n_val]),
          'test': sorted(order[n_train + n_val:])}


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
    center, side_px, angle = (np.asarray(v) for v in hands.forearm_box(
        elbow[:2], wrist[:2], d_mm / 1000.0, focal_px))
    if side_px < 4:
      skipped.append(f'{side}: hand box too small ({float(side_px):.1f} px)')
      continue
    image = hands.crop_rotated(rgb, center, float(side_px), float(angle), crop_size)
    depth = hands.crop_rotated(depth_mm, center, float(side_px), float(angle), crop_size,
                               interpolation='nearest', border_value=0.0)
    depth = np.where(opensign_io.valid_depth_mask(depth), depth / 1000.0, 0.0).astype(np.float32)
    out.append({'image': image, 'depth': depth, 'wrist_depth': np.float32(d_mm / 1000.0),
                'side': side})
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
            'label': tfds.features.ClassLabel(names=CLASSES),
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
    unknown = sorted({f.label for f in frames} - set(CLASSES))
    if unknown:
      raise ValueError(f'{manual_dir}: unknown label folders {unknown}; expected {CLASSES}')
    cfg = self.builder_config
    if cfg.split_by == 'subject':
      assign = split_subjects([f.subject for f in frames], cfg.split_seed)
      splits = {k: [f for f in frames if f.subject in v] for k, v in assign.items()}
    elif cfg.split_by == 'frame':
      order = np.random.default_rng(cfg.split_seed).permutation(len(frames))
      n_tr, n_va = round(len(frames) * 0.6), round(len(frames) * 0.2)
      idx = {'train': order[:n_tr], 'validation': order[n_tr:n_tr + n_va],
             'test': order[n_tr + n_va:]}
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
        yield key, {'image': png,
                    'depth': h['depth'], 'wrist_depth': h['wrist_depth'],
                    'label': frame.label, 'subject': frame.subject, 'side': h['side'],
                    'source': os.path.relpath(frame.bin_path, os.path.dirname(
                        os.path.dirname(os.path.dirname(frame.bin_path))))}
    self._write_bad_report()

  def _record_bad(self, split: str, reason: str) -> None:
    self._bad[split] += 1
    self._bad_examples.append(reason)
    log.warning('OpenSign: skipping bad frame (%s)', reason)

  def _write_bad_report(self) -> None:
    # Saved in the prepared data set's metadata.json; see `bad_sample_report`.
    self.info.metadata['bad_samples'] = {
        'skipped': dict(self._bad), 'total': int(sum(self._bad.values())),
        'reasons': self._bad_examples[:1000]}


def bad_sample_report(builder: OpenSign) -> dict:
  """The skipped-frame counts and reasons recorded when the data set was prepared."""
  return dict(builder.info.metadata.get('bad_samples', {'total': 0, 'skipped': {}, 'reasons': []}))
