"""Background textures (scene walls, the substitution pool) and background photos from a folder."""

import itertools
import logging

import cv2
import numpy as np
import pytest

from gesture_jax.config import ConfigError
from gesture_jax.data import background_photos, backgrounds


def test_backgrounds_deterministic_and_varied():
  a = backgrounds.make_background(np.random.default_rng(4), 48, 64)
  b = backgrounds.make_background(np.random.default_rng(4), 48, 64)
  assert a.dtype == np.uint8 and a.shape == (48, 64, 3)
  np.testing.assert_array_equal(a, b)
  for kind in backgrounds.KINDS:
    image = backgrounds.make_background(np.random.default_rng(1), 48, 64, kind=kind)
    assert image.shape == (48, 64, 3)
    assert image.std() > 2.0, kind  # a texture, not a flat colour
  pool = backgrounds.background_pool(seed=2, n=6, height=32, width=40)
  assert pool.shape == (6, 32, 40, 3) and pool.dtype == np.uint8
  np.testing.assert_array_equal(backgrounds.background_pool(2, 3, 32, 40), pool[:3])
  flat = pool.reshape(6, -1).astype(float)
  assert min(np.abs(p - q).mean() for p, q in itertools.combinations(flat, 2)) > 5
  with pytest.raises(ValueError, match='unknown background kind'):
    backgrounds.make_background(np.random.default_rng(0), 8, 8, kind='marble')


# ------------------------------------------------------------------------------------------------
# Background photos from a folder (gesture_jax.data.background_photos).
# ------------------------------------------------------------------------------------------------

RED_BGR, BLUE_BGR = (0, 0, 255), (255, 0, 0)


def _write_photos(folder):
  folder.mkdir()
  # 40 x 80 landscape: left half red, right half blue. Shorter side 40 -> 20 halves it
  # exactly (area interpolation), then the centre 20 x 20 is columns 10..29 of 40.
  halves = np.zeros((40, 80, 3), np.uint8)
  halves[:, :40] = RED_BGR
  halves[:, 40:] = BLUE_BGR
  assert cv2.imwrite(str(folder / 'a_halves.png'), halves)
  # 10 x 6 portrait grey bmp, upscaled: shorter side 6 -> 20, every pixel grey 77.
  assert cv2.imwrite(str(folder / 'b_grey.bmp'), np.full((10, 6), 77, np.uint8))
  # A jpg: lossy, checked by shape only; one in a sub-folder.
  (folder / 'sub').mkdir()
  assert cv2.imwrite(str(folder / 'sub' / 'c_photo.JPG'),
                     np.random.default_rng(0).integers(0, 256, (30, 50, 3), dtype=np.uint8))
  (folder / 'd_corrupt.jpg').write_bytes(b'\xff\xd8\xff garbage')
  (folder / 'notes.txt').write_text('not an image')
  (folder / '.hidden.png').write_bytes(b'')
  return folder


def test_photos_are_resized_centre_cropped_rgb_and_corrupt_ones_skipped(tmp_path, caplog):
  caplog.set_level(logging.WARNING, logger='gesture_jax.data.background_photos')
  folder = _write_photos(tmp_path / 'photos')
  assert background_photos.image_files(
      str(folder)) == ['a_halves.png', 'b_grey.bmp', 'd_corrupt.jpg', 'sub/c_photo.JPG']
  pool, skipped = background_photos.load_background_photos(str(folder), 20)
  assert skipped == ['d_corrupt.jpg']
  assert any(
      'd_corrupt.jpg' in r.getMessage() and 'cannot read' in r.getMessage() for r in caplog.records)
  assert pool.shape == (3, 20, 20, 3) and pool.dtype == np.uint8
  expected = np.zeros((20, 20, 3), np.uint8)
  expected[:, :10] = (255, 0, 0)  # RGB red: left of the centre crop.
  expected[:, 10:] = (0, 0, 255)  # RGB blue.
  np.testing.assert_array_equal(pool[0], expected)
  np.testing.assert_array_equal(pool[1], np.full((20, 20, 3), 77, np.uint8))
  assert pool[2].std() > 10  # The random jpg.
  assert background_photos.check_background_dir(str(folder)) == 4


def test_more_crops_per_photo_are_seeded_squares_after_the_centre(tmp_path):
  image = np.arange(10 * 30 * 3, dtype=np.int64).reshape(10, 30, 3).astype(np.uint8)
  rng = np.random.default_rng(5)
  crops = background_photos.square_crops(image, 10, 4, rng)
  assert crops.shape == (4, 10, 10, 3)
  np.testing.assert_array_equal(crops[0], image[:, 10:20])  # Centre of a 30-wide strip.
  for crop in crops[1:]:
    starts = [x for x in range(21) if np.array_equal(image[:, x:x + 10], crop)]
    assert len(starts) == 1  # Every crop is a real 10 x 10 window of the photo.
  again = background_photos.square_crops(image, 10, 4, np.random.default_rng(5))
  np.testing.assert_array_equal(again, crops)
  folder = tmp_path / 'p'
  folder.mkdir()
  cv2.imwrite(str(folder / 'x.png'), image[..., ::-1])
  pool, _ = background_photos.load_background_photos(str(folder), 10, crops_per_photo=3, seed=2)
  assert pool.shape == (3, 10, 10, 3)
  np.testing.assert_array_equal(pool[0], image[:, 10:20])


def test_pool_is_procedural_without_a_folder(tmp_path):
  np.testing.assert_array_equal(background_photos.substitution_pool(16, num_backgrounds=3, seed=4),
                                backgrounds.background_pool(4, 3, 16, 16))
  folder = _write_photos(tmp_path / 'photos')
  assert background_photos.substitution_pool(16, background_dir=str(folder)).shape == (3, 16, 16, 3)


def test_background_folder_errors_name_the_folder(tmp_path):
  with pytest.raises(FileNotFoundError, match=r'^config\.data\.background_dir=\S+/none: no such '
                     r'folder$'):
    background_photos.check_background_dir(str(tmp_path / 'none'))
  (tmp_path / 'empty').mkdir()
  (tmp_path / 'empty' / 'readme.txt').write_text('x')
  with pytest.raises(
      ConfigError, match=r'^config\.data\.background_dir=\S+/empty: no image files '
      r'in the folder'):
    background_photos.check_background_dir(str(tmp_path / 'empty'))
  (tmp_path / 'broken').mkdir()
  for name in ('a.jpg', 'b.png'):
    (tmp_path / 'broken' / name).write_bytes(b'\x00' * 10)
  with pytest.raises(ConfigError, match=r'/broken: none of its 2 image files could be read'):
    background_photos.check_background_dir(str(tmp_path / 'broken'))
  with pytest.raises(ConfigError, match=r'/broken: none of its 2 image files could be read'):
    background_photos.load_background_photos(str(tmp_path / 'broken'), 8)


def test_substitution_counts_are_hand_computed():
  counts = background_photos.substitution_counts(10, 2.3, seed=1)
  assert sorted(counts.tolist()) == [2] * 7 + [3] * 3
  thesis = background_photos.substitution_counts(8646, 12304 / 8646, seed=0)
  assert thesis.sum() == 12304 and set(thesis.tolist()) == {1, 2}
  assert background_photos.substitution_counts(5, 0.0, seed=0).tolist() == [0] * 5
  np.testing.assert_array_equal(background_photos.substitution_counts(10, 2.3, 1), counts)
  with pytest.raises(ValueError, match='copies_per_frame must be finite and >= 0'):
    background_photos.substitution_counts(5, -1.0, seed=0)
