"""Throughput of skeleton filtering + 129-feature extraction: jitted vs per-frame NumPy.

Both sides run the same computation on BODY_25 videos with random dropouts:
the skeleton filter of ch. 4.3.1 (K = 7, sigma 1, rules a-c of Fig. 4.2),
scale normalization by a (given) neck depth, and the 129-component dynamic
augmented pose (SPEC 4). The JAX side is ``filtering.filter_sequence`` +
``focus.normalize_scale`` + ``features.dynamic_129``, jitted, on a batch of
videos. The reference is what one would write without JAX: a Python loop over
frames that applies the rules joint by joint to a window list, then computes
each feature with ``math`` and ``np.linalg.eigh`` (an independent line fit).
It runs on fewer videos and is extrapolated per frame.

The reference functions (``reference_*``) double as the test oracle of
tests/pose/test_filtering.py and tests/pose/test_features.py.

``--mixed-lengths N`` times instead the filtering of N videos of 40-80 frames
(a split of the synthetic world), from a cold start as a data reader meets
them: ``filtering.filter_padded`` once on the videos padded to one length
bucket, against the baseline of one ``filter_sequence`` call per distinct
length (one compiled program each; ``data.frame_tables`` did this before).

Usage::

    PYTHONPATH=. python benchmarks/pose_features.py [--videos 256 --frames 40 --ref-videos 4]
    PYTHONPATH=. python benchmarks/pose_features.py --mixed-lengths 96

``--json PATH`` also writes the printed ratio as a table (``benchmarks/table.py``).
"""

from __future__ import annotations

import argparse
import itertools
import math
import time

import numpy as np

# ---------------------------------------------------------------------------
# NumPy reference (straightforward, per frame)
# ---------------------------------------------------------------------------

_UPPER = ('Nose', 'Neck', 'RSh', 'REl', 'RWr', 'LSh', 'LEl', 'LWr')
REF_LINKS_97 = [(1, 0), (1, 2), (2, 3), (3, 4), (1, 5), (5, 6), (6, 7)]
REF_TRIPLETS_97 = [(0, 1, 2), (0, 1, 5), (1, 2, 3), (2, 3, 4), (1, 5, 6), (5, 6, 7)]
REF_HAND_JOINTS = {'right': [0, 1, 2, 3, 4, 5], 'left': [0, 1, 5, 6, 7, 2]}
REF_LINKS_54 = [(1, 0), (1, 2), (2, 3), (3, 4), (1, 5)]
REF_TRIPLETS_54 = [(0, 1, 2), (0, 1, 5), (1, 2, 3), (2, 3, 4)]


def _ref_present(value):
  """One joint [C]: missing if (0, 0), non-finite, or negative confidence."""
  if not all(math.isfinite(float(v)) for v in value):
    return False
  if value[0] == 0 and value[1] == 0:
    return False
  return not (len(value) >= 3 and value[2] < 0)


def reference_filter_sequence(x, window=7, sigma=1.0):
  """Streaming filter applied frame by frame, joint by joint, then flushed.

  x: [T, J, C] -> [T, J, C]; out[t] is the smoothed centre emitted after
  frame t + (K-1)/2, the last (K-1)/2 frames by replicating the last entry.
  """
  x = np.asarray(x, np.float64)
  t_len, n_joints, channels = x.shape
  half = (window - 1) // 2
  offsets = np.arange(window) - half
  weights = np.exp(-0.5 * (offsets / sigma)**2)
  weights /= weights.sum()
  zero = np.zeros(channels)
  windows = [[zero.copy() for _ in range(window)] for _ in range(n_joints)]
  counters = [0] * n_joints
  emitted = []

  def centre():
    return np.array([sum(w * v for w, v in zip(weights, windows[j])) for j in range(n_joints)])

  for t in range(t_len):
    for j in range(n_joints):
      win = windows[j]
      value = x[t, j]
      present = _ref_present(value)
      previous_present = bool(win[-1][0] != 0 or win[-1][1] != 0)
      if present:
        if not previous_present:  # rule (c)
          windows[j] = [value.copy() for _ in range(window)]
        else:
          windows[j] = win[1:] + [value.copy()]
        counters[j] = 0
      elif previous_present and counters[j] < window:  # rule (a)
        windows[j] = win[1:] + [win[-1].copy()]
        counters[j] += 1
      elif previous_present:  # rule (b)
        windows[j] = [zero.copy() for _ in range(window)]
        counters[j] = 0
      else:  # missing after missing
        windows[j] = win[1:] + [zero.copy()]
        counters[j] = 0
    emitted.append(centre())
  for _ in range(half):  # flush: replicate the last entry
    for j in range(n_joints):
      windows[j] = windows[j][1:] + [windows[j][-1].copy()]
    emitted.append(centre())
  return np.array(emitted[half:]).reshape(t_len, n_joints, channels)


