"""Tests for the OpenSign .bin reader/writer against hand-built byte layouts."""

import struct

import numpy as np
import pytest

from gesture_jax.data import opensign_io


def _random_frame(rng, height=5, width=7):
  rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
  depth = rng.uniform(500, 4500, (height, width)).astype(np.float32)
  depth[0, 0] = 0.0
  depth[1, 2] = np.inf
  return rgb, depth


def _hand_built(rows, cols, bgra, depth):
  """The layout as SPEC 2.2 states it, assembled with struct / tobytes."""
  return (struct.pack('<ii', rows, cols) + bgra.astype(np.uint8).tobytes() +
          depth.astype('<f4').tobytes())


def test_write_read_round_trip_is_exact(tmp_path):
  rgb, depth = _random_frame(np.random.default_rng(0))
  path = tmp_path / 'frame.bin'
  opensign_io.write_bin(path, rgb, depth)
  rgb2, depth2 = opensign_io.read_bin(path)
  assert rgb2.dtype == np.uint8 and depth2.dtype == np.float32
  np.testing.assert_array_equal(rgb2, rgb)
  # Bitwise equality, inf included.
  np.testing.assert_array_equal(depth2.view(np.uint32), depth.view(np.uint32))


def test_file_size_matches_real_kinect_layout():
  # 8 header bytes + 1080 x 1920 x 4 BGRA + 1082 x 1920 float32.
  assert opensign_io.expected_size(1082, 1920) == 8 + 1080 * 1920 * 4 + 1082 * 1920 * 4
  assert opensign_io.expected_size(1082, 1920) == 16_604_168


def test_read_hand_built_file_flips_and_drops_border_rows(tmp_path):
  rows, cols = 4, 3  # 2 x 3 colour, 4 x 3 depth
  # Asymmetric colour: distinct B, G, R per pixel, alpha 255.
  bgra = np.zeros((rows - 2, cols, 4), np.uint8)
  for r in range(rows - 2):
    for c in range(cols):
      bgra[r, c] = (10 * r + c, 100 + 10 * r + c, 200 + 10 * r + c, 255)
  depth = np.arange(rows * cols, dtype=np.float32).reshape(rows, cols) + 1000
  path = tmp_path / 'hand.bin'
  path.write_bytes(_hand_built(rows, cols, bgra, depth))

  rgb, d = opensign_io.read_bin(path)  # flip=True by default
  # Pixel (r, c) of the result is stored pixel (r, cols - 1 - c), BGR -> RGB.
  assert rgb.shape == (2, 3, 3) and d.shape == (2, 3)
  assert tuple(rgb[0, 0]) == (202, 102, 2)
  assert tuple(rgb[1, 0]) == (212, 112, 12)
  assert tuple(rgb[0, 2]) == (200, 100, 0)
  # Depth row 0 of the result is stored row 1, mirrored.
  np.testing.assert_array_equal(d, [[1005, 1004, 1003], [1008, 1007, 1006]])

  rgb_raw, d_raw = opensign_io.read_bin(path, flip=False)
  assert tuple(rgb_raw[0, 0]) == (200, 100, 0)
  np.testing.assert_array_equal(d_raw, depth[1:-1])
  bgra_stored, depth_stored = opensign_io.read_bin_raw(path)
  np.testing.assert_array_equal(bgra_stored, bgra)
  np.testing.assert_array_equal(depth_stored, depth)


def test_written_bytes_equal_hand_built_layout(tmp_path):
  rgb, depth = _random_frame(np.random.default_rng(1), 3, 4)
  path = tmp_path / 'w.bin'
  opensign_io.write_bin(path, rgb, depth)
  rows, cols = 5, 4
  bgra = np.concatenate([rgb[:, ::-1, ::-1], np.full((3, 4, 1), 255, np.uint8)], axis=2)
  big = np.full((rows, cols), np.inf, np.float32)
  big[1:-1] = depth[:, ::-1]
  assert path.read_bytes() == _hand_built(rows, cols, bgra, big)


def test_truncated_file_names_path_and_both_sizes(tmp_path):
  rgb, depth = _random_frame(np.random.default_rng(2))
  path = tmp_path / 'short.bin'
  opensign_io.write_bin(path, rgb, depth)
  full = path.read_bytes()
  path.write_bytes(full[:-10])
  with pytest.raises(ValueError) as info:
    opensign_io.read_bin(path)
  message = str(info.value)
  assert str(path) in message
  assert str(len(full)) in message and str(len(full) - 10) in message
  assert 'truncated' in message


def test_too_short_for_header(tmp_path):
  path = tmp_path / 'tiny.bin'
  path.write_bytes(b'\x01\x02\x03')
  with pytest.raises(ValueError, match='tiny.bin.*3 bytes'):
    opensign_io.read_bin(path)


@pytest.mark.parametrize('rows, cols', [(-1082, 1920), (1082, 0), (2, 5), (10**9, 1920)])
def test_bad_header_names_file(tmp_path, rows, cols):
  path = tmp_path / 'bad.bin'
  path.write_bytes(struct.pack('<ii', rows, cols) + b'\x00' * 64)
  with pytest.raises(ValueError, match=r'bad\.bin.*header'):
    opensign_io.read_bin(path)


def test_header_inconsistent_with_size(tmp_path):
  # A valid-looking header whose payload is the size of a different frame.
  path = tmp_path / 'mis.bin'
  path.write_bytes(_hand_built(4, 3, np.zeros((2, 3, 4)), np.zeros((4, 3))))
  data = bytearray(path.read_bytes())
  data[:8] = struct.pack('<ii', 5, 3)
  path.write_bytes(bytes(data))
  with pytest.raises(ValueError) as info:
    opensign_io.read_bin(path)
  assert 'mis.bin' in str(info.value)
  assert str(opensign_io.expected_size(5, 3)) in str(info.value)
  assert str(len(data)) in str(info.value)


def test_write_rejects_bad_shapes(tmp_path):
  with pytest.raises(ValueError, match='x.bin.*depth'):
    opensign_io.write_bin(tmp_path / 'x.bin', np.zeros((4, 4, 3), np.uint8),
                          np.zeros((4, 5), np.float32))
  with pytest.raises(ValueError, match='x.bin.*uint8'):
    opensign_io.write_bin(tmp_path / 'x.bin', np.zeros((4, 4, 3), np.float32),
                          np.zeros((4, 4), np.float32))
  assert not list(tmp_path.iterdir())  # nothing half-written


def test_valid_depth_mask():
  depth = np.array([0.0, 0.5, 1.0, 1500.0, np.inf, -np.inf, np.nan], np.float32)
  np.testing.assert_array_equal(opensign_io.valid_depth_mask(depth),
                                [False, False, True, True, False, False, False])
