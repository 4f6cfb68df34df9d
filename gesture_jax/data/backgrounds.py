"""Procedural background textures: the synthetic scenes' walls and the pool
for training-time background substitution.

The thesis substitutes hand-crop backgrounds with ~1100 "random pattern and
indoor architecture" images from the internet (ch. 3.3.2). We cannot ship
those, so this module draws comparable textures: stripes, checkers, smooth
noise blobs, gradients, "indoor architecture" (walls, doors, windows,
shelves, posters) and clutter (random shapes), sometimes blended in pairs.
Everything is a pure function of the numpy Generator (or seed) passed in.

    >>> from gesture_jax.data import backgrounds
    >>> wall = backgrounds.make_background(np.random.default_rng(0), 240, 320)  # [240, 320, 3]
    >>> pool = backgrounds.background_pool(seed=1, n=64, height=224, width=224)  # [64, 224, 224, 3]
"""

from __future__ import annotations

import cv2
import numpy as np

KINDS = ('stripes', 'checkers', 'blobs', 'gradient', 'indoor', 'clutter')


def random_colour(rng: np.random.Generator, saturation: float | None = None) -> np.ndarray:
  """A random RGB colour, float32 [3] in [0, 255], drawn in HSV.

  Args:
    rng: numpy Generator.
    saturation: fixed saturation in [0, 1], or None for a random one.
  """
  hue = rng.uniform(0, 180)
  sat = rng.uniform(0.05, 0.9) if saturation is None else saturation
  val = rng.uniform(0.15, 0.95)
  hsv = np.array([[[hue, sat * 255, val * 255]]], np.uint8)
  return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
  return np.stack([random_colour(rng) for _ in range(n)])


def _grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
  y, x = np.mgrid[0:height, 0:width].astype(np.float32)
  return x, y


def _rotated_coords(rng, height, width):
  x, y = _grid(height, width)
  angle = rng.uniform(0, np.pi)
  u = x * np.cos(angle) + y * np.sin(angle)
  v = -x * np.sin(angle) + y * np.cos(angle)
  return u, v


def _stripes(rng, height, width):
  u, _ = _rotated_coords(rng, height, width)
  period = rng.uniform(4, max(6.0, 0.3 * min(height, width)))
  colours = _palette(rng, int(rng.integers(2, 5)))
  if rng.random() < 0.5:
    # Hard-edged bands cycling through the palette.
    index = np.floor(u / period).astype(np.int64) % len(colours)
    return colours[index]
  # Soft sinusoidal stripes between two colours.
  t = 0.5 + 0.5 * np.sin(2 * np.pi * u / period + rng.uniform(0, 2 * np.pi))
  return colours[0] * t[..., None] + colours[1] * (1 - t[..., None])


def _checkers(rng, height, width):
  u, v = _rotated_coords(rng, height, width)
  size = rng.uniform(4, max(6.0, 0.25 * min(height, width)))
  aspect = rng.uniform(0.6, 1.6)
  parity = (np.floor(u / size) + np.floor(v / (size * aspect))).astype(np.int64) % 2
  colours = _palette(rng, 2)
  return colours[parity]


