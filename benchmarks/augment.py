"""Throughput of the jitted training augmentation vs a per-image NumPy/OpenCV loop.

``augment_batch`` is timed with both execution strategies: ``per_image_loop``
True (lax.map; only the chosen branch runs; the default on CPU) and False
(vmap; every branch for every image; the default on accelerators). Both
sides run the same pipeline (SPEC 3, thesis ch. 3.3.2) on the same batch:
background substitution from a pool (p = config.p_background, dilated depth
mask), one of histogram equalization / Gaussian noise / salt-and-pepper / none,
then the Keras-style random affine (rotation, shift, shear, zoom, flip; one
resample) and channel shift. The reference is what one would write without
JAX: a Python loop over images with cv2.equalizeHist, cv2.dilate and
cv2.warpAffine. Optionally (--keras) also Keras' ImageDataGenerator, which the
thesis used, for the geometric part alone.

Usage::

    PYTHONPATH=. python benchmarks/augment.py --batch 100 --sizes 64 224 [--keras] [--json PATH]

``--json PATH`` also writes the table (``benchmarks/table.py``): per size,
each strategy's images/s against the NumPy/OpenCV loop's (Keras' figure,
geometric part only, is in the details).
"""

from __future__ import annotations

import argparse
import math
import time

import cv2
import jax
import numpy as np

from gesture_jax.data import augment as A

import table


def make_batch(rng, n, size, pool=16):
  """Random crops with a hand-shaped near region, its depth and a background pool."""
  images = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
  depth = np.full((n, size, size), 3.0, np.float32)
  yy, xx = np.mgrid[0:size, 0:size]
  hand = ((yy - size / 2) / (0.35 * size))**2 + ((xx - size / 2) / (0.2 * size))**2 <= 1
  depth[:, hand] = 1.5
  depth[:, :2, :2] = 0.0  # a few invalid pixels
  wrist = np.full((n,), 1.5, np.float32)
  backgrounds = rng.integers(0, 256, (pool, size + 32, size + 32, 3), dtype=np.uint8)
  return images, depth, wrist, backgrounds


def keras_matrix(h, w, theta, tx, ty, shear, zx, zy, flip_h, flip_v):
  """NumPy float64 twin of ``image_ops.affine_matrix`` (output -> input, (x, y))."""
  t, s = math.radians(theta), math.radians(shear)
  rot = np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])
  shift = np.array([[1, 0, tx], [0, 1, ty], [0, 0, 1]], float)
  shear_m = np.array([[1, -math.sin(s), 0], [0, math.cos(s), 0], [0, 0, 1]])
  zoom = np.diag([zx, zy, 1.0])
  cx, cy = (w - 1) / 2, (h - 1) / 2
  centre = np.array([[1, 0, cx], [0, 1, cy], [0, 0, 1]], float)
  uncentre = np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1]], float)
  flip = np.array([[-1 if flip_h else 1, 0, w - 1 if flip_h else 0],
                   [0, -1 if flip_v else 1, h - 1 if flip_v else 0], [0, 0, 1]], float)
  return centre @ rot @ shift @ shear_m @ zoom @ uncentre @ flip


