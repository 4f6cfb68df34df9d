"""OpenSign TFDS builder on hand-built frames in the real .bin + OpenPose formats."""

import logging
import os
import time

import numpy as np
import pytest
import tensorflow_datasets as tfds

from gesture_jax.config import ConfigError
from gesture_jax.data import opensign, opensign_io
from gesture_jax.pose import openpose

SUBJECTS = ['s0', 's1', 's2', 's3', 's4']
FOCAL = 200.0


def _frame(stem, hand_rgb, low_left=True):
  """A 160x120 frame: right forearm up, hand patch of `hand_rgb` at 1.5 m."""
  rgb = np.zeros((120, 160, 3), np.uint8)
  rgb[..., 2] = 30
  depth = np.full((120, 160), 3000.0, np.float32)
  # Elbow (80, 100) -> wrist (80, 70): centre = wrist + (wrist - elbow)/3 = (80, 60).
  rgb[50:71, 70:91] = hand_rgb
  depth[40:80, 60:100] = 1500.0
  depth[70, 80] = 0.0  # An invalid pixel inside the wrist patch is ignored.
  pose = np.zeros((25, 3), np.float32)
  pose[3] = [80, 100, 0.9]
  pose[4] = [80, 70, 0.9]
  pose[6] = [120, 60, 0.9]
  pose[7] = [120, 100 if low_left else 20, 0.9]
  opensign_io.write_bin(stem + '.bin', rgb, depth)
  openpose.write_frame(stem + '_keypoints.json', pose)


def _write_manual(manual):
  for si, subject in enumerate(SUBJECTS):
    for li, label in enumerate(['A', 'L']):
      d = manual / subject / label
      d.mkdir(parents=True)
      _frame(str(d / f'{subject}_{label}_000000000000'), (200, 10 * li, 10 * si))
  (manual / 'camera.json').write_text('{"focal_px": %f}' % FOCAL)
  (manual / 's0' / 'A' / 'broken.bin').write_bytes(b'\x00' * 20)
  bad_json = manual / 's1' / 'L' / 'badjson'
  opensign_io.write_bin(
      str(bad_json) + '.bin', np.zeros((10, 10, 3), np.uint8), np.ones((10, 10), np.float32))
  (manual / 's1' / 'L' / 'badjson_keypoints.json').write_text('{"people": [')


def _build(root):
  manual = root / 'manual'
  _write_manual(manual)
  builder = opensign.OpenSign(config='crop64', data_dir=str(root / 'tfds'),
                              file_format='array_record')
  builder.download_and_prepare(download_config=tfds.download.DownloadConfig(manual_dir=str(manual)))
  return builder


@pytest.fixture(scope='module')
def built(tmp_path_factory):
  return _build(tmp_path_factory.mktemp('opensign'))


def test_same_data_elsewhere_gives_the_same_records(built, tmp_path):
  # TFDS orders examples by a hash of their keys: keys must not contain the
  # data root, or a demo in another directory trains on another order.
  other = _build(tmp_path / 'elsewhere')
  for split in ('train', 'validation', 'test'):
    a = [dict(x) for x in built.as_data_source(split)]
    b = [dict(x) for x in other.as_data_source(split)]
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
      assert x['source'] == y['source']
      np.testing.assert_array_equal(x['image'], y['image'])


def test_crops_are_centred_on_the_forearm_extension(built):
  ds = built.as_data_source()
  assert sum(len(v) for v in ds.values()) == len(SUBJECTS) * 2  # Left arm is low: skipped.
  for split in ds.values():
    for i in range(len(split)):
      e = split[i]
      subject = e['subject'].decode()
      label = built.info.features['label'].int2str(e['label'])
      expected = (200, 10 * ['A', 'L'].index(label), 10 * SUBJECTS.index(subject))
      # side = 200 * 0.25 / 1.5 = 33.3 px maps to 64 px: the 21-px patch fills the middle.
      np.testing.assert_array_equal(e['image'][32, 32], expected)
      np.testing.assert_array_equal(e['image'][16:48, 16:48].reshape(-1, 3).max(0)[0], 200)
      assert e['image'][1, 1, 0] == 0  # Corners are outside the hand patch.
      assert e['wrist_depth'] == pytest.approx(1.5)
      assert e['depth'][32, 32] == pytest.approx(1.5)
      assert built.info.features['side'].int2str(e['side']) == 'right'