def _smooth_noise(rng, height, width, cells):
  """Value noise: random values on a coarse grid, bicubically upsampled."""
  coarse = rng.random((cells + 3, int(cells * width / height) + 3)).astype(np.float32)
  big = cv2.resize(coarse, (width + 2 * width // cells, height + 2 * height // cells),
                   interpolation=cv2.INTER_CUBIC)
  oy = int(rng.integers(0, big.shape[0] - height + 1))
  ox = int(rng.integers(0, big.shape[1] - width + 1))
  return big[oy:oy + height, ox:ox + width]


def _blobs(rng, height, width):
  field = np.zeros((height, width), np.float32)
  amplitude = 1.0
  # Two or three octaves of value noise: large blobs with some detail.
  for octave in range(int(rng.integers(2, 4))):
    cells = int(rng.integers(2, 6)) * (2**octave)
    field += amplitude * _smooth_noise(rng, height, width, cells)
    amplitude *= 0.5
  field = (field - field.min()) / max(float(np.ptp(field)), 1e-6)
  colours = _palette(rng, int(rng.integers(2, 4)))
  # Piecewise-linear colour map through the palette.
  pos = field * (len(colours) - 1)
  lo = np.clip(np.floor(pos).astype(np.int64), 0, len(colours) - 2)
  t = (pos - lo)[..., None]
  return colours[lo] * (1 - t) + colours[lo + 1] * t


def _gradient(rng, height, width):
  x, y = _grid(height, width)
  a, b = _palette(rng, 2)
  if rng.random() < 0.5:
    u, _ = _rotated_coords(rng, height, width)
    t = (u - u.min()) / max(float(np.ptp(u)), 1e-6)
  else:
    cx, cy = rng.uniform(0, width), rng.uniform(0, height)
    r = np.hypot(x - cx, y - cy)
    t = np.clip(r / rng.uniform(0.3, 1.2) / max(height, width), 0, 1)
  return a * (1 - t[..., None]) + b * t[..., None]


def _indoor(rng, height, width):
  """Wall, floor, corners, and framed rectangles (doors, windows, shelves)."""
  wall = random_colour(rng, saturation=rng.uniform(0.0, 0.35))
  image = np.empty((height, width, 3), np.float32)
  image[:] = wall
  # Floor band with a skirting line.
  if rng.random() < 0.6:
    floor_y = int(rng.uniform(0.6, 0.95) * height)
    image[floor_y:] = random_colour(rng, saturation=rng.uniform(0.0, 0.5))
    cv2.line(image, (0, floor_y), (width - 1, floor_y),
             random_colour(rng).tolist(), int(rng.integers(1, 4)))
  # Room corners: vertical shading steps.
  for _ in range(int(rng.integers(0, 3))):
    x0 = int(rng.integers(0, width))
    image[:, x0:] *= rng.uniform(0.75, 1.15)
  for _ in range(int(rng.integers(2, 9))):
    w = int(rng.uniform(0.08, 0.45) * width)
    h = int(rng.uniform(0.1, 0.7) * height)
    x0 = int(rng.integers(-w // 3, width - w // 2))
    y0 = int(rng.integers(-h // 3, height - h // 2))
    fill = random_colour(rng)
    cv2.rectangle(image, (x0, y0), (x0 + w, y0 + h), fill.tolist(), -1)
    frame = (fill * rng.uniform(0.3, 0.8)).tolist()
    cv2.rectangle(image, (x0, y0), (x0 + w, y0 + h), frame, int(rng.integers(1, 5)))
    style = rng.random()
    if style < 0.35:
      # Window panes.
      for k in range(1, int(rng.integers(2, 4))):
        xs = x0 + k * w // 3
        cv2.line(image, (xs, y0), (xs, y0 + h), frame, 2)
      cv2.line(image, (x0, y0 + h // 2), (x0 + w, y0 + h // 2), frame, 2)
    elif style < 0.6:
      # Shelves with "books".
      for k in range(1, int(rng.integers(2, 5))):
        ys = y0 + k * h // 4
        cv2.line(image, (x0, ys), (x0 + w, ys), frame, 2)
        bx = x0 + 2
        while bx < x0 + w - 3:
          bw = int(rng.integers(2, 7))
          bh = int(rng.uniform(0.4, 0.95) * h / 4)
          cv2.rectangle(image, (bx, ys - bh), (bx + bw, ys - 1), random_colour(rng).tolist(), -1)
          bx += bw + int(rng.integers(0, 3))
    elif style < 0.75:
      # Door handle.
      cv2.circle(image, (x0 + int(0.85 * w), y0 + h // 2), max(1, w // 20), frame, -1)
  return image


def _clutter(rng, height, width):
  image = np.empty((height, width, 3), np.float32)
  image[:] = random_colour(rng)
  for _ in range(int(rng.integers(5, 30))):
    colour = random_colour(rng).tolist()
    kind = rng.integers(0, 3)
    cx, cy = int(rng.integers(0, width)), int(rng.integers(0, height))
    size = int(rng.uniform(0.03, 0.25) * min(height, width)) + 1
    if kind == 0:
      cv2.circle(image, (cx, cy), size, colour, -1 if rng.random() < 0.7 else 2, cv2.LINE_AA)
    elif kind == 1:
      points = rng.normal(0, size, (int(rng.integers(3, 7)), 2)) + (cx, cy)
      cv2.fillPoly(image, [points.astype(np.int32)], colour, cv2.LINE_AA)
    else:
      end = (cx + int(rng.normal(0, 3 * size)), cy + int(rng.normal(0, 3 * size)))
      cv2.line(image, (cx, cy), end, colour, int(rng.integers(1, 6)), cv2.LINE_AA)
  return image


_MAKERS = {
    'stripes': _stripes, 'checkers': _checkers, 'blobs': _blobs, 'gradient': _gradient,
    'indoor': _indoor, 'clutter': _clutter
}
# Indoor scenes come up most often: the thesis pool is "random pattern and
# indoor architecture" images (ch. 3.3.2).
_WEIGHTS = np.array([0.15, 0.12, 0.18, 0.1, 0.3, 0.15])


def make_background(rng: np.random.Generator, height: int, width: int,
                    kind: str | None = None) -> np.ndarray:
  """One procedural background texture.

  Args:
    rng: numpy Generator; the image is a pure function of its state.
    height, width: image size in pixels.
    kind: one of `KINDS`, or None for a random kind (30 % of random images
      blend two kinds).

  Returns:
    uint8 [height, width, 3] RGB.
  """
  if kind is None:
    kinds = [KINDS[rng.choice(len(KINDS), p=_WEIGHTS / _WEIGHTS.sum())]]
    if rng.random() < 0.3:
      kinds.append(KINDS[rng.choice(len(KINDS), p=_WEIGHTS / _WEIGHTS.sum())])
  elif kind in _MAKERS:
    kinds = [kind]
  else:
    raise ValueError(f'unknown background kind {kind!r}; expected one of {KINDS}')
  image = _MAKERS[kinds[0]](rng, height, width)
  if len(kinds) == 2:
    alpha = rng.uniform(0.25, 0.6)
    image = (1 - alpha) * image + alpha * _MAKERS[kinds[1]](rng, height, width)
  # Camera-like finish: slight blur and sensor noise so that edges are not
  # perfectly crisp synthetic steps.
  sigma = rng.uniform(0.0, 1.2)
  if sigma > 0.3:
    image = cv2.GaussianBlur(image.astype(np.float32), (0, 0), sigma)
  image = image + rng.normal(0, rng.uniform(0.5, 4.0), image.shape)
  return np.clip(image + 0.5, 0, 255).astype(np.uint8)


def background_pool(seed: int, n: int, height: int, width: int) -> np.ndarray:
  """A deterministic pool of `n` backgrounds for background substitution.

  Image i depends only on (seed, i), so a pool of n images is a prefix of a
  pool of m > n images with the same seed.

  Args:
    seed: non-negative integer.
    n: number of images.
    height, width: image size (the model input size, e.g. 224 in the thesis).

  Returns:
    uint8 [n, height, width, 3].
  """
  pool = np.empty((n, height, width, 3), np.uint8)
  for i in range(n):
    # A stream distinct from the scene generator's (which uses other keys).
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xBAC6, i]))
    pool[i] = make_background(rng, height, width)
  return pool
