"""Reader and writer for OpenSign per-frame RGB-D `.bin` files (SPEC 2.2).

One `.bin` holds one Kinect V2 frame as the thesis author saved it (ch. 3.3.1)
from libfreenect2's `Registration::apply(..., bigdepth)`, little-endian:

    offset 0           int32[2]                       {rows, cols} = {1082, 1920}
    offset 8           uint8[rows - 2, cols, 4]       colour, BGRA
    offset 8 + C       float32[rows, cols]            depth registered to colour

with C = (rows - 2) * cols * 4. Total size 8 + (rows - 2) * cols * 4 +
rows * cols * 4 bytes (16,604,168 for a real frame).

Conventions decided here (the thesis does not state them; these follow
libfreenect2, which produced the files):
  * Depth unit: millimetres (`DEPTH_UNIT`). libfreenect2 reports Kinect V2
    depth in mm (its `getPointXYZRGB` divides by 1000 "so that value of 1 is
    one meter"), and the SPEC's invalid rule "< 1 or inf" only makes sense in
    mm. Invalid depth is any value < 1, NaN or +-inf (`valid_depth_mask`).
  * The two extra depth rows: libfreenect2's `bigdepth` is 1920 x 1082 with a
    blank first and last row (a one-row border of its z-filter), so colour row
    r is depth row r + 1. `read_bin` drops the first and last row, returning
    depth aligned pixel for pixel with the colour image; `write_bin` writes
    them as +inf (invalid), as libfreenect2 leaves them.
  * Mirroring: Kinect V2 frames are mirror images; the author's reader flips
    both images horizontally. `read_bin(flip=True)` does the same, and
    `write_bin` stores the mirror image so that write -> read round-trips.
    Pixel coordinates (e.g. OpenPose keypoints) refer to the image as returned
    by `read_bin(path)` with the default `flip=True`.

    >>> from gesture_jax.data import opensign_io
    >>> opensign_io.write_bin('frame.bin', rgb, depth_mm)   # [H, W, 3], [H, W]
    >>> rgb, depth_mm = opensign_io.read_bin('frame.bin')
    >>> valid = opensign_io.valid_depth_mask(depth_mm)
"""

from __future__ import annotations

import os

import numpy as np

from gesture_jax import files

# SPEC 2.1 / ch. 3.3: the OpenSign labels (9 ASL letters / numbers + None), in label order.
CLASSES = ('A', 'F', 'D', 'L', '7', '5', '2', 'W', 'Y', 'None')
DEPTH_UNIT = 'mm'
# SPEC 2.2: "invalid: < 1 or inf" (in mm).
MIN_VALID_DEPTH = 1.0
# Real OpenSign frames: 1080 x 1920 colour, 1082 x 1920 depth.
KINECT_ROWS = 1082
KINECT_COLS = 1920
HEADER_BYTES = 8
# No sensor produces frames this big; a larger header means a corrupt file.
_MAX_SIDE = 1 << 15

_HEADER_DTYPE = np.dtype('<i4')
_DEPTH_DTYPE = np.dtype('<f4')


class BinFormatError(ValueError):
  """A `.bin` file whose header or size does not match the OpenSign layout."""


def expected_size(rows: int, cols: int) -> int:
  """File size in bytes of a `.bin` with header {rows, cols}."""
  return HEADER_BYTES + (rows - 2) * cols * 4 + rows * cols * _DEPTH_DTYPE.itemsize