def test_subject_independent_split(built):
  ds = built.as_data_source()
  subjects = {k: {v[i]['subject'].decode() for i in range(len(v))} for k, v in ds.items()}
  assert subjects['train'].isdisjoint(subjects['test'])
  assert subjects['train'].isdisjoint(subjects['validation'])
  assert subjects['validation'].isdisjoint(subjects['test'])
  assert [len(subjects[k]) for k in ('train', 'validation', 'test')] == [3, 1, 1]


def test_bad_frames_are_skipped_and_counted(built):
  report = opensign.bad_sample_report(built)
  assert report['total'] == 2
  reasons = ' '.join(report['reasons'])
  assert 'broken.bin' in reasons and 'badjson_keypoints.json' in reasons


def test_split_subjects_ratios():
  split = opensign.split_subjects([f's{i}' for i in range(10)], seed=3)
  assert [len(split[k]) for k in ('train', 'validation', 'test')] == [6, 2, 2]
  assert sorted(sum(split.values(), [])) == sorted(f's{i}' for i in range(10))
  with pytest.raises(ValueError, match='>= 3 subjects'):
    opensign.split_subjects(['a', 'b'])


def test_unknown_label_folder_is_an_error(tmp_path):
  d = tmp_path / 'manual' / 's0' / 'Q'
  d.mkdir(parents=True)
  _frame(str(d / 'x'), (1, 2, 3))
  builder = opensign.OpenSign(config='crop64', data_dir=str(tmp_path / 'tfds'),
                              file_format='array_record')
  with pytest.raises(ValueError, match=r"unknown label folders \['Q'\]"):
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig(
        manual_dir=str(tmp_path / 'manual')))


def test_extract_hands_rules():
  rgb = np.zeros((120, 160, 3), np.uint8)
  depth = np.full((120, 160), 1500.0, np.float32)
  pose = np.zeros((25, 3), np.float32)
  pose[3], pose[4] = [80, 100, 0.9], [80, 70, 0.4]  # Wrist not confident.
  pose[6], pose[7] = [40, 60, 0.9], [40, 90, 0.9]  # Left hand low.
  found, skipped = opensign.extract_hands(rgb, depth, pose, FOCAL, 32)
  assert found == []
  assert any('not detected' in s for s in skipped) and any('low' in s for s in skipped)
  depth[:] = 0.0  # No valid depth anywhere.
  pose[4, 2] = 0.9
  found, skipped = opensign.extract_hands(rgb, depth, pose, FOCAL, 32)
  assert found == [] and any('no valid depth' in s for s in skipped)


def _prepare(root, **kwargs):
  return opensign.prepare(
      {'config': 'crop64', 'data_dir': str(root / 'tfds'), 'file_format': 'array_record'},
      str(root / 'manual'), **kwargs)


def _count(builder):
  return sum(len(v) for v in builder.as_data_source().values())


def _warnings(caplog):
  return [
      r.getMessage()
      for r in caplog.records
      if r.levelno == logging.WARNING and 'rebuilding' in r.getMessage()
  ]


