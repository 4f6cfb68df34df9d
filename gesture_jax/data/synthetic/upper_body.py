"""Synthetic upper-body gesture videos in the ChaLearn IsoGD layout (SPEC 2.1).

A stand-in for IsoGD (ch. 4.2.1) and the depth / 3D-pose ground truth the
thesis takes from RGB-D sensors (ch. 4.3, 5): the 19-angle body model of
`gesture_jax.kinematics` performs parametric gestures (`motion.GESTURES`),
seen by a Kinect-like pinhole camera at 320 x 240 and 10 fps. Each video is
written as an RGB and a depth AVI, per-frame OpenPose JSON with
OpenPose-like corruption, and a ground-truth .npz, so the real IsoGD /
OpenPose readers and the thesis pipeline run on it unchanged
(`gesture_jax.data.isogd` holds the formats):

  out/classes.txt                        class names, one per line, label order
  out/subjects.json                      per-subject parameters and split folder
  out/info.json                          camera, fps, depth encoding, seed, ...
  out/{train,valid,test}_list.txt        `train/001/M_00001.avi train/001/K_00001.avi 3`
                                         (1-based labels, as IsoGD)
  out/train/001/M_00001.avi              RGB video (MJPG), <= 200 videos a folder
  out/train/001/K_00001.avi              depth video, 8-bit grey (`isogd.encode_depth`)
  out/openpose/train/001/M_00001/M_00001_<12 digits>_keypoints.json
  out/ground_truth/train/001/M_00001.npz (`isogd.GROUND_TRUTH`)

Splits are by subject, 3:1:1 (train:validation:test, on disk
train/valid/test), so validation/test subjects are never seen in training
(IsoGD's official protocol is subject-independent too). Every subject
performs every class `videos_per_class` times. The pieces: `subjects` (who),
`motion` (what they do), `render_body` (the frames), `detections` (the
OpenPose JSON).

    >>> from gesture_jax.data.synthetic import upper_body
    >>> summary = upper_body.generate_dynamic_dataset('/tmp/isogd_synth', subjects=10,
    ...                                               classes=12, videos_per_class=2, seed=0)
    >>> upper_body.subject_split(seed=0, num_subjects=10)   # {'train': [...], ...}
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Sequence

import numpy as np
import tqdm

from gesture_jax import files
from gesture_jax.data import isogd
from gesture_jax.data import splits
from gesture_jax.data.synthetic import detections
from gesture_jax.data.synthetic import generation
from gesture_jax.data.synthetic import motion as motion_lib
from gesture_jax.data.synthetic import render_body
from gesture_jax.data.synthetic import seeding
from gesture_jax.data.synthetic import subjects as subjects_lib
from gesture_jax.kinematics import body
from gesture_jax.pose import hands as hands_lib
from gesture_jax.pose import openpose

# Every split gets its full 3:1:1 share: at least 3 + 1 + 1 subjects.
MIN_SUBJECTS = sum(splits.FRACTIONS)
# The order in which the splits take their subjects from the shuffled list;
# fixed, as another order would move subjects between the splits of a seed.
_DEAL_ORDER = ('validation', 'test', 'train')

# Files this generator writes (and temporary names of interrupted writes).
OUTPUT_RE = re.compile(
    r'^((classes|info|subjects|(train|valid|test)_list)(\.tmp\d+)?\.(txt|json)'
    r'|(train|valid|test)/\d{3}/[MK]_\d{5}(\.tmp\d+)?\.avi'
    r'|openpose/(train|valid|test)/\d{3}/M_\d{5}/M_\d{5}_\d{12}_keypoints\.json'
    r'|ground_truth/(train|valid|test)/\d{3}/M_\d{5}(\.tmp\d+)?\.npz)(\.tmp\d+)?$')


def subject_split(seed: int, num_subjects: int) -> dict[str, list[int]]:
  """Subject indices of each split of a data set (`splits.split_subjects`, 3:1:1).

  Raises:
    ValueError: fewer than `MIN_SUBJECTS` subjects.
  """
  if num_subjects < MIN_SUBJECTS:
    raise ValueError(f'subjects must be >= {MIN_SUBJECTS} for a subject-independent '
                     f'{":".join(map(str, splits.FRACTIONS))} train/validation/test split, '
                     f'got {num_subjects}')
  return splits.split_subjects(range(num_subjects), (int(seed), seeding.DYNAMIC_SPLIT),
                               deal_order=_DEAL_ORDER)


def _resolve_classes(classes) -> tuple[str, ...]:
  names_all = motion_lib.CLASS_NAMES
  if isinstance(classes, (int, np.integer)):
    if not 1 <= classes <= len(names_all):
      raise ValueError(f'classes must be between 1 and {len(names_all)} (the available gesture '
                       f'classes: {", ".join(names_all)}), got {classes}')
    return names_all[:int(classes)]
  names = tuple(classes)
  if not names:
    raise ValueError('classes must not be empty')
  unknown = [c for c in names if c not in names_all]
  if unknown:
    raise ValueError(f'unknown gesture classes {unknown}; available: {", ".join(names_all)}')
  if len(set(names)) != len(names):
    raise ValueError(f'classes has duplicates: {list(names)}')
  return names


def ground_truth_arrays(motion: dict, render: dict, subject: dict, label: int, class_name: str,
                        jitter_px: float) -> dict:
  """The arrays of a video's ground-truth .npz (`isogd.GROUND_TRUTH`)."""
  K = body.Keypoint
  j3, j2 = motion['joints3d'], motion['joints2d']
  wrist_depth = j3[:, [K.LWRIST, K.RWRIST], 2]
  hand_centre = render['hand_joints2d'].mean(axis=2)  # eq. 4.4, true joints
  forearm = j2[:, [K.LWRIST, K.RWRIST]] - j2[:, [K.LELBOW, K.RELBOW]]
  angle = np.arctan2(forearm[..., 1], forearm[..., 0])
  side = motion['focal_px'] * hands_lib.HAND_EXTENT_M / wrist_depth
  boxes = np.concatenate([hand_centre, side[..., None], angle[..., None]], axis=-1)
  cam = motion['camera']
  f32 = np.float32
  return {
      'joints3d': j3.astype(f32),
      'joints2d': j2.astype(f32),
      'neck_depth': j3[:, K.NECK, 2].astype(f32),
      'wrist_depth': wrist_depth.astype(f32),
      'hand_boxes': boxes.astype(f32),
      'angles': motion['angles'].astype(f32),
      'subject': np.int64(subject['index']),
      'label': np.int64(label),
      'label_name': np.str_(class_name),
      'fps': np.float64(motion['fps']),
      'focal_px': np.float64(motion['focal_px']),
      'handedness': np.str_(motion['handedness']),
      'hand_joints2d': render['hand_joints2d'].astype(f32),
      'hand_shape': render['hand_shape'],
      'head3d': motion['head3d'].astype(f32),
      'head2d': motion['head2d'].astype(f32),
      'camera_K': np.asarray(cam.K, f32),
      'camera_R': np.asarray(cam.R, f32),
      'camera_t': np.asarray(cam.t, f32),
      'height_m': np.float64(subject['height_m']),
      'keypoint_jitter_px': np.float64(jitter_px),
      'envelope': motion['envelope'].astype(f32),
  }