def read_bin_raw(path) -> tuple[np.ndarray, np.ndarray]:
  """Reads a `.bin` exactly as stored: no flip, no cropping, BGRA.

  Args:
    path: the `.bin` file.

  Returns:
    bgra: uint8 [rows - 2, cols, 4] as on disk (mirrored for Kinect data).
    depth: float32 [rows, cols] as on disk, including the 2 border rows.

  Raises:
    BinFormatError (a ValueError): bad header or file size; the message names
      the file and the expected and actual sizes in bytes.
  """
  path = os.fspath(path)
  actual = os.path.getsize(path)
  with open(path, 'rb') as f:
    header = np.fromfile(f, dtype=_HEADER_DTYPE, count=2)
    if header.size != 2:
      raise BinFormatError(f'{path}: truncated .bin: {actual} bytes, too short for the '
                           f'{HEADER_BYTES}-byte {{rows, cols}} header')
    rows, cols = int(header[0]), int(header[1])
    if not (3 <= rows <= _MAX_SIDE and 1 <= cols <= _MAX_SIDE):
      raise BinFormatError(f'{path}: bad .bin header {{rows={rows}, cols={cols}}}: expected '
                           f'3 <= rows <= {_MAX_SIDE} and 1 <= cols <= {_MAX_SIDE} '
                           f'(real OpenSign frames: rows={KINECT_ROWS}, cols={KINECT_COLS})')
    expected = expected_size(rows, cols)
    if actual != expected:
      kind = 'truncated' if actual < expected else 'oversized'
      raise BinFormatError(f'{path}: {kind} .bin: header {{rows={rows}, cols={cols}}} needs '
                           f'{expected} bytes, file has {actual} bytes')
    bgra = np.fromfile(f, dtype=np.uint8, count=(rows - 2) * cols * 4)
    depth = np.fromfile(f, dtype=_DEPTH_DTYPE, count=rows * cols)
  if bgra.size != (rows - 2) * cols * 4 or depth.size != rows * cols:
    # The file shrank between the size check and the read.
    raise BinFormatError(f'{path}: truncated .bin while reading '
                         f'(expected {expected} bytes)')
  return (bgra.reshape(rows - 2, cols, 4), depth.astype(np.float32, copy=False).reshape(rows, cols))


def read_bin(path, *, flip: bool = True) -> tuple[np.ndarray, np.ndarray]:
  """Reads one OpenSign frame as colour-aligned RGB and depth.

  Args:
    path: the `.bin` file.
    flip: mirror both images horizontally, as the author's reader does
      (undoes the Kinect mirroring; keypoints refer to this view).

  Returns:
    rgb: uint8 [H, W, 3], H = rows - 2, W = cols.
    depth: float32 [H, W] in millimetres, aligned with `rgb` (the blank first
      and last stored rows are dropped). Invalid pixels (< 1, inf, NaN) are
      returned as stored; see `valid_depth_mask`.

  Raises:
    BinFormatError (a ValueError): bad header or size, naming the file.
  """
  bgra, depth = read_bin_raw(path)
  rgb = bgra[:, :, 2::-1]
  depth = depth[1:-1]
  if flip:
    rgb = rgb[:, ::-1]
    depth = depth[:, ::-1]
  return np.ascontiguousarray(rgb), np.ascontiguousarray(depth)


def write_bin(path, rgb: np.ndarray, depth: np.ndarray) -> None:
  """Writes one frame in the exact OpenSign layout (inverse of `read_bin`).

  The colour image is stored mirrored as BGRA with alpha 255, the depth
  mirrored with a +inf row above and below. The file is written to a
  temporary name and renamed, so a crash never leaves a partial `.bin`.

  Args:
    path: destination `.bin` file.
    rgb: uint8 [H, W, 3].
    depth: float [H, W] in millimetres, aligned with `rgb` (stored as float32).

  Raises:
    ValueError: wrong shapes or dtype, naming the destination file.
  """
  path = os.fspath(path)
  rgb = np.asarray(rgb)
  depth = np.asarray(depth)
  if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
    raise ValueError(f'{path}: rgb must be uint8 [H, W, 3], got '
                     f'{rgb.dtype} {rgb.shape}')
  if depth.shape != rgb.shape[:2]:
    raise ValueError(f'{path}: depth must be [H, W] = {rgb.shape[:2]}, got '
                     f'{depth.shape}')
  height, width = rgb.shape[:2]
  if not (1 <= height <= _MAX_SIDE - 2 and 1 <= width <= _MAX_SIDE):
    raise ValueError(f'{path}: image size {height}x{width} out of range')
  rows = height + 2
  bgra = np.empty((height, width, 4), np.uint8)
  bgra[..., :3] = rgb[:, ::-1, ::-1]
  bgra[..., 3] = 255
  big = np.empty((rows, width), _DEPTH_DTYPE)
  big[0] = np.inf
  big[-1] = np.inf
  big[1:-1] = depth[:, ::-1]
  with files.atomic_write(path, 'wb') as f:
    f.write(np.array([rows, width], _HEADER_DTYPE).tobytes())
    f.write(bgra.tobytes())
    f.write(big.tobytes())


def valid_depth_mask(depth: np.ndarray) -> np.ndarray:
  """True where a depth value is valid (finite and >= 1 mm, SPEC 2.2).

  Args:
    depth: [..., H, W] in millimetres.

  Returns:
    bool [..., H, W].
  """
  depth = np.asarray(depth)
  return np.isfinite(depth) & (depth >= MIN_VALID_DEPTH)
