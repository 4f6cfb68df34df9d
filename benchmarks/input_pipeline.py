"""Training input throughput: batches from grain worker processes against one prefetch thread.

    PYTHONPATH=. python benchmarks/input_pipeline.py               # IsoGD-sized records + 224 crops
    PYTHONPATH=. python benchmarks/input_pipeline.py --quick       # smoke run, small sizes
    PYTHONPATH=. python benchmarks/input_pipeline.py --json t.json # also write the table

Two real sources, written here in their on-disk formats, are read the way
training reads them (``data.pipeline.iterate_steps``), with the step taking
no time, so the figure is what the input side alone can deliver:

  * ``records``: prepared dynamic-gesture data (``data.dynamic_records``:
    ArrayRecord shards of msgpack records), IsoGD-sized: 40 steps, pose 129,
    float16 hand embeddings of 2 x 1024 (~180 KB a record), batch 32;
  * ``tfds``: the OpenSign TFDS set (``crop224``, PNG-encoded 224 x 224 RGB
    crops and depth), as the static experiment reads a split too large to
    keep in memory, batch 100 (the thesis's).

Baseline, measured in the same run: ``workers=0``, one thread of the
training process (the default, ``train.input_workers=0``). Each row gives
batches/s after the workers have started (``--warmup`` batches are not
timed) and the ratio to the thread; worker start-up (spawned processes that
import the package and open the source) is given separately, since it is
paid once per training phase. A 2-core machine can gain at most about 2x,
and only where the reading, not the copying back, is the cost.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

import table

from gesture_jax.data import dynamic_records as dr
from gesture_jax.data import pipeline


def write_records(folder: str, n: int, emb_dim: int, shards: int) -> None:
  rng = np.random.default_rng(0)
  records = []
  for k in range(n):
    records.append({
        'pose': rng.normal(size=(40, dr.POSE_DIM)).astype(np.float32),
        'emb_left': rng.normal(size=(40, emb_dim)).astype(np.float32),
        'emb_right': rng.normal(size=(40, emb_dim)).astype(np.float32), 'hand_label': np.full(
            (40, 2), -1), 'mask': np.ones(40, bool), 'label': k % 249, 'subject': 0,
        'video_id': f'v{k}', 'length': 40
    })
  for s in range(shards):
    dr.write_shard(dr.shard_path(folder, 'train', s, shards), records[s::shards])


def build_tfds(root: str, frames_per_class: int, subjects: int):
  import tensorflow_datasets as tfds

  from gesture_jax.data import opensign
  from gesture_jax.data.synthetic import static_hands
  raw = os.path.join(root, 'raw')
  static_hands.generate_static_dataset(raw, subjects=subjects, frames_per_class=frames_per_class,
                                       seed=0, progress=False)
  builder = opensign.OpenSign(config='crop224', data_dir=os.path.join(root, 'tfds'),
                              file_format='array_record')
  builder.download_and_prepare(download_config=tfds.download.DownloadConfig(manual_dir=raw))
  return pipeline.TfdsSource(builder.as_data_source('train'), ('image', 'depth', 'label'))


def measure(source, batch_size: int, workers: int, batches: int, warmup: int) -> dict:
  start = time.perf_counter()
  it = pipeline.iterate_steps(source, batch_size, seed=0, stop=warmup + batches, workers=workers)
  for _ in range(warmup):
    next(it)
  ready = time.perf_counter()
  nbytes = 0
  for batch in it:
    nbytes += sum(v.nbytes for v in batch.values())
  end = time.perf_counter()
  return {
      'workers': workers, 'startup_s': ready - start, 'batches_per_s': batches / (end - ready),
      'mb_per_batch': nbytes / batches / 1e6
  }


def main():
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--quick', action='store_true', help='small sizes (smoke run)')
  parser.add_argument('--workers', default='1,2', help='worker counts to compare with the thread')
  parser.add_argument('--records', type=int, default=640, help='dynamic records written')
  parser.add_argument('--batches', type=int, default=40, help='timed batches per setting')
  parser.add_argument('--warmup', type=int, default=4)
  parser.add_argument('--tfds-frames', type=int, default=12,
                      help='OpenSign frames per class and subject (0: no tfds section)')
  parser.add_argument('--json', help='also write the table here')
  args = parser.parse_args()
  if args.quick:
    args.records, args.batches, args.warmup, args.tfds_frames = 96, 6, 2, 2
  workers = [int(w) for w in args.workers.split(',')]
  cpu = table.cpu()
  print(f'CPU: {cpu}; load average {os.getloadavg()[0]:.1f} at the start')
  rows, details = [], {'cpu': cpu, 'load_at_start': os.getloadavg()[0], 'sections': {}}
  with tempfile.TemporaryDirectory() as tmp:
    sections = [('records', 32)]
    if args.tfds_frames:
      sections.append(('tfds', 100 if not args.quick else 16))
    for name, batch_size in sections:
      t0 = time.perf_counter()
      if name == 'records':
        folder = os.path.join(tmp, 'records')
        write_records(folder, args.records, 1024, shards=4)
        source = dr.RecordSource(folder, 'train', length=40, emb_dim=1024)
        what = f'dynamic records (ArrayRecord, float16 2x1024 embeddings), batch {batch_size}'
      else:
        source = build_tfds(os.path.join(tmp, 'tfds'), args.tfds_frames, subjects=8)
        what = f'OpenSign TFDS crop224 (PNG), batch {batch_size}'
      print(f'{name}: {len(source)} examples written in {time.perf_counter() - t0:.0f} s')
      batch_size = min(batch_size, len(source))
      needed = (args.batches + args.warmup)
      results = [measure(source, batch_size, 0, args.batches, args.warmup)]
      for w in workers:
        results.append(measure(source, batch_size, w, args.batches, args.warmup))
      base = results[0]['batches_per_s']
      print(f'{what}; {results[0]["mb_per_batch"]:.1f} MB a batch; {needed} batches '
            f'({needed * batch_size / len(source):.1f} epochs)')
      for r in results:
        label = 'thread (workers=0)' if r['workers'] == 0 else f'{r["workers"]} grain workers'
        print(f'  {label:20s} {r["batches_per_s"]:8.1f} batches/s  '
              f'({r["batches_per_s"] / base:.2f}x the thread; start-up {r["startup_s"]:.1f} s)')
        if r['workers']:
          rows.append(
              table.row(f'input {name}: {what}, {r["workers"]} grain workers (batches/s)',
                        f'{r["batches_per_s"]:.1f}', f'one prefetch thread: {base:.1f}',
                        f'{r["batches_per_s"] / base:.2f}x', cpu))
      details['sections'][name] = results
      if hasattr(source, 'close'):
        source.close()
  print(table.markdown(rows))
  if args.json:
    table.write_json(args.json, rows, details)


if __name__ == '__main__':
  main()
