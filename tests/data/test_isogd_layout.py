"""IsoGD readers on fixtures in the real on-disk layouts: released (phase folders, labels zip)
and flat (the synthetic generator's), malformed lines, unreadable videos, both protocols."""

import logging
import os
import zipfile

import numpy as np
import pytest

from gesture_jax.data import isogd, isogd_layout
from gesture_jax.data.synthetic import upper_body

DUMMY = os.path.join(os.path.dirname(__file__), '..', '..', 'datasets', 'chalearn_isogd',
                     'dummy_data')
P1, P2 = isogd_layout.PHASE_1, isogd_layout.PHASE_2


def _video(path, frames=2, width=32, height=24, fps=10.0):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  pixels = np.random.default_rng(len(str(path))).integers(0, 256, (frames, height, width, 3),
                                                          dtype=np.uint8)
  isogd.write_video(path, pixels, fps)


def _released(root, labels_in='zip', counts=(3, 2, 2)):
  """The released layout: train labelled, valid / test lists without labels, labels elsewhere.

  Labels: train 1, 2, 3, ...; valid 10, 11; test 20, 21.
  """
  phase = {'train': P1, 'validation': P1, 'test': P2}
  first = {'train': 1, 'validation': 10, 'test': 20}
  labels = {}
  for (split, count) in zip(phase, counts):
    folder = isogd.split_folder(split)
    rows = []
    for i in range(1, count + 1):
      sub, m, k = isogd.video_name(i)
      row = (f'{folder}/{sub}/{m}.avi', f'{folder}/{sub}/{k}.avi', first[split] + i - 1)
      _video(os.path.join(root, phase[split], row[0]))
      _video(os.path.join(root, phase[split], row[1]))
      rows.append(row)
    list_file = os.path.join(root, phase[split], f'{folder}_list.txt')
    if split == 'train':
      isogd.write_list_file(list_file, rows)
    else:
      with open(list_file, 'w') as f:
        f.write(''.join(f'{r[0]} {r[1]}\n' for r in rows))
      labels[f'{folder}_labels.txt'] = ''.join(f'{r[0]} {r[1]} {r[2]}\n' for r in rows)
  if labels_in == 'zip':
    with zipfile.ZipFile(os.path.join(root, isogd_layout.LABELS_ZIP), 'w') as zf:
      for name, text in labels.items():
        zf.writestr(f'IsoGD_labels/{name}', text)
  elif labels_in == 'folder':
    os.makedirs(os.path.join(root, isogd_layout.LABELS_DIR))
    for name, text in labels.items():
      with open(os.path.join(root, isogd_layout.LABELS_DIR, name), 'w') as f:
        f.write(text)
  return str(root)


@pytest.fixture(scope='module')
def released(tmp_path_factory):
  return _released(tmp_path_factory.mktemp('isogd'))


@pytest.fixture(scope='module')
def flat(tmp_path_factory):
  root = tmp_path_factory.mktemp('synthetic') / 'data'
  summary = upper_body.generate_dynamic_dataset(root, subjects=upper_body.MIN_SUBJECTS, classes=1,
                                                videos_per_class=1, frames=(2, 2), progress=False)
  return str(root), summary


# ----------------------------------------------------------------- layouts --


def test_find_layout_released_and_flat(released, flat, tmp_path):
  layout = isogd_layout.find_layout(released)
  assert layout.kind == 'released'
  assert layout.list_files == {
      'train': os.path.join(released, P1, 'train_list.txt'),
      'validation': os.path.join(released, P1, 'valid_list.txt'),
      'test': os.path.join(released, P2, 'test_list.txt')
  }
  assert layout.data_roots['test'] == os.path.join(released, P2)
  assert layout.label_sources[0] == os.path.join(released, isogd_layout.LABELS_ZIP)
  assert isogd_layout.find_layout(flat[0]).kind == 'flat'
  with pytest.raises(FileNotFoundError, match='not an IsoGD folder'):
    isogd_layout.find_layout(tmp_path)
  (tmp_path / P1).mkdir()
  with pytest.raises(FileNotFoundError, match='no train list file'):
    isogd_layout.find_layout(tmp_path)


