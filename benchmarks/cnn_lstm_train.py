"""CNN-LSTM train-step throughput and MFU at the thesis size: bf16 vs float32, batched vs batch 1.

    PYTHONPATH=. python benchmarks/cnn_lstm_train.py                  # f32 vs bf16, batch 100
    PYTHONPATH=. python benchmarks/cnn_lstm_train.py --dtypes bfloat16,float32  # GPU: bf16 first
    PYTHONPATH=. python benchmarks/cnn_lstm_train.py --json t.json    # also write the table

The model is the thesis's (ch. 4.5.3, the author's script; as in
``benchmarks/dynamic_inference.py``): 129-d pose -> Dense(256), two 1024-d
hand embeddings -> Dense(1024) each (BatchNorm, ReLU, dropout 0.85), 3 x 1024
LSTMs, FC 1024, 249 classes, 40 frames, on precomputed embeddings (the
two-stage path the dynamic task trains). The step is the one the task runs
(`gesture_jax.tasks.dynamic_gestures` through `gesture_jax.train.loop`),
written out here like ``static_train_step.py``'s: forward in train mode
(dropout, BatchNorm batch statistics), softmax cross-entropy, backward,
Adam (lr 1e-3), jitted with the state donated; inputs are random (the cost
does not depend on the values). Sequences/s of each contestant, timed in
alternating rounds in one process (best and median step):

  * the first of ``--dtypes`` (compute dtype of the matmuls; parameters,
    LSTM state and BatchNorm stay float32) at ``--batch``: the figure;
  * each other dtype at ``--batch``: the dtype's baseline;
  * the first dtype at ``--baseline-batch`` (1; 0 leaves it out): the
    batching's baseline.

MFU: the FLOPs of one step by XLA's cost analysis of the same step lowered
with the LSTM time loop unrolled (a while loop's body counts once; the timed
step keeps ``unroll=1``), over the median step time and the device's dense
peak for the dtype (``static_train_step.PEAK_TFLOPS``; 'n/a' on CPUs).

Not a test: prints numbers, never fails on them.
"""

from __future__ import annotations

import argparse
import functools
import os
import time

import numpy as np

import dynamic_inference
import static_train_step as sts
import table


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  p.add_argument('--batch', type=int, default=100, help='sequences per step (thesis: 100)')
  p.add_argument('--baseline-batch', type=int, default=1,
                 help='batch of the batching baseline (first dtype); 0: none')
  p.add_argument('--frames', type=int, default=40)
  p.add_argument('--classes', type=int, default=249)
  p.add_argument('--dtypes', default='float32,bfloat16',
                 help='comma-separated compute dtypes; the first is the figure')
  dynamic_inference.add_width_args(p)
  p.add_argument('--steps', type=int, default=5, help='timed steps per round')
  p.add_argument('--rounds', type=int, default=3, help='alternating rounds per contestant')
  p.add_argument('--json', default='', help='also write the table (and details) here')
  args = p.parse_args(argv)
  args.dtypes = [d.strip() for d in args.dtypes.split(',') if d.strip()]
  if not args.dtypes or set(args.dtypes) - set(sts.DTYPES) or len(set(args.dtypes)) != len(
      args.dtypes):
    p.error(f'--dtypes: distinct names from {sts.DTYPES}, got {",".join(args.dtypes)}')
  return args


def build_model(args, dtype: str, unroll: int = 1):
  import jax.numpy as jnp

  from gesture_jax.models import cnn_lstm
  return cnn_lstm.CNNLSTM(num_classes=args.classes, pose_widths=args.pose_widths,
                          hand_widths=args.hand_widths, lstm_widths=args.lstm_widths,
                          head_width=args.head_width, dtype=jnp.dtype(dtype), unroll=unroll)


def make_batch(args, batch: int) -> dict:
  from gesture_jax.models import cnn_lstm
  rng = np.random.default_rng(0)
  t = args.frames
  return {
      'pose': rng.standard_normal((batch, t, cnn_lstm.POSE_DIM), np.float32),
      'left': rng.uniform(0, 1, (batch, t, cnn_lstm.EMBEDDING_DIM)).astype(np.float32),
      'right': rng.uniform(0, 1, (batch, t, cnn_lstm.EMBEDDING_DIM)).astype(np.float32),
      'label': (np.arange(batch) % args.classes).astype(np.int32),
  }


def train_step_fn(model, tx):
  """The pure step: (params, batch_stats, opt_state, batch, key) -> (..., loss)."""
  import jax
  import optax

  def train_step(params, batch_stats, opt_state, batch, key):
    inputs = {k: batch[k] for k in ('pose', 'left', 'right')}

    def loss_fn(params):
      (logits, _), updates = model.apply({'params': params, 'batch_stats': batch_stats}, inputs,
                                         train=True, rngs={'dropout': key}, mutable=['batch_stats'])
      loss = optax.softmax_cross_entropy_with_integer_labels(logits, batch['label']).mean()
      return loss, updates['batch_stats']

    (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), batch_stats, opt_state, loss

  return train_step


