"""Inception V3 train-step throughput: gesture_jax vs Keras 3 on the same batch.

Times one optimizer step (forward, cross-entropy, backward, SGD-momentum
update, BatchNorm statistics) of our `InceptionV3` and of Keras 3's
``keras.applications.InceptionV3`` with the same head (GAP -> Dense(1024,
relu) -> Dropout(0.5) -> Dense(classes)), same batch, resolution and
optimizer, in one process, and prints images/s and the ratio. Keras with the
TensorFlow backend is run in a subprocess when tensorflow is installed.
Rounds alternate between the contestants so that load from other processes
hits both alike; the best and median step of each are reported.

    PYTHONPATH=. python benchmarks/static_train_step.py                   # 224, batch 8, f32
    PYTHONPATH=. python benchmarks/static_train_step.py --dtype bfloat16  # bf16 compute (AMX)

Not a test: prints numbers, never fails on them.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import time


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  p.add_argument('--batch', type=int, default=8)
  p.add_argument('--size', type=int, default=224)
  p.add_argument('--classes', type=int, default=10)
  p.add_argument('--steps', type=int, default=4, help='timed steps per round')
  p.add_argument('--rounds', type=int, default=3, help='alternating rounds per contestant')
  p.add_argument('--dtype', choices=('float32', 'bfloat16'), default='float32',
                 help='compute dtype of our model (params stay float32)')
  p.add_argument('--keras-policy', default='float32',
                 help="Keras dtype policy, e.g. 'float32' or 'mixed_bfloat16'")
  p.add_argument('--skip-keras', action='store_true')
  p.add_argument(
      '--tf-python', default=sys.executable,
      help='Python with tensorflow + keras for the Keras-TF contestant (default: '
      'this one); lets TensorFlow live in its own virtualenv')
  p.add_argument('--only-keras', action='store_true', help=argparse.SUPPRESS)
  return p.parse_args(argv)


def make_batch(args):
  import numpy as np
  rng = np.random.default_rng(0)
  x = rng.uniform(-1, 1, (args.batch, args.size, args.size, 3)).astype(np.float32)
  y = (np.arange(args.batch) % args.classes).astype(np.int32)
  return x, y


# ----------------------------------------------------------------------------
# Our train step: a small local pure step (the engine's step does the same).
# ----------------------------------------------------------------------------


def ours(args):
  """Returns (step_fn() -> None (blocks), description)."""
  import jax
  import jax.numpy as jnp
  import optax

  from gesture_jax.models.inception_v3 import InceptionV3

  dtype = jnp.bfloat16 if args.dtype == 'bfloat16' else jnp.float32
  model = InceptionV3(args.classes, dtype=dtype)
  tx = optax.sgd(0.01, momentum=0.9)
  x_np, y_np = make_batch(args)
  x, y = jnp.asarray(x_np), jnp.asarray(y_np)
  variables = jax.jit(model.init)(jax.random.key(0), x[:1])
  state = (variables['params'], variables['batch_stats'], tx.init(variables['params']))

  def train_step(params, batch_stats, opt_state, x, y, key):

    def loss_fn(params):
      (logits, _), updates = model.apply({'params': params, 'batch_stats': batch_stats}, x,
                                         train=True, rngs={'dropout': key}, mutable=['batch_stats'])
      loss = optax.softmax_cross_entropy_with_integer_labels(logits, y).mean()
      return loss, updates['batch_stats']

    (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), batch_stats, opt_state, loss

  step = jax.jit(train_step, donate_argnums=(0, 1, 2))
  key = jax.random.key(1)
  holder = {'state': state}

  def run():
    *new_state, loss = step(*holder['state'], x, y, key)
    jax.block_until_ready(loss)
    holder['state'] = tuple(new_state)

  return run, f'gesture_jax InceptionV3 ({args.dtype})'


# ----------------------------------------------------------------------------
# Keras 3 reference.
# ----------------------------------------------------------------------------


def keras_model(args):
  """Returns (step_fn, description) for Keras 3 with the configured backend."""
  import keras

  keras.config.set_dtype_policy(args.keras_policy)
  base = keras.applications.InceptionV3(include_top=False, weights=None,
                                        input_shape=(args.size, args.size, 3), pooling='avg')
  h = keras.layers.Dense(1024, activation='relu')(base.output)
  h = keras.layers.Dropout(0.5)(h)
  logits = keras.layers.Dense(args.classes, dtype='float32')(h)
  model = keras.Model(base.input, logits)
  model.compile(optimizer=keras.optimizers.SGD(0.01, momentum=0.9),
                loss=keras.losses.SparseCategoricalCrossentropy(from_logits=True))
  x, y = make_batch(args)

  def run():
    model.train_on_batch(x, y)  # returns host floats: blocks until done.

  return run, f'Keras {keras.__version__} {keras.backend.backend()} ({args.keras_policy})'


# ----------------------------------------------------------------------------
# Timing.
# ----------------------------------------------------------------------------


def time_contestants(contestants, args):
  """Warm up each, then alternate rounds; returns {name: [seconds per step]}."""
  times = {}
  for name, run in contestants:
    t = time.perf_counter()
    run()  # compile
    run()
    print(f'  {name}: warm-up (compile + 1 step) {time.perf_counter() - t:.1f} s', flush=True)
    times[name] = []
  for _ in range(args.rounds):
    for name, run in contestants:
      for _ in range(args.steps):
        t = time.perf_counter()
        run()
        times[name].append(time.perf_counter() - t)
  return times


def cpu_times():
  """(busy, steal) jiffies of all CPUs from /proc/stat (Linux), else None."""
  try:
    with open('/proc/stat') as f:
      fields = [int(v) for v in f.readline().split()[1:]]
  except (OSError, ValueError):
    return None
  idle = fields[3] + fields[4]
  steal = fields[7] if len(fields) > 7 else 0
  return sum(fields[:8]) - idle - steal, steal


def summary(name, seconds, batch):
  best, median = min(seconds), statistics.median(seconds)
  return {
      'name': name, 'best_img_s': batch / best, 'median_img_s': batch / median,
      'best_ms': 1e3 * best, 'median_ms': 1e3 * median
  }


def keras_tf_subprocess(args):
  """Keras with the TensorFlow backend in a fresh process (backend is per process)."""
  if args.tf_python == sys.executable and importlib.util.find_spec('tensorflow') is None:
    return None, 'skipped (tensorflow is not installed; see --tf-python)'
  cmd = [
      args.tf_python, __file__, '--only-keras', '--batch',
      str(args.batch), '--size',
      str(args.size), '--classes',
      str(args.classes), '--steps',
      str(args.steps), '--rounds',
      str(args.rounds), '--keras-policy', args.keras_policy
  ]
  env = dict(os.environ, KERAS_BACKEND='tensorflow')
  out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
  for line in out.stdout.splitlines():
    if line.startswith('RESULT '):
      return json.loads(line[len('RESULT '):]), ''
  return None, f'failed: {out.stderr.strip().splitlines()[-1:]}'


def main(argv=None):
  args = parse_args(argv)
  if args.only_keras:  # Child process: one Keras backend, machine-readable result.
    run, name = keras_model(args)
    times = time_contestants([(name, run)], args)
    print('RESULT ' + json.dumps(summary(name, times[name], args.batch)))
    return
  os.environ.setdefault('KERAS_BACKEND', 'jax')
  if os.environ['KERAS_BACKEND'] != 'jax':
    raise SystemExit('run with KERAS_BACKEND=jax (or unset); TF runs in a subprocess')
  import jax
  print(
      f'train step, batch {args.batch}, {args.size}x{args.size}, {args.classes} classes, '
      f'SGD momentum, {jax.device_count()} x {jax.devices()[0].device_kind}, '
      f'{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}', flush=True)
  contestants = [ours(args)[::-1]]
  if not args.skip_keras:
    contestants.append(keras_model(args)[::-1])
  before = cpu_times()
  times = time_contestants([(n, r) for n, r in contestants], args)
  after = cpu_times()
  results = [summary(name, times[name], args.batch) for name, _ in contestants]
  tf_result, tf_note = (None, 'skipped (--skip-keras)') if args.skip_keras else \
      keras_tf_subprocess(args)
  if tf_result:
    results.append(tf_result)
  print(f'\n{"model":42s} {"best img/s":>10s} {"median img/s":>12s} {"best ms":>9s}')
  for r in results:
    print(f'{r["name"]:42s} {r["best_img_s"]:10.2f} {r["median_img_s"]:12.2f} '
          f'{r["best_ms"]:9.0f}')
  if tf_result is None:
    print(f'{"Keras tensorflow":42s} {tf_note}')
  ref = results[0]
  for r in results[1:]:
    print(f'ratio ours / {r["name"]}: {ref["best_img_s"] / r["best_img_s"]:.2f}x best, '
          f'{ref["median_img_s"] / r["median_img_s"]:.2f}x median')
  note = ''
  if before and after:
    busy, steal = after[0] - before[0], after[1] - before[1]
    note = f', hypervisor steal {100 * steal / max(busy + steal, 1):.0f}% of CPU time'
  print(f'load average at the end: {os.getloadavg()[0]:.1f}{note} '
        '(load and steal slow both contestants alike)')


if __name__ == '__main__':
  main()