def numpy_augment(rng, images, depth, wrist, backgrounds, config):
  """Straightforward per-image NumPy/OpenCV version of ``augment_batch``."""
  n, h, w, _ = images.shape
  out = np.empty(images.shape, np.float32)
  kernel = np.ones((2 * config.mask_dilation_px + 1,) * 2, np.uint8)
  zlo, zhi = config.zoom_bounds
  for i in range(n):
    img = images[i]
    if rng.random() < config.p_background:
      b = rng.integers(len(backgrounds))
      top = rng.integers(backgrounds.shape[1] - h + 1)
      left = rng.integers(backgrounds.shape[2] - w + 1)
      bg = backgrounds[b, top:top + h, left:left + w]
      if config.background_flip and rng.random() < 0.5:
        bg = bg[:, ::-1]
      d = depth[i]
      mask = np.isfinite(d) & (d > 0) & (np.abs(d - wrist[i]) <= config.mask_tolerance * wrist[i])
      mask = cv2.dilate(mask.astype(np.uint8), kernel) > 0
      img = np.where(mask[..., None], img, bg)
    op = rng.choice(4, p=config.preprocess_probs)
    if op == 0:
      x = np.stack([cv2.equalizeHist(np.ascontiguousarray(img[..., c])) for c in range(3)], -1)
      x = x.astype(np.float32)
    elif op == 1:
      x = np.clip(img + config.noise_sigma * rng.standard_normal(img.shape, np.float32), 0, 255)
    elif op == 2:
      u = rng.random((h, w, 1))
      half = config.salt_pepper_amount / 2
      x = np.where(u < half, 255.0, np.where(u < 2 * half, 0.0, img)).astype(np.float32)
    else:
      x = img.astype(np.float32)
    m = keras_matrix(
        h,
        w,
        rng.uniform(-config.rotation_range, config.rotation_range),
        rng.uniform(-config.width_shift_range, config.width_shift_range) * w,
        rng.uniform(-config.height_shift_range, config.height_shift_range) * h,
        rng.uniform(-config.shear_range, config.shear_range),
        rng.uniform(zlo, zhi),
        rng.uniform(zlo, zhi),
        config.horizontal_flip and rng.random() < 0.5,
        config.vertical_flip and rng.random() < 0.5,
    )
    border = cv2.BORDER_REPLICATE if config.fill_mode == "nearest" else cv2.BORDER_CONSTANT
    x = cv2.warpAffine(x, m[:2], (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                       borderMode=border, borderValue=(config.cval,) * 4)
    c = rng.uniform(-config.channel_shift_range, config.channel_shift_range)
    out[i] = np.clip(x + c, x.min(), x.max())
  return out


def keras_geometric(gen, images):
  return np.stack([gen.random_transform(img.astype(np.float32)) for img in images])


def timeit(fn, repeats):
  fn()  # warm-up (and compile)
  best = math.inf
  for _ in range(repeats):
    start = time.perf_counter()
    fn()
    best = min(best, time.perf_counter() - start)
  return best


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch", type=int, default=100)
  parser.add_argument("--sizes", type=int, nargs="+", default=[64, 224])
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--keras", action="store_true",
                      help="also time Keras ImageDataGenerator (geometric part)")
  parser.add_argument("--json", default="", help="also write the table (and details) here")
  args = parser.parse_args()

  config = A.AugmentConfig()
  rng = np.random.default_rng(0)
  gen = None
  if args.keras:
    import os

    os.environ.setdefault("KERAS_BACKEND", "jax")
    from keras.src.legacy.preprocessing.image import ImageDataGenerator

    gen = ImageDataGenerator(rotation_range=config.rotation_range,
                             width_shift_range=config.width_shift_range,
                             height_shift_range=config.height_shift_range,
                             shear_range=config.shear_range, zoom_range=config.zoom_range,
                             channel_shift_range=config.channel_shift_range,
                             horizontal_flip=config.horizontal_flip, fill_mode=config.fill_mode)

  device = jax.devices()[0]
  print(
      f"device: {device.device_kind} ({jax.default_backend()}), batch {args.batch}, best of {args.repeats}"
  )
  header = (f"{'size':>5} {'jax loop img/s':>15} {'jax vmap img/s':>15} {'numpy+cv2 img/s':>16}"
            f" {'loop/np':>8} {'vmap/np':>8}")
  if gen is not None:
    header += f" {'keras(geom) img/s':>18}"
  print(header)
  machine = table.machine()
  rows, measured = [], []
  for size in args.sizes:
    images, depth, wrist, backgrounds = make_batch(rng, args.batch, size)
    dev = [jax.device_put(a) for a in (images, depth, wrist, backgrounds)]
    key = jax.random.key(0)

    def run_jax(loop):
      return lambda: A.augment_batch(key, *dev, config, per_image_loop=loop).block_until_ready()

    t_loop = timeit(run_jax(True), args.repeats)
    t_vmap = timeit(run_jax(False), args.repeats)
    t_np = timeit(lambda: numpy_augment(rng, images, depth, wrist, backgrounds, config),
                  args.repeats)
    line = (
        f"{size:>5} {args.batch / t_loop:>15.1f} {args.batch / t_vmap:>15.1f} {args.batch / t_np:>16.1f}"
        f" {t_np / t_loop:>8.2f} {t_np / t_vmap:>8.2f}")
    if gen is not None:
      t_k = timeit(lambda: keras_geometric(gen, images), max(1, args.repeats - 2))
      line += f" {args.batch / t_k:>18.1f}"
    print(line)
    for strategy, t_jax in (("per_image_loop=True (lax.map)", t_loop),
                            ("per_image_loop=False (vmap)", t_vmap)):
      rows.append(
          table.row(f"augment_batch, {strategy}, batch {args.batch}, {size}x{size} uint8 images",
                    f"{args.batch / t_jax:.1f} img/s",
                    f"NumPy/OpenCV per-image loop {args.batch / t_np:.1f} img/s",
                    f"{t_np / t_jax:.2f}x", machine))
    measured.append({
        "size": size, "jax_loop_s": t_loop, "jax_vmap_s": t_vmap, "numpy_cv2_s": t_np,
        "keras_geometric_s": t_k if gen is not None else None
    })
  if args.json:
    details = {
        "args": vars(args), "device": f"{device.device_kind} ({jax.default_backend()})",
        "best_seconds_per_batch": measured
    }
    table.write_json(args.json, rows, details)


if __name__ == "__main__":
  main()
