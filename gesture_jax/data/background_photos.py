"""Backgrounds for substitution (ch. 3.3.2): photos from a folder, the pool, offline copies.

The thesis replaces hand-crop backgrounds with "nearly 1100 images of random
pattern and indoor architectures" cropped to the 224 x 224 hand-crop size.
A user who has such photos points ``config.data.background_dir`` at their
folder; without one, the procedural textures of `gesture_jax.data.backgrounds`
are the pool (the default). Every image file under the folder (recursively,
sorted by relative path) in a format OpenCV reads (`IMAGE_SUFFIXES`) is
loaded as RGB, resized so that its shorter side is the crop size, and cut to
``crops_per_photo`` crop-size squares: the centre square first, then random
squares drawn from ``(seed, photo index)``. Unreadable files are skipped,
counted and named in a warning; a folder with no readable image is an error
naming the folder (`check_background_dir` finds that in a moment, before any
long work).

    >>> from gesture_jax.data import background_photos
    >>> background_photos.check_background_dir('/data/patterns')
    >>> pool = background_photos.substitution_pool(224, background_dir='/data/patterns')
    >>> pool.shape                                 # uint8 [N, 224, 224, 3], RGB

The thesis substituted backgrounds offline, writing the copies into its data
set; `substitution_counts` and `substituted_copy` are that step, used by the
``*_thesis`` OpenSign builder configs (`gesture_jax.data.opensign`).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os

import cv2
import numpy as np

from gesture_jax import config as config_lib
from gesture_jax.data import backgrounds, image_ops

log = logging.getLogger(__name__)

# Formats OpenCV's imread decodes (lower-case suffixes; matched case-insensitively).
IMAGE_SUFFIXES = ('.bmp', '.dib', '.jpg', '.jpeg', '.jpe', '.jp2', '.png', '.webp', '.pbm', '.pgm',
                  '.ppm', '.pnm', '.sr', '.ras', '.tif', '.tiff', '.exr', '.hdr', '.pic')


def image_files(background_dir: str) -> list[str]:
  """Relative paths (``/``-separated, sorted) of the image files under `background_dir`.

  Hidden files and folders (``.name``) and files without an image suffix are
  left out.
  """
  out = []
  for folder, subdirs, names in os.walk(background_dir):
    subdirs[:] = sorted(d for d in subdirs if not d.startswith('.'))
    for name in names:
      if not name.startswith('.') and name.lower().endswith(IMAGE_SUFFIXES):
        rel = os.path.relpath(os.path.join(folder, name), background_dir)
        out.append(rel.replace(os.sep, '/'))
  return sorted(out)


def read_rgb(path: str) -> np.ndarray | None:
  """uint8 [H, W, 3] RGB of an image file (grey and alpha images made RGB), or None
  when OpenCV cannot decode it."""
  try:
    image = cv2.imread(path, cv2.IMREAD_COLOR)
  except cv2.error:
    return None
  if image is None or image.ndim != 3 or image.shape[0] < 1 or image.shape[1] < 1:
    return None
  return np.ascontiguousarray(image[..., ::-1])


def _no_image_error(background_dir: str, what: str, detail: str) -> config_lib.ConfigError:
  return config_lib.ConfigError(f'{what}={background_dir}: {detail}; put the background photos '
                                f'there ({", ".join(IMAGE_SUFFIXES[:8])}, ...) or set {what}=\'\' '
                                'for the procedural textures')


def check_background_dir(background_dir: str, what: str = 'config.data.background_dir') -> int:
  """Checks that `background_dir` holds at least one readable image; quick.

  Only the images up to the first readable one are decoded, so a good folder
  is checked in milliseconds; the unreadable ones are reported when the pool
  is loaded.

  Args:
    background_dir: the folder of background photos.
    what: how the user named it, for the messages.

  Returns:
    The number of image files (readable or not) under it.

  Raises:
    FileNotFoundError: no such folder.
    ConfigError: not a folder, no image file in it, or none readable.
  """
  if not os.path.exists(background_dir):
    raise FileNotFoundError(f'{what}={background_dir}: no such folder')
  if not os.path.isdir(background_dir):
    raise config_lib.ConfigError(f'{what}={background_dir}: is not a folder')
  names = image_files(background_dir)
  if not names:
    raise _no_image_error(background_dir, what, 'no image files in the folder')
  for name in names:
    if read_rgb(os.path.join(background_dir, name)) is not None:
      return len(names)
  raise _no_image_error(background_dir, what, f'none of its {len(names)} image files could be read')


def square_crops(image: np.ndarray, size: int, count: int, rng: np.random.Generator) -> np.ndarray:
  """`count` squares of side `size` from a photo whose shorter side is resized to `size`.

  Args:
    image: uint8 [H, W, 3].
    size: the crop side in pixels.
    count: number of squares (>= 1): the centre one, then ``count - 1`` at
      offsets along the longer side drawn from `rng`.
    rng: numpy Generator (only used when ``count > 1``).

  Returns:
    uint8 [count, size, size, 3].
  """
  h, w = image.shape[:2]
  scale = size / min(h, w)
  # The shorter side exactly `size`; the longer one rounded, never below it.
  new_h, new_w = (size, max(size, round(w * scale))) if h <= w else (max(size, round(h * scale)),
                                                                     size)
  shrink = new_h < h or new_w < w
  resized = cv2.resize(image, (new_w, new_h),
                       interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
  spare_y, spare_x = new_h - size, new_w - size
  offsets = [(spare_y // 2, spare_x // 2)]
  for _ in range(count - 1):
    offsets.append((int(rng.integers(0, spare_y + 1)), int(rng.integers(0, spare_x + 1))))
  return np.stack([resized[y:y + size, x:x + size] for y, x in offsets])


def load_background_photos(background_dir: str, size: int, *, crops_per_photo: int = 1,
                           seed: int = 0,
                           what: str = 'config.data.background_dir') -> tuple[np.ndarray, list]:
  """Every readable photo under `background_dir` as crop-size squares.

  Args:
    background_dir: the folder of background photos.
    size: the crop side (the hand-crop size, 224 in the thesis).
    crops_per_photo: squares per photo (see `square_crops`).
    seed: seeds the random squares: photo i's come from ``(seed, i)``.
    what: how the user named the folder, for the messages.

  Returns:
    (pool, skipped): uint8 [N * crops_per_photo, size, size, 3] RGB in the
    sorted order of the files, and the relative paths of the unreadable files.

  Raises:
    FileNotFoundError, ConfigError: see `check_background_dir`; also when no
      file could be read.
  """
  if isinstance(crops_per_photo, bool) or int(crops_per_photo) != crops_per_photo or \
      crops_per_photo < 1:
    raise ValueError(f'crops_per_photo must be an integer >= 1, got {crops_per_photo!r}')
  if not os.path.isdir(background_dir):
    check_background_dir(background_dir, what)  # Raises the folder error.
  names = image_files(background_dir)
  crops, skipped = [], []
  for i, name in enumerate(names):
    path = os.path.join(background_dir, name)
    image = read_rgb(path)
    if image is None:
      skipped.append(name)
      log.warning('background photos: skipping %s: OpenCV cannot read it as an image', path)
      continue
    rng = np.random.default_rng([int(seed), i])
    crops.append(square_crops(image, size, int(crops_per_photo), rng))
  if not crops:
    detail = (f'none of its {len(names)} image files could be read'
              if names else 'no image files in the folder')
    raise _no_image_error(background_dir, what, detail)
  if skipped:
    log.warning('background photos: %d of %d files under %s could not be read and were skipped',
                len(skipped), len(names), background_dir)
  return np.concatenate(crops), skipped


def substitution_pool(size: int, *, background_dir: str = '', num_backgrounds: int = 64,
                      seed: int = 1, crops_per_photo: int = 1) -> np.ndarray:
  """The background pool: the photos of `background_dir`, or procedural textures.

  Args:
    size: crop side in pixels.
    background_dir: folder of photos (`load_background_photos`); '' for
      `num_backgrounds` procedural textures (`backgrounds.background_pool`).
    num_backgrounds: pool size of the procedural textures (photos: unused).
    seed: the textures' seed, or the photos' random-crop seed.
    crops_per_photo: squares per photo (textures: unused).

  Returns:
    uint8 [N, size, size, 3] RGB.
  """
  if background_dir:
    pool, _ = load_background_photos(background_dir, size, crops_per_photo=crops_per_photo,
                                     seed=seed)
    return pool
  return backgrounds.background_pool(seed, num_backgrounds, size, size)


def files_fingerprint(background_dir: str) -> dict[str, list[int]]:
  """{relative path: [size, mtime_ns]} of the image files under `background_dir`."""
  out = {}
  for name in image_files(background_dir):
    stat = os.stat(os.path.join(background_dir, name))
    out[name] = [int(stat.st_size), int(stat.st_mtime_ns)]
  return out


def substitution_counts(num_frames: int, copies_per_frame: float, seed: int) -> np.ndarray:
  """Substituted copies per frame: ``floor(r)`` each, one more for ``round(frac(r) x N)``.

  The frames that get the extra copy are the first of a permutation drawn
  from `seed`, so ``sum = floor(r) x N + round(frac(r) x N)`` (8,646 frames at
  the thesis's ``r = 12304 / 8646`` give 12,304 copies).

  Args:
    num_frames: N.
    copies_per_frame: r >= 0.
    seed: non-negative integer.

  Returns:
    int64 [N].
  """
  if not (math.isfinite(copies_per_frame) and copies_per_frame >= 0):
    raise ValueError(f'copies_per_frame must be finite and >= 0, got {copies_per_frame!r}')
  whole = math.floor(copies_per_frame)
  counts = np.full(num_frames, whole, np.int64)
  extra = round((copies_per_frame - whole) * num_frames)
  if extra:
    counts[np.random.default_rng([int(seed), 0x5B]).permutation(num_frames)[:extra]] += 1
  return counts


def substituted_copy(image: np.ndarray, depth: np.ndarray, wrist_depth: float, pool: np.ndarray,
                     key: str, seed: int, tolerance: float = image_ops.BACKGROUND_TOLERANCE,
                     dilation_px: int = 2) -> tuple[np.ndarray, int]:
  """One offline background-substituted copy of a hand crop (ch. 3.3.2, Fig. 3.6).

  The background (a pool image, mirrored half of the time) is a pure function
  of ``(seed, key)``, so the same inputs give the same bytes on every run and
  machine.

  Args:
    image: uint8 [S, S, 3] hand crop.
    depth: float32 [S, S] depth crop (0 = invalid), same unit as `wrist_depth`.
    wrist_depth: the hand's depth.
    pool: uint8 [B, S, S, 3] backgrounds.
    key: names the copy (e.g. ``s0/A/x.bin:right:1``).
    seed: non-negative integer.
    tolerance, dilation_px: the hand mask (`image_ops.background_mask`).

  Returns:
    (uint8 [S, S, 3], index of the pool image used).
  """
  digest = hashlib.sha256(key.encode()).digest()
  rng = np.random.default_rng([int(seed), int.from_bytes(digest[:8], 'little')])
  index = int(rng.integers(len(pool)))
  background = pool[index][:, ::-1] if rng.random() < 0.5 else pool[index]
  mask = np.asarray(image_ops.background_mask(depth, wrist_depth, tolerance, int(dilation_px)))
  return np.where(mask[..., None], image, background).astype(np.uint8), index
