"""Synthetic OpenSign: writes RGB-D frames of static hand gestures (SPEC 2.1).

A stand-in for the OpenSign recordings (ch. 3.3.1), which cannot be
downloaded here: every (subject, sign, frame) is rendered by
`render_static.render_frame` and written in the real on-disk formats, so the
real readers and the thesis pipeline (hand box from OpenPose elbow/wrist +
depth at the wrist, depth-mask background substitution) run on it unchanged:

  out_dir/subject_00/A/subject_00_A_000000000000.bin              OpenSign .bin
  out_dir/subject_00/A/subject_00_A_000000000000_keypoints.json   OpenPose JSON
  out_dir/camera.json                 {"width", "height", "focal_px", "cx", "cy", "depth_unit", ...}
  out_dir/classes.txt                 one label per line, in `CLASSES` order
  out_dir/ground_truth.jsonl          one line per frame (see `generate_static_dataset`)

Keypoints refer to the image as `opensign_io.read_bin` returns it
(flip=True). The metadata files are written last: a folder with
camera.json holds a complete set.

    >>> from gesture_jax.data.synthetic import static_hands
    >>> summary = static_hands.generate_static_dataset('/tmp/opensign_synth', subjects=4,
    ...                                                frames_per_class=10)
    >>> frame = static_hands.render_dataset_frame(seed=0, subject_index=0, class_index=3,
    ...                                           frame_index=0)   # exactly the written frame
"""

from __future__ import annotations

import json
import os
import re
import time

import numpy as np
import tqdm

from gesture_jax import files
from gesture_jax.data import opensign_io
from gesture_jax.data.synthetic import canvas as canvas_lib
from gesture_jax.data.synthetic import generation
from gesture_jax.data.synthetic import render_static
from gesture_jax.data.synthetic import seeding
from gesture_jax.data.synthetic import subjects as subjects_lib
from gesture_jax.pose import hands as hands_lib
from gesture_jax.pose import openpose

# The labels this generator draws: the OpenSign labels, in label order.
CLASSES = opensign_io.CLASSES

# Files this generator writes (and the temporary names of interrupted writes).
OUTPUT_RE = re.compile(
    r'^(camera\.json|classes\.txt|ground_truth\.jsonl|subject_\d+/[^/]+/subject_\d+_[^/]+_\d{12}'
    r'(\.bin|_keypoints\.json))(\.tmp\d+)?$')


def frame_rng(seed: int, subject_index: int, class_index: int,
              frame_index: int) -> np.random.Generator:
  """The RNG of one frame: a pure function of its (subject, class, frame)."""
  return seeding.rng(seed, seeding.STATIC_FRAME, subject_index, class_index, frame_index)


def frame_stem(subject_name: str, label: str, frame_index: int) -> str:
  """`<subject>_<label>_<12-digit frame index>`, the file stem of one frame."""
  return f'{subject_name}_{label}_{frame_index:0{openpose.FRAME_DIGITS}d}'


def render_dataset_frame(seed: int, subject_index: int, class_index: int, frame_index: int, *,
                         width: int = render_static.WIDTH, height: int = render_static.HEIGHT,
                         focal_px: float = render_static.FOCAL_PX,
                         room: np.ndarray | None = None) -> dict:
  """Exactly the frame `generate_static_dataset` writes for these indices.

  The side (left/right) is the frame RNG's first draw; see
  `render_static.render_frame` for the returned dict. `room` may pass a
  precomputed `canvas.room_background`.
  """
  subject = subjects_lib.static_subject(seed, subject_index)
  rng = frame_rng(seed, subject_index, class_index, frame_index)
  side = render_static.SIDES[int(rng.integers(0, 2))]
  if room is None:
    room = canvas_lib.room_background(subject, height, width)
  return render_static.render_frame(rng, subject, CLASSES[class_index], side, width=width,
                                    height=height, focal_px=focal_px, room=room)


def _ground_truth_line(bin_rel, json_rel, subject, label, class_index, frame_index, meta):
  return json.dumps(
      {
          'bin': bin_rel,
          'keypoints': json_rel,
          'subject': subject['name'],
          'label': label,
          'label_index': class_index,
          'frame_index': frame_index,
          'side': meta['side'],
          'hand_center_xy': [round(v, 3) for v in meta['hand_center_xy']],
          'hand_side_px': round(meta['hand_side_px'], 3),
          'hand_depth': round(meta['hand_depth'], 2),
          'hand_depth_m': round(meta['hand_depth_m'], 5),
          'wrist_xy': [round(v, 3) for v in meta['wrist_xy']],
          'elbow_xy': [round(v, 3) for v in meta['elbow_xy']],
          'forearm_angle_deg': round(meta['forearm_angle_deg'], 3),
      }, sort_keys=True)


def _render_recording(task) -> list[str]:
  """Renders and writes the frames of one (subject, class); returns their GT lines."""
  (out_dir, seed, subject_index, class_index, frames, width, height, focal_px) = task
  subject = subjects_lib.static_subject(seed, subject_index)
  label = CLASSES[class_index]
  room = canvas_lib.room_background(subject, height, width)
  folder = os.path.join(out_dir, subject['name'], label)
  os.makedirs(folder, exist_ok=True)
  lines = []
  for frame_index in range(frames):
    frame = render_dataset_frame(seed, subject_index, class_index, frame_index, width=width,
                                 height=height, focal_px=focal_px, room=room)
    stem = frame_stem(subject['name'], label, frame_index)
    bin_rel = f'{subject["name"]}/{label}/{stem}.bin'
    json_rel = f'{subject["name"]}/{label}/{stem}_keypoints.json'
    opensign_io.write_bin(os.path.join(out_dir, bin_rel), frame['rgb'], frame['depth'])
    openpose.write_frame(os.path.join(out_dir, json_rel), frame['pose'], frame['hand_left'],
                         frame['hand_right'])
    lines.append(
        _ground_truth_line(bin_rel, json_rel, subject, label, class_index, frame_index,
                           frame['meta']))
  return lines


