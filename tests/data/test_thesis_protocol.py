"""The thesis's static protocol (ch. 3.3): offline substituted copies from real photo files,
random 3:1:1 split of all images, on synthetic frames in the real OpenSign layout."""

import collections
import logging

import cv2
import numpy as np
import pytest

from gesture_jax import config as config_lib
from gesture_jax.data import background_photos, opensign
from gesture_jax.data.synthetic import static_hands
from gesture_jax.tasks import static_gestures

SUBJECTS = 3


def _photos(folder):
  """Four photo files (jpg, png, bmp, png) and one corrupt jpg."""
  folder.mkdir()
  rng = np.random.default_rng(0)
  for i, ext in enumerate(('.jpg', '.png', '.bmp', '.png')):
    image = rng.integers(0, 256, (50 + 10 * i, 90, 3), dtype=np.uint8)
    assert cv2.imwrite(str(folder / f'photo_{i}{ext}'), image)
  (folder / 'photo_9_broken.jpg').write_bytes(b'\xff\xd8 not a jpeg')
  return folder


@pytest.fixture(scope='module')
def world(tmp_path_factory):
  root = tmp_path_factory.mktemp('thesis')
  manual = root / 'manual'
  static_hands.generate_static_dataset(str(manual), subjects=SUBJECTS, frames_per_class=1,
                                       progress=False)
  return root, manual, _photos(root / 'photos')


def _prepare(root, manual, photos, data_dir='tfds', **kwargs):
  config = opensign.builder_config('crop64_thesis', background_dir=str(photos), **kwargs)
  return opensign.prepare(
      {'config': config, 'data_dir': str(root / data_dir), 'file_format': 'array_record'},
      str(manual))


@pytest.fixture(scope='module')
def built(world):
  root, manual, photos = world
  return _prepare(root, manual, photos)


def _records(builder):
  out = {}
  for split, source in builder.as_data_source().items():
    for e in source:
      side = builder.info.features['side'].int2str(e['side'])
      out[(e['source'].decode(), side, int(e['copy']))] = dict(e, split=split)
  return out


def test_every_original_is_kept_with_its_counted_copies(built, world):
  records = _records(built)
  frames = [f.bin_path[len(str(world[1])) + 1:] for f in opensign.find_frames(str(world[1]))]
  counts = background_photos.substitution_counts(len(frames), opensign.THESIS_COPIES_PER_FRAME,
                                                 seed=0)
  # floor(12304 / 8646) = 1 copy each, and round(0.423 x 30) = 13 frames one more.
  assert sorted(counts.tolist()) == [1] * 17 + [2] * 13
  hands = sorted({(s, side) for s, side, _ in records})
  assert len(hands) >= 20
  for source, side in hands:
    k = counts[frames.index(source)]
    assert {c for s, sd, c in records if (s, sd) == (source, side)} == set(range(1 + k))
  assert all(r['background'] == -1 for (_, _, c), r in records.items() if c == 0)
  assert all(0 <= r['background'] < 4 for (_, _, c), r in records.items() if c > 0)


