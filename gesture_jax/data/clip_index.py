"""Anyone's gesture clips: a CSV index of labels, subjects and video / keypoint paths -> jobs.

    label,subject,video,keypoints,split
    wave,anna,anna/wave_1.mp4,,
    stop,ben,,ben/stop_1,test

    >>> from gesture_jax.data import clip_index
    >>> index = clip_index.read_index('clips/index.csv')      # checked rows + bad rows
    >>> jobs = clip_index.clip_jobs(index.clips, seed=0)      # VideoJobs, class names, subjects
    >>> summary = clip_index.prepare_clips(index, 'prepared/clips', config)

Columns (header names, any order, case-insensitive): ``label`` and
``subject`` (any strings), then ``video`` (an RGB video) and / or
``keypoints`` (a folder of OpenPose JSON, one file per frame), optional
``depth`` (a depth video: checked to exist, not read; the pipeline's
depths come from ``--depth-run`` or the reference depth) and ``split``
(train, validation / valid / val, test). Paths are relative to the CSV's
folder. A row's keypoints go with its video (hand crops); a video without
keypoints uses ``<pose_dir>/<video path without extension>/`` (default
``<CSV folder>/openpose``: what ``pose.mediapipe_openpose --videos <CSV
folder> --out <pose_dir>`` writes); keypoints without a video give a
pose-only record. Without a split column, whole subjects go 3:1:1 to
train / validation / test (``splits.split_subjects``). Class ids are the
sorted unique label strings (``classes.txt``), subject ids the sorted
unique subjects (``subjects.txt``). A bad row (a missing file, cells past
the header, an empty label or subject, a bad split, a repeated clip) is
skipped and listed with its CSV line number; a bad header, or no good
row, is an `IndexFileError` naming the file.
"""

from __future__ import annotations

import collections
import csv
import logging
import os
from collections.abc import Mapping, Sequence
from typing import NamedTuple

from gesture_jax import files
from gesture_jax.data import dynamic_prepare as dp
from gesture_jax.data import splits as splits_lib

log = logging.getLogger(__name__)

COLUMNS = ('label', 'subject', 'video', 'depth', 'keypoints', 'split')
REQUIRED = ('label', 'subject')
CLIP_COLUMNS = ('video', 'keypoints')  # At least one of them.
SPLIT_VALUES = {
    'train': 'train', 'validation': 'validation', 'valid': 'validation', 'val': 'validation',
    'test': 'test'
}
POSE_FOLDER = 'openpose'  # Default keypoint root for video-only rows, in the CSV's folder.
CLASSES_FILE = 'classes.txt'
SUBJECTS_FILE = 'subjects.txt'


class IndexFileError(ValueError):
  """An index CSV that cannot be used as a whole (bad header, no good row); names the file."""


class Clip(NamedTuple):
  """One good row of an index.

  Attributes:
    line: the CSV line number (1 = the header).
    label, subject: the row's strings (stripped).
    video: the RGB video path, or '' (keypoints only: a pose-only record).
    keypoints: the folder of its OpenPose JSON (the row's, or looked up).
    split: 'train', 'validation', 'test', or '' (no split column).
    clip_id: the video (else keypoint folder) path relative to the CSV's
      folder, without extension, '/'-separated: the record's video_id.
    depth: the depth video path, or ''.
  """
  line: int
  label: str
  subject: str
  video: str
  keypoints: str
  split: str
  clip_id: str
  depth: str = ''


class ClipIndex(NamedTuple):
  """A read index: its path, good clips (CSV order) and bad rows.

  ``bad_rows``: [{'list_file', 'line', 'text', 'problem', 'reason'}], the
  ``bad_lines`` of ``dynamic_prepare.prepare`` (``report.json``).
  """
  path: str
  clips: tuple[Clip, ...]
  bad_rows: tuple[dict, ...]
  has_split: bool


class ClipJobs(NamedTuple):
  """`clip_jobs`' result: {split: [VideoJob]}, class names (label order), subjects (id order)."""
  jobs: dict[str, list[dp.VideoJob]]
  class_names: tuple[str, ...]
  subjects: tuple[str, ...]


def read_header(path: str, header: Sequence[str]) -> list[str]:
  """The header's column names (stripped, lower case), checked.

  Raises:
    IndexFileError: an unknown, repeated or missing column.
  """
  names = [h.strip().lower() for h in header]
  unknown = [h for h in names if h not in COLUMNS]
  if unknown:
    raise IndexFileError(f'{path}: unknown column(s) {unknown} in the header (known: '
                         f'{", ".join(COLUMNS)})')
  repeated = sorted({h for h in names if names.count(h) > 1})
  if repeated:
    raise IndexFileError(f'{path}: column(s) {repeated} named twice in the header')
  missing = [c for c in REQUIRED if c not in names]
  if missing or not any(c in names for c in CLIP_COLUMNS):
    need = missing or [' and / or '.join(CLIP_COLUMNS)]
    raise IndexFileError(f'{path}: the header lacks the {", ".join(need)} column (it needs '
                         f'label, subject and video and / or keypoints; has {names})')
  return names


