"""Throughput of the dynamic-gesture preparation (videos/s) and the projected time for IsoGD.

    python benchmarks/prepare_throughput.py --quick       # smoke run: 4 tiny videos
    python benchmarks/prepare_throughput.py --videos 24   # IsoGD-sized: 320 x 240, 40-80 frames
    python benchmarks/prepare_throughput.py --json t.json # also write the table

Generates synthetic IsoGD-sized videos (``data.synthetic.upper_body``), then
prepares them in this process (workers = 1) twice: pose only (the baseline)
and with a default-width ``SmallCNN`` (random init: the timing does not
depend on the weights) for the hand embeddings. A warm-up pass over the
same videos compiles every bucket first, so the figures are steady-state.
A third pass times what is left after ``prepare_poses`` (done ahead,
untimed): decoding, crops and the CNN. Prints the CPU model, videos/s of
each, their ratios, a per-stage split of one pass (keypoint reading, video
decoding, filtering + features, CNN), and the projected time for all of
IsoGD (47,933 videos) on this machine with one worker and with
``--workers`` processes (assuming linear scaling). ``--json PATH`` also
writes the two ratios as a table (``benchmarks/table.py``) and the rest as
details.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import tempfile
import time

from gesture_jax import precision

import table

ISOGD_VIDEOS = 47933

cpu_model = precision.cpu_model


def timed_pass(jobs, out, config, models):
  start = time.perf_counter()
  from gesture_jax.data import dynamic_prepare as dp
  dp.prepare(jobs, out, config, models=models, num_shards=1, progress=False, overwrite=True)
  return time.perf_counter() - start


def stage_split(jobs, config, models) -> dict:
  from gesture_jax.data import dynamic_prepare as dp
  profile = cProfile.Profile()
  profile.enable()
  for split_jobs in jobs.values():
    for job in split_jobs:
      dp.prepare_video(job, config, models)
  profile.disable()
  stats = pstats.Stats(profile).stats
  wanted = {
      'read_sequence': 'keypoints (JSON + tracking)', 'open_video': 'video (cv2)',
      'filter_padded': 'filter', 'pose_and_boxes': 'features + boxes', 'video_depths': 'depth',
      '__call__': 'CNN (crops + embedding)'
  }
  out = {}
  for (path, _, name), row in stats.items():
    if name in wanted and ('dynamic_prepare' in path or 'openpose' in path):
      out[wanted[name]] = out.get(wanted[name], 0.0) + row[3]
  return out


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--quick', action='store_true', help='4 tiny videos (smoke run)')
  parser.add_argument('--videos', type=int, default=24, help='about this many videos')
  parser.add_argument('--workers', type=int, default=os.cpu_count() or 1,
                      help='for the projection only')
  parser.add_argument('--json', default='', help='also write the table (and details) here')
  args = parser.parse_args()
  import jax
  import jax.numpy as jnp
  from gesture_jax.data import dynamic_prepare as dp
  from gesture_jax.data.synthetic import upper_body
  from gesture_jax.models import small_cnn
  size = dict(frames=(10, 14), width=64, height=48, focal_px=67.2) if args.quick else dict(
      frames=(40, 80), width=320, height=240, focal_px=336.0)
  per_class = max(1, args.videos // 10) if not args.quick else 1
  classes = 2 if args.quick else 2
  with tempfile.TemporaryDirectory() as tmp:
    root = os.path.join(tmp, 'world')
    upper_body.generate_dynamic_dataset(root, subjects=5, classes=classes,
                                        videos_per_class=per_class, num_workers=1, progress=False,
                                        **size)
    jobs, _ = dp.read_jobs(root, with_ground_truth=True)
    if args.quick:
      jobs = {'train': jobs['train'][:4]}
    n = sum(len(v) for v in jobs.values())
    config = dp.PrepareConfig(focal_px=size['focal_px'], depth_source='ground_truth')
    model = small_cnn.SmallCNN(num_classes=10)
    input_size = 64
    variables = model.init(jax.random.PRNGKey(0), jnp.zeros((1, input_size, input_size, 3)))
    with_cnn = dp.Models(dp.embedder_from_model(model, variables, input_size), None)
    pose_only = dp.Models(None, None)
    results = {}
    for name, models in (('pose only', pose_only), ('with CNN', with_cnn)):
      out = os.path.join(tmp, name.replace(' ', '_'))
      timed_pass(jobs, out, config, models)  # compile every bucket
      results[name] = timed_pass(jobs, out, config, models)
    # What is left after `prepare_poses` ran ahead (the demo: beside the
    # static CNN's training): decoding, crops and the CNN.
    for i in range(2):  # (the first pass compiles; a fresh folder each: a done shard is skipped)
      out = os.path.join(tmp, f'ahead{i}')
      dp.prepare_poses(jobs, out, config, models=pose_only, num_shards=1, progress=False)
      results['CNN after prepare_poses'] = timed_pass(jobs, out, config, with_cnn)
    stages = stage_split(jobs, config, with_cnn)
  print(f'CPU: {cpu_model()} ({os.cpu_count()} cores); {n} videos of '
        f"{size['width']} x {size['height']}, {size['frames'][0]}-{size['frames'][1]} frames")
  for name, seconds in results.items():
    rate = n / seconds
    one = ISOGD_VIDEOS / rate
    print(f'  {name:23s}: {rate:6.2f} videos/s; IsoGD ({ISOGD_VIDEOS} videos): '
          f'{one / 3600:.2f} h with 1 worker, {one / 3600 / args.workers:.2f} h with '
          f'{args.workers} workers (linear scaling assumed)')
  print(
      f"  ratio with CNN / pose only (baseline): {results['with CNN'] / results['pose only']:.2f}x"
      ' the time')
  print(f"  ratio CNN after prepare_poses / with CNN (baseline): "
        f"{results['CNN after prepare_poses'] / results['with CNN']:.2f}x the time")
  total = sum(stages.values())
  print('  stages of one pass with the CNN (s): ' +
        ', '.join(f'{k} {v:.2f}' for k, v in stages.items()) + f' (sum {total:.2f})')
  if args.json:
    rate, machine = {name: n / seconds for name, seconds in results.items()}, table.machine()
    setting = (f"{n} videos of {size['width']} x {size['height']}, {size['frames'][0]}-"
               f"{size['frames'][1]} frames, 1 worker")
    rows = [
        table.row(f'dynamic preparation with SmallCNN hand embeddings ({setting})',
                  f"{rate['with CNN']:.2f} videos/s", f"pose only {rate['pose only']:.2f} videos/s",
                  f"{results['with CNN'] / results['pose only']:.2f}x the time", machine),
        table.row(f'dynamic preparation, CNN pass after prepare_poses ({setting})',
                  f"{rate['CNN after prepare_poses']:.2f} videos/s",
                  f"with CNN (one pass) {rate['with CNN']:.2f} videos/s",
                  f"{results['CNN after prepare_poses'] / results['with CNN']:.2f}x the time",
                  machine),
    ]
    details = {
        'args': vars(args), 'videos': n, 'size': size, 'seconds': results, 'videos_per_s': rate,
        'isogd_hours_one_worker': {name: ISOGD_VIDEOS / r / 3600 for name, r in rate.items()},
        'stage_seconds': stages
    }
    table.write_json(args.json, rows, details)


if __name__ == '__main__':
  main()