def test_released_layout_labels_from_zip(released):
  found = isogd_layout.read_samples(released)
  assert found.report.num_skipped == 0 and found.report.summary().endswith('0 samples skipped')
  train, valid, test = (found.splits[k] for k in ('train', 'validation', 'test'))
  assert [s.label_1based for s in train] == [1, 2, 3]
  assert [s.label for s in train] == [0, 1, 2]
  # Labels of the unlabelled valid / test lists come from IsoGD_labels.zip.
  assert [s.label_1based for s in valid] == [10, 11] and [s.label for s in test] == [19, 20]
  assert test[1].rgb == f'{P2}/test/001/M_00002.avi' and test[1].depth.endswith('K_00002.avi')
  assert test[1].video_id == 'test/001/M_00002' and test[1].split == 'test'
  assert all(s.subject == -1 for s in train + valid + test)
  rgb, depth = valid[0].paths(released)
  assert rgb == os.path.join(released, P1, 'valid', '001', 'M_00001.avi')
  assert os.path.isfile(rgb) and os.path.isfile(depth)


def test_labels_from_unpacked_folder_and_missing_labels(tmp_path):
  root = _released(tmp_path / 'a', labels_in='folder', counts=(1, 1, 1))
  found = isogd_layout.read_samples(root)
  assert [found.splits[k][0].label_1based for k in ('train', 'validation', 'test')] == [1, 10, 20]
  root = _released(tmp_path / 'b', labels_in=None, counts=(1, 1, 1))
  with pytest.raises(FileNotFoundError, match=r'valid_list.txt: lines without labels.*'
                     r'IsoGD_labels.zip'):
    isogd_layout.read_samples(root)


def test_malformed_lines_reported_with_file_and_line(tmp_path):
  root = _released(tmp_path, counts=(3, 2, 1))
  train_list = os.path.join(root, P1, 'train_list.txt')
  good = open(train_list).read().splitlines()
  with open(train_list, 'w') as f:
    f.write('\n'.join([
        good[0],  # 1 ok
        'train/001/M_00002.avi train/001/K_00002.avi 2 extra',  # 2 four columns
        'train/001/M_00002.avi train/001/K_00002.avi two',  # 3 not an integer
        'train/001/M_00002.avi train/001/K_00002.avi 250',  # 4 out of 1..249
        'train/001/M_00002.avi train/001/K_00002.avi 0',  # 5 out of 1..249
        'train/001/M_00099.avi train/001/K_00099.avi 5',  # 6 no such video
        '',  # 7 blank: ignored
        good[2],  # 8 ok
        good[0],  # 9 repeats line 1
    ]) + '\n')
  # One labels-file line malformed: valid/001/M_00002 then has no label.
  with zipfile.ZipFile(os.path.join(root, isogd_layout.LABELS_ZIP), 'w') as zf:
    zf.writestr('valid_labels.txt', 'valid/001/M_00001.avi valid/001/K_00001.avi 10\n'
                'valid/001/M_00002.avi 11\n')
    zf.writestr('test_labels.txt', 'test/001/M_00001.avi test/001/K_00001.avi 20\n')
  found = isogd_layout.read_samples(root)
  report = found.report
  assert [s.label_1based for s in found.splits['train']] == [1, 3]
  skipped = {(p.path, p.line_number) for p in report.skipped_lines}
  labels_member = os.path.join(root, isogd_layout.LABELS_ZIP) + '/valid_labels.txt'
  valid_list = os.path.join(root, P1, 'valid_list.txt')
  assert skipped == {(train_list, 2), (train_list, 3), (train_list, 4), (train_list, 5),
                     (train_list, 9), (labels_member, 2), (valid_list, 2)}
  reasons = {p.line_number: p.reason for p in report.skipped_lines if p.path == train_list}
  assert reasons[2].startswith('expected "<M video> <K video> [<label>]"')
  assert reasons[3] == "label 'two' is not an integer"
  assert reasons[4] == 'label 250 outside 1..249 (unknown class)'
  assert reasons[5] == 'label 0 outside 1..249 (unknown class)'
  assert reasons[9] == 'train/001/M_00001.avi repeats line 1'
  assert [(p.path, p.line_number) for p in report.missing_videos] == [(train_list, 6)]
  assert 'M_00099.avi does not exist' in report.missing_videos[0].reason
  assert str(report.missing_videos[0]).startswith(f'{train_list}:6: video ')
  assert [s.label_1based for s in found.splits['validation']] == [10]
  assert report.num_skipped == 8
  # A configurable class count: 3 classes make labels 10, 20 unknown.
  small = isogd_layout.read_samples(root, num_classes=3)
  assert [s.label_1based for s in small.splits['train']] == [1, 3]
  assert small.splits['validation'] == [] and small.splits['test'] == []