def _render_task(task) -> int:
  """Renders and writes one video; returns its number of frames."""
  (out_dir, seed, subject, class_name, label, rep, entry, motion_kw) = task
  room = render_body.subject_room(subject, motion_kw['width'], motion_kw['height'])
  render = render_body.render_video(seed, subject, class_name, rep, room=room, **motion_kw)
  motion = render['motion']
  keypoints = detections.openpose_keypoints(seed, subject, class_name, rep, render)
  os.makedirs(os.path.dirname(os.path.join(out_dir, entry.rgb)), exist_ok=True)
  isogd.write_video(os.path.join(out_dir, entry.rgb), render['rgb'], motion['fps'])
  isogd.write_video(os.path.join(out_dir, entry.depth), render['depth_grey'], motion['fps'])
  json_dir = isogd.openpose_dir(out_dir, entry.rgb)
  os.makedirs(json_dir, exist_ok=True)
  m_name = os.path.basename(isogd.video_stem(entry.rgb))
  for i in range(len(motion['angles'])):
    openpose.write_frame(os.path.join(json_dir, openpose.frame_filename(m_name,
                                                                        i)), keypoints['pose'][i],
                         keypoints['hand_left'][i], keypoints['hand_right'][i])
  gt_path = isogd.ground_truth_path(out_dir, entry.rgb)
  os.makedirs(os.path.dirname(gt_path), exist_ok=True)
  isogd.write_ground_truth(
      gt_path,
      ground_truth_arrays(motion, render, subject, label, class_name, keypoints['jitter_px']))
  return len(motion['angles'])