@functools.lru_cache(maxsize=None)
def counted_flops(args_key, batch: int) -> tuple[float | None, str]:
  """FLOPs of one step at `batch` (XLA's cost analysis of the step lowered, time loop unrolled)."""
  import jax
  import optax
  args = argparse.Namespace(**dict(args_key))
  model = build_model(args, 'float32', unroll=args.frames)  # (the dtype does not change the count)
  tx = optax.adam(1e-3)
  variables, batch_np = host_variables(args_key), make_batch(args, batch)
  opt_state = jax.eval_shape(tx.init, variables['params'])
  try:
    cost = jax.jit(train_step_fn(model, tx)).lower(variables['params'],
                                                   variables['batch_stats'], opt_state, batch_np,
                                                   jax.random.key(0)).cost_analysis()
  except Exception as e:  # pylint: disable=broad-except  (a backend without cost analysis)
    return None, f'no cost analysis ({type(e).__name__}: {e})'
  flops = sts.cost_flops(cost)
  return flops, 'XLA cost analysis of the lowered step, LSTM loop unrolled'


@functools.lru_cache(maxsize=None)
def host_variables(args_key) -> dict:
  """The model's variables as NumPy arrays (no compilation; the same for every dtype and batch)."""
  import jax

  from gesture_jax.models import cnn_lstm
  args = argparse.Namespace(**dict(args_key))
  example = {k: v[:1] for k, v in make_batch(args, 1).items() if k != 'label'}
  return cnn_lstm.host_init(build_model(args, 'float32'), jax.random.key(0), example)


def contestant(args, dtype: str, batch: int) -> sts.Contestant:
  """The compiled train step in `dtype` at `batch`, with its FLOPs: a `Contestant`."""
  import jax
  import jax.numpy as jnp
  import optax

  args_key = tuple(sorted((k, v) for k, v in vars(args).items() if k != 'dtypes'))
  model = build_model(args, dtype)
  tx = optax.adam(1e-3)
  variables = jax.tree.map(jnp.asarray, host_variables(args_key))  # (fresh buffers: donated)
  state = (variables['params'], variables['batch_stats'], tx.init(variables['params']))
  data = jax.tree.map(jnp.asarray, make_batch(args, batch))
  start = time.perf_counter()
  step = jax.jit(train_step_fn(model, tx),
                 donate_argnums=(0, 1, 2)).lower(*state, data, jax.random.key(1)).compile()
  compile_s = time.perf_counter() - start
  flops, source = counted_flops(args_key, batch)
  holder = {'state': state, 'i': 0}

  def run():
    holder['i'] += 1
    *new_state, loss = step(*holder['state'], data, jax.random.key(holder['i']))
    jax.block_until_ready(loss)
    holder['state'] = tuple(new_state)

  name = f'CNN-LSTM {dtype}, batch {batch}'
  print(
      f'  {name}: compiled in {compile_s:.1f} s, '
      f'{flops / 1e9 if flops else float("nan"):.4g} GFLOP per step ({source})', flush=True)
  return sts.Contestant(name, run, flops, dtype, source)


def main(argv=None):
  args = parse_args(argv)
  import jax

  kind = sts.device_kind()
  pose, hands, lstm = ('x'.join(str(w)
                                for w in widths)
                       for widths in (args.pose_widths, args.hand_widths, args.lstm_widths))
  setting = (f'CNN-LSTM train step (Adam; Dense pose {pose}, hands {hands}, LSTMs {lstm}, head '
             f'{args.head_width}, {args.classes} classes, {args.frames} frames)')
  print(
      f'{setting}, {jax.device_count()} x {kind}, {os.cpu_count()} CPUs, load average '
      f'{os.getloadavg()[0]:.1f}', flush=True)
  specs = [(d, args.batch) for d in args.dtypes]
  if args.baseline_batch and args.baseline_batch != args.batch:
    specs.append((args.dtypes[0], args.baseline_batch))
  contestants = [contestant(args, dtype, batch) for dtype, batch in specs]
  times = sts.time_contestants(contestants, args)
  results = []
  for c, (dtype, batch) in zip(contestants, specs):
    r = sts.summary(c.name, times[c.name], batch, c)  # (img/s: sequences/s here)
    r.update(
        {'batch': batch, 'best_seq_s': r.pop('best_img_s'), 'median_seq_s': r.pop('median_img_s')})
    results.append(r)
  print(f'\n{"contestant":30s} {"best seq/s":>10s} {"median seq/s":>12s} {"median ms":>9s} '
        f'{"GFLOP/step":>10s}  MFU (median step)')
  for r in results:
    gflop = f'{r["gflop_per_step"]:10.4g}' if r['gflop_per_step'] else f'{"-":>10s}'
    print(f'{r["name"]:30s} {r["best_seq_s"]:10.1f} {r["median_seq_s"]:12.1f} '
          f'{r["median_ms"]:9.2f} {gflop}  {r["mfu_text"]}')
  ref, rows, machine = results[0], [], table.machine()

  def figures(r):
    return f'{r["best_seq_s"]:.1f} / {r["median_seq_s"]:.1f} sequences/s; {r["mfu_text"]}'

  for r in results[1:]:
    best, median = ref['best_seq_s'] / r['best_seq_s'], ref['median_seq_s'] / r['median_seq_s']
    print(f'ratio {ref["name"]} / {r["name"]}: {best:.2f}x best, {median:.2f}x median')
    rows.append(
        table.row(f'{setting}: {ref["name"]}, best / median', figures(ref),
                  f'{r["name"]} {figures(r)}', f'{best:.2f}x best, {median:.2f}x median', machine))
  if not rows:
    rows.append(
        table.row(f'{setting}: {ref["name"]}, best / median', figures(ref),
                  'none (one dtype, --baseline-batch 0)', 'n/a', machine))
  if args.json:
    table.write_json(args.json, rows, {'args': vars(args), 'results': results})


if __name__ == '__main__':
  main()
