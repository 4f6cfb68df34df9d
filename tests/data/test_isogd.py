"""Tests for the IsoGD list files, split folders and the synthetic ground-truth schema."""

import os

import numpy as np
import pytest

from gesture_jax.data import isogd

ROWS = [('train/001/M_00001.avi', 'train/001/K_00001.avi', 10),
        ('train/001/M_00002.avi', 'train/001/K_00002.avi', 249),
        ('train/002/M_00201.avi', 'train/002/K_00201.avi', 1)]

# --------------------------------------------------------------- list files --


def test_list_file_round_trip_and_exact_form(tmp_path):
  path = tmp_path / 'train_list.txt'
  isogd.write_list_file(path, ROWS)
  # The on-disk form is IsoGD's: '<M> <K> <label>' per line, single spaces.
  assert path.read_bytes() == (b'train/001/M_00001.avi train/001/K_00001.avi 10\n'
                               b'train/001/M_00002.avi train/001/K_00002.avi 249\n'
                               b'train/002/M_00201.avi train/002/K_00201.avi 1\n')
  listing = isogd.read_list_file(path)
  assert listing.entries == [isogd.ListEntry(*r) for r in ROWS] and listing.skipped == []
  assert listing.entries[0].rgb == 'train/001/M_00001.avi' and listing.entries[0].label == 10
  assert isogd.format_list_line(listing.entries[1]) == ' '.join(map(str, ROWS[1]))
  # No temporary file is left beside it.
  assert os.listdir(tmp_path) == ['train_list.txt']


def test_reader_accepts_other_whitespace_and_blank_lines(tmp_path):
  path = tmp_path / 'l.txt'
  path.write_text('\ntrain/001/M_00001.avi\ttrain/001/K_00001.avi   10\r\n\n  \n')
  assert isogd.read_list_file(path).entries == [isogd.ListEntry(*ROWS[0])]


def _malformed(tmp_path):
  path = tmp_path / 'valid_list.txt'
  path.write_text('valid/001/M_00001.avi valid/001/K_00001.avi 3\n'
                  '\n'
                  'valid/001/M_00002.avi valid/001/K_00002.avi\n'
                  'valid/001/M_00003.avi valid/001/K_00003.avi 4\n'
                  'valid/001/M_00004.avi valid/001/K_00004.avi four\n'
                  'valid/001/M_00005.avi valid/001/K_00005.avi 5\n')
  return path


def test_malformed_line_raises_with_file_and_line_number(tmp_path):
  path = _malformed(tmp_path)
  with pytest.raises(ValueError, match=f'^{path}:3: expected "<M video> <K video> <label>"'):
    isogd.read_list_file(path)
  path.write_text('valid/001/M_00004.avi valid/001/K_00004.avi four\n')
  with pytest.raises(ValueError, match=f"^{path}:1: label 'four' is not an integer"):
    isogd.read_list_file(path, on_error='raise')


def test_malformed_lines_skipped_and_counted(tmp_path):
  listing = isogd.read_list_file(_malformed(tmp_path), on_error='skip')
  assert [e.label for e in listing.entries] == [3, 4, 5]
  assert [s.line_number for s in listing.skipped] == [3, 5]
  assert listing.skipped[0].text == 'valid/001/M_00002.avi valid/001/K_00002.avi'
  assert 'not an integer' in listing.skipped[1].reason
  with pytest.raises(ValueError, match='on_error'):
    isogd.read_list_file(_malformed(tmp_path), on_error='ignore')


@pytest.mark.parametrize('row, message', [
    (('train/001/M 1.avi', 'train/001/K_00001.avi', 1), 'without whitespace'),
    (('', 'train/001/K_00001.avi', 1), 'non-empty'),
    (('train/001/M_00001.avi', 'train/001/K_00001.avi', '1'), 'label must be an integer'),
    (('train/001/M_00001.avi', 'train/001/K_00001.avi', 1.5), 'label must be an integer'),
])
def test_writer_rejects_rows_it_could_not_read_back(tmp_path, row, message):
  path = tmp_path / 'l.txt'
  with pytest.raises(ValueError, match=message):
    isogd.write_list_file(path, [ROWS[0], row])
  assert not path.exists()


def test_layout_names():
  assert isogd.split_folder('validation') == 'valid'
  assert isogd.list_path('/d', 'validation') == os.path.join('/d', 'valid_list.txt')
  assert isogd.list_path('/d', 'test') == os.path.join('/d', 'test_list.txt')
  with pytest.raises(ValueError, match='unknown split'):
    isogd.split_folder('valid')
  assert isogd.video_name(1) == ('001', 'M_00001', 'K_00001')
  assert isogd.video_name(200) == ('001', 'M_00200', 'K_00200')
  assert isogd.video_name(201) == ('002', 'M_00201', 'K_00201')
  rgb = 'valid/003/M_00401.avi'
  assert isogd.openpose_dir('/d', rgb) == os.path.join('/d', 'openpose', 'valid/003/M_00401')
  assert isogd.ground_truth_path('/d', rgb) == os.path.join('/d', 'ground_truth',
                                                            'valid/003/M_00401.npz')


