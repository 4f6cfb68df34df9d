"""Drawing surfaces and camera effects shared by the synthetic renderers.

Both renderers paint a scene far to near with the same primitives
(polygon, disc, ellipse, capsule) in sub-pixel cv2 fixed point (`SHIFT`
fractional bits). A primitive carries a colour, a depth and a part label, so
one pass yields the colour image, the depth image and a part-label image:

- `Canvas` draws all three images directly (still frames: `render_static`).
- `IndexCanvas` draws the colour image and an image of primitive indices;
  lookup tables turn it into depth and part labels (videos: `render_body`,
  where two extra full draws per primitive would cost more than the rest).

The rest are the scene's surroundings and the sensor: the subject's room
texture (`room_background`, `crop_room`), a tilted wall (`tilted_wall`), and
lighting, gamma, blur, noise and Kinect-like depth holes.

    >>> canvas = Canvas(rgb, depth_mm, labels)
    >>> canvas.capsule((10.0, 20.0), (30.5, 40.0), 3.0, 2.0, (200, 150, 120), 1.5, part=4)
    >>> rgb = camera_effects(rng, canvas.rgb)
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from gesture_jax.data import backgrounds

SHIFT = 4  # cv2 fractional bits: sub-pixel geometry
ONE = 1 << SHIFT  # 1 pixel in fixed point
MM_PER_M = 1000.0  # metres -> the depth unit of the .bin files (opensign_io.DEPTH_UNIT)


def fix(point) -> tuple[int, int]:
  """A 2D point in cv2 fixed point (`SHIFT` fractional bits)."""
  return int(round(float(point[0]) * ONE)), int(round(float(point[1]) * ONE))


def project(points, focal_px: float, cx: float, cy: float) -> np.ndarray:
  """Pinhole projection of camera-frame points.

  Args:
    points: [..., 3] (x right, y down, z forward), metres.
    focal_px: focal length in pixels; cx, cy: principal point.

  Returns:
    float64 [..., 2] pixels.
  """
  points = np.asarray(points, np.float64)
  return np.stack([
      focal_px * points[..., 0] / points[..., 2] + cx,
      focal_px * points[..., 1] / points[..., 2] + cy
  ], axis=-1)


class Canvas:
  """The three images of a still frame being drawn; mutated in place while drawing.

  Every primitive goes to the colour image (anti-aliased), the depth image
  (its depth in mm) and the part-label image (hard edges, same geometry).

  Attributes:
    rgb: uint8 [H, W, 3]; depth: float32 [H, W] mm; labels: uint8 [H, W].
  """

  def __init__(self, rgb: np.ndarray, depth: np.ndarray, labels: np.ndarray):
    self.rgb, self.depth, self.labels = rgb, depth, labels

  def _values(self, colour, depth_m, part):
    return ((float(colour[0]), float(colour[1]), float(colour[2])), (float(depth_m * MM_PER_M),),
            (int(part),))

  def polygon(self, points, colour, depth_m, part):
    pts = np.round(np.asarray(points, np.float64) * ONE).astype(np.int32)
    c, z, p = self._values(colour, depth_m, part)
    cv2.fillPoly(self.rgb, [pts], c, cv2.LINE_AA, SHIFT)
    cv2.fillPoly(self.depth, [pts], z, cv2.LINE_8, SHIFT)
    cv2.fillPoly(self.labels, [pts], p, cv2.LINE_8, SHIFT)

  def _disc(self, centre, radius, c, z, p):
    centre = fix(centre)
    r = max(int(round(radius * ONE)), 1)
    cv2.circle(self.rgb, centre, r, c, -1, cv2.LINE_AA, SHIFT)
    cv2.circle(self.depth, centre, r, z, -1, cv2.LINE_8, SHIFT)
    cv2.circle(self.labels, centre, r, p, -1, cv2.LINE_8, SHIFT)

  def disc(self, centre, radius, colour, depth_m, part):
    self._disc(centre, radius, *self._values(colour, depth_m, part))

  def ellipse(self, centre, axes, angle_deg, colour, depth_m, part):
    centre = fix(centre)
    axes = tuple(max(v, 1) for v in fix(axes))
    c, z, p = self._values(colour, depth_m, part)
    for image, value, line in ((self.rgb, c, cv2.LINE_AA), (self.depth, z, cv2.LINE_8),
                               (self.labels, p, cv2.LINE_8)):
      cv2.ellipse(image, centre, axes, float(angle_deg), 0.0, 360.0, value, -1, line, SHIFT)

  def capsule(self, p0, p1, r0, r1, colour, depth_m, part):
    """A tapered stick with round ends (a finger segment, a limb)."""
    c, z, p = self._values(colour, depth_m, part)
    x0, y0, x1, y1 = float(p0[0]), float(p0[1]), float(p1[0]), float(p1[1])
    dx, dy = x1 - x0, y1 - y0
    n = (dx * dx + dy * dy)**0.5
    if n > 1e-3:
      nx, ny = -dy / n, dx / n
      quad = np.array([[x0 + r0 * nx, y0 + r0 * ny], [x1 + r1 * nx, y1 + r1 * ny],
                       [x1 - r1 * nx, y1 - r1 * ny], [x0 - r0 * nx, y0 - r0 * ny]])
      pts = np.round(quad * ONE).astype(np.int32)
      cv2.fillConvexPoly(self.rgb, pts, c, cv2.LINE_AA, SHIFT)
      cv2.fillConvexPoly(self.depth, pts, z, cv2.LINE_8, SHIFT)
      cv2.fillConvexPoly(self.labels, pts, p, cv2.LINE_8, SHIFT)
    self._disc((x0, y0), r0, c, z, p)
    self._disc((x1, y1), r1, c, z, p)


class IndexCanvas:
  """Draws the colour image (anti-aliased) and an image of primitive indices.

  Each primitive gets the next index (1..255) with its depth (metres) and
  part, so one extra cheap draw gives the depth image and the part labels
  (lookup tables on `index`) instead of two more. Index 0 is "nothing
  drawn", part 0. Same drawing interface as `Canvas`, so
  `hand_model.draw_hand` draws into either. Capsules are thick round-capped
  lines (the mean of the two radii).

  Attributes:
    rgb: uint8 [H, W, 3]; index: uint8 [H, W]; depth_m, parts: per index.
  """

  def __init__(self, rgb: np.ndarray, colour_map: Callable):
    """`colour_map(colour) -> (r, g, b)` maps scene colours to the image (lighting)."""
    self.rgb = rgb
    self.index = np.zeros(rgb.shape[:2], np.uint8)
    self.depth_m = [0.0]
    self.parts = [0]
    self._colour_map = colour_map

  def reset(self, background: np.ndarray) -> None:
    np.copyto(self.rgb, background)
    self.index[:] = 0
    self.depth_m = [0.0]
    self.parts = [0]

  def _add(self, colour, depth_m, part):
    k = len(self.parts)
    if k > 255:  # out of indices: reuse the last (never happens in practice)
      k = 255
      self.depth_m[k], self.parts[k] = float(depth_m), int(part)
    else:
      self.depth_m.append(float(depth_m))
      self.parts.append(int(part))
    return self._colour_map(colour), k

  def polygon(self, points, colour, depth_m, part):
    c, k = self._add(colour, depth_m, part)
    pts = np.round(np.asarray(points, np.float64) * ONE).astype(np.int32)
    cv2.fillPoly(self.rgb, [pts], c, cv2.LINE_AA, SHIFT)
    cv2.fillPoly(self.index, [pts], k, cv2.LINE_8, SHIFT)

  def disc(self, centre, radius, colour, depth_m, part):
    c, k = self._add(colour, depth_m, part)
    centre = fix(centre)
    r = max(int(round(radius * ONE)), 1)
    cv2.circle(self.rgb, centre, r, c, -1, cv2.LINE_AA, SHIFT)
    cv2.circle(self.index, centre, r, k, -1, cv2.LINE_8, SHIFT)

  def ellipse(self, centre, axes, angle_deg, colour, depth_m, part):
    c, k = self._add(colour, depth_m, part)
    centre = fix(centre)
    axes = tuple(max(v, 1) for v in fix(axes))
    cv2.ellipse(self.rgb, centre, axes, float(angle_deg), 0.0, 360.0, c, -1, cv2.LINE_AA, SHIFT)
    cv2.ellipse(self.index, centre, axes, float(angle_deg), 0.0, 360.0, k, -1, cv2.LINE_8, SHIFT)

  def capsule(self, p0, p1, r0, r1, colour, depth_m, part):
    # The hot path (a hand is ~40 capsules): no numpy calls here.
    c, k = self._add(colour, depth_m, part)
    a = (round(float(p0[0]) * ONE), round(float(p0[1]) * ONE))
    b = (round(float(p1[0]) * ONE), round(float(p1[1]) * ONE))
    thickness = max(round(r0 + r1), 1)
    cv2.line(self.rgb, a, b, c, thickness, cv2.LINE_AA, SHIFT)
    cv2.line(self.index, a, b, k, thickness, cv2.LINE_8, SHIFT)


# ------------------------------------------------------------------ the room --


def room_background(subject: dict, height: int, width: int) -> np.ndarray:
  """The subject's recording room: a texture larger than the frame.

  Frames crop it at a random offset (`crop_room`: the person and camera move
  a little).

  Args:
    subject: a subject dict with 'room_seed' (`subjects`).
    height, width: the frame size.

  Returns:
    uint8 [height + 2 * (height // 8), width + 2 * (width // 8), 3].
  """
  rng = np.random.default_rng(subject['room_seed'])
  return backgrounds.make_background(rng, height + 2 * (height // 8), width + 2 * (width // 8))


def crop_room(rng: np.random.Generator, room: np.ndarray, height: int, width: int) -> np.ndarray:
  """A random [height, width, 3] window of `room` (a contiguous copy)."""
  oy = int(rng.integers(0, room.shape[0] - height + 1))
  ox = int(rng.integers(0, room.shape[1] - width + 1))
  return np.ascontiguousarray(room[oy:oy + height, ox:ox + width])


def tilted_wall(depth_m, tilt_m, height: int, width: int) -> np.ndarray:
  """Depth (metres) of a wall plane: `depth_m` at the centre, `tilt_m` (x, y) across the frame.

  Returns:
    [height, width] metres (float64 for a float64 `depth_m`).
  """
  ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
  tilt_x, tilt_y = tilt_m
  return (depth_m + tilt_x * (xs - width / 2.0) / width + tilt_y * (ys - height / 2.0) / height)


# ------------------------------------------------------------ camera effects --


def random_direction(rng: np.random.Generator) -> np.ndarray:
  """A random unit 2D vector (the direction light falls off across the frame)."""
  direction = rng.normal(0, 1, 2)
  direction /= max(np.hypot(*direction), 1e-9)
  return direction


def gamma_lut(gamma: float) -> np.ndarray:
  """uint8 [256] lookup table of a gamma curve (for `cv2.LUT`)."""
  return np.clip(255.0 * (np.arange(256) / 255.0)**gamma + 0.5, 0, 255).astype(np.uint8)


def sensor_noise(rng: np.random.Generator, k: int, shape) -> np.ndarray:
  """int16 sensor noise in [-2k, 2k]: the sum of two uniform integers.

  Close enough to Gaussian (sigma ~0.8 k + 0.4) and several times cheaper
  to draw.
  """
  return (rng.integers(0, 2 * k + 1, shape, dtype=np.int16) +
          rng.integers(0, 2 * k + 1, shape, dtype=np.int16) - 2 * k)


def camera_effects(rng: np.random.Generator, rgb: np.ndarray) -> np.ndarray:
  """Lighting, colour cast, gamma, blur and sensor noise of a still frame.

  Args:
    rng: numpy Generator.
    rgb: uint8 [H, W, 3], the clean render.

  Returns:
    uint8 [H, W, 3].
  """
  height, width = rgb.shape[:2]
  gain = (rng.uniform(0.7, 1.25) * rng.uniform(0.9, 1.1, 3)).astype(np.float32)
  # Light falling off across the frame from a random direction.
  direction = random_direction(rng)
  ramp = (np.linspace(-0.5, 0.5, width, dtype=np.float32)[None, :] * direction[0] +
          np.linspace(-0.5, 0.5, height, dtype=np.float32)[:, None] * direction[1])
  light = (1.0 + rng.uniform(0.0, 0.35) * ramp).astype(np.float32)
  image = cv2.multiply(rgb, light[..., None] * gain, dtype=cv2.CV_8U)
  image = cv2.LUT(image, gamma_lut(rng.uniform(0.8, 1.25)))
  if rng.random() < 0.6:
    image = cv2.GaussianBlur(image, (0, 0), rng.uniform(0.3, 1.1))
  elif rng.random() < 0.4:
    # Motion blur along a random direction.
    size = int(rng.integers(3, 6))
    kernel = np.zeros((size, size), np.float32)
    angle = rng.uniform(0, np.pi)
    h = size // 2
    cv2.line(kernel, (int(round(h - np.cos(angle) * h)), int(round(h - np.sin(angle) * h))),
             (int(round(h + np.cos(angle) * h)), int(round(h + np.sin(angle) * h))), 1.0)
    image = cv2.filter2D(image, -1, kernel / kernel.sum())
  # Sensor noise, sigma 1.2-3.7 levels.
  noise = sensor_noise(rng, int(rng.integers(1, 5)), image.shape)
  return np.clip(image.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def kinect_depth(rng: np.random.Generator, depth_mm: np.ndarray, labels: np.ndarray) -> np.ndarray:
  """Kinect V2-like noise and holes on a clean depth image.

  Args:
    rng: numpy Generator.
    depth_mm: float32 [H, W] clean depth, mm.
    labels: uint8 [H, W] part labels (holes gather at their edges).

  Returns:
    float32 [H, W] mm; holes read 0 or inf.
  """
  shape = depth_mm.shape
  z = depth_mm * np.float32(1.0 / MM_PER_M)
  # Time-of-flight noise grows with distance (~1.5 mm + 1.5 mm / m^2).
  out = depth_mm + rng.standard_normal(shape, dtype=np.float32) * (1.5 + 1.5 * z * z)
  rate = rng.uniform(0.002, 0.012)
  u = rng.random(shape, dtype=np.float32)
  # Flying pixels at depth edges: a quarter of the boundary pixels have no depth.
  edges = cv2.morphologyEx(labels, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
  invalid = (u < rate) | (edges & (u > 0.75))
  # Holes read 0 or, less often, inf (both occur in registered Kinect depth).
  as_inf = rng.random(shape, dtype=np.float32) < 0.3
  out[invalid & ~as_inf] = 0.0
  out[invalid & as_inf] = np.inf
  return out
