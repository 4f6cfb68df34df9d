"""Praxis recordings (`gesture_jax.data.praxis`) as preparation jobs, under the thesis protocol.

    >>> cfg = praxis.make_config({'root': '/data/praxis'})
    >>> found = praxis_prepare.praxis_jobs(cfg, 'prepared/praxis/keypoints', protocol='thesis')
    >>> {k: len(v) for k, v in found.jobs.items()}   # 1,247 recordings, each and its mirror
    {'train': 1594, 'validation': 399, 'test': 501}
    >>> dynamic_prepare.prepare(found.jobs, 'prepared/praxis', config, class_names=found.gestures)

Each sample's skeleton (Kinect V2 text, OpenPose, or OpenPose from
``--pose-dir`` for ``skeleton='none'``) becomes an OpenPose JSON folder, the
mirrored copy's mirrored, so that one pipeline reads every data set; a
mirrored job also flips its frames before the hand crops
(``VideoJob.mirror``). Unmirrored OpenPose sources are read where they are.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from gesture_jax.data import dynamic_prepare as dp
from gesture_jax.data import praxis
from gesture_jax.data import splits as splits_lib
from gesture_jax.pose import openpose

log = logging.getLogger(__name__)

PROTOCOLS = ('thesis', 'subject')
# ch. 4.6.3: "501 videos are randomly extracted as test set while 1993
# samples are utilized for training with a validation split of 0.2", of the
# 2 x 1,247 recordings and their mirrors.
THESIS_TEST, THESIS_SAMPLES = 501, 2494
THESIS_VALIDATION_SPLIT = 0.2
# Kinect V2 colour camera: fx ~ 1,081 px at 1920 x 1080 (a common
# calibration; the thesis gives none), halved for the 960 x 540 frames. Ours.
FOCAL_PX = 540.0
FPS = 30.0  # Kinect V2's frame rate, for containers without one.
MIRROR_SUFFIX = '@mirrored'
THESIS_WARNING = (
    'Praxis thesis protocol: recordings and their mirrored copies are split at random (ch. '
    '4.6.3), so test holds mirrors of training recordings and the same subjects; its accuracy '
    "is not subject-independent (use --protocol subject for that)")


class PraxisJobs(NamedTuple):
  """`praxis_jobs`' result: {split: [VideoJob]}, class names, skipped samples, subjects."""
  jobs: dict[str, list[dp.VideoJob]]
  gestures: tuple[str, ...]
  bad: list[dict]
  subjects: tuple[str, ...]


def thesis_sizes(num_samples: int) -> dict[str, int]:
  """Split sizes of the thesis protocol: test round(N x 501 / 2494), then 0.2 of the rest.

  Exactly 1,594 / 399 / 501 for the thesis's 2,494 samples (Keras's
  ``validation_split=0.2`` of 1,993 keeps int(1993 x 0.8) = 1,594).
  """
  test = round(num_samples * THESIS_TEST / THESIS_SAMPLES)
  validation = round((num_samples - test) * THESIS_VALIDATION_SPLIT)
  return {'train': num_samples - test - validation, 'validation': validation, 'test': test}


def split_samples(samples: Sequence[praxis.PraxisSample], protocol: str = 'thesis',
                  seed: int = 0) -> dict[str, list[int]]:
  """{split: sample indices}: 'thesis' (random over all samples) or 'subject' (3:1:1 by subject).

  Under 'subject' a mirrored copy goes with its recording's subject.

  Raises:
    ValueError: an unknown protocol, or too few subjects for 'subject'.
  """
  if protocol == 'thesis':
    sizes = thesis_sizes(len(samples))
    order = np.random.default_rng(seed).permutation(len(samples))
    test, validation = sizes['test'], sizes['validation']
    chosen = {
        'train': order[test + validation:], 'validation': order[test:test + validation],
        'test': order[:test]
    }
    return {k: sorted(v.tolist()) for k, v in chosen.items()}
  if protocol != 'subject':
    raise ValueError(f'Praxis protocol must be one of {PROTOCOLS}, got {protocol!r}')
  names = [s.subject for s in samples]
  if '' in names:
    raise ValueError("Praxis protocol 'subject' needs a (?P<subject>...) group in path_regex")
  assigned = splits_lib.split_subjects(names, seed)
  where = {name: split for split, members in assigned.items() for name in members}
  return {
      split: [i for i, s in enumerate(samples) if where[s.subject] == split]
      for split in splits_lib.SPLITS
  }