def _check_arguments(videos_per_class, seed, num_workers, frames, distance_m, fps, focal_px, width,
                     height) -> None:
  if videos_per_class < 1:
    raise ValueError(f'videos_per_class must be >= 1, got {videos_per_class}')
  if seed < 0:
    raise ValueError(f'seed must be non-negative, got {seed}')
  if num_workers < 1:
    raise ValueError(f'num_workers must be >= 1, got {num_workers}')
  lo, hi = frames
  if not 1 <= lo <= hi:
    raise ValueError(f'frames must be (min, max) with 1 <= min <= max, got {frames}')
  if not 0 < distance_m[0] <= distance_m[1]:
    raise ValueError(f'distance_m must be (min, max) with 0 < min <= max, got {distance_m}')
  if fps <= 0 or focal_px <= 0 or width < 16 or height < 16:
    raise ValueError(f'need fps > 0, focal_px > 0 and an image of at least 16 x 16, got '
                     f'fps={fps}, focal_px={focal_px}, {width} x {height}')


def _plan_videos(out_dir, seed, people, split_of, names, videos_per_class, motion_kw):
  """The render tasks and the list-file entries of every split.

  Within a split, videos are numbered subject by subject, each subject's
  (class, repetition) pairs in a seeded order, 200 per folder.
  """
  tasks, lists = [], {}
  for split in splits.SPLITS:
    folder_name = isogd.split_folder(split)
    entries = []
    for s in split_of[split]:
      order = [(c, r) for c in range(len(names)) for r in range(videos_per_class)]
      perm = seeding.rng(seed, seeding.DYNAMIC_SPLIT, 1, s).permutation(len(order))
      for c, r in (order[k] for k in perm):
        folder, m_name, k_name = isogd.video_name(len(entries) + 1)
        entry = isogd.ListEntry(f'{folder_name}/{folder}/{m_name}.avi',
                                f'{folder_name}/{folder}/{k_name}.avi', c + isogd.LABEL_BASE)
        tasks.append((out_dir, seed, people[s], names[c], c, r, entry, motion_kw))
        entries.append(entry)
    lists[split] = entries
  return tasks, lists


def _write_metadata(out_dir, lists, names, people, split_of, info) -> None:
  """List files, classes.txt, subjects.json and info.json (after the videos they name)."""
  for split in splits.SPLITS:
    isogd.write_list_file(isogd.list_path(out_dir, split), lists[split])
  with files.atomic_write(os.path.join(out_dir, 'classes.txt')) as f:
    f.write('\n'.join(names) + '\n')
  folder_of = {s: isogd.split_folder(split) for split in splits.SPLITS for s in split_of[split]}
  with files.atomic_write(os.path.join(out_dir, 'subjects.json')) as f:
    records = [{**people[s], 'split': folder_of[s]} for s in sorted(people)]
    f.write(json.dumps({'subjects': records}, indent=1, sort_keys=True) + '\n')
  with files.atomic_write(os.path.join(out_dir, 'info.json')) as f:
    f.write(json.dumps(info, indent=1, sort_keys=True) + '\n')