def test_bytes_that_are_not_text_name_the_file_and_line(tmp_path):
  root = _released(tmp_path, counts=(3, 1, 1))
  train_list = os.path.join(root, P1, 'train_list.txt')
  lines = open(train_list, 'rb').read().splitlines()
  lines[1] = lines[1].replace(b'M_00002', b'M_\xff0002')
  open(train_list, 'wb').write(b'\n'.join(lines) + b'\n')
  found = isogd_layout.read_samples(root)
  assert [s.label_1based for s in found.splits['train']] == [1, 3]
  [problem] = found.report.skipped_lines
  assert (problem.path, problem.line_number) == (train_list, 2)
  assert problem.reason.startswith('bytes that are not UTF-8 text in')
  assert problem.text == lines[1].decode('utf-8', 'replace')
  with pytest.raises(ValueError, match=f'{train_list}:2: bytes that are not UTF-8'):
    isogd.read_list_file(train_list)
  # Every problem carries its line's text (report.json's bad_lines[].text).
  open(train_list, 'a').write('train/001/M_00001.avi train/001/K_00001.avi x\n')
  found = isogd_layout.read_samples(root)
  assert found.report.skipped_lines[-1].text == 'train/001/M_00001.avi train/001/K_00001.avi x'


def test_unreadable_videos_reported_not_fatal(tmp_path):
  root = _released(tmp_path, counts=(4, 1, 1))
  train = os.path.join(root, P1, 'train', '001')
  with open(os.path.join(train, 'M_00002.avi'), 'wb') as f:
    f.write(b'RIFF\x00\x00\x00\x00AVI garbage' * 20)
  data = open(os.path.join(train, 'K_00003.avi'), 'rb').read()
  with open(os.path.join(train, 'K_00003.avi'), 'wb') as f:
    f.write(data[:len(data) // 3])  # truncated
  open(os.path.join(train, 'M_00004.avi'), 'wb').close()  # empty
  train_list = os.path.join(root, P1, 'train_list.txt')
  probed = isogd_layout.read_samples(root, check_videos='probe')
  assert [s.label_1based for s in probed.splits['train']] == [1]
  assert len(probed.splits['validation']) == len(probed.splits['test']) == 1
  bad = probed.report.unreadable_videos
  assert [(p.path, p.line_number) for p in bad] == [(train_list, 2), (train_list, 3),
                                                    (train_list, 4)]
  assert 'M_00002.avi' in bad[0].reason and 'K_00003.avi' in bad[1].reason
  assert 'empty video file' in bad[2].reason
  # 'exists' does not open videos: only the empty file is caught.
  cheap = isogd_layout.read_samples(root)
  assert [s.label_1based for s in cheap.splits['train']] == [1, 2, 3]
  assert [p.line_number for p in cheap.report.unreadable_videos] == [4]


def test_probe_video(tmp_path):
  path = str(tmp_path / 'v.avi')
  _video(path, frames=5, width=40, height=30, fps=12.5)
  assert isogd.probe_video(path) == (5, 12.5, 40, 30)
  assert isogd.probe_video(path, decode=True) == (5, 12.5, 40, 30)
  garbage = tmp_path / 'g.avi'
  garbage.write_bytes(b'not a video' * 50)
  with pytest.raises(isogd.VideoError, match=f'^{garbage}: OpenCV cannot open it'):
    isogd.probe_video(garbage)
  with pytest.raises(FileNotFoundError, match='no such video file'):
    isogd.probe_video(tmp_path / 'missing.avi')


# --------------------------------------------------------------- protocols --


def test_thesis_split_sizes():
  assert isogd_layout.thesis_split_sizes(47930) == {
      'train': 35930, 'validation': 6000, 'test': 6000
  }
  # 7 x 35930 / 47930 = 5.247 -> 5; 7 x 6000 / 47930 = 0.876 -> 1; test the rest.
  assert isogd_layout.thesis_split_sizes(7) == {'train': 5, 'validation': 1, 'test': 1}
  # 100: 74.96 -> 75, 12.52 -> 13, 12.
  assert isogd_layout.thesis_split_sizes(100) == {'train': 75, 'validation': 13, 'test': 12}


def test_thesis_protocol_reshuffles_and_warns(released, caplog):
  with caplog.at_level(logging.WARNING, logger='gesture_jax.data.isogd'):
    official = isogd_layout.read_samples(released)
  assert not caplog.records
  with caplog.at_level(logging.WARNING, logger='gesture_jax.data.isogd'):
    thesis = isogd_layout.read_samples(released, 'thesis', seed=3)
  assert [r.getMessage() for r in caplog.records] == [isogd_layout.THESIS_WARNING]
  warning = isogd_layout.THESIS_WARNING
  assert 'subjects' in warning and 'not comparable' in warning
  sizes = {k: len(v) for k, v in thesis.splits.items()}
  assert sizes == isogd_layout.thesis_split_sizes(7) == {'train': 5, 'validation': 1, 'test': 1}
  pooled = sorted(s._replace(split='') for v in official.splits.values() for s in v)
  assert sorted(s._replace(split='') for v in thesis.splits.values() for s in v) == pooled
  assert all(s.split == k for k, v in thesis.splits.items() for s in v)
  assert isogd_layout.read_samples(released, 'thesis', seed=3).splits == thesis.splits
  moved = [
      isogd_layout.read_samples(released, 'thesis', seed=seed).splits['test'][0].video_id
      for seed in range(6)
  ]
  assert len(set(moved)) > 1  # the seed picks the shuffle
  # Some official validation / test sample lands in thesis train for some seed.
  assert any(s.official_split != 'train'
             for seed in range(4)
             for s in isogd_layout.read_samples(released, 'thesis', seed=seed).splits['train'])
  with pytest.raises(ValueError, match='protocol must be one of'):
    isogd_layout.read_samples(released, 'random')


def test_flat_synthetic_layout_official_split_is_by_subject(flat):
  root, summary = flat
  found = isogd_layout.read_samples(root, check_videos='probe')
  assert found.report.layout.kind == 'flat' and found.report.num_skipped == 0
  assert {k: len(v) for k, v in found.splits.items()} == summary['splits']
  for split, samples in found.splits.items():
    assert {s.subject for s in samples} == set(summary['subjects'][split])
    for s in samples:
      assert s.rgb == s.video_id + '.avi' and s.split == s.official_split == split
      truth = isogd.read_ground_truth(isogd.ground_truth_path(root, s.rgb), ('label', 'subject'))
      assert (int(truth['label']), int(truth['subject'])) == (s.label, s.subject)
  # classes.txt (1 class) sets the label range of the flat layout.
  list_file = isogd.list_path(root, 'test')
  text = open(list_file).read()
  try:
    with open(list_file, 'w') as f:
      f.write(text.replace(' 1\n', ' 3\n', 1))
    bad = isogd_layout.read_samples(root).report.skipped_lines
    assert [(p.path, p.reason) for p in bad] == [(list_file, 'label 3 outside 1..1 (unknown class)')
                                                ]
  finally:
    with open(list_file, 'w') as f:
      f.write(text)


def test_dummy_data_reads_in_released_layout():
  root = os.path.normpath(DUMMY)
  found = isogd_layout.read_samples(root, check_videos='decode')
  assert found.report.layout.kind == 'released' and found.report.num_skipped == 0
  assert {k: len(v) for k, v in found.splits.items()} == {'train': 2, 'validation': 1, 'test': 1}
  # Labels as the files hold them, read here without the reader.
  with zipfile.ZipFile(os.path.join(root, isogd_layout.LABELS_ZIP)) as zf:
    zipped = {n: zf.read(n).decode().split() for n in zf.namelist()}
  assert [s.label_1based for s in found.splits['validation']
         ] == [int(zipped['valid_labels.txt'][2])]
  assert [s.label_1based for s in found.splits['test']] == [int(zipped['test_labels.txt'][2])]
  train_lines = open(os.path.join(root, P1, 'train_list.txt')).read().split('\n')
  assert [s.label_1based for s in found.splits['train']
         ] == [int(l.split()[2]) for l in train_lines if l]
  assert len(open(os.path.join(root, P1, 'valid_list.txt')).read().split()) == 2  # unlabelled
  for split in found.splits.values():
    for s in split:
      for path in s.paths(root):
        assert isogd.probe_video(path) == (2, 10.0, 320, 240)
  size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(root) for f in fs)
  assert size < 300_000
