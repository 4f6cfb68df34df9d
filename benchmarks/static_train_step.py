"""Static-gesture train-step throughput and MFU: SmallCNN dtypes and conv paths; Inception V3.

``--model small_cnn`` (the demo's model, `gesture_jax/configs/static_synthetic.py`
'quick': 64x64, batch 64, two convs per block, Adam) times, side by side in
one process, the train step (forward, cross-entropy, backward, Adam update)
in float32 with the current convolutions, in float32 with the former
convolution path (``cpu_conv.conv2d(f32_method='im2col')``: whole-batch
im2col matmuls from 32 input channels, XLA's convolution below), and in
bfloat16 (im2col matmuls; AMX on Xeons), and prints the compute dtype that
``model.dtype='auto'`` picks on this machine. ``--augment`` adds the demo's
augmentation (`gesture_jax.data.augment.augment_batch`) to every step, as in
the real train step.

``--model inception_v3`` times one optimizer step (forward, cross-entropy,
backward, SGD-momentum update, BatchNorm statistics) of our `InceptionV3`
and of Keras 3's ``keras.applications.InceptionV3`` with the same head (GAP
-> Dense(1024, relu) -> Dropout(0.5) -> Dense(classes)), same batch,
resolution and optimizer, and prints images/s and the ratio. Keras with the
TensorFlow backend is run in a subprocess when tensorflow is installed.

``--dtypes bfloat16,float32`` times our InceptionV3 in each of these compute
dtypes side by side (the first is the figure, the others its baselines; with
``--skip-keras`` the only ones), e.g. on a GPU, where Keras is not installed.

Rounds alternate between the contestants so that load from other processes
hits them alike; the best and median step of each are reported, with the
CPU model and the load.

MFU (model FLOP utilization) of our contestants: the FLOPs of one step from
XLA's cost analysis of the compiled train step (``compiled.cost_analysis()``;
where that counts under half of what the cost analysis of the lowered,
unoptimized program does -- e.g. convolutions that became library calls --
the lowered count), divided by the median step time and by the device's
dense peak FLOP/s for the compute dtype (`PEAK_TFLOPS`: bf16 tensor cores,
float32 without them, TF32 beside it: XLA may run float32 convolutions on
TF32 tensor cores at JAX's default precision, so float32 MFU can pass 100%
of the float32 peak). 'n/a' where the device has no entry (CPUs).

    PYTHONPATH=. python benchmarks/static_train_step.py --model small_cnn [--augment]
    PYTHONPATH=. python benchmarks/static_train_step.py                   # 224, batch 8, f32
    PYTHONPATH=. python benchmarks/static_train_step.py --dtype bfloat16  # bf16 compute (AMX)
    PYTHONPATH=. python benchmarks/static_train_step.py --dtypes bfloat16,float32 --skip-keras
    PYTHONPATH=. python benchmarks/static_train_step.py --json t.json     # also write the table

Not a test: prints numbers, never fails on them.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import time
from typing import Callable, NamedTuple

DTYPES = ('float32', 'bfloat16')

# Dense peak FLOP/s (TFLOP/s, no sparsity) by `jax.Device.device_kind`: the
# first entry whose name is in the device kind. bf16: tensor cores; float32:
# the CUDA cores (no tensor cores); tf32: the tensor cores' TF32 (what XLA
# may use for float32 convolutions and matmuls at JAX's default precision).
# NVIDIA's data sheets; the H200 is the H100's chip with more memory.
PEAK_TFLOPS = (
    ('H100 PCIe', {'bfloat16': 756.0, 'float32': 51.2, 'tf32': 378.0}),
    ('H100 NVL', {'bfloat16': 835.0, 'float32': 60.0, 'tf32': 418.0}),
    ('H100', {'bfloat16': 989.4, 'float32': 66.9, 'tf32': 494.7}),  # SXM, '... 80GB HBM3'
    ('H200', {'bfloat16': 989.4, 'float32': 66.9, 'tf32': 494.7}),  # (GH200 too)
    ('A100', {'bfloat16': 312.0, 'float32': 19.5, 'tf32': 156.0}),
)


class Contestant(NamedTuple):
  """One timed train step: ``run()`` does a step and blocks."""
  name: str
  run: Callable[[], None]
  flops: float | None = None  # per step (None: not counted, e.g. Keras)
  dtype: str | None = None  # the compute dtype, for the peak FLOP/s (None: no MFU)
  flops_source: str = ''


def peak_flops(device_kind: str, dtype: str) -> float | None:
  """Dense peak FLOP/s of `device_kind` for `dtype` ('bfloat16', 'float32', 'tf32'), or None."""
  for name, peaks in PEAK_TFLOPS:
    if name.lower() in device_kind.lower():
      return 1e12 * peaks[dtype] if dtype in peaks else None
  return None


def cost_flops(cost) -> float | None:
  """The 'flops' of a ``cost_analysis()`` result (a dict, or a list of dicts; None if absent)."""
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else None
  try:
    flops = float(cost['flops'])
  except (TypeError, KeyError, ValueError):
    return None
  return flops if flops > 0 else None


def step_flops(lowered, compiled) -> tuple[float | None, str]:
  """(FLOPs of one step, where they come from) by XLA's cost analysis.

  The compiled program's count, unless it is under half of the lowered
  (unoptimized) program's -- a backend whose library calls (cuDNN
  convolutions, cuBLAS matmuls) its cost analysis does not count -- then the
  lowered count. A while loop's body counts once (unroll loops to count them).
  """
  counts = {}
  for name, stage in (('compiled', compiled), ('lowered', lowered)):
    try:
      counts[name] = cost_flops(stage.cost_analysis())
    except Exception as e:  # pylint: disable=broad-except  (a backend without cost analysis)
      print(f'  cost analysis of the {name} step failed: {type(e).__name__}: {e}', flush=True)
      counts[name] = None
  got, low = counts['compiled'], counts['lowered']
  if got and (not low or got >= 0.5 * low):
    return got, f'XLA cost analysis of the compiled step; lowered: {low or 0:.4g}'
  if low:
    return low, f'XLA cost analysis of the lowered step; compiled: {got or 0:.4g}'
  return None, 'no cost analysis'


def device_kind() -> str:
  import jax
  return jax.devices()[0].device_kind


def mfu(flops: float | None, seconds: float, dtype: str, kind: str | None = None) -> float | None:
  """Achieved FLOP/s (``flops / seconds``) over the device's peak for `dtype`; None if unknown."""
  peak = peak_flops(kind or device_kind(), dtype)
  if not flops or not peak or not seconds > 0:
    return None
  return flops / seconds / peak