# ------------------------------------------------------------ ground truth --


def _arrays(frames=4, seed=0):
  rng = np.random.default_rng(seed)
  out = {}
  for key, field in isogd.GROUND_TRUTH.items():
    shape = tuple(frames if d == 'T' else d for d in field.shape)
    if field.dtype == 'str':
      out[key] = np.full(shape, 'None', '<U4') if shape else np.str_('wave')
    elif field.dtype == 'int64':
      out[key] = np.int64(rng.integers(0, 10))
    else:
      # float64 on purpose: the writer stores the schema dtype.
      out[key] = rng.normal(size=shape)
  return out


def test_ground_truth_round_trip_is_exact_and_reproducible(tmp_path):
  arrays = _arrays()
  path = tmp_path / 'M_00001.npz'
  isogd.write_ground_truth(path, arrays)
  back = isogd.read_ground_truth(path)
  assert set(back) == set(isogd.GROUND_TRUTH)
  for key, field in isogd.GROUND_TRUTH.items():
    if field.dtype == 'str':
      assert back[key].dtype.kind == 'U'
      np.testing.assert_array_equal(back[key], arrays[key])
    else:
      assert back[key].dtype == np.dtype(field.dtype), key
      np.testing.assert_array_equal(back[key], np.asarray(arrays[key], field.dtype))
  # Same arrays, same bytes (fixed zip timestamps), whenever written.
  again = tmp_path / 'again.npz'
  isogd.write_ground_truth(again, arrays)
  assert path.read_bytes() == again.read_bytes()
  assert sorted(os.listdir(tmp_path)) == ['M_00001.npz', 'again.npz']
  some = isogd.read_ground_truth(path, keys=('neck_depth', 'focal_px'))
  assert set(some) == {'neck_depth', 'focal_px'} and some['neck_depth'].shape == (4,)


def test_ground_truth_writer_checks_the_schema(tmp_path):
  path = tmp_path / 'g.npz'
  arrays = _arrays()
  del arrays['angles']
  with pytest.raises(isogd.GroundTruthError, match=r"lacks keys \['angles'\]"):
    isogd.write_ground_truth(path, arrays)
  arrays = _arrays()
  arrays['wrist_depth'] = arrays['wrist_depth'][:3]
  with pytest.raises(isogd.GroundTruthError, match='wrist_depth has 3 frames'):
    isogd.write_ground_truth(path, arrays)
  arrays = _arrays()
  arrays['hand_boxes'] = arrays['hand_boxes'][..., :3]
  with pytest.raises(isogd.GroundTruthError, match=r'hand_boxes must have shape'):
    isogd.write_ground_truth(path, arrays)
  arrays = _arrays()
  arrays['extra'] = np.zeros(3)
  with pytest.raises(isogd.GroundTruthError, match=r"unknown keys \['extra'\]"):
    isogd.write_ground_truth(path, arrays)
  assert not path.exists()


def test_ground_truth_reader_names_the_file(tmp_path):
  path = tmp_path / 'g.npz'
  np.savez(path, neck_depth=np.zeros(5, np.float32), wrist_depth=np.zeros((4, 2), np.float32))
  with pytest.raises(isogd.GroundTruthError, match=f'{path}: ground truth lacks keys'):
    isogd.read_ground_truth(path)
  with pytest.raises(isogd.GroundTruthError, match=f'{path}: wrist_depth has 4 frames'):
    isogd.read_ground_truth(path, keys=('neck_depth', 'wrist_depth'))
  np.savez(path, label_name=np.zeros(3))
  with pytest.raises(isogd.GroundTruthError, match='label_name must be str'):
    isogd.read_ground_truth(path, keys=('label_name',))
  path.write_bytes(b'PK\x03\x04 not a zip')
  with pytest.raises(isogd.GroundTruthError, match=f'{path}: not a readable'):
    isogd.read_ground_truth(path)
  single = tmp_path / 'one.npy'
  np.save(single, np.zeros(3))
  with pytest.raises(isogd.GroundTruthError, match='single array'):
    isogd.read_ground_truth(single)
  with pytest.raises(FileNotFoundError):
    isogd.read_ground_truth(tmp_path / 'missing.npz')
  with pytest.raises(ValueError, match='unknown ground-truth keys'):
    isogd.read_ground_truth(path, keys=('depth',))


def test_depth_encoding_round_trip_to_a_grey_level():
  depth = np.array([0.5, 0.7, 1.234, 3.0, 6.85])
  back = isogd.decode_depth(isogd.encode_depth(depth))
  assert np.all(np.abs(back - depth) <= isogd.DEPTH_STEP_M / 2 + 1e-6)
