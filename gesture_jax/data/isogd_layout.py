"""ChaLearn IsoGD data sets on disk: the released and the flat layout, read into samples.

`find_layout` detects which layout a manual_dir holds: the ChaLearn archives
unpacked (``IsoGD_phase_1/``, ``IsoGD_phase_2/``, ``IsoGD_labels.zip``, lists
without labels for valid and test) or the flat one the synthetic generator
writes (`gesture_jax.data.isogd`: every list in the root, every line
labelled). `read_samples` reads either into `Sample`s per split, under the
official protocol or the thesis's re-shuffle (ch. 4.2.1). Bad lines and
videos are reported in `Samples.report`, each naming its file and line, and
never fatal:

    >>> from gesture_jax.data import isogd, isogd_layout
    >>> found = isogd_layout.read_samples(manual_dir)                     # official split
    >>> found = isogd_layout.read_samples(manual_dir, 'thesis')   # the author's 35,930 / 6,000 / 6,000
    >>> found.splits['train'][0].label, found.report.summary()
    >>> isogd.probe_video(found.splits['test'][0].paths(manual_dir)[0])   # (frames, fps, w, h)

The formats themselves (list lines, videos, depth encoding, ground truth),
each with its one writer beside its one reader, are `gesture_jax.data.isogd`.
"""

from __future__ import annotations

import logging
import os
import zipfile
from collections.abc import Iterable, Sequence
from typing import NamedTuple

import numpy as np

from gesture_jax.data import isogd

log = logging.getLogger(__name__)

# The archives of the released data set (ChaLearn LAP IsoGD; README of
# datasets/chalearn_isogd) unpack to these names in manual_dir.
PHASE_1 = 'IsoGD_phase_1'  # train/, valid/, train_list.txt, valid_list.txt
PHASE_2 = 'IsoGD_phase_2'  # test/, test_list.txt
LABELS_ZIP = 'IsoGD_labels.zip'  # valid_labels.txt, test_labels.txt
LABELS_DIR = 'IsoGD_labels'  # the same, unpacked
# IsoGD has 249 classes, 1..249 in the list files (ch. 4.2.1).
NUM_CLASSES = 249
# Where each split's list file is looked for in the released layout, in order.
_PHASES = {
    'train': (PHASE_1, PHASE_2), 'validation': (PHASE_1, PHASE_2), 'test': (PHASE_2, PHASE_1)
}
LAYOUTS = ('released', 'flat')


class Layout(NamedTuple):
  """Where `find_layout` found an IsoGD-style data set's files.

  Attributes:
    kind: 'released' (phase folders, labels zip: the ChaLearn archives
      unpacked into manual_dir) or 'flat' (`root/{train,valid,test}_list.txt`,
      every line labelled: the synthetic generator's layout).
    manual_dir: the data set root.
    list_files: {split: list file}, splits as in `splits.SPLITS`.
    data_roots: {split: the folder the list file's paths are relative to}
      (the phase folder, or manual_dir).
    label_sources: folders and zip files where `<folder>_labels.txt` files
      are looked for, in order (only those that exist).
  """
  kind: str
  manual_dir: str
  list_files: dict[str, str]
  data_roots: dict[str, str]
  label_sources: tuple[str, ...]