def _check_arguments(subjects, frames_per_class, seed, width, height, focal_px,
                     num_workers) -> None:
  for name, value in (('subjects', subjects), ('frames_per_class', frames_per_class),
                      ('num_workers', num_workers)):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
      raise ValueError(f'{name} must be an integer >= 1, got {value!r}')
  if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
    raise ValueError(f'seed must be a non-negative integer, got {seed!r}')
  for name, value in (('width', width), ('height', height)):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
      raise ValueError(f'{name} must be an integer, got {value!r}')
  render_static.check_camera(width, height, focal_px)


def generate_static_dataset(out_dir, *, subjects: int = 8, frames_per_class: int = 20,
                            seed: int = 0, width: int = render_static.WIDTH,
                            height: int = render_static.HEIGHT,
                            focal_px: float = render_static.FOCAL_PX, progress: bool = True,
                            num_workers: int = 1, overwrite: bool = False) -> dict:
  """Writes a synthetic OpenSign data set in the real on-disk formats.

  Layout (see the module docstring): `<subject>/<label>/<subject>_<label>_
  <12 digits>.bin` (+ `_keypoints.json`), then `camera.json`, `classes.txt`
  and `ground_truth.jsonl` with one JSON object per frame: `bin`,
  `keypoints` (paths relative to `out_dir`), `subject`, `label`,
  `label_index`, `frame_index`, `side` ('left'/'right'), `hand_center_xy`
  (true wrist + (wrist - elbow) / 3, px), `hand_side_px` (focal_px x 0.25 m
  / depth), `hand_depth` (mm, the .bin unit), `hand_depth_m`, `wrist_xy`,
  `elbow_xy`, `forearm_angle_deg`.

  Every (subject, class, frame) has its own RNG, so the files are
  byte-identical for a seed whatever `num_workers` is. The arguments are
  checked before anything is written.

  Args:
    out_dir: destination folder; created, or empty. About 0.6 MB per frame at
      320 x 240 (float32 depth, as in the real files).
    subjects: number of synthetic subjects (>= 1), named subject_00, ...
    frames_per_class: frames per (subject, class) (>= 1).
    seed: non-negative integer.
    width, height, focal_px: the pinhole camera; the frame must hold the
      nearest hand (`render_static.check_camera`).
    progress: show a tqdm progress bar.
    num_workers: processes rendering in parallel (1 = in this process).
    overwrite: replace a data set previously written to `out_dir`, or the
      files a failed run left there (only this generator's files are
      removed; any other file is an error). Without it a non-empty
      `out_dir` is an error, so nothing is lost and no stale frame of an
      earlier, larger run survives.

  Returns:
    dict: out_dir, num_frames, subjects (names), classes, width, height,
    focal_px, depth_unit, seconds, frames_per_second.

  Raises:
    ValueError: a bad argument (named in the message) or a non-empty
      `out_dir` without `overwrite`; nothing is written.
  """
  _check_arguments(subjects, frames_per_class, seed, width, height, focal_px, num_workers)
  out_dir = generation.prepare_output_dir(out_dir, overwrite, OUTPUT_RE)
  start = time.perf_counter()
  tasks = [(out_dir, seed, s, c, frames_per_class, width, height, focal_px)
           for s in range(subjects)
           for c in range(len(CLASSES))]
  results = []
  bar = tqdm.tqdm(total=len(tasks) * frames_per_class, disable=not progress, desc='static hands',
                  unit='frame')
  with bar:
    for lines in generation.map_tasks(_render_recording, tasks, num_workers):
      results.append(lines)
      bar.update(frames_per_class)
  # Metadata last: a folder with camera.json holds a complete set.
  camera = {
      'width': int(width), 'height': int(height), 'focal_px': float(focal_px), 'cx': width / 2.0,
      'cy': height / 2.0, 'depth_unit': opensign_io.DEPTH_UNIT,
      'hand_extent_m': hands_lib.HAND_EXTENT_M, 'keypoints_frame': 'read_bin(flip=True)'
  }
  with files.atomic_write(os.path.join(out_dir, 'ground_truth.jsonl')) as f:
    for lines in results:
      for line in lines:
        f.write(line + '\n')
  with files.atomic_write(os.path.join(out_dir, 'classes.txt')) as f:
    f.write('\n'.join(CLASSES) + '\n')
  with files.atomic_write(os.path.join(out_dir, 'camera.json')) as f:
    json.dump(camera, f, indent=1, sort_keys=True)
  seconds = time.perf_counter() - start
  num_frames = len(tasks) * frames_per_class
  return {
      'out_dir': out_dir, 'num_frames': num_frames,
      'subjects': [f'subject_{s:02d}' for s in range(subjects)], 'classes': list(CLASSES),
      'width': width, 'height': height, 'focal_px': float(focal_px),
      'depth_unit': opensign_io.DEPTH_UNIT, 'seconds': seconds,
      'frames_per_second': num_frames / max(seconds, 1e-9)
  }