def test_copies_differ_from_originals_only_off_the_hand(built):
  records = _records(built)
  pool, skipped = background_photos.load_background_photos(str(_photo_dir(built)), 64)
  assert skipped == ['photo_9_broken.jpg'] and pool.shape == (4, 64, 64, 3)
  checked = 0
  for (source, side, copy), r in records.items():
    if not copy:
      continue
    original = records[(source, side, 0)]
    depth, wd = original['depth'], float(original['wrist_depth'])
    # Independent reference: the +-18 % band (ch. 3.3.2), dilated by a 5x5 square (2 px).
    band = (depth > 0) & (np.abs(depth - wd) <= np.float32(0.18) * np.float32(wd))
    mask = cv2.dilate(band.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert 0 < mask.sum() < mask.size
    np.testing.assert_array_equal(r['image'][mask], original['image'][mask])
    background = pool[r['background']]
    off = ~mask
    assert (np.array_equal(r['image'][off], background[off]) or
            np.array_equal(r['image'][off], background[:, ::-1][off]))
    assert not np.array_equal(r['image'][off], original['image'][off])
    np.testing.assert_array_equal(r['depth'], depth)
    assert r['label'] == original['label'] and r['subject'] == original['subject']
    checked += 1
  assert checked > 30


def _photo_dir(builder):
  return builder.builder_config.background_dir


def test_random_split_of_all_images_and_leak_warning(world, caplog, tmp_path):
  root, manual, photos = world
  caplog.set_level(logging.WARNING, logger='gesture_jax.data.opensign')
  builder = _prepare(tmp_path, manual, photos)
  sizes = {k: len(v) for k, v in builder.as_data_source().items()}
  records = _records(builder)
  assert sum(sizes.values()) == len(records)
  warning = ' '.join(
      r.getMessage() for r in caplog.records if 'random 3:1:1 split' in r.getMessage())
  assert 'frames of one recording' in warning and 'copies of one frame' in warning
  # Units (frame, copy) are split: 30 frames + 43 copies = 73 -> 44 / 15 / 14 units.
  assert '73 images (30 frames, 43 substituted copies)' in warning
  by_split = collections.defaultdict(set)
  for (source, _, copy), r in records.items():
    by_split[r['split']].add((source, copy))
  assert [len(by_split[k]) for k in ('train', 'validation', 'test')] == [44, 15, 14]
  # Copies of one frame land in other splits than its original: the leak the warning names.
  split_of = {key: split for split, keys in by_split.items() for key in keys}
  assert any(split_of[(s, 0)] != split for (s, c), split in split_of.items() if c)
  # The bad photo was skipped with a warning naming it.
  assert any('photo_9_broken.jpg' in r.getMessage() for r in caplog.records)


def test_same_seed_gives_byte_identical_copies(built, world, tmp_path):
  root, manual, photos = world
  again = _records(_prepare(tmp_path, manual, photos, data_dir='again'))
  first = _records(built)
  assert again.keys() == first.keys()
  for key, r in first.items():
    assert again[key]['split'] == r['split']
    assert again[key]['background'] == r['background']
    np.testing.assert_array_equal(again[key]['image'], r['image'])


def test_substituted_copy_is_a_function_of_seed_and_key():
  rng = np.random.default_rng(3)
  image = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
  depth = np.full((8, 8), 3.0, np.float32)
  depth[2:5, 2:5] = 1.0  # The hand at 1 m; 3 m is background.
  pool = rng.integers(0, 256, (5, 8, 8, 3), dtype=np.uint8)
  a, ia = background_photos.substituted_copy(image, depth, 1.0, pool, 'x:right:1', 7, 0.18, 0)
  b, ib = background_photos.substituted_copy(image, depth, 1.0, pool, 'x:right:1', 7, 0.18, 0)
  assert ia == ib and a.tobytes() == b.tobytes()
  np.testing.assert_array_equal(a[2:5, 2:5], image[2:5, 2:5])
  outside = np.ones((8, 8), bool)
  outside[2:5, 2:5] = False
  assert (np.array_equal(a[outside], pool[ia][outside]) or
          np.array_equal(a[outside], pool[ia][:, ::-1][outside]))
  others = {
      background_photos.substituted_copy(image, depth, 1.0, pool, f'x:right:{k}', 7)[1]
      for k in range(20)
  }
  assert len(others) > 1  # Keys pick different backgrounds.


def test_frame_split_keeps_its_split_and_is_not_called_the_thesis_protocol():
  cfg = {c.name: c for c in opensign.OpenSign.BUILDER_CONFIGS}
  assert 'not the thesis protocol' in cfg['crop224_frame_split'].description
  assert cfg['crop224_frame_split'].copies_per_frame == 0
  assert cfg['crop224_thesis'].split_by == 'frame'
  assert cfg['crop224_thesis'].copies_per_frame == pytest.approx(12304 / 8646)
  assert opensign.OpenSign.DEFAULT_CONFIG_NAME == 'crop224'  # Subject-independent default.


def test_static_validate_checks_the_data_keys_first(world, tmp_path):
  _, manual, photos = world
  config = static_gestures.base_config()
  config.data.manual_dir = str(manual)
  config.data.background_dir = str(photos)
  config.model.name = 'small_cnn'
  static_gestures.validate(config, str(tmp_path / 'ok'))
  (tmp_path / 'empty').mkdir()
  for key, value, message in [
      ('background_dir', str(tmp_path / 'empty'), r'^config\.data\.background_dir=\S+/empty: no '
       r'image files in the folder'),
      ('background_dir', str(tmp_path / 'none'), r'/none: no such folder$'),
      ('path_filter', '(', r"^config\.data\.path_filter='\(' is not a regular expression"),
      ('path_filter', 'no_such_name', r"^config\.data\.path_filter='no_such_name' selects none "
       r'of the 30 frames .* under \S+manual$'),
      ('background_crops', 0, r'^config\.data\.background_crops=0 must be an integer >= 1$'),
      ('builder_config', 'crop99', r'^config\.data\.builder_config must be one of'),
  ]:
    bad = static_gestures.base_config()
    bad.model.name = 'small_cnn'
    bad.data.manual_dir = str(manual)
    bad.data[key] = value
    with pytest.raises((config_lib.ConfigError, FileNotFoundError), match=message):
      static_gestures.validate(bad, str(tmp_path / 'run'))
  bad = static_gestures.base_config()
  bad.data.backgrounds_dir = 'x'  # A typo of background_dir.
  with pytest.raises(config_lib.ConfigError, match=r"config\.data has unknown keys "
                     r"\['backgrounds_dir'\]"):
    static_gestures.validate(bad, str(tmp_path / 'run'))
  (tmp_path / 'bad_photos').mkdir()
  (tmp_path / 'bad_photos' / 'a.png').write_bytes(b'not a png')
  bad = static_gestures.base_config()
  bad.data.manual_dir = str(manual)
  bad.data.background_dir = str(tmp_path / 'bad_photos')
  with pytest.raises(config_lib.ConfigError, match=r'bad_photos: none of its 1 image files could '
                     r'be read'):
    static_gestures.validate(bad, str(tmp_path / 'run'))