def _angle_between(u, v):
  cross = u[0] * v[1] - u[1] * v[0]
  return math.atan2(abs(cross), float(np.dot(u, v)))


def _reference_augmented(points, ok, links, triplets):
  n = len(points)
  pairs = list(links) + [
      p for p in itertools.combinations(range(n), 2) if p not in links and p[::-1] not in links
  ]
  vecs, lengths = [], []
  for a, b in pairs:
    if ok[a] and ok[b]:
      d = points[b] - points[a]
      vecs += [d[0], d[1]]
      lengths.append(math.hypot(d[0], d[1]))
    else:
      vecs += [0.0, 0.0]
      lengths.append(0.0)
  tri = []
  for a, b, c in triplets:
    u, v = points[a] - points[b], points[c] - points[b]
    tri.append(_angle_between(u, v) if ok[a] and ok[b] and ok[c] and u.any() and v.any() else 0.0)
  found = np.array([points[i] for i in range(n) if ok[i]])
  direction = None
  if len(found) >= 2:
    centred = found - found.mean(axis=0)
    evals, evecs = np.linalg.eigh(centred.T @ centred)
    if evals[1] - evals[0] > 1e-6 * (evals[0] + evals[1]) and evals[1] > 0:
      direction = evecs[:, 1]
  fit = []
  for a, b in links:
    d = points[b] - points[a]
    if direction is None or not (ok[a] and ok[b]) or not d.any():
      fit.append(0.0)
    else:
      fit.append(
          math.atan2(abs(d[0] * direction[1] - d[1] * direction[0]), abs(float(np.dot(d,
                                                                                      direction)))))
  return np.array(vecs + lengths + tri + fit)


def _ref_points(frame):
  frame = np.asarray(frame, np.float64)[:8]
  ok = [_ref_present(v) for v in frame]
  points = np.array([v[:2] if o else np.zeros(2) for v, o in zip(frame, ok)])
  return points, ok


def reference_upper_body_97(frame):
  """frame [8 or 25, C] -> [97]."""
  points, ok = _ref_points(frame)
  return _reference_augmented(points, ok, REF_LINKS_97, REF_TRIPLETS_97)


def reference_hand_54(frame, side):
  """frame [8 or 25, C] -> [54]."""
  points, ok = _ref_points(frame)
  idx = REF_HAND_JOINTS[side]
  return _reference_augmented(points[idx], [ok[i] for i in idx], REF_LINKS_54, REF_TRIPLETS_54)


def reference_dynamic_129(seq, fps):
  """seq [T, 8 or 25, C] -> [T, 129], frame by frame."""
  t_len = len(seq)
  frames = [_ref_points(f) for f in seq]
  out = []
  for t in range(t_len):

    def get(o):
      return frames[min(max(t + o, 0), t_len - 1)]

    static = reference_upper_body_97(seq[t])
    vel, acc = [], []
    for j in range(8):
      (pn, okn), (pp, okp) = get(1), get(-1)
      (pn2, okn2), (pp2, okp2), (pc, okc) = get(2), get(-2), get(0)
      v = (pn[j] - pp[j]) * fps if okn[j] and okp[j] else np.zeros(2)
      a = (pn2[j] + pp2[j] - 2 * pc[j]) * fps if okn2[j] and okp2[j] and okc[j] else np.zeros(2)
      vel += list(v)
      acc += list(a)
    out.append(np.concatenate([static, vel, acc]))
  return np.array(out).reshape(t_len, 129)