def test_changed_source_files_rebuild_the_prepared_set(tmp_path, caplog):
  caplog.set_level(logging.WARNING, logger='gesture_jax.data.opensign')
  manual = tmp_path / 'manual'
  _write_manual(manual)
  first = _prepare(tmp_path)
  assert _count(first) == 10
  info = os.path.join(first.data_dir, 'dataset_info.json')
  built_at = os.stat(info).st_mtime_ns
  # Unchanged: reused as it is, no rebuild.
  assert _count(_prepare(tmp_path)) == 10
  assert os.stat(info).st_mtime_ns == built_at and not _warnings(caplog)

  # A frame rewritten with the left arm raised too: new mtime and size, one more hand.
  stem = str(manual / 's2' / 'A' / 's2_A_000000000000')
  size = os.path.getsize(stem + '_keypoints.json')
  time.sleep(0.01)
  _frame(stem, (200, 0, 20), low_left=False)
  assert os.path.getsize(stem + '_keypoints.json') != size
  assert _count(_prepare(tmp_path)) == 11
  (warning,) = _warnings(caplog)
  assert f'the source files under {manual} changed since {first.data_dir} was prepared' in warning
  assert '2 files changed (e.g. s2/A/s2_A_000000000000.bin)' in warning

  # One frame deleted (both files), one added.
  caplog.clear()
  os.remove(stem + '.bin')
  os.remove(stem + '_keypoints.json')
  _frame(str(manual / 's3' / 'L' / 'extra'), (200, 10, 30))
  builder = _prepare(tmp_path)
  assert _count(builder) == 10  # -2 hands of the deleted frame, +1 of the new one.
  sources = {x['source'].decode() for split in builder.as_data_source().values() for x in split}
  assert os.path.join('s3', 'L', 'extra.bin') in sources
  assert os.path.join('s2', 'A', 's2_A_000000000000.bin') not in sources
  (warning,) = _warnings(caplog)
  assert '2 files added (e.g. s3/L/extra.bin), 2 files removed (e.g. s2/A/s2_A_' in warning


def test_changed_source_can_be_refused(tmp_path):
  _write_manual(tmp_path / 'manual')
  builder = _prepare(tmp_path)
  (tmp_path / 'manual' / 's0' / 'A' / 'broken.bin').write_bytes(b'\x00' * 30)
  with pytest.raises(
      ValueError, match=rf'^{builder.data_dir}: was prepared from other source '
      r'files than config\.data\.manual_dir=.* holds now \(1 '
      r'files changed \(e\.g\. s0/A/broken\.bin\)\)'):
    _prepare(tmp_path, on_change='error')
  assert _count(_prepare(tmp_path)) == 10  # Rebuilt by default; broken.bin is still broken.


def test_manual_dir_errors_are_one_line(tmp_path):
  with pytest.raises(FileNotFoundError, match=r'^config\.data\.manual_dir=\S+/none: no such '
                     r'folder$'):
    opensign.prepare({'config': 'crop64', 'data_dir': str(tmp_path)}, str(tmp_path / 'none'))
  (tmp_path / 'file').write_text('x')
  with pytest.raises(ConfigError, match=r'^config\.data\.manual_dir=\S+/file: is not a folder$'):
    opensign.check_manual_dir(str(tmp_path / 'file'))
  (tmp_path / 'empty').mkdir()
  with pytest.raises(FileNotFoundError, match=r'/empty: the folder is empty'):
    opensign.check_manual_dir(str(tmp_path / 'empty'))
  with pytest.raises(ConfigError, match=r'^config\.data\.manual_dir is empty'):
    opensign.check_manual_dir('')
  assert not (tmp_path / 'open_sign').exists()  # Nothing was prepared.


def _write_sessions(manual):
  """Subjects s0..s4, labels A and L, one frame at 1.5 m and one at 3 m per (subject, label)."""
  for si, subject in enumerate(SUBJECTS):
    for li, label in enumerate(['A', 'L']):
      d = manual / subject / label
      d.mkdir(parents=True)
      for distance in ('d150', 'd300'):
        _frame(str(d / f'{subject}_{label}_{distance}_000000000000'), (200, 10 * li, 10 * si))
  (manual / 'camera.json').write_text('{"focal_px": %f}' % FOCAL)


def _prepare_filtered(root, path_filter, name='crop64'):
  config = opensign.builder_config(name, path_filter=path_filter)
  return opensign.prepare(
      {'config': config, 'data_dir': str(root / 'tfds'), 'file_format': 'array_record'},
      str(root / 'manual'))


