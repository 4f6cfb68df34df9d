"""CNN-LSTM inference speed at the thesis size, beside the thesis's 57.17 ms per video.

    PYTHONPATH=. python benchmarks/dynamic_inference.py                  # float32, batch 64
    PYTHONPATH=. python benchmarks/dynamic_inference.py --quick          # batch 8, 5 repeats
    PYTHONPATH=. python benchmarks/dynamic_inference.py --dtype bfloat16 # bf16 matmuls (AMX)
    PYTHONPATH=. python benchmarks/dynamic_inference.py --mirror-average # video + mirror image
    PYTHONPATH=. python benchmarks/dynamic_inference.py --json t.json    # also write the table

The model is the thesis's (ch. 4.5.3, the author's script): 129-d pose ->
Dense(256), two 1024-d hand embeddings -> Dense(1024) each, 3 x 1024 LSTMs,
FC 1024, 249 classes, 40 frames. Inputs are precomputed embeddings, so like
the thesis's figure this excludes pre-processing (pose, crops, the CNN).
Measured, all jitted, medians after warm-up:

- per-video latency at batch 1 (``cnn_lstm.predict``);
- batched throughput (``--batch`` videos per call), as ms per video;
- the streaming per-frame cost (``cnn_lstm.step`` at batch 1).

Ratios are against baselines measured in the same run: a float32 NumPy
forward of the same weights (per-frame loop, input projections hoisted like
ours) for batch 1, batch 1 for the batched figure, and one whole-sequence
call for 40 streaming steps. Prints numbers, never fails on them; the 2-core
development machine is shared, so quote the load average printed with them.
``--json PATH`` also writes the ratios as a table (``benchmarks/table.py``),
with the thesis's and the goal's columns as rows of their own.
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import time

import numpy as np

from gesture_jax import precision

import table

THESIS_MS_PER_VIDEO = 57.17  # ch. 4.7, GTX 1080, excluding pre-processing.
GOAL_MS_PER_VIDEO = 2.0


def _widths(text: str) -> tuple[int, ...]:
  return tuple(int(w) for w in text.split(','))


def add_width_args(p: argparse.ArgumentParser) -> None:
  """The CNN-LSTM's layer widths, the thesis's by default (also cnn_lstm_train's)."""
  p.add_argument('--pose-widths', type=_widths, default=(256,), help='e.g. 256 or 128,64')
  p.add_argument('--hand-widths', type=_widths, default=(1024,))
  p.add_argument('--lstm-widths', type=_widths, default=(1024, 1024, 1024))
  p.add_argument('--head-width', type=int, default=1024)


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  p.add_argument('--batch', type=int, default=64, help='videos per batched call')
  p.add_argument('--frames', type=int, default=40)
  p.add_argument('--classes', type=int, default=249)
  p.add_argument('--repeats', type=int, default=30, help='timed calls per measurement')
  p.add_argument('--dtype', choices=('float32', 'bfloat16'), default='float32',
                 help='compute dtype of the matmuls (params and LSTM state stay float32)')
  add_width_args(p)
  p.add_argument('--unroll', type=int, default=1, help='LSTM time steps per scan iteration')
  p.add_argument('--use-mask', action='store_true', help='masked model (carry passes through)')
  p.add_argument(
      '--mirror-average', action='store_true',
      help='mirror-averaged inference (model.mirror_average): also times the plain '
      'model at batch 1 as its baseline')
  p.add_argument('--quick', action='store_true', help='batch 8, 5 repeats (~30 s on 2 busy cores)')
  p.add_argument('--json', default='', help='also write the table (and details) here')
  args = p.parse_args(argv)
  if args.quick:
    args.batch, args.repeats = min(args.batch, 8), min(args.repeats, 5)
  return args


cpu_model = precision.cpu_model


def median_ms(fn, repeats: int, warmup: int = 2) -> tuple[float, float]:
  """(median, best) milliseconds of ``fn()`` (which blocks) after `warmup` calls."""
  for _ in range(warmup):
    fn()
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    fn()
    times.append(1e3 * (time.perf_counter() - t))
  return statistics.median(times), min(times)


# ----------------------------------------------------------------------------
# The NumPy baseline: the same forward pass in float32, per-frame loop.
# ----------------------------------------------------------------------------


def numpy_forward(model, variables, inputs) -> np.ndarray:
  """Eval-mode logits [N, C] with NumPy (no masking): stream layers, LSTMs, head."""
  p = {k: v for k, v in variables['params'].items()}
  s = variables['batch_stats']
  parts = []
  for stream in model.streams:
    h = inputs[stream]
    for i in range(len(model.stream_widths(stream))):
      name = f'{stream}_dense{i}'
      h = h @ p[name]['dense']['kernel'] + p[name]['dense']['bias']
      bn, st = p[name]['batch_norm'], s[name]['batch_norm']
      h = np.maximum((h - st['mean']) / np.sqrt(st['var'] + 1e-3) * bn['scale'] + bn['bias'], 0)
    parts.append(h)
  h = np.concatenate(parts, -1)
  for i in range(len(model.lstm_widths)):
    q = p[f'lstm{i}']
    xw = h @ q['kernel'] + q['bias']
    width = q['recurrent_kernel'].shape[0]
    c = np.zeros((h.shape[0], width), np.float32)
    state = np.zeros_like(c)
    outputs = []
    for t in range(h.shape[1]):
      z = xw[:, t] + state @ q['recurrent_kernel']
      gate = lambda k, z=z, width=width: z[:, k * width:(k + 1) * width]
      sig = lambda v: 1 / (1 + np.exp(-v))
      c = sig(gate(1)) * c + sig(gate(0)) * np.tanh(gate(2))
      state = sig(gate(3)) * np.tanh(c)
      outputs.append(state)
    h = np.stack(outputs, 1)
  fc = np.maximum(state @ p['fc']['kernel'] + p['fc']['bias'], 0)
  return fc @ p['classifier']['kernel'] + p['classifier']['bias']


# ----------------------------------------------------------------------------
# Main.
# ----------------------------------------------------------------------------


def flops_per_video(model, frames: int) -> float:
  """Multiply-adds x 2 of one video's forward pass (matmuls only)."""
  macs, width = 0, 0
  for stream in model.streams:
    fan_in = model.input_dim(stream)
    for w in model.stream_widths(stream):
      macs += frames * fan_in * w
      fan_in = w
    width += fan_in
  for h in model.lstm_widths:
    macs += frames * (width + h) * 4 * h
    width = h
  macs += width * model.head_width + model.head_width * model.num_classes
  return 2.0 * macs


def main(argv=None):
  args = parse_args(argv)
  import jax
  import jax.numpy as jnp

  from gesture_jax.models import cnn_lstm

  dtype = jnp.bfloat16 if args.dtype == 'bfloat16' else jnp.float32
  sizes = dict(pose_widths=args.pose_widths, hand_widths=args.hand_widths,
               lstm_widths=args.lstm_widths, head_width=args.head_width, dtype=dtype,
               unroll=args.unroll, use_mask=args.use_mask)
  plain = cnn_lstm.CNNLSTM(args.classes, **sizes)
  # Mirror averaging: classes 0 and 1 swap in a mirror image, the others are their own.
  mirror = (1, 0) + tuple(range(2, args.classes))
  model = cnn_lstm.CNNLSTM(args.classes, **sizes, mirror_labels=mirror if args.mirror_average else
                           ())
  rng = np.random.default_rng(0)

  def batch(n):
    return {
        'pose': rng.normal(size=(n, args.frames, cnn_lstm.POSE_DIM)).astype(np.float32),
        'left': rng.normal(size=(n, args.frames, cnn_lstm.EMBEDDING_DIM)).astype(np.float32),
        'right': rng.normal(size=(n, args.frames, cnn_lstm.EMBEDDING_DIM)).astype(np.float32),
        'mask': np.ones((n, args.frames), bool),
    }

  one, many = batch(1), batch(args.batch)
  t = time.perf_counter()
  host = cnn_lstm.host_init(plain, jax.random.key(0), one)  # (the same tree)
  init_s = time.perf_counter() - t
  variables = jax.device_put(host)
  num_params = sum(int(np.prod(v.shape)) for v in jax.tree.leaves(host['params']))
  print(f'CPU: {cpu_model()}, {os.cpu_count()} CPUs visible, load average '
        f'{os.getloadavg()[0]:.1f}; jax {jax.__version__} on {jax.devices()[0].device_kind}')
  print(f'model: pose {cnn_lstm.POSE_DIM} -> {model.pose_widths}, hands 2 x '
        f'{cnn_lstm.EMBEDDING_DIM} -> {model.hand_widths}, LSTMs {model.lstm_widths}, fc '
        f'{model.head_width}, {args.classes} classes, T = {args.frames}, '
        f'{num_params / 1e6:.1f} M params; compute dtype {args.dtype}; host_init {init_s:.1f} s'
        f'{"; mirror-averaged" if args.mirror_average else ""}')

  predict = jax.jit(functools.partial(cnn_lstm.predict, model))
  step = jax.jit(functools.partial(cnn_lstm.step, model))
  dev_one = jax.device_put(one)
  dev_many = jax.device_put(many)

  def call(inputs):
    return lambda: jax.block_until_ready(
        predict(variables, inputs['pose'], inputs['left'], inputs['right'], inputs['mask']))

  t = time.perf_counter()
  call(dev_one)()
  compile_s = time.perf_counter() - t
  one_ms, one_best = median_ms(call(dev_one), args.repeats)
  many_ms, many_best = median_ms(call(dev_many), max(3, args.repeats // 3))

  state0 = cnn_lstm.init_state(model, 1)
  frame = {k: jax.device_put(v[:, 0]) for k, v in one.items()}
  holder = {'state': state0}

  def one_step():
    holder['state'], logits = step(variables, holder['state'], frame['pose'], frame['left'],
                                   frame['right'], frame['mask'])
    jax.block_until_ready(logits)

  step_ms, step_best = median_ms(one_step, 4 * args.repeats)

  np_vars = jax.tree.map(np.asarray, host)
  np_ms, np_best = median_ms(lambda: numpy_forward(model, np_vars, one), max(3, args.repeats // 5),
                             warmup=1)
  if args.mirror_average:
    plain_predict = jax.jit(functools.partial(cnn_lstm.predict, plain))
    plain_ms, plain_best = median_ms(
        lambda: jax.block_until_ready(
            plain_predict(variables, dev_one['pose'], dev_one['left'], dev_one['right'], dev_one[
                'mask'])), args.repeats)
  if args.dtype == 'float32' and not args.use_mask and not args.mirror_average:
    # The baseline computes the same numbers.
    want = numpy_forward(model, np_vars, one)
    got = np.asarray(model.apply(variables, dev_one)[0])
    assert np.allclose(got, want, atol=1e-3), 'jitted forward and NumPy baseline disagree'

  per_video = many_ms / args.batch
  rows = [
      (f'batch-1 latency, jitted ({compile_s:.1f} s compile)', one_ms, one_best, 'ms/video'),
      (f'batch-{args.batch} throughput ({1e3 / per_video:.0f} videos/s)', per_video,
       many_best / args.batch, 'ms/video'),
      ('streaming step, batch 1', step_ms, step_best, 'ms/frame'),
      ('baseline: NumPy float32, batch 1', np_ms, np_best, 'ms/video'),
  ]
  if args.mirror_average:
    rows.append(('baseline: plain (no mirror), batch 1', plain_ms, plain_best, 'ms/video'))
  print(f'\n{"measurement":48s} {"median":>9s} {"best":>9s}          {"thesis":>7s} {"goal":>6s}')
  for name, med, best, unit in rows:
    vs = ''
    if unit == 'ms/video':
      vs = f'{THESIS_MS_PER_VIDEO / med:6.1f}x {GOAL_MS_PER_VIDEO / med:6.2f}x'
    print(f'{name:48s} {med:9.2f} {best:9.2f} {unit:9s} {vs}')
  print(f'(thesis / goal columns: how many times faster than {THESIS_MS_PER_VIDEO} ms and '
        f'{GOAL_MS_PER_VIDEO} ms per video; > 1 is better)')
  gflop = flops_per_video(model, args.frames) / 1e9
  print(f'{gflop:.2f} GFLOP per video: batch 1 runs at {gflop / one_ms * 1e3:.0f} GFLOP/s, batch '
        f'{args.batch} at {gflop / per_video * 1e3:.0f} GFLOP/s; {GOAL_MS_PER_VIDEO} ms per video '
        f'needs {gflop / GOAL_MS_PER_VIDEO * 1e3:.0f} GFLOP/s')
  print(f'ratio jitted / NumPy at batch 1: {np_ms / one_ms:.1f}x faster')
  print(f'ratio batched / batch-1 per video: {one_ms / per_video:.1f}x faster')
  if args.mirror_average:
    print(f'ratio mirror-averaged / plain at batch 1: {one_ms / plain_ms:.2f}x the time')
  print(f'ratio {args.frames} streaming steps / one batch-1 call: '
        f'{args.frames * step_ms / one_ms:.2f}x the time')
  print(f'load average at the end: {os.getloadavg()[0]:.1f}')
  if args.json:
    details = {
        'args': vars(args), 'num_params': num_params, 'host_init_s': init_s, 'compile_s': compile_s,
        'gflop_per_video': gflop,
        'median_best_ms': {name: (med, best) for name, med, best, _ in rows},
        'load_average_end': os.getloadavg()[0]
    }
    plain = plain_ms if args.mirror_average else None
    perf = table_rows(args, one_ms, per_video, step_ms, np_ms, plain, table.machine())
    table.write_json(args.json, perf, details)


def table_rows(args, one_ms, per_video, step_ms, np_ms, plain_ms, machine) -> list[dict]:
  """The printed ratios as table rows (ms medians; ``plain_ms``: None without mirror averaging)."""
  row = functools.partial(table.row, machine=machine)
  setting = f'{args.dtype}, T = {args.frames}, {args.classes} classes'
  sizes = (args.pose_widths, args.hand_widths, args.lstm_widths, args.head_width)
  if sizes != ((256,), (1024,), (1024, 1024, 1024), 1024):
    setting += (f', pose {args.pose_widths}, hands {args.hand_widths}, LSTMs '
                f'{args.lstm_widths}, fc {args.head_width}')
  if args.unroll != 1:
    setting += f', unroll {args.unroll}'
  if args.use_mask:
    setting += ', masked'
  if args.mirror_average:
    setting += ', mirror-averaged'
  one = f'CNN-LSTM batch-1 latency, jitted ({setting})'
  many = f'CNN-LSTM batch-{args.batch} throughput, jitted ({setting})'
  many_ours = f'{per_video:.2f} ms/video ({1e3 / per_video:.0f} videos/s)'
  thesis = f'thesis {THESIS_MS_PER_VIDEO} ms/video (GTX 1080)'
  goal = f'goal {GOAL_MS_PER_VIDEO} ms/video'
  rows = [
      row(one, f'{one_ms:.2f} ms/video', f'NumPy float32 forward, batch 1 {np_ms:.2f} ms/video',
          f'{np_ms / one_ms:.1f}x faster'),
      row(one, f'{one_ms:.2f} ms/video', thesis, f'{THESIS_MS_PER_VIDEO / one_ms:.1f}x faster'),
      row(one, f'{one_ms:.2f} ms/video', goal, f'{GOAL_MS_PER_VIDEO / one_ms:.2f}x faster'),
      row(many, many_ours, f'batch 1 {one_ms:.2f} ms/video', f'{one_ms / per_video:.1f}x faster'),
      row(many, many_ours, thesis, f'{THESIS_MS_PER_VIDEO / per_video:.1f}x faster'),
      row(many, many_ours, goal, f'{GOAL_MS_PER_VIDEO / per_video:.2f}x faster'),
  ]
  if plain_ms is not None:
    rows.append(
        row(one, f'{one_ms:.2f} ms/video', f'plain (no mirror), batch 1 {plain_ms:.2f} ms/video',
            f'{one_ms / plain_ms:.2f}x the time'))
  rows.append(
      row(f'CNN-LSTM streaming, {args.frames} steps at batch 1, jitted ({setting})',
          f'{args.frames * step_ms:.2f} ms ({step_ms:.2f} ms/frame)',
          f'one batch-1 call {one_ms:.2f} ms', f'{args.frames * step_ms / one_ms:.2f}x the time'))
  return rows


if __name__ == '__main__':
  main()