def find_layout(manual_dir: str | os.PathLike) -> Layout:
  """Detects which IsoGD layout `manual_dir` holds.

  'released' when `manual_dir/IsoGD_phase_1` or `IsoGD_phase_2` is a
  folder: each split's list file `<folder>_list.txt` is taken from the first
  phase folder that has it (train and valid: phase 1, then 2; test: phase 2,
  then 1), and its paths are relative to that phase folder. Labels missing
  from a list file come from `<folder>_labels.txt` in `IsoGD_labels.zip`
  (any member of that name), an unpacked `IsoGD_labels/` folder, manual_dir
  or a phase folder, in that order. Otherwise 'flat' when
  `manual_dir/train_list.txt` exists: every list in manual_dir, paths
  relative to it.

  Args:
    manual_dir: the data set root.

  Returns:
    Layout.

  Raises:
    FileNotFoundError: manual_dir is not a folder, it holds neither layout,
      or a split's list file is missing (the message lists where it looked).
  """
  root = os.fspath(manual_dir)
  if not os.path.isdir(root):
    raise FileNotFoundError(f'{root}: IsoGD manual_dir is not a folder')
  phases = [p for p in (PHASE_1, PHASE_2) if os.path.isdir(os.path.join(root, p))]
  list_files, data_roots = {}, {}
  if phases:
    kind = 'released'
    for split, order in _PHASES.items():
      tried = [os.path.join(root, p, f'{isogd.split_folder(split)}_list.txt') for p in order]
      found = [(p, t) for p, t in zip(order, tried) if os.path.isfile(t)]
      if not found:
        raise FileNotFoundError(f'{root}: no {split} list file; looked for {tried} '
                                f'(see datasets/chalearn_isogd/README.md)')
      list_files[split] = found[0][1]
      data_roots[split] = os.path.join(root, found[0][0])
    sources = [os.path.join(root, LABELS_ZIP), os.path.join(root, LABELS_DIR), root]
    sources += [os.path.join(root, p) for p in phases]
  elif os.path.isfile(isogd.list_path(root, 'train')):
    kind = 'flat'
    for split in isogd.SPLIT_FOLDERS:
      list_files[split] = isogd.list_path(root, split)
      if not os.path.isfile(list_files[split]):
        raise FileNotFoundError(f'{root}: flat IsoGD layout without {list_files[split]}')
      data_roots[split] = root
    sources = [os.path.join(root, LABELS_ZIP), os.path.join(root, LABELS_DIR), root]
  else:
    raise FileNotFoundError(
        f'{root}: not an IsoGD folder: expected {PHASE_1}/ and {PHASE_2}/ (the released '
        f'archives unpacked) or train_list.txt, valid_list.txt, test_list.txt (flat layout)')
  sources = tuple(s for s in sources if os.path.exists(s))
  return Layout(kind, root, list_files, data_roots, sources)


# ---------------------------------------------------------------- samples --


class Sample(NamedTuple):
  """One IsoGD video pair.

  Attributes:
    rgb: the M_ video, relative to manual_dir with '/' separators
      (released layout: 'IsoGD_phase_1/train/001/M_00001.avi'; flat:
      'train/001/M_00001.avi'); `paths(manual_dir)` gives absolute paths.
    depth: the K_ video, the same way.
    label: 0-based class (what models and the synthetic .npz use).
    label_1based: the label as the list files write it (1..num_classes).
    subject: subject index where known (the synthetic ground truth), else
      -1 (the real IsoGD lists have no subject column).
    video_id: the M_ video's path in its list file without extension,
      'train/001/M_00001': unique over the data set, and the key of its side
      files (`isogd.openpose_dir`, `isogd.ground_truth_path`).
    split: the split under the protocol read ('train', 'validation', 'test').
    official_split: the split of the released data set it came from.
    list_line: its 1-based line in the official split's list file.
    labels_line: the line of the labels file that labelled it (valid and
      test of the released layout), 0 where the list line carries the label.
  """
  rgb: str
  depth: str
  label: int
  label_1based: int
  subject: int
  video_id: str
  split: str
  official_split: str
  list_line: int = 0
  labels_line: int = 0

  def paths(self, manual_dir: str | os.PathLike) -> tuple[str, str]:
    """(RGB, depth) absolute paths under manual_dir."""
    root = os.fspath(manual_dir)
    return (os.path.join(root, *self.rgb.split('/')), os.path.join(root, *self.depth.split('/')))


class Problem(NamedTuple):
  """A line or file `read_samples` left out: where ('<file>:<line>') and why."""
  path: str
  line_number: int  # 1-based; 0 when the problem is not on one line
  reason: str
  text: str = ''  # the line as the file has it, where there is one

  def __str__(self) -> str:
    where = f'{self.path}:{self.line_number}' if self.line_number else self.path
    return f'{where}: {self.reason}'