def mfu_text(flops: float | None, seconds: float, dtype: str, kind: str | None = None) -> str:
  """'MFU 41.3% of bf16 peak 989 TFLOP/s' (float32: also of TF32), or 'MFU n/a (...)'."""
  kind = kind or device_kind()
  if not flops:
    return 'MFU n/a (no FLOP count)'
  peak = peak_flops(kind, dtype)
  if not peak:
    return f'MFU n/a (no peak FLOP/s for {kind})'
  short = {'bfloat16': 'bf16', 'float32': 'f32'}[dtype]
  text = f'MFU {100 * flops / seconds / peak:.1f}% of {short} peak {peak / 1e12:.0f} TFLOP/s'
  tf32 = peak_flops(kind, 'tf32') if dtype == 'float32' else None
  if tf32:
    text += f' ({100 * flops / seconds / tf32:.1f}% of tf32 {tf32 / 1e12:.0f})'
  return text


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  p.add_argument('--model', choices=('inception_v3', 'small_cnn'), default='inception_v3')
  p.add_argument('--batch', type=int, default=None, help='default: 8 (inception_v3), 64')
  p.add_argument('--size', type=int, default=None, help='default: 224 (inception_v3), 64')
  p.add_argument('--augment', action='store_true',
                 help="small_cnn: the demo's augmentation inside every step")
  p.add_argument('--former-convs', action='store_true',
                 help='inception_v3, float32: also time the former convolution path')
  p.add_argument('--dump-hlo', default='',
                 help='small_cnn: write each step\'s optimized HLO to PREFIX.<dtype>.<method>.txt')
  p.add_argument('--classes', type=int, default=10)
  p.add_argument('--steps', type=int, default=4, help='timed steps per round')
  p.add_argument('--rounds', type=int, default=3, help='alternating rounds per contestant')
  p.add_argument('--dtype', choices=DTYPES, default='float32',
                 help='compute dtype of our model (params stay float32)')
  p.add_argument(
      '--dtypes', default='', help='inception_v3: comma-separated compute dtypes of our model, '
      'timed side by side (the first is the figure, the others its baselines); default: --dtype')
  p.add_argument('--keras-policy', default='float32',
                 help="Keras dtype policy, e.g. 'float32' or 'mixed_bfloat16'")
  p.add_argument('--skip-keras', action='store_true')
  p.add_argument(
      '--tf-python', default=sys.executable,
      help='Python with tensorflow + keras for the Keras-TF contestant (default: '
      'this one); lets TensorFlow live in its own virtualenv')
  p.add_argument('--json', default='', help='also write the table (and details) here')
  p.add_argument('--only-keras', action='store_true', help=argparse.SUPPRESS)
  args = p.parse_args(argv)
  small = args.model == 'small_cnn'
  args.batch = args.batch or (64 if small else 8)
  args.size = args.size or (64 if small else 224)
  args.dtypes = [d.strip() for d in args.dtypes.split(',') if d.strip()] or [args.dtype]
  unknown = sorted(set(args.dtypes) - set(DTYPES))
  if unknown or len(set(args.dtypes)) != len(args.dtypes):
    p.error(f'--dtypes: distinct names from {DTYPES}, got {",".join(args.dtypes)}')
  args.dtype = args.dtypes[0]
  return args