def _path(base: str, value: str) -> str:
  return os.path.normpath(os.path.join(base, os.path.expanduser(value)))


def _clip_id(base: str, path: str) -> str:
  rel = os.path.relpath(path, base)
  stem = os.path.splitext(rel)[0] if os.path.isfile(path) else rel
  return stem.replace(os.sep, '/')


def parse_row(cells: Mapping[str, str], extra: Sequence[str], base: str,
              pose_dir: str) -> tuple[Clip | None, str, str]:
  """One row's cells -> (its Clip, '', '') or (None, problem key, message); line left 0."""
  if any(c.strip() for c in extra):
    return None, 'unknown_column', f'{len(cells) + len(extra)} cells, the header names {len(cells)}'
  get = lambda k: (cells.get(k) or '').strip()  # noqa: E731
  label, subject = get('label'), get('subject')
  if not label:
    return None, 'empty_label', 'empty label'
  if not subject:
    return None, 'empty_subject', 'empty subject'
  split = ''
  if 'split' in cells:
    split = SPLIT_VALUES.get(get('split').lower(), '')
    if not split:
      return None, 'bad_split', (f'split {get("split")!r} is not one of '
                                 f'{", ".join(SPLIT_VALUES)}')
  video, depth, keypoints = (_path(base, get(k)) if get(k) else '' for k in COLUMNS[2:5])
  if not (video or keypoints):
    return None, 'no_clip', 'neither a video nor a keypoints folder'
  for kind, value, exists in (('video', video, os.path.isfile), ('depth', depth, os.path.isfile),
                              ('keypoints', keypoints, os.path.isdir)):
    if value and not exists(value):
      what = 'folder' if kind == 'keypoints' else 'file'
      return None, 'missing_file', f'{kind} {value}: no such {what}'
  clip_id = _clip_id(base, video or keypoints)
  if not keypoints:
    keypoints = os.path.join(pose_dir, *clip_id.split('/'))
    if not os.path.isdir(keypoints):
      return None, 'missing_keypoints', (
          f'video {video} has no keypoints folder and {keypoints} does not exist (give the row a '
          'keypoints folder, pass --pose-dir, or run python -m gesture_jax.pose.'
          f'mediapipe_openpose --videos {base} --out {pose_dir})')
  return Clip(0, label, subject, video, keypoints, split, clip_id, depth), '', ''


def read_index(path: str, pose_dir: str | None = None) -> ClipIndex:
  """Reads and checks an index CSV (module docstring); bad rows are listed, not fatal.

  Args:
    path: the CSV file (UTF-8, an Excel BOM is fine; blank rows are ignored).
    pose_dir: keypoint root for rows with a video and no keypoints; None:
      ``<CSV folder>/openpose``.

  Raises:
    FileNotFoundError: no such file.
    IndexFileError: a bad header, or no good row (the first problems named).
  """
  if not os.path.isfile(path):
    raise FileNotFoundError(f'--index {path}: no such file')
  base = os.path.dirname(os.path.abspath(path))
  pose_dir = os.path.abspath(pose_dir) if pose_dir else os.path.join(base, POSE_FOLDER)
  try:
    return _read_rows(path, base, pose_dir)
  except UnicodeDecodeError as e:
    with open(path, 'rb') as f:
      data = f.read()
    try:
      data.decode('utf-8-sig')
      where = ''
    except UnicodeDecodeError as whole:  # its offset is the file's (the first one's, a block's)
      where = ':' + str(data[:whole.start].count(b'\n') + 1)
    raise IndexFileError(f'{path}{where}: not UTF-8 text ({e.reason}): save the index as '
                         'UTF-8') from None