class Report(NamedTuple):
  """What `read_samples` skipped, per kind of problem (each a list of `Problem`).

  Attributes:
    layout: the `Layout` read.
    skipped_lines: malformed list / labels lines (column count, non-integer
      label), labels outside 1..num_classes, unlabelled lines, duplicates.
    missing_videos: lines whose M_ or K_ video does not exist.
    unreadable_videos: lines whose video is empty or does not decode.
    notes: other findings that dropped nothing (e.g. a ground-truth file
      without a readable subject).
  """
  layout: Layout
  skipped_lines: list[Problem]
  missing_videos: list[Problem]
  unreadable_videos: list[Problem]
  notes: list[str]

  @property
  def num_skipped(self) -> int:
    """Samples left out, over all kinds of problem."""
    return len(self.skipped_lines) + len(self.missing_videos) + len(self.unreadable_videos)

  def summary(self) -> str:
    """One line per problem, under a count (for logs and CLI output)."""
    lines = [
        f'IsoGD ({self.layout.kind} layout, {self.layout.manual_dir}): '
        f'{self.num_skipped} samples skipped'
    ]
    lines += [str(p) for p in self.skipped_lines + self.missing_videos + self.unreadable_videos]
    return '\n'.join(lines + self.notes)


class Samples(NamedTuple):
  """`read_samples`' result: {split: [Sample]} (`splits.SPLITS` order) and the `Report`."""
  splits: dict[str, list[Sample]]
  report: Report


PROTOCOLS = ('official', 'thesis')
# ch. 4.2.1: train, valid and test (47,930 videos) pooled and re-shuffled
# into 35,930 / 6,000 / 6,000.
THESIS_SPLIT_SIZES = {'train': 35930, 'validation': 6000, 'test': 6000}
# The author's re-shuffle: np.random.seed(7) (model_eval_isogd.py:14).
THESIS_SEED = 7
THESIS_WARNING = (
    'IsoGD thesis protocol: the official train, valid and test sets are pooled and '
    're-shuffled into 35,930 / 6,000 / 6,000 (thesis ch. 4.2.1); the same subjects appear in '
    'train, validation and test, so its accuracies are optimistic and not comparable with '
    'papers that report the official subject-independent split')
CHECK_VIDEOS = ('none', 'exists', 'probe', 'decode')


def _label_lines(text: str, where: str):
  """(line number, rgb, depth, label text) of each non-blank 3-column line; Problems for others."""
  good, bad = [], []
  for number, line in enumerate(text.splitlines(), 1):
    parts = line.split()
    if not parts:
      continue
    if '\ufffd' in line:
      bad.append(
          Problem(where, number, f'bytes that are not UTF-8 text in {line.strip()!r}',
                  line.strip()))
    elif len(parts) != 3:
      bad.append(
          Problem(where, number, f'expected "<M video> <K video> <label>", got '
                  f'{line.strip()!r}', line.strip()))
    else:
      good.append((number, *parts))
  return good, bad


def _find_labels(layout: Layout, split: str) -> tuple[str, str] | None:
  """(where, text) of the first `<folder>_labels.txt` among the label sources, or None."""
  name = f'{isogd.split_folder(split)}_labels.txt'
  for source in layout.label_sources:
    if os.path.isdir(source):
      path = os.path.join(source, name)
      if os.path.isfile(path):
        with open(path, encoding='utf-8', errors='replace') as f:
          return path, f.read()
    elif zipfile.is_zipfile(source):
      with zipfile.ZipFile(source) as zf:
        members = sorted(m for m in zf.namelist() if m.rsplit('/', 1)[-1] == name)
        if members:
          return f'{source}/{members[0]}', zf.read(members[0]).decode('utf-8', 'replace')
  return None


def _parse_label(text: str, num_classes: int) -> tuple[int | None, str]:
  try:
    label = int(text)
  except ValueError:
    return None, f'label {text!r} is not an integer'
  if not isogd.LABEL_BASE <= label < isogd.LABEL_BASE + num_classes:
    return None, (f'label {label} outside {isogd.LABEL_BASE}..{num_classes + isogd.LABEL_BASE - 1} '
                  f'(unknown class)')
  return label, ''