def reference_pipeline(videos, neck_depth, fps, reference_depth, window=7):
  """videos [N, T, 25, 3], neck_depth [N, T] -> [N, T, 129]."""
  out = []
  for video, depth in zip(videos, neck_depth):
    filtered = reference_filter_sequence(video, window)
    scaled = filtered.copy()
    for t in range(len(scaled)):
      for j in range(scaled.shape[1]):
        if _ref_present(scaled[t, j]):
          scaled[t, j, :2] *= depth[t] / reference_depth
        else:
          scaled[t, j] = 0
    out.append(reference_dynamic_129(scaled[:, :8], fps))
  return np.array(out)


# ---------------------------------------------------------------------------
# Data and timing
# ---------------------------------------------------------------------------


def make_videos(rng, n, t_len, joints=25, dropout=0.15, burst=0.02):
  """Random walking poses with independent dropouts and a few long gaps."""
  base = rng.uniform(200, 900, (n, 1, joints, 2))
  walk = np.cumsum(rng.normal(0, 3, (n, t_len, joints, 2)), axis=1)
  xy = base + walk
  conf = rng.uniform(0.2, 1.0, (n, t_len, joints, 1))
  x = np.concatenate([xy, conf], -1).astype(np.float32)
  drop = rng.random((n, t_len, joints)) < dropout
  for v, j in zip(*np.nonzero(rng.random((n, joints)) < burst * t_len / 4)):
    start = rng.integers(t_len)
    drop[v, start:start + rng.integers(5, 15), j] = True
  x[drop] = 0
  return x


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--videos', type=int, default=256)
  parser.add_argument('--frames', type=int, default=40)
  parser.add_argument('--ref-videos', type=int, default=4)
  parser.add_argument('--repeats', type=int, default=5)
  parser.add_argument('--mixed-lengths', type=int, default=0, metavar='N',
                      help='time the filtering of N videos of 40-80 frames instead')
  parser.add_argument('--json', default='', help='also write the table (and details) here')
  args = parser.parse_args()
  # (Imported here: the tests load this file by path, for its reference functions.)
  import table
  if args.mixed_lengths:
    rows, details = mixed_lengths(args.mixed_lengths)
    if args.json:
      table.write_json(args.json, rows, dict(details, args=vars(args)))
    return

  import jax
  from gesture_jax.pose import features, filtering, focus

  fps, reference_depth = 10.0, focus.REFERENCE_NECK_DEPTH_M
  rng = np.random.default_rng(0)
  videos = make_videos(rng, args.videos, args.frames)
  depth = rng.uniform(1.5, 5.0, (args.videos, args.frames)).astype(np.float32)

  @jax.jit
  def pipeline(v, d):
    filtered = filtering.filter_sequence(v, window=7, sigma=1.0)
    scaled = focus.normalize_scale(filtered, d, reference_depth)
    return features.dynamic_129(scaled[..., :8, :], fps)

  frames = args.videos * args.frames
  t0 = time.perf_counter()
  out = pipeline(videos, depth).block_until_ready()
  compile_s = time.perf_counter() - t0
  times = []
  for _ in range(args.repeats):
    t0 = time.perf_counter()
    pipeline(videos, depth).block_until_ready()
    times.append(time.perf_counter() - t0)
  jax_s = min(times)
  jax_fps = frames / jax_s

  n_ref = min(args.ref_videos, args.videos)
  t0 = time.perf_counter()
  ref = reference_pipeline(videos[:n_ref], depth[:n_ref], fps, reference_depth)
  ref_s = time.perf_counter() - t0
  ref_fps = n_ref * args.frames / ref_s
  err = float(np.max(np.abs(np.asarray(out[:n_ref], np.float64) - ref)))

  print(f'devices: {jax.devices()}')
  print(f'input: {args.videos} videos x {args.frames} frames x 25 joints, '
        f'{np.mean(videos[..., 0] == 0):.1%} joints missing; K=7, sigma=1, fps={fps}')
  print(
      f'jax jit (filter + scale + 129 features), batched: {jax_s * 1e3:8.2f} ms / {frames} frames '
      f'= {jax_fps:12,.0f} frames/s  (compile {compile_s:.2f} s, best of {args.repeats})')
  print(
      f'numpy per-frame loop ({n_ref} videos, {n_ref * args.frames} frames):  {ref_s * 1e3:8.2f} ms '
      f'= {ref_fps:12,.0f} frames/s')
  print(f'ratio jax / numpy: {jax_fps / ref_fps:,.0f}x;  goal >= 100,000 frames/s: '
        f'{"met" if jax_fps >= 1e5 else "NOT met"}')
  scale = float(np.max(np.abs(ref)))
  print(f'max |jax - numpy| on the reference videos: {err:.2e} (largest |value| {scale:.2e}; '
        f'relative {err / scale:.1e}: float32 vs float64 rounding)')
  if args.json:
    row = table.row(
        f'skeleton filter + scale + 129 features, jitted, batched ({args.videos} videos x '
        f'{args.frames} frames x 25 joints, best of {args.repeats})', f'{jax_fps:,.0f} frames/s',
        f'NumPy per-frame loop ({n_ref} videos) {ref_fps:,.0f} frames/s',
        f'{jax_fps / ref_fps:,.0f}x', table.machine())
    details = {
        'args': vars(args), 'jax_s': jax_s, 'compile_s': compile_s, 'numpy_s': ref_s,
        'max_abs_difference': err, 'largest_abs_value': scale
    }
    table.write_json(args.json, [row], details)