def make_batch(args):
  import numpy as np
  rng = np.random.default_rng(0)
  x = rng.uniform(-1, 1, (args.batch, args.size, args.size, 3)).astype(np.float32)
  y = (np.arange(args.batch) % args.classes).astype(np.int32)
  return x, y


# ----------------------------------------------------------------------------
# Our train step: a small local pure step (the engine's step does the same).
# ----------------------------------------------------------------------------


@contextlib.contextmanager
def conv_path(f32_method):
  """Traces `layers.conv2d` with ``cpu_conv.conv2d(f32_method=...)`` inside the block."""
  from gesture_jax.models import cpu_conv, layers
  original = layers.cpu_conv.conv2d
  layers.cpu_conv.conv2d = functools.partial(cpu_conv.conv2d, f32_method=f32_method)
  try:
    yield
  finally:
    layers.cpu_conv.conv2d = original


_INIT = {}  # (classes, size) -> our InceptionV3's initial variables, shared by the contestants


def ours(args, f32_method='xla_chunked_wgrad'):
  """Our InceptionV3 train step in ``args.dtype``, compiled: a `Contestant`."""
  import jax
  import jax.numpy as jnp
  import optax

  from gesture_jax.models.inception_v3 import InceptionV3

  dtype = jnp.bfloat16 if args.dtype == 'bfloat16' else jnp.float32
  model = InceptionV3(args.classes, dtype=dtype)
  tx = optax.sgd(0.01, momentum=0.9)
  x_np, y_np = make_batch(args)
  x, y = jnp.asarray(x_np), jnp.asarray(y_np)
  if (args.classes, args.size) not in _INIT:  # (the tree and values do not depend on the dtype)
    _INIT[args.classes, args.size] = jax.jit(model.init)(jax.random.key(0), x[:1])
  variables = jax.tree.map(jnp.copy, _INIT[args.classes, args.size])  # (own buffers: donated)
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

  key = jax.random.key(1)
  start = time.perf_counter()
  with conv_path(f32_method):  # The convolution path is fixed when the step is traced.
    lowered = jax.jit(train_step, donate_argnums=(0, 1, 2)).lower(*state, x, y, key)
    step = lowered.compile()
  flops, source = step_flops(lowered, step)
  holder = {'state': state}

  def run():
    *new_state, loss = step(*holder['state'], x, y, key)
    jax.block_until_ready(loss)
    holder['state'] = tuple(new_state)

  former = ', former convs' if f32_method == 'im2col' and args.dtype == 'float32' else ''
  name = f'gesture_jax InceptionV3 ({args.dtype}{former})'
  print(
      f'  {name}: compiled in {time.perf_counter() - start:.1f} s, '
      f'{flops / 1e9 if flops else float("nan"):.1f} GFLOP per step ({source})', flush=True)
  return Contestant(name, run, flops, args.dtype, source)