def _labels_of(layout: Layout, split: str, num_classes: int, problems: list) -> dict | None:
  """{rgb path: (1-based label, line)} from the split's labels file (None if there is none)."""
  found = _find_labels(layout, split)
  if found is None:
    return None
  where, text = found
  good, bad = _label_lines(text, where)
  problems.extend(bad)
  labels = {}
  for number, rgb, depth, label_text in good:
    label, reason = _parse_label(label_text, num_classes)
    if label is None:
      problems.append(Problem(where, number, reason, f'{rgb} {depth} {label_text}'))
    else:
      labels[os.path.normpath(rgb)] = (label, number)
  return labels


def _check_video(path: str, check: str) -> tuple[str, str]:
  """('', '') for a usable video, else ('missing' | 'unreadable', reason)."""
  if not os.path.isfile(path):
    return 'missing', f'video {path} does not exist'
  if check == 'exists':
    if os.path.getsize(path) == 0:
      return 'unreadable', f'{path}: empty video file (0 bytes)'
    return '', ''
  try:
    isogd.probe_video(path, decode=check == 'decode')
  except (isogd.VideoError, OSError) as e:
    return 'unreadable', str(e)
  return '', ''


def _subject_of(root: str, video_id: str, notes: list) -> int:
  path = isogd.ground_truth_path(root, video_id + '.avi')
  if not os.path.isfile(path):
    return -1
  try:
    return int(isogd.read_ground_truth(path, keys=('subject',))['subject'])
  except ValueError as e:
    notes.append(f'{path}: no subject read ({e})')
    return -1


def _default_num_classes(layout: Layout) -> int:
  classes = os.path.join(layout.manual_dir, 'classes.txt')
  if layout.kind == 'flat' and os.path.isfile(classes):
    with open(classes) as f:
      return sum(1 for line in f if line.strip())
  return NUM_CLASSES


def _read_split(layout: Layout, split: str, num_classes: int, read_subjects: bool,
                report: Report) -> list[Sample]:
  """The Samples of one official split, in list-file order; problems go to `report`."""
  path = layout.list_files[split]
  data_root = layout.data_roots[split]
  prefix = os.path.relpath(data_root, layout.manual_dir)
  prefix = '' if prefix == os.curdir else prefix.replace(os.sep, '/') + '/'
  with open(path, encoding='utf-8', errors='replace') as f:
    text = f.read()
  labels = None
  columns = [len(line.split()) for line in text.splitlines()]
  if 2 in columns:
    labels = _labels_of(layout, split, num_classes, report.skipped_lines)
    # Without a labels file, a list whose other lines carry labels only has
    # malformed lines (reported below); one without any needs the file.
    if labels is None and 3 not in columns:
      raise FileNotFoundError(
          f'{path}: lines without labels and no {isogd.split_folder(split)}_labels.txt in '
          f'{LABELS_ZIP}, {LABELS_DIR}/ or the phase folders of {layout.manual_dir}; put '
          f'{LABELS_ZIP} there (see datasets/chalearn_isogd/README.md)')
  samples, seen = [], {}
  for number, line in enumerate(text.splitlines(), 1):
    parts = line.split()
    if not parts:
      continue
    if '\ufffd' in line:
      report.skipped_lines.append(
          Problem(path, number, f'bytes that are not UTF-8 text in {line.strip()!r}', line.strip()))
      continue
    if len(parts) not in (2, 3):
      report.skipped_lines.append(
          Problem(path, number, f'expected "<M video> <K video> [<label>]", got '
                  f'{line.strip()!r}', line.strip()))
      continue
    rgb, depth = os.path.normpath(parts[0]), os.path.normpath(parts[1])
    labels_line = 0
    if len(parts) == 3:
      label, reason = _parse_label(parts[2], num_classes)
    elif labels is not None and rgb in labels:
      (label, labels_line), reason = labels[rgb], ''
    elif labels is None:
      label, reason = None, (
          f'no label on the line, and no {isogd.split_folder(split)} labels file: '
          f'{line.strip()!r}')
    else:
      label, reason = None, f'no label for {parts[0]} in the {isogd.split_folder(split)} labels file'
    if label is None:
      report.skipped_lines.append(Problem(path, number, reason, line.strip()))
      continue
    if rgb in seen:
      report.skipped_lines.append(
          Problem(path, number, f'{parts[0]} repeats line {seen[rgb]}', line.strip()))
      continue
    seen[rgb] = number
    video_id = isogd.video_stem(rgb).replace(os.sep, '/')
    subject = _subject_of(data_root, video_id, report.notes) if read_subjects else -1
    samples.append(
        Sample(prefix + rgb.replace(os.sep, '/'), prefix + depth.replace(os.sep, '/'),
               label - isogd.LABEL_BASE, label, subject, video_id, split, split, number,
               labels_line))
  return samples


