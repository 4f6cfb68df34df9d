"""Training-loop throughput: measurements read back every step vs only on logging steps.

Runs the real loop (`gesture_jax.train.loop.train_and_evaluate`) twice per
round on the same task and config: once with ``sync_every_step=True`` (the
host reads each step's loss before it queues the next step, so the device
waits on the host every step) and once as it trains by default (read-back on
logging, checkpoint and epoch-end steps only). Rounds alternate the two so
that load from other processes hits both alike. The loop's own figure,
``summary['train_steps_per_s']``, leaves compilation, validation and
checkpoint saves out.

    PYTHONPATH=. python benchmarks/train_loop.py                    # toy model, 4 x 64 steps
    PYTHONPATH=. python benchmarks/train_loop.py --model small_cnn  # the demo's SmallCNN, 64x64
    PYTHONPATH=. python benchmarks/train_loop.py --json t.json      # also write the table

Models: ``toy`` is the test suite's two-block MLP (tests/train/toy.py), where
the step is so short that the host's per-step round trip shows most;
``small_cnn`` is the demo's SmallCNN (`gesture_jax.configs.static_synthetic`,
'quick') on random 64x64 crops without augmentation.

Not a test: prints numbers, never fails on them.
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import tempfile

import numpy as np

import table


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  p.add_argument('--model', choices=('toy', 'small_cnn'), default='toy')
  p.add_argument('--steps-per-epoch', type=int, default=64)
  p.add_argument('--epochs', type=int, default=4)
  p.add_argument('--log-every', type=int, default=10, help='config.train.log_every_steps')
  p.add_argument('--rounds', type=int, default=3, help='alternating rounds per mode')
  p.add_argument('--json', default='', help='also write the table (and details) here')
  return p.parse_args(argv)


def toy_task(args):
  import ml_collections

  from gesture_jax.train import loop
  from tests.train import toy
  batch = 16
  train = toy.blobs(batch * args.steps_per_epoch, seed=1)
  task = loop.Task(model=toy.ToyNet(3), splits={'train': train, 'validation': toy.blobs(32, 2)},
                   preprocess=toy.preprocess, class_names=('a', 'b', 'c'),
                   consts={'scale': np.float32(1.0)})
  config = toy.config()
  config.train = ml_collections.ConfigDict(
      dict(batch_size=batch, eval_batch_size=32, log_every_steps=args.log_every,
           checkpoint_every_steps=0, label_smoothing=0.0))
  return task, config


def small_cnn_task(args):
  import jax.numpy as jnp
  import ml_collections

  from gesture_jax.configs import static_synthetic
  from gesture_jax.data import pipeline
  from gesture_jax.models import classifier
  from gesture_jax.train import loop
  demo = static_synthetic.get_config('quick')
  batch = demo.train.batch_size
  rng = np.random.default_rng(0)
  n = batch * args.steps_per_epoch
  images = rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)
  labels = rng.integers(0, 10, n).astype(np.int32)
  train = pipeline.ArraySource({'image': images, 'label': labels})
  validation = pipeline.ArraySource({'image': images[:128], 'label': labels[:128]})
  model = classifier.build_classifier(demo.model, 10)  # dtype 'auto': this machine's choice.

  def preprocess(key, batch, consts, train):
    return batch['image'].astype(jnp.float32) / 127.5 - 1.0, batch['label']

  task = loop.Task(model=model, splits={'train': train, 'validation': validation},
                   preprocess=preprocess, class_names=tuple('0123456789'))
  config = ml_collections.ConfigDict(demo.to_dict())
  config.train.log_every_steps = args.log_every
  config.train.checkpoint_every_steps = 0
  return task, config


def main(argv=None):
  args = parse_args(argv)
  logging.basicConfig(level=logging.WARNING)
  os.environ.setdefault('TQDM_DISABLE', '1')
  import jax

  from gesture_jax.train import loop
  task, config = (toy_task if args.model == 'toy' else small_cnn_task)(args)
  config.phase_order = ('all',)
  config.phases = {'all': dict(epochs=args.epochs, rules=(('.*', True),))}
  rates = {'every step': [], 'logging steps': []}
  with tempfile.TemporaryDirectory() as root:
    for r in range(args.rounds):
      for mode, sync in (('every step', True), ('logging steps', False)):
        workdir = os.path.join(root, f'{r}-{sync}')
        summary = loop.train_and_evaluate(config, workdir, task, sync_every_step=sync)
        rates[mode].append(summary['train_steps_per_s'])
        print(f'round {r + 1} read-back on {mode:>13}: {rates[mode][-1]:8.1f} steps/s', flush=True)
  device = jax.devices()[0]
  print(f'\n{args.model}: {args.steps_per_epoch * args.epochs} steps per run, log every '
        f'{args.log_every}, {device.platform} ({device.device_kind})')
  for mode, values in rates.items():
    print(f'  read-back on {mode:>13}: best {max(values):8.1f}, median '
          f'{statistics.median(values):8.1f} steps/s')
  ratio = statistics.median(rates['logging steps']) / statistics.median(rates['every step'])
  print(f'  ratio (logging steps / every step, medians): {ratio:.2f}x')
  if args.json:
    row = table.row(
        f'training loop ({args.model}, {args.steps_per_epoch * args.epochs} steps per run, log '
        f'every {args.log_every}, {args.rounds} rounds): read-back on logging steps only, median',
        f"{statistics.median(rates['logging steps']):.1f} steps/s",
        f"read-back every step {statistics.median(rates['every step']):.1f} steps/s",
        f'{ratio:.2f}x', table.machine())
    table.write_json(args.json, [row], {'args': vars(args), 'steps_per_s': rates})


if __name__ == '__main__':
  main()