# ----------------------------------------------------------------------------
# SmallCNN: the demo's model, float32 (current and former convolutions), bf16.
# ----------------------------------------------------------------------------


def small_cnn_step(args, dtype_name, f32_method):
  """The demo's SmallCNN train step, compiled: a `Contestant`."""
  import jax
  import jax.numpy as jnp
  import numpy as np
  import optax

  from gesture_jax.configs import static_synthetic
  from gesture_jax.data import augment
  from gesture_jax.models import classifier, preprocessing
  from gesture_jax.tasks import static_gestures

  config = static_synthetic.get_config('quick')
  config.model.dtype = dtype_name
  model = classifier.build_classifier(config.model, args.classes)
  tx = optax.adam(1e-3)
  rng = np.random.default_rng(0)
  n, size = args.batch, args.size
  images = jnp.asarray(rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8))
  depth = np.full((n, size, size), 3.0, np.float32)
  depth[:, size // 4:-size // 4, size // 3:-size // 3] = 1.5  # a hand-shaped near region
  depth, wrist = jnp.asarray(depth), jnp.full((n,), 1.5, jnp.float32)
  pool = jnp.asarray(rng.integers(0, 256, (16, size, size, 3), dtype=np.uint8))
  labels = jnp.asarray(np.arange(n) % args.classes, jnp.int32)
  aug = static_gestures.augment_config(config)

  def train_step(params, opt_state, key):
    aug_key, dropout_key = jax.random.split(key)
    if args.augment:
      x = augment.augment_batch(aug_key, images, depth, wrist, pool, aug)
    else:
      x = images.astype(jnp.float32)
    x = preprocessing.classifier_inputs(x)

    def loss_fn(params):
      logits, _ = model.apply({'params': params}, x, train=True, rngs={'dropout': dropout_key})
      return optax.softmax_cross_entropy_with_integer_labels(logits, labels).mean()

    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss

  params = jax.jit(model.init)(jax.random.key(0), images[:1].astype(jnp.float32))['params']
  state = (params, tx.init(params))
  with conv_path(f32_method):  # The convolution path is fixed when the step is traced.
    lowered = jax.jit(train_step, donate_argnums=(0, 1)).lower(*state, jax.random.key(1))
    step = lowered.compile()
    if args.dump_hlo:  # The optimized HLO, to map profiler op names to layers.
      with open(f'{args.dump_hlo}.{dtype_name}.{f32_method}.txt', 'w') as f:
        f.write(step.as_text())
  holder = {'state': state, 'i': 0}

  def run():
    holder['i'] += 1
    *new_state, loss = step(*holder['state'], jax.random.key(holder['i']))
    jax.block_until_ready(loss)
    holder['state'] = tuple(new_state)

  convs = 'im2col matmuls' if model.dtype == jnp.bfloat16 else {
      'im2col': 'former convs (im2col)', 'xla_chunked_wgrad': 'XLA conv + chunked wgrad'
  }[f32_method]
  flops, source = step_flops(lowered, step)
  return Contestant(f'SmallCNN {jnp.dtype(model.dtype).name}, {convs}', run, flops,
                    jnp.dtype(model.dtype).name, source)


def small_cnn_contestants(args):
  """[Contestant]: float32 now, float32 former path (the baseline), bfloat16."""
  return [
      small_cnn_step(args, 'float32', 'xla_chunked_wgrad'),
      small_cnn_step(args, 'float32', 'im2col'),
      small_cnn_step(args, 'bfloat16', 'xla_chunked_wgrad'),
  ]


# ----------------------------------------------------------------------------
# Keras 3 reference.
# ----------------------------------------------------------------------------


def keras_model(args):
  """Keras 3's InceptionV3 train step with the configured backend: a `Contestant`."""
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

  return Contestant(f'Keras {keras.__version__} {keras.backend.backend()} ({args.keras_policy})',
                    run)


# ----------------------------------------------------------------------------
# Timing.
# ----------------------------------------------------------------------------


def time_contestants(contestants, args):
  """Warm up each, then alternate rounds; returns {name: [seconds per step]}.

  Args:
    contestants: (name, run) pairs (`Contestant` is one).
    args: with ``steps`` (timed steps per round) and ``rounds``.
  """
  times = {}
  for name, run, *_ in contestants:
    t = time.perf_counter()
    run()  # compile
    run()
    print(f'  {name}: warm-up (compile + 1 step) {time.perf_counter() - t:.1f} s', flush=True)
    times[name] = []
  for _ in range(args.rounds):
    for name, run, *_ in contestants:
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


def summary(name, seconds, batch, contestant=None):
  """Best and median images/s and ms; with a `Contestant`, its FLOPs and MFU (median step)."""
  best, median = min(seconds), statistics.median(seconds)
  out = {
      'name': name, 'best_img_s': batch / best, 'median_img_s': batch / median,
      'best_ms': 1e3 * best, 'median_ms': 1e3 * median
  }
  if contestant is not None and contestant.dtype:
    flops, dtype = contestant.flops, contestant.dtype
    out.update({
        'dtype': dtype, 'gflop_per_step': flops / 1e9 if flops else None,
        'flops_source': contestant.flops_source, 'device_kind': device_kind(),
        'achieved_tflop_s': flops / median / 1e12 if flops else None,
        'mfu': mfu(flops, median, dtype), 'mfu_text': mfu_text(flops, median, dtype)
    })
  return out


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
    keras_step = keras_model(args)
    times = time_contestants([keras_step], args)
    print('RESULT ' + json.dumps(summary(keras_step.name, times[keras_step.name], args.batch)))
    return
  os.environ.setdefault('KERAS_BACKEND', 'jax')
  if os.environ['KERAS_BACKEND'] != 'jax':
    raise SystemExit('run with KERAS_BACKEND=jax (or unset); TF runs in a subprocess')
  import jax

  # (Imported here, like gesture_jax: the Keras-TF child may run in a Python without them.)
  import table
  from gesture_jax import precision
  cpuinfo = precision.read_cpuinfo()
  flags = precision.parse_cpu_flags(cpuinfo)
  auto, reason = precision.choose('auto', backend=jax.default_backend(), cpu_flags=flags)
  bf16_flags = sorted(set(precision.BF16_CPU_FLAGS) & flags) or 'none'
  print(
      f'CPU: {precision.parse_cpu_model(cpuinfo) or "unknown"} (bf16 flags: {bf16_flags}); '
      f"model.dtype='auto' -> {auto.name}: {reason}", flush=True)
  optimizer = 'Adam' if args.model == 'small_cnn' else 'SGD momentum'
  print(
      f'{args.model} train step, batch {args.batch}, {args.size}x{args.size}, {args.classes} '
      f'classes, {optimizer}{", with augmentation" if args.augment else ""}, '
      f'{jax.device_count()} x {jax.devices()[0].device_kind}, '
      f'{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}', flush=True)
  if args.model == 'small_cnn':
    contestants = small_cnn_contestants(args)
    args.skip_keras = True
  else:
    contestants = []
    for dtype in args.dtypes:
      contestants.append(ours(argparse.Namespace(**dict(vars(args), dtype=dtype))))
      if args.former_convs and dtype == 'float32':
        contestants.append(ours(argparse.Namespace(**dict(vars(args), dtype=dtype)), 'im2col'))
    if not args.skip_keras:
      contestants.append(keras_model(args))
  before = cpu_times()
  times = time_contestants(contestants, args)
  after = cpu_times()
  results = [summary(c.name, times[c.name], args.batch, c) for c in contestants]
  tf_result, tf_note = (None, 'skipped (--skip-keras)') if args.skip_keras else \
      keras_tf_subprocess(args)
  if tf_result:
    results.append(tf_result)
  print(f'\n{"model":46s} {"best img/s":>10s} {"median img/s":>12s} {"best ms":>9s} '
        f'{"GFLOP/step":>10s}  MFU (median step)')
  for r in results:
    gflop = f'{r["gflop_per_step"]:10.1f}' if r.get('gflop_per_step') else f'{"-":>10s}'
    print(f'{r["name"]:46s} {r["best_img_s"]:10.2f} {r["median_img_s"]:12.2f} '
          f'{r["best_ms"]:9.0f} {gflop}  {r.get("mfu_text", "n/a (not counted)")}')
  if tf_result is None and args.model == 'inception_v3':
    print(f'{"Keras tensorflow":46s} {tf_note}')
  ref = results[0]
  setting = (f'{args.model} train step ({optimizer}{", with augmentation" if args.augment else ""}'
             f'), batch {args.batch}, {args.size}x{args.size}, {args.classes} classes')
  rows = []

  def figures(r):  # img/s, with the MFU where counted
    mfu_part = f'; {r["mfu_text"]}' if 'mfu_text' in r else ''
    return f'{r["best_img_s"]:.2f} / {r["median_img_s"]:.2f} img/s{mfu_part}'

  for r in results[1:]:
    print(f'ratio {ref["name"]} / {r["name"]}: '
          f'{ref["best_img_s"] / r["best_img_s"]:.2f}x best, '
          f'{ref["median_img_s"] / r["median_img_s"]:.2f}x median')
    rows.append(
        table.row(
            f'{setting}: {ref["name"]}, best / median', figures(ref), f'{r["name"]} {figures(r)}',
            f'{ref["best_img_s"] / r["best_img_s"]:.2f}x best, '
            f'{ref["median_img_s"] / r["median_img_s"]:.2f}x median', table.machine()))
  if len(results) == 1:  # (no baseline ran: the figure and its MFU alone)
    rows.append(
        table.row(f'{setting}: {ref["name"]}, best / median', figures(ref),
                  'none (one dtype, --skip-keras)', 'n/a', table.machine()))
  note = ''
  if before and after:
    busy, steal = after[0] - before[0], after[1] - before[1]
    note = f', hypervisor steal {100 * steal / max(busy + steal, 1):.0f}% of CPU time'
  print(f'load average at the end: {os.getloadavg()[0]:.1f}{note} '
        '(load and steal slow both contestants alike)')
  if args.json:
    details = {
        'args': vars(args), 'auto_dtype': auto.name, 'auto_reason': reason, 'results': results,
        'keras_tensorflow': tf_note or 'ran', 'steal_note': note.lstrip(', ')
    }
    table.write_json(args.json, rows, details)


if __name__ == '__main__':
  main()