def _drop_bad_videos(samples: list[Sample], layout: Layout, check_videos: str,
                     report: Report) -> list[Sample]:
  """The samples whose M_ and K_ videos pass `check_videos`; the others go to `report`."""
  if check_videos == 'none':
    return samples
  kept = []
  for sample in samples:
    kind, reason = '', ''
    for video in sample.paths(layout.manual_dir):
      kind, reason = _check_video(video, check_videos)
      if kind:
        break
    if kind:
      target = report.missing_videos if kind == 'missing' else report.unreadable_videos
      text = f'{sample.rgb} {sample.depth} {sample.label_1based}'
      target.append(
          Problem(layout.list_files[sample.official_split], sample.list_line, reason, text))
    else:
      kept.append(sample)
  return kept


def thesis_split_sizes(num_samples: int) -> dict[str, int]:
  """Split sizes of the thesis protocol for `num_samples` pooled samples.

  validation = round(N x 6000 / 47930), test = round(N x 6000 / 47930),
  train = the rest (Python's round, half to even): exactly 35,930 / 6,000 /
  6,000 for the thesis's 47,930 videos, proportionally smaller for a smaller
  set.
  """
  total = sum(THESIS_SPLIT_SIZES.values())
  train = round(num_samples * THESIS_SPLIT_SIZES['train'] / total)
  validation = round(num_samples * THESIS_SPLIT_SIZES['validation'] / total)
  return {'train': train, 'validation': validation, 'test': num_samples - train - validation}


def author_order(samples: Sequence[Sample]) -> list[Sample]:
  """One official split in the row order of the author's pose files.

  label_data.py:82-104 writes one file per class, ``gesture_<label>_dataset.h5``,
  with its videos in the order of the labelled list it read (the labels
  file for valid and test); list.py:19-20 stacks those files in sorted name
  order, so class 10 comes before class 1 ('0' < '_').
  """
  return sorted(
      samples, key=lambda s: (f'gesture_{s.label_1based}_dataset.h5', s.labels_line or s.list_line))


def thesis_split(num_samples: int, seed: int = THESIS_SEED) -> dict[str, np.ndarray]:
  """{split: indices into the pool} of the author's re-shuffle, in the shuffled order.

  model_eval_isogd.py:53-74: ``np.random.seed(7)``, one ``np.random.shuffle``
  of ``arange(N)``, validation ``[:6000]``, test ``[6000:12000]``, train
  ``[12000:]``; `thesis_split_sizes` scales the cuts for another N.
  """
  order = np.arange(num_samples)
  np.random.RandomState(seed).shuffle(order)
  sizes = thesis_split_sizes(num_samples)
  cut = sizes['validation'] + sizes['test']
  return {
      'train': order[cut:], 'validation': order[:sizes['validation']],
      'test': order[sizes['validation']:cut]
  }


def _excluded(pool: list[Sample], exclude: Iterable[str], report: Report) -> list[Sample]:
  """`pool` without the videos named in `exclude` (video ids, with or without '.avi')."""
  names = {isogd.video_stem(os.path.normpath(v)).replace(os.sep, '/') for v in exclude}
  if not names:
    return pool
  kept = [s for s in pool if s.video_id not in names]
  unknown = names - {s.video_id for s in pool}
  report.notes.append(f'thesis protocol: {len(pool) - len(kept)} videos excluded before the '
                      'shuffle')
  if unknown:
    report.notes.append(f'thesis protocol: {len(unknown)} excluded videos are not in the lists, '
                        f'e.g. {sorted(unknown)[0]}')
  return kept