def _source(config: praxis.PraxisConfig, sample: praxis.PraxisSample,
            pose_dir: str | None) -> tuple[str, praxis.Skeleton | None]:
  """(an OpenPose folder to read as it is, '' if none; else the skeleton to write)."""
  root = os.fspath(config.root)
  if config.skeleton == 'none':
    if pose_dir is None:
      raise ValueError(f'{sample.path}: no skeleton configured; pass --pose-dir (the OpenPose '
                       'or MediaPipe keypoints, <pose-dir>/<sample path without extension>/)')
    folder = os.path.join(pose_dir, *os.path.splitext(sample.path)[0].split('/'))
    if not sample.mirrored:
      return folder, None
    seq = openpose.read_sequence(folder, strict=True)
    hands = praxis.mirror_hands(seq.hand_left, seq.hand_right, config.width)
    return '', praxis.Skeleton(praxis.mirror_keypoints(seq.pose, config.width), *hands)
  if config.skeleton == 'openpose' and not sample.mirrored:
    return os.path.join(root, sample.skeleton), None
  return '', praxis.read_skeleton(config, sample)


def write_keypoints(folder: str, skeleton: praxis.Skeleton) -> None:
  """One OpenPose JSON file per frame in `folder` (replaced whole: written aside, then renamed)."""
  tmp = folder + '.tmp'
  os.makedirs(tmp, exist_ok=True)
  for name in os.listdir(tmp):
    os.unlink(os.path.join(tmp, name))
  stem = os.path.basename(folder)
  for t, pose in enumerate(skeleton.pose):
    hands = (None, None) if skeleton.hand_left is None else (skeleton.hand_left[t],
                                                             skeleton.hand_right[t])
    openpose.write_frame(os.path.join(tmp, openpose.frame_filename(stem, t)), pose, *hands)
  if os.path.isdir(folder):
    for name in os.listdir(folder):
      os.unlink(os.path.join(folder, name))
    os.rmdir(folder)
  os.rename(tmp, folder)


def praxis_jobs(config: praxis.PraxisConfig, keypoints_dir: str, *, protocol: str = 'thesis',
                seed: int = 0, pose_dir: str | None = None, fps: float = FPS) -> PraxisJobs:
  """The jobs of a Praxis data set: listed, split, keypoints written where needed.

  Args:
    config: the reader's config (`praxis.make_config`); the thesis's has
      ``correct_only`` and ``mirror`` on (the defaults).
    keypoints_dir: where the OpenPose folders of the samples are written.
    protocol: 'thesis' (ch. 4.6.3: test, then a 0.2 validation hold-out,
      drawn at random from recordings and mirrors alike) or 'subject'.
    seed: the split's shuffle (the thesis gives none; ours).
    pose_dir: keypoints of ``skeleton='none'`` samples.
    fps: frame rate for videos whose container has none.

  Returns:
    PraxisJobs. Samples whose frames or skeleton cannot be read are in
    ``bad`` (file and reason), as prepare's list-line problems.
  """
  found = praxis.read_praxis(config)
  if protocol == 'thesis':
    log.warning(THESIS_WARNING)
  bad = [
      {'list_file': p.path, 'line': None, 'text': '', 'reason': p.reason} for p in found.report.bad
  ]
  subjects = tuple(sorted({s.subject for s in found.samples if s.subject}))
  jobs = {split: [] for split in splits_lib.SPLITS}
  root = os.fspath(config.root)
  for split, indices in split_samples(found.samples, protocol, seed).items():
    for i in indices:
      sample = found.samples[i]
      stem = os.path.splitext(sample.path)[0] + (MIRROR_SUFFIX if sample.mirrored else '')
      try:
        folder, skeleton = _source(config, sample, pose_dir)
      except (OSError, ValueError) as e:
        bad.append({'list_file': sample.path, 'line': None, 'text': '', 'reason': str(e)})
        continue
      if skeleton is not None:
        folder = os.path.join(keypoints_dir, *stem.split('/'))
        write_keypoints(folder, skeleton)
      video = os.path.join(root, sample.path) if config.frames == 'video' else ''
      jobs[split].append(
          dp.VideoJob(video_id=stem, rgb_path=video, pose_dir=folder, label=sample.label,
                      subject=subjects.index(sample.subject) if sample.subject else -1, split=split,
                      fps=fps, mirror=sample.mirrored and bool(video)))
  if config.frames == 'images':
    log.warning('Praxis frames=images: frame folders give pose-only records (the hand crops '
                'read videos)')
  return PraxisJobs(jobs, found.gestures, bad, subjects)