def test_path_filter_selects_exactly_the_matching_recordings(tmp_path):
  _write_sessions(tmp_path / 'manual')
  builder = _prepare_filtered(tmp_path, r'_d150_')
  sources = sorted(
      x['source'].decode() for split in builder.as_data_source().values() for x in split)
  assert sources == sorted(
      os.path.join(s, label, f'{s}_{label}_d150_000000000000.bin')
      for s in SUBJECTS
      for label in ('A', 'L'))
  # Only the selected frames are in the fingerprint: a new 3 m frame does not rebuild it.
  fingerprint = builder.info.metadata['source_fingerprint']
  assert fingerprint['config']['path_filter'] == '_d150_'
  assert sorted(fingerprint['files']) == ['camera.json'] + sorted(
      f'{s}/{label}/{s}_{label}_d150_000000000000{ext}' for s in SUBJECTS for label in ('A', 'L')
      for ext in ('.bin', '_keypoints.json'))
  # A filter on subjects: its own builder config (a distinct prepared set).
  other = _prepare_filtered(tmp_path, r'^s[012]/')
  assert other.builder_config.name != builder.builder_config.name
  assert other.data_dir != builder.data_dir
  assert {x['subject'].decode() for split in other.as_data_source().values() for x in split
         } == {'s0', 's1', 's2'}
  assert sum(len(v) for v in other.as_data_source().values()) == 12
  # Nothing to filter: the registered config, unchanged fingerprint (no path_filter key).
  plain = opensign.builder_config('crop64')
  assert plain is next(c for c in opensign.OpenSign.BUILDER_CONFIGS if c.name == 'crop64')
  assert 'path_filter' not in opensign.source_fingerprint(str(tmp_path / 'manual'), plain)['config']


def test_path_filter_without_matches_is_an_error_naming_it(tmp_path):
  _write_sessions(tmp_path / 'manual')
  with pytest.raises(
      ConfigError, match=r"^config\.data\.path_filter='_d500_' selects none of the "
      r'20 frames \(<subject>/<label>/<name>\.bin\) under \S+/manual$'):
    _prepare_filtered(tmp_path, '_d500_')
  with pytest.raises(ConfigError, match=r"path_filter='\[' is not a regular expression"):
    opensign.builder_config('crop64', path_filter='[')
  assert not (tmp_path / 'tfds').exists()  # Refused before anything was prepared.


def test_changing_the_background_photos_rebuilds_a_thesis_set(tmp_path, caplog):
  import cv2
  caplog.set_level(logging.WARNING, logger='gesture_jax.data.opensign')
  _write_manual(tmp_path / 'manual')
  photos = tmp_path / 'photos'
  photos.mkdir()
  cv2.imwrite(str(photos / 'a.png'), np.full((70, 80, 3), 90, np.uint8))
  config = opensign.builder_config('crop64_thesis', background_dir=str(photos))
  kwargs = {'config': config, 'data_dir': str(tmp_path / 'tfds'), 'file_format': 'array_record'}
  first = opensign.prepare(kwargs, str(tmp_path / 'manual'))
  assert first.info.metadata['source_fingerprint']['files']['<background_dir>/a.png']
  cv2.imwrite(str(photos / 'b.jpg'), np.full((70, 80, 3), 10, np.uint8))
  opensign.prepare(kwargs, str(tmp_path / 'manual'))
  (warning,) = _warnings(caplog)
  assert '1 files added (e.g. <background_dir>/b.jpg)' in warning


def test_the_data_source_goes_to_worker_processes(built):
  # Pickling TFDS's own data source would re-create the builder; ours reopens the
  # prepared folder, and grain's workers read what the training process reads.
  import pickle

  from gesture_jax.data import pipeline
  source = pipeline.TfdsSource(built.as_data_source('train'), ('image', 'depth', 'label'))
  copy = pickle.loads(pickle.dumps(source))
  assert len(copy) == len(source) > 4
  a, b = source[[3, 0, 1]], copy[[3, 0, 1]]
  for key in ('image', 'depth', 'label'):
    np.testing.assert_array_equal(a[key], b[key])
  threaded = list(pipeline.iterate_steps(source, 2, seed=4, stop=5))
  workers = list(pipeline.iterate_steps(source, 2, seed=4, stop=5, workers=2))
  for x, y in zip(threaded, workers, strict=True):
    for key in x:
      np.testing.assert_array_equal(x[key], y[key])