def mixed_lengths(n: int) -> tuple[list[dict], dict]:
  """Cold-start filtering of n videos of 40-80 frames: one padded call vs one call per length.

  Returns the table's row and the details.
  """
  import jax

  import table
  from gesture_jax import batching
  from gesture_jax.pose import filtering
  rng = np.random.default_rng(1)
  lengths = rng.integers(40, 81, n)
  videos = [make_videos(rng, 1, int(t))[0] for t in lengths]
  t0 = time.perf_counter()
  t_pad = batching.bucket_size(int(lengths.max()))
  stacked = np.stack([batching.pad_to(v, t_pad) for v in videos])
  size = batching.bucket_size(n)
  padded = np.asarray(
      filtering.filter_padded(batching.pad_to(stacked, size),
                              batching.pad_to(lengths, size, dtype=np.int32)))
  padded_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  by_length = {}
  for t in np.unique(lengths):
    group = [i for i in range(n) if lengths[i] == t]
    out = np.asarray(filtering.filter_sequence(np.stack([videos[i] for i in group])))
    by_length.update(zip(group, out))
  grouped_s = time.perf_counter() - t0
  err = max(float(np.abs(padded[i, :t] - by_length[i]).max()) for i, t in enumerate(lengths))
  print(f'devices: {jax.devices()}')
  print(f'{n} videos of 40-80 frames ({len(np.unique(lengths))} distinct lengths), 25 joints, '
        'cold start (compilation included)')
  print(f'filter_padded, one call on [{size}, {t_pad}, 25, 3]: {padded_s:7.2f} s')
  print(f'filter_sequence per distinct length (baseline): {grouped_s:7.2f} s')
  print(f'ratio baseline / padded: {grouped_s / padded_s:.1f}x;  max |difference| {err:.1e}')
  row = table.row(
      f'cold-start filtering (compilation included) of {n} videos of 40-80 frames: '
      f'filter_padded, one call on [{size}, {t_pad}, 25, 3]', f'{padded_s:.2f} s',
      f'filter_sequence per distinct length ({len(np.unique(lengths))} lengths) {grouped_s:.2f} s',
      f'{grouped_s / padded_s:.1f}x faster', table.machine())
  return [row], {'padded_s': padded_s, 'per_length_s': grouped_s, 'max_abs_difference': err}


if __name__ == '__main__':
  main()