def generate_dynamic_dataset(out_dir, *, subjects: int = 10, classes: int | Sequence[str] = 12,
                             videos_per_class: int = 2, seed: int = 0, num_workers: int = 1,
                             progress: bool = True, overwrite: bool = False,
                             frames: tuple[int, int] = motion_lib.FRAMES,
                             fps: float = motion_lib.FPS, width: int = motion_lib.WIDTH,
                             height: int = motion_lib.HEIGHT, focal_px: float = motion_lib.FOCAL_PX,
                             distance_m: tuple[float, float] = motion_lib.DISTANCE_M) -> dict:
  """Writes a synthetic IsoGD-style data set (layout in the module docstring).

  Every subject performs every class `videos_per_class` times; subjects are
  split 3:1:1 into train/validation/test (`subject_split`), so every class
  is in every split and no subject is in two. Within a split, videos are
  numbered subject by subject (in a seeded order of classes), 200 per
  folder. The ground truth of each video is `isogd.GROUND_TRUTH`.

  Each video has its own RNG streams, so every file is byte-identical for a
  seed whatever `num_workers` is. The arguments are checked before anything
  is written; the list files and metadata are written last, so a list only
  names videos that exist.

  Args:
    out_dir: destination folder; created, or empty.
    subjects: number of synthetic subjects (>= `MIN_SUBJECTS`).
    classes: number of classes (the first K of `motion.CLASS_NAMES`) or a
      sequence of class names; labels follow this order.
    videos_per_class: videos per (subject, class).
    seed: non-negative integer.
    num_workers: processes rendering in parallel (1 = in this process).
    progress: show a tqdm progress bar.
    overwrite: replace a data set previously written to `out_dir`, or the
      files a failed run left there (only this generator's files are
      removed; any other file is an error).
    frames: (min, max) frames per video (IsoGD-like 40-80 at 10 fps).
    fps, width, height, focal_px: the camera (principal point at the centre).
    distance_m: (min, max) camera distance.

  Returns:
    dict: out_dir, num_videos, num_frames, classes, splits ({split: number
    of videos}), subjects ({split: subject indices}), seconds,
    frames_per_second; splits named train / validation / test.

  Raises:
    ValueError: bad arguments (too few subjects, unknown or too many
      classes, ...) or a non-empty `out_dir` without `overwrite`.
  """
  names = _resolve_classes(classes)
  _check_arguments(videos_per_class, seed, num_workers, frames, distance_m, fps, focal_px, width,
                   height)
  split_of = subject_split(seed, subjects)
  out_dir = generation.prepare_output_dir(out_dir, overwrite, OUTPUT_RE)
  start = time.perf_counter()
  people = {s: subjects_lib.dynamic_subject(seed, s) for s in range(subjects)}
  lo, hi = frames
  motion_kw = {
      'frames': (int(lo), int(hi)), 'fps': float(fps), 'width': int(width), 'height': int(height),
      'focal_px': float(focal_px), 'distance_m': (float(distance_m[0]), float(distance_m[1]))
  }
  tasks, lists = _plan_videos(out_dir, seed, people, split_of, names, videos_per_class, motion_kw)
  num_frames = 0
  with tqdm.tqdm(total=len(tasks), disable=not progress, desc='upper-body videos',
                 unit='video') as bar:
    for count in generation.map_tasks(_render_task, tasks, num_workers):
      num_frames += count
      bar.update(1)
  gestures = {n: motion_lib.gesture(n) for n in names}
  info = {
      'seed': int(seed), 'classes': list(names),
      'hand_shapes': {n: gestures[n].hand_shape for n in names
                     }, 'two_handed': [n for n in names if gestures[n].two_handed],
      'videos_per_class': int(videos_per_class), 'num_subjects': int(subjects), 'fps': float(fps),
      'width': int(width), 'height': int(height), 'focal_px': float(focal_px), 'principal_point': [
          (width - 1) / 2.0, (height - 1) / 2.0
      ], 'frames': [int(lo), int(hi)], 'distance_m': [float(v) for v in distance_m],
      'hand_extent_m': hands_lib.HAND_EXTENT_M, 'depth_encoding': {
          'near_m': isogd.DEPTH_NEAR_M, 'step_m': isogd.DEPTH_STEP_M, 'far_m': isogd.DEPTH_FAR_M,
          'formula': isogd.DEPTH_FORMULA
      }, 'label_base': isogd.LABEL_BASE, 'split_ratio': list(splits.FRACTIONS)
  }
  _write_metadata(out_dir, lists, names, people, split_of, info)
  seconds = time.perf_counter() - start
  return {
      'out_dir': out_dir, 'num_videos': len(tasks), 'num_frames': int(num_frames),
      'classes': list(names), 'splits': {k: len(v) for k, v in lists.items()}, 'subjects': split_of,
      'seconds': seconds, 'frames_per_second': num_frames / max(seconds, 1e-9)
  }