def read_samples(manual_dir: str | os.PathLike, protocol: str = 'official', *,
                 seed: int = THESIS_SEED, exclude: Iterable[str] = (),
                 num_classes: int | None = None, check_videos: str = 'exists',
                 read_subjects: bool = True) -> Samples:
  """Reads the samples of an IsoGD-style data set (either `find_layout` layout).

  Bad lines and videos are left out and reported, never fatal: malformed
  lines, non-integer labels, labels outside 1..num_classes, lines without a
  label, repeated videos (`Report.skipped_lines`), missing videos
  (`missing_videos`) and, with check_videos='probe' or 'decode', videos
  OpenCV cannot read (`unreadable_videos`); each names the list file and
  line.

  Protocols:
    'official': the released train / valid / test sets as they are (IsoGD's
      are subject-independent; so are the synthetic generator's).
    'thesis': the author's re-shuffle (ch. 4.2.1): every labelled line of
      train, valid and test, each split in `author_order`, pooled in that
      order, less `exclude`, and cut by `thesis_split` (35,930 / 6,000 /
      6,000 for 47,930 videos). Videos are checked after the cut, so a
      missing one leaves every other sample in its split. Subjects leak
      across these splits: a `logging.warning` (`THESIS_WARNING`) says so.

  Args:
    manual_dir: the data set root (`find_layout`).
    protocol: 'official' or 'thesis'.
    seed: the thesis protocol's shuffle (the author's: 7).
    exclude: thesis protocol: videos left out of the pool before the
      shuffle. The released lists hold 47,933 videos, the author's 47,930
      (ch. 4.2.1); which 3 his pipeline dropped is in no published file.
    num_classes: labels must be 1..num_classes; default 249, or for a flat
      layout with a classes.txt (the synthetic set) its number of lines.
    check_videos: 'none', 'exists' (default; the file exists and is not
      empty), 'probe' (`isogd.probe_video`: opens and decodes the first frame) or
      'decode' (every frame: finds truncated files; slow on the full set).
    read_subjects: take subject ids from the synthetic ground truth
      (`isogd.ground_truth_path`) where it exists; -1 otherwise.

  Returns:
    Samples(splits={'train': [...], 'validation': [...], 'test': [...]},
    report).

  Raises:
    FileNotFoundError: no IsoGD layout in manual_dir, a missing list file,
      or a list without labels and no labels file.
    ValueError: a bad protocol, num_classes or check_videos.
  """
  if protocol not in PROTOCOLS:
    raise ValueError(f'protocol must be one of {PROTOCOLS}, got {protocol!r}')
  if check_videos not in CHECK_VIDEOS:
    raise ValueError(f'check_videos must be one of {CHECK_VIDEOS}, got {check_videos!r}')
  layout = find_layout(manual_dir)
  if num_classes is None:
    num_classes = _default_num_classes(layout)
  if isinstance(num_classes, bool) or not isinstance(num_classes, int) or num_classes < 1:
    raise ValueError(f'num_classes must be a positive integer, got {num_classes!r}')
  report = Report(layout, [], [], [], [])
  official = {
      split: _read_split(layout, split, num_classes, read_subjects, report)
      for split in isogd.SPLIT_FOLDERS
  }
  if protocol == 'official':
    return Samples(
        {k: _drop_bad_videos(v, layout, check_videos, report) for k, v in official.items()}, report)
  log.warning(THESIS_WARNING)
  pool = [s for split in isogd.SPLIT_FOLDERS for s in author_order(official[split])]
  pool = _excluded(pool, exclude, report)
  out = {
      split:
          _drop_bad_videos([pool[i]._replace(split=split)
                            for i in indices], layout, check_videos, report)
      for split, indices in thesis_split(len(pool), seed).items()
  }
  return Samples({split: out[split] for split in isogd.SPLIT_FOLDERS}, report)
