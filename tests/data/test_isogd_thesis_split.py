"""The thesis's IsoGD re-shuffle against a literal port of the author's scripts, on list files
in the released format at the full size (47,933 lines; no videos are read)."""

import os
import zipfile

import numpy as np
import pytest

from gesture_jax.data import isogd, isogd_layout

RELEASED = {'train': 35878, 'validation': 5784, 'test': 6271}  # 47,933 lines
# Three videos that the author's pipeline did not keep (47,930 in ch. 4.2.1).
DROPPED = ('train/001/M_00007', 'train/100/M_19990', 'valid/002/M_00250')


def _rows(split, count, rng):
  folder = isogd.split_folder(split)
  labels = rng.integers(1, 250, count)
  labels[:3] = (249, 1, 10)  # every class up to 249 present, ties likely
  rows = []
  for i, label in enumerate(labels, 1):
    sub, m, k = isogd.video_name(i)
    rows.append((f'{folder}/{sub}/{m}.avi', f'{folder}/{sub}/{k}.avi', int(label)))
  return rows


@pytest.fixture(scope='module')
def lists(tmp_path_factory):
  """The released layout's list files; valid's labels file in another order than its list."""
  root = tmp_path_factory.mktemp('isogd_lists')
  rng = np.random.default_rng(0)
  rows = {split: _rows(split, n, rng) for split, n in RELEASED.items()}
  labelled = dict(rows)
  labelled['validation'] = [rows['validation'][i] for i in rng.permutation(RELEASED['validation'])]
  (root / isogd_layout.PHASE_1).mkdir()
  (root / isogd_layout.PHASE_2).mkdir()
  isogd.write_list_file(str(root / isogd_layout.PHASE_1 / 'train_list.txt'), rows['train'])
  with zipfile.ZipFile(root / isogd_layout.LABELS_ZIP, 'w') as zf:
    for split, phase in (('validation', isogd_layout.PHASE_1), ('test', isogd_layout.PHASE_2)):
      folder = isogd.split_folder(split)
      with open(root / phase / f'{folder}_list.txt', 'w') as f:
        f.write(''.join(f'{r[0]} {r[1]}\n' for r in rows[split]))
      zf.writestr(f'IsoGD_labels/{folder}_labels.txt',
                  ''.join(f'{r[0]} {r[1]} {r[2]}\n' for r in labelled[split]))
  return str(root), labelled


def _author_set(rows):
  """label_data.py:44-104 then list.py:19-64 for one set: M_ paths in the stacked order."""
  color = np.asarray([r[0] for r in rows]).reshape(-1, 1)
  label = np.asarray([r[2] for r in rows])
  num_of_videos_each_label = []
  for i in range(0, max(label)):
    num_of_videos_each_label = np.append(num_of_videos_each_label,
                                         np.size(np.where(label == i + 1)))
  sorted_indices = np.unravel_index(np.argsort(-num_of_videos_each_label, axis=None),
                                    num_of_videos_each_label.shape)
  label_indices_top, num_of_videos_top = [], []
  for i in range(0, 249):
    label_indices_top = np.append(label_indices_top, np.where(label == sorted_indices[0][i] + 1))
    num_of_videos_top = np.append(num_of_videos_top, num_of_videos_each_label[sorted_indices[0][i]])
  files, start_index = {}, 0
  for i in range(0, 249):
    start_index = 0 if i == 0 else start_index + int(num_of_videos_top[i - 1])
    end_index = start_index + int(num_of_videos_top[i])
    current = label_indices_top[start_index:end_index].astype(int)
    files[f'gesture_{sorted_indices[0][i] + 1}_dataset.h5'] = list(color[current][:, 0])
  return [path for name in sorted(files) for path in files[name]]  # glob(...).sort()


def _author_split(labelled):
  """model_eval_isogd.py:14-74: the three sets stacked, np.random.seed(7), one shuffle."""
  stacked = np.asarray(
      [p for split in ('train', 'validation', 'test') for p in _author_set(labelled[split])])
  state = np.random.get_state()
  try:
    np.random.seed(7)
    random_index_train = np.arange(np.shape(stacked)[0])
    np.random.shuffle(random_index_train)
  finally:
    np.random.set_state(state)
  pooled = stacked[random_index_train]
  return {'validation': pooled[:6000], 'test': pooled[6000:12000], 'train': pooled[12000:]}


def test_thesis_split_picks_the_authors_items_in_his_order(lists):
  root, labelled = lists
  found = isogd_layout.read_samples(root, 'thesis', exclude=[v + '.avi' for v in DROPPED],
                                    check_videos='none', read_subjects=False)
  assert found.report.num_skipped == 0
  assert found.report.notes == ['thesis protocol: 3 videos excluded before the shuffle']
  ours = {k: [s.video_id + '.avi' for s in v] for k, v in found.splits.items()}
  assert {k: len(v) for k, v in ours.items()} == {'train': 35930, 'validation': 6000, 'test': 6000}
  # The author's list files: the released ones without the three videos.
  authors = {
      k: [r for r in rows if r[0][:-len('.avi')] not in DROPPED] for k, rows in labelled.items()
  }
  expected = _author_split(authors)
  for split in ours:
    assert ours[split] == list(expected[split]), split
  # The labels file's order decides valid's rows: the list's order gives another test set.
  listed = dict(authors, validation=sorted(authors['validation']))
  assert list(_author_split(listed)['test']) != ours['test']
  assert found.splits['test'][0].official_split in ('train', 'validation', 'test')


def test_a_missing_video_leaves_the_others_in_their_splits(tmp_path):
  root = tmp_path / 'isogd'
  rng = np.random.default_rng(1)
  rows = _rows('train', 40, rng)
  os.makedirs(root / isogd_layout.PHASE_1)
  os.makedirs(root / isogd_layout.PHASE_2)
  isogd.write_list_file(str(root / isogd_layout.PHASE_1 / 'train_list.txt'), rows)
  for split, phase in (('validation', isogd_layout.PHASE_1), ('test', isogd_layout.PHASE_2)):
    isogd.write_list_file(str(root / phase / f'{isogd.split_folder(split)}_list.txt'),
                          _rows(split, 10, rng))
  every = isogd_layout.read_samples(root, 'thesis', check_videos='none')
  for split in every.splits.values():
    for s in split:
      for path in s.paths(root):
        os.makedirs(os.path.dirname(path), exist_ok=True)
        open(path, 'wb').write(b'x')
  gone = every.splits['validation'][0]
  os.remove(gone.paths(root)[0])
  found = isogd_layout.read_samples(root, 'thesis')
  assert found.splits == {
      k: [s for s in v if s.video_id != gone.video_id] for k, v in every.splits.items()
  }
  [problem] = found.report.missing_videos
  assert problem.path.endswith(f'{isogd.split_folder(gone.official_split)}_list.txt')
  assert problem.line_number == gone.list_line and gone.rgb in problem.reason