def _read_rows(path: str, base: str, pose_dir: str) -> ClipIndex:
  clips, bad, seen = [], [], {}
  with open(path, newline='', encoding='utf-8-sig') as f:
    reader = csv.reader(f)
    header = next(reader, None)
    if header is None:
      raise IndexFileError(f'{path}: empty file (no header line)')
    names = read_header(path, header)
    for row in reader:
      if not any(c.strip() for c in row):
        continue
      clip, problem, message = parse_row(dict(zip(names, row)), row[len(names):], base, pose_dir)
      if clip is not None and clip.clip_id in seen:
        problem, message = 'duplicate', f'{clip.clip_id} is also on line {seen[clip.clip_id]}'
        clip = None
      if clip is None:
        bad.append({
            'list_file': path, 'line': reader.line_num, 'text': ','.join(row), 'problem': problem,
            'reason': f'{path}:{reader.line_num}: {message}'
        })
        continue
      seen[clip.clip_id] = reader.line_num
      clips.append(clip._replace(line=reader.line_num))
  if not clips:
    first = '; '.join(b['reason'] for b in bad[:3]) or 'no rows after the header'
    raise IndexFileError(f'{path}: no usable row ({len(bad)} bad: {first})')
  return ClipIndex(path, tuple(clips), tuple(bad), 'split' in names)


def clip_splits(clips: Sequence[Clip], seed: int = 0) -> dict[str, list[Clip]]:
  """{split: clips in input order}: the clips' own splits, else whole subjects 3:1:1.

  Raises:
    ValueError: no split given and fewer than 3 subjects.
  """
  if all(c.split for c in clips):
    split_of = {c: c.split for c in clips}
    subjects = collections.defaultdict(set)
    for c in clips:
      subjects[c.subject].add(c.split)
    shared = sorted(s for s, v in subjects.items() if len(v) > 1)
    if shared:
      log.warning('the index puts subjects %s in several splits (not subject-independent)',
                  shared[:10])
  else:
    by_subject = splits_lib.split_subjects([c.subject for c in clips], seed)
    split_name = {s: name for name, members in by_subject.items() for s in members}
    split_of = {c: split_name[c.subject] for c in clips}
  return {name: [c for c in clips if split_of[c] == name] for name in splits_lib.SPLITS}


def clip_jobs(clips: Sequence[Clip], *, seed: int = 0, fps: float | None = None) -> ClipJobs:
  """Clips -> `ClipJobs`: labels as ids of the sorted unique label strings, subjects likewise.

  Args:
    clips: good clips (``read_index``, or any other reader's).
    seed: the subject split's seed (clips without a split).
    fps: the frame rate of clips without a video (or a container without one).
  """
  class_names = tuple(sorted({c.label for c in clips}))
  subjects = tuple(sorted({c.subject for c in clips}))
  label_of = {n: i for i, n in enumerate(class_names)}
  subject_of = {n: i for i, n in enumerate(subjects)}
  jobs = {
      split: [
          dp.VideoJob(video_id=c.clip_id, rgb_path=c.video, pose_dir=c.keypoints,
                      label=label_of[c.label], subject=subject_of[c.subject], split=split, fps=fps)
          for c in members
      ] for split, members in clip_splits(clips, seed).items() if members
  }
  return ClipJobs(jobs, class_names, subjects)


def write_names(path: str, names: Sequence[str]) -> None:
  """One name a line (``classes.txt``, ``subjects.txt``), atomically."""
  with files.atomic_write(path, 'w') as f:
    f.write(''.join(f'{n}\n' for n in names))


def prepare_clips(index: ClipIndex, out_dir: str, config: dp.PrepareConfig, *, seed: int = 0,
                  fps: float | None = None, dataset: str = 'index', **prepare_kw) -> dict:
  """``dynamic_prepare.prepare`` of an index's clips, then classes.txt and subjects.txt.

  Args:
    index: ``read_index``'s result (its bad rows go to report.json).
    out_dir: the prepared folder.
    config: the settings.
    seed, fps: as `clip_jobs`.
    dataset: the manifest's data set name.
    **prepare_kw: ``dynamic_prepare.prepare``'s keywords (static_run,
      depth_run, workers, num_shards, overwrite, progress, models).

  Returns:
    ``prepare``'s summary plus 'class_names', 'subjects' and 'num_jobs'
    ({split: clips}).
  """
  try:
    built = clip_jobs(index.clips, seed=seed, fps=fps)
  except ValueError as e:  # Too few subjects for a subject split.
    raise IndexFileError(f'{index.path}: {e}; add a split column') from None
  summary = dp.prepare(built.jobs, out_dir, config, bad_lines=index.bad_rows, dataset=dataset,
                       class_names=built.class_names, **prepare_kw)
  write_names(os.path.join(summary['out_dir'], CLASSES_FILE), built.class_names)
  write_names(os.path.join(summary['out_dir'], SUBJECTS_FILE), built.subjects)
  return {
      **summary, 'class_names': list(built.class_names), 'subjects': list(built.subjects),
      'num_jobs': {k: len(v) for k, v in built.jobs.items()}
  }
