"""The training loop shared by every model: phases, sharding, checkpoints, metrics.

    >>> task = Task(model=SmallCNN(10), splits={'train': tr, 'validation': va, 'test': te},
    ...             preprocess=preprocess, class_names=CLASSES)
    >>> summary = train_and_evaluate(config, workdir, task)

Config keys read here (see `gesture_jax/configs/static_synthetic.py`): ``seed``,
``train.{batch_size, eval_batch_size, log_every_steps, checkpoint_every_steps,
eval_every_epochs, label_smoothing, prefetch_to_device, input_workers}`` (batches put
on the devices that many steps ahead, default 2; training batches prepared by that many
grain worker processes, default 0: by a thread of this process),
``optim.{name, learning_rate, decay, momentum,
grad_clip_norm}``, ``phase_order`` and ``phases.<name>.{epochs, rules}``,
``checkpoint.{keep, best_metric, best_mode, every_epochs}`` (best_mode 'max'
by default, 'min' for a loss; every_epochs 1 by default), optionally ``train.early_stopping``
(`gesture_jax.train.early_stopping`).

`validate_config` checks these keys; tasks call it before they make or
prepare data, and `train_and_evaluate` calls it before it writes anything.

The loop, in the order things happen:
  1. setup: config check, device mesh (data parallel over all local
     devices), writers;
  2. init or resume: variables from the model (or pretrained), or the newest
     intact checkpoint (exact resume: the step fixes phase, epoch and batch);
  3. phases: each builds its masked optimizer once and compiles its step;
     epochs of steps, validation at the end of every
     ``train.eval_every_epochs``-th epoch (default 1) and of each phase
     (best-by-metric checkpoint, saved only when it is kept; early
     stopping ends training there), a checkpoint at the end of every
     ``checkpoint.every_epochs``-th epoch and of each phase, periodic logging
     and checkpoints. The steps' measurements stay on the device and are read
     back only on logging, checkpoint and epoch-end steps, so the host never
     makes the device wait in between;
     the NaN guard then checks every step since the last read-back;
  4. final evaluation of the best checkpoint on validation and test, and
     ``summary.json`` (with the task's own facts, `Task.summary`).

Why one module: like big_vision's ``train.py``, the loop is read top to
bottom in the order things happen; the config check, the read-back of the
measurements and the restore trees are steps of that loop used nowhere else.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import NamedSharding, PartitionSpec as P
from tqdm.auto import tqdm

from gesture_jax import config as config_lib
from gesture_jax import files, plots
from gesture_jax.data import pipeline
from gesture_jax.train import distributed
from gesture_jax.train import checkpoint as ckpt_lib
from gesture_jax.train import early_stopping, freeze
from gesture_jax.train import metrics as metrics_lib
from gesture_jax.train import steps

log = logging.getLogger(__name__)


class NonFiniteError(FloatingPointError):
  """Training produced a NaN/inf loss (the message says where and why)."""


@dataclasses.dataclass
class Task:
  """What the generic loop needs to know about a model and its data.

  Attributes:
    model: flax module with ``apply(vars, x, train, frozen, rngs)`` ->
      ``(logits, out)``.
    splits: 'train', 'validation' (and optionally 'test') sources.
    preprocess: pure ``(key, batch, consts, train) -> (inputs, labels)``;
      key is None when train is False.
    class_names: label names, index = class id.
    consts: constant arrays for preprocess (e.g. the background pool).
    init_variables: optional ``(rng, inputs) -> variables`` (pretrained
      weights); default is ``model.init``.
    meta: extra JSON-able facts saved with every checkpoint (e.g. input
      statistics for inference).
    loss_fn: optional ``(outputs, labels) -> per-example loss [N]`` for
      models that are not classifiers (e.g. the depth regressors); it
      replaces softmax cross-entropy in the train and eval steps, and the
      loop then reports losses only (no accuracy, no confusion matrices;
      ``class_names`` may be empty). Select the best checkpoint with
      ``checkpoint.best_metric='val/loss'`` and ``best_mode='min'``.
    summary: JSON-able facts about the run's data, merged into
      ``summary.json`` and the returned summary (e.g. ``{'bad_samples': 3}``,
      the frames skipped while preparing the data set); its keys must not
      be the loop's own (`SUMMARY_KEYS`).
  """

  model: Any
  splits: Mapping[str, Any]
  preprocess: Callable
  class_names: Sequence[str]
  consts: Any = dataclasses.field(default_factory=dict)
  init_variables: Callable | None = None
  meta: Mapping[str, Any] = dataclasses.field(default_factory=dict)
  loss_fn: Callable | None = None
  summary: Mapping[str, Any] = dataclasses.field(default_factory=dict)


# The keys of summary.json that the loop writes itself.
# Training batches put on the devices ahead of their step (train.prefetch_to_device).
DEVICE_PREFETCH = 2
SUMMARY_KEYS = ('workdir', 'final_step', 'best_step', 'classes', 'num_devices', 'phase_starts',
                'input_wait', 'phases', 'train_steps_per_s', 'early_stopped_at', 'validation',
                'test')


def make_optimizer(config: ml_collections.ConfigDict,
                   num_steps: int | None = None) -> optax.GradientTransformation:
  """Adam or SGD with a learning-rate schedule over one phase.

  Args:
    config: the ``optim`` block: name ('adam' | 'sgd'), learning_rate,
      schedule ('inverse_time': Keras-style lr / (1 + decay * step), SPEC 5,
      the default; 'cosine': linear warm-up over warmup_steps, then cosine
      decay to final_lr_fraction * lr at the end of the phase), decay,
      warmup_steps, final_lr_fraction, momentum (sgd), grad_clip_norm.
    num_steps: steps of the phase the optimizer serves (each phase builds its
      own optimizer, so the schedule's count restarts per phase, as Keras's
      does after a recompile); needed by 'cosine'.
  """
  lr, kind = config.learning_rate, config.get('schedule', 'inverse_time')
  if kind == 'inverse_time':
    decay = config.get('decay', 0.0)

    def schedule(count):
      return lr / (1.0 + decay * count)

  elif kind == 'cosine':
    warmup = int(config.get('warmup_steps', 0))
    if num_steps is None:
      raise ValueError("config.optim.schedule='cosine' needs the phase length (num_steps)")
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0 if warmup else lr, peak_value=lr, warmup_steps=warmup,
        decay_steps=max(int(num_steps),
                        warmup + 1), end_value=lr * config.get('final_lr_fraction', 0.0))
  else:
    raise config_lib.ConfigError(
        f"config.optim.schedule must be 'inverse_time' or 'cosine', got {kind!r}")
  if config.name == 'adam':
    tx = optax.adam(schedule)
  elif config.name == 'sgd':
    tx = optax.sgd(schedule, momentum=config.get('momentum', 0.0) or None)
  else:
    raise config_lib.ConfigError(f"config.optim.name must be 'adam' or 'sgd', got {config.name!r}")
  if config.get('grad_clip_norm', 0.0):
    tx = optax.chain(optax.clip_by_global_norm(config.grad_clip_norm), tx)
  return tx


@dataclasses.dataclass(frozen=True)
class Schedule:
  """Maps a global step to (phase, epoch, batch) for resumable iteration."""

  phase_names: tuple[str, ...]
  phase_epochs: tuple[int, ...]
  steps_per_epoch: int

  @property
  def phase_starts(self) -> tuple[int, ...]:
    starts, s = [], 0
    for e in self.phase_epochs:
      starts.append(s)
      s += e * self.steps_per_epoch
    return tuple(starts)

  @property
  def total_steps(self) -> int:
    return sum(self.phase_epochs) * self.steps_per_epoch

  def phase_of(self, step: int) -> int:
    starts = self.phase_starts
    for p in reversed(range(len(starts))):
      if step >= starts[p] and self.phase_epochs[p] > 0:
        return p
    return 0


# ------------------------------------------------------------------------------------------------
# Config validation: before any data is made or any file is written.
# ------------------------------------------------------------------------------------------------


def validate_config(config: ml_collections.ConfigDict, num_train_examples: int | None = None,
                    num_devices: int | None = None) -> None:
  """Checks every key the loop reads, so that a bad value fails in seconds.

  Tasks call this before they generate or prepare data; `train_and_evaluate`
  calls it again (with the training split's size) before it writes anything.

  Args:
    config: the experiment config (keys in the module docstring).
    num_train_examples: the training split's size, when known: a batch must fit.
    num_devices: devices the batch is split over (default: all local devices).

  Raises:
    ConfigError: one line naming the key and the problem.
  """
  num_devices = len(jax.devices()) if num_devices is None else int(num_devices)
  batch_size = _int_at_least(config, 'train.batch_size', 1)
  eval_batch_size = _int_at_least(config, 'train.eval_batch_size', 1, default=batch_size)
  for key, size in (('train.batch_size', batch_size), ('train.eval_batch_size', eval_batch_size)):
    if size % num_devices:
      raise config_lib.ConfigError(f'config.{key}={size} must be divisible by the '
                                   f'{num_devices} devices')
  if num_train_examples is not None and num_train_examples < batch_size:
    raise config_lib.ConfigError(f'config.train.batch_size={batch_size} is larger than the '
                                 f'training split ({num_train_examples} examples)')
  _int_at_least(config, 'train.log_every_steps', 1)
  _int_at_least(config, 'train.checkpoint_every_steps', 0, default=0)
  _int_at_least(config, 'train.eval_every_epochs', 1, default=1)
  _int_at_least(config, 'train.prefetch_to_device', 0, default=DEVICE_PREFETCH)
  _int_at_least(config, 'train.input_workers', 0, default=0)
  smoothing = _value(config, 'train.label_smoothing', default=0.0)
  if not isinstance(smoothing, (int, float)) or not 0.0 <= smoothing < 1.0:
    raise config_lib.ConfigError(f'config.train.label_smoothing={smoothing!r} must be in [0, 1)')
  _int_at_least(config, 'seed', 0)
  _int_at_least(config, 'checkpoint.keep', 1)
  _int_at_least(config, 'checkpoint.every_epochs', 1, default=1)
  mode = _value(config, 'checkpoint.best_mode', default='max')
  if mode not in ('max', 'min'):
    raise config_lib.ConfigError(f"config.checkpoint.best_mode must be 'max' or 'min', "
                                 f'got {mode!r}')
  lr = _value(config, 'optim.learning_rate')
  if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not lr > 0:
    raise config_lib.ConfigError(f'config.optim.learning_rate={lr!r} must be a positive number')
  _value(config, 'optim.name')
  make_optimizer(config.optim, num_steps=1)  # Name and schedule.

  order = _value(config, 'phase_order')
  if isinstance(order, str) or not order:
    raise config_lib.ConfigError(f'config.phase_order={order!r} must be a non-empty sequence '
                                 'of phase names')
  phases = _value(config, 'phases')
  for name in order:
    if name not in phases:
      raise config_lib.ConfigError(
          f"config.phase_order names '{name}' but config.phases has no such entry "
          f'(has: {", ".join(phases.keys())})')
  total = 0
  for name in order:
    total += _int_at_least(config, f'phases.{name}.epochs', 0)
    _value(config, f'phases.{name}.rules')
  if total == 0:
    raise config_lib.ConfigError(
        f'config.phases.{{{",".join(order)}}}.epochs are all 0: nothing would be trained '
        '(set at least one phase\'s epochs >= 1)')
  early_stopping.validate_config(config, order)


_REQUIRED = object()  # `_value`'s default: the key must be there.


def _value(config: ml_collections.ConfigDict, key: str, default: Any = _REQUIRED) -> Any:
  """``config.<key>`` for a dotted key; a missing key is an error naming it (or `default`)."""
  node = config
  for part in key.split('.'):
    if not isinstance(node, (Mapping, ml_collections.ConfigDict)) or part not in node:
      if default is _REQUIRED:
        raise config_lib.ConfigError(f'config.{key} is missing')
      return default
    node = node[part]
  return node


def _int_at_least(config: ml_collections.ConfigDict, key: str, minimum: int,
                  default: Any = _REQUIRED) -> int:
  value = _value(config, key, default)
  if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
    raise config_lib.ConfigError(f'config.{key}={value!r} must be an integer >= {minimum}')
  return int(value)


# ------------------------------------------------------------------------------------------------
# Measurements: read back from the device in batches of steps, checked there.
# ------------------------------------------------------------------------------------------------


def read_back(
    pending: Sequence[Mapping[str, jax.Array]], step: int, phase: str,
    batch_at: Callable[[int], Mapping[str, np.ndarray]] | None = None) -> dict[str, float]:
  """Reads the measurements of the steps since the last read-back and checks them.

  Args:
    pending: the train step's measurements (device arrays) of global steps
      ``step - len(pending) + 1 .. step``, oldest first.
    step: the global step count after the last of them.
    phase: the phase's name, for the message.
    batch_at: ``step index (0-based) -> that step's input batch``, to name the
      inputs that were not finite (the batches are a pure function of the
      step, so they need not be kept).

  Returns:
    The last step's measurements as floats.

  Raises:
    NonFiniteError: a loss or gradient norm was NaN/inf; names the step range
      since the last read-back, the first bad step and the probable cause.
  """
  values = jax.device_get(list(pending))
  first = step - len(values) + 1
  for offset, m in enumerate(values):
    loss = float(m['loss'])
    if np.isfinite(loss) and np.isfinite(float(m['grad_norm'])):
      continue
    bad_step = first + offset
    batch = batch_at(bad_step - 1) if batch_at is not None else {}
    bad = [
        k for k, v in batch.items()
        if np.issubdtype(np.asarray(v).dtype, np.floating) and not np.all(np.isfinite(v))
    ]
    cause = (f'the input batch of step {bad_step} has non-finite values in {bad}'
             if bad else 'the inputs were finite: the model diverged; lower the learning rate')
    where = f'at step {step}' if first == step else f'between steps {first} and {step}'
    raise NonFiniteError(f'non-finite loss {where} in phase {phase!r} (first at step '
                         f'{bad_step}: loss {loss}): {cause}. Training stopped; the last good '
                         'checkpoint is kept.')
  return {k: float(v) for k, v in values[-1].items()}


def evaluate(eval_fn, params, batch_stats, source, batch_size: int, consts, batch_sharding,
             desc: str = 'eval') -> dict[str, np.ndarray]:
  """Runs eval over a whole source; returns per-example labels, preds, probs, loss.

  ``eval_fn``'s outputs must be replicated (every process gets the whole
  batch's); each process reads only its rows of each batch.
  """
  labels, logits, losses = [], [], []
  n = len(source)
  total = pipeline.num_batches(n, batch_size, drop_remainder=False)
  rows = distributed.local_rows(batch_size) if jax.process_count() > 1 else None
  batches = pipeline.iterate_batches(source, batch_size, shuffle=False, drop_remainder=False,
                                     rows=rows)
  for b, batch in enumerate(
      tqdm(batches, total=total, desc=desc, leave=False, disable=total < 2 or
           not distributed.is_main())):
    batch.pop('valid')
    valid = b * batch_size + np.arange(batch_size) < n  # the global batch's (padding at the end)
    out = eval_fn(params, batch_stats, _put(batch, batch_sharding), consts)
    out = jax.device_get(out)
    labels.append(out['labels'][valid])
    logits.append(out['logits'][valid])
    losses.append(out['loss'][valid])
  logits = np.concatenate(logits)
  # Class predictions for classifiers ([N, C] logits); regressors' outputs as they are.
  preds = logits.argmax(-1) if logits.ndim == 2 else logits
  return {
      'labels': np.concatenate(labels), 'logits': logits, 'preds': preds,
      'loss': np.concatenate(losses)
  }


def eval_setup(task: Task, devices: Sequence[jax.Device] | None = None):
  """The jitted eval step of `task` over a data-parallel mesh, and its shardings.

  Returns:
    (eval_fn, replicated, data_sharding). The outputs are replicated, so that
    every process has the whole batch's (``evaluate``).
  """
  mesh = jax.sharding.Mesh(np.asarray(list(devices or jax.devices())), ('data',))
  replicated, data_sharding = NamedSharding(mesh, P()), NamedSharding(mesh, P('data'))
  eval_fn = jax.jit(steps.make_eval_step(task.model.apply, task.preprocess, task.loss_fn),
                    in_shardings=(replicated, replicated, data_sharding, replicated),
                    out_shardings=replicated)
  return eval_fn, replicated, data_sharding


def _put(batch, sharding):
  """A batch onto the mesh: one process's whole batch, or this process's rows of the global one."""
  if jax.process_count() > 1:
    return distributed.global_array(sharding, batch)
  return jax.device_put(batch, sharding)


def _ahead(items, n: int):
  """``items``, each produced ``n`` items before it is taken (batches on the device early)."""
  queue = collections.deque()
  for item in items:
    queue.append(item)
    if len(queue) > n:
      yield queue.popleft()
  yield from queue


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, task: Task, *,
                       devices: Sequence[jax.Device] | None = None,
                       interrupt_at_step: int | None = None, sync_every_step: bool = False) -> dict:
  """Trains through all phases (resuming if `workdir` has checkpoints), then evaluates.

  Args:
    config: the experiment config (keys in the module docstring).
    workdir: run directory; checkpoints, metrics and plots go here.
    task: model, data and preprocessing.
    devices: devices to shard the batch over (default: all local devices).
    interrupt_at_step: testing aid that simulates a kill: raises
      KeyboardInterrupt once this global step is reached (after any
      checkpoint of that step).
    sync_every_step: benchmark aid: read the measurements back after every
      step, as a loop that checks each loss on the host does (the device
      then waits for the host between steps).

  Returns:
    The summary dict (also written to ``workdir/summary.json``).

  Raises:
    ConfigError: a bad config value (before anything is written).
    NonFiniteError: a NaN/inf loss (the checkpoints before it are kept).
    DamagedCheckpointError, ModelMismatchError: the run folder cannot be
      resumed (see `gesture_jax.train.checkpoint`).
  """
  # ---------------------------------------------------------------- setup --
  devices = list(devices or jax.devices())
  multi = jax.process_count() > 1
  if multi and len(devices) != jax.device_count():
    raise ValueError(f'with {jax.process_count()} processes the mesh takes every device '
                     f'({jax.device_count()}), not {len(devices)}')
  main = distributed.is_main()
  train_src, val_src = task.splits['train'], task.splits['validation']
  validate_config(config, num_train_examples=len(train_src), num_devices=len(devices))
  clash = sorted(set(task.summary) & set(SUMMARY_KEYS))
  if clash:
    raise ValueError(f'Task.summary keys {clash} are written by the loop itself')
  files.check_writable_dir(workdir, '--workdir')
  mesh = jax.sharding.Mesh(np.asarray(devices), ('data',))
  replicated = NamedSharding(mesh, P())
  data_sharding = NamedSharding(mesh, P('data'))
  batch_size = config.train.batch_size
  eval_batch_size = config.train.get('eval_batch_size', batch_size)
  rows = distributed.local_rows(batch_size) if multi else None  # this process's rows
  device_ahead = config.train.get('prefetch_to_device', DEVICE_PREFETCH)
  input_workers = config.train.get('input_workers', 0)
  log_every = config.train.log_every_steps
  checkpoint_every = config.train.get('checkpoint_every_steps', 0)
  eval_every = config.train.get('eval_every_epochs', 1)
  save_every = config.checkpoint.get('every_epochs', 1)
  steps_per_epoch = pipeline.num_batches(len(train_src), batch_size)
  phase_names = tuple(config.phase_order)
  schedule = Schedule(phase_names, tuple(int(config.phases[n].epochs) for n in phase_names),
                      steps_per_epoch)
  seed = int(config.seed)
  consts = jax.device_put(task.consts, replicated)
  log.info('devices: %d (%s); %d steps/epoch; phases %s', len(devices), devices[0].platform,
           steps_per_epoch, dict(zip(phase_names, schedule.phase_epochs)))

  # -------------------------------------------------------- init / resume --
  first = train_src[np.arange(batch_size)]
  init_inputs, _ = task.preprocess(None, first, task.consts, False)
  init_rng, state_rng = jax.random.split(jax.random.PRNGKey(seed))
  if task.init_variables is not None:
    variables = task.init_variables(init_rng, init_inputs)
  else:
    variables = jax.jit(lambda r, x: task.model.init({'params': r, 'dropout': r}, x, train=False))(
        init_rng, init_inputs)
  variables = dict(variables)
  params, batch_stats = variables['params'], variables.get('batch_stats', {})

  def build_phase(p):
    rules = [tuple(r) for r in config.phases[phase_names[p]].rules]
    mask = freeze.trainable_mask(rules, params)
    phase_steps = schedule.phase_epochs[p] * steps_per_epoch
    tx = freeze.masked_optimizer(make_optimizer(config.optim, phase_steps), mask)
    return mask, tx

  batch_at = pipeline.StepBatches(train_src, batch_size, seed)  # step index -> its input batch

  def abstract_for(meta):  # The checkpoint's own phase fixes its optimizer state's tree.
    return abstract_state(config, params, batch_stats, int(meta['phase']))

  ckpt = ckpt_lib.Checkpointer(workdir, keep=config.checkpoint.keep,
                               best_metric=config.checkpoint.best_metric,
                               best_mode=config.checkpoint.get('best_mode', 'max'))
  writer = None
  bar = None
  try:
    restored = ckpt.restore_latest(abstract_for)
    stopper, stopping = early_stopping.from_config(config), early_stopping.initial_state()
    ckpt.discard_after(restored)
    if restored is None:
      start_step, state_phase = 0, schedule.phase_of(0)
      _, tx = build_phase(state_phase)
      state = {
          'params': params, 'batch_stats': batch_stats, 'opt_state': tx.init(params),
          'step': jnp.asarray(0, jnp.int32), 'rng': state_rng
      }
    else:
      start_step, state_phase = restored.step, int(restored.meta['phase'])
      stopping = dict(restored.meta.get('early_stopping', stopping))
      state = restored.state
      log.info('resumed from step %d (phase %s)', start_step, phase_names[state_phase])
    # Written only now: a folder that holds another model keeps its own config.
    if main:
      with files.atomic_write(os.path.join(workdir, 'config.json')) as f:
        f.write(config.to_json_best_effort(indent=2))
      writer = metrics_lib.MetricWriter(workdir, resume_step=start_step if restored else None)
    state = jax.device_put(state, replicated)

    def log_metrics(step, scalars):  # (process 0 writes the run's metrics)
      if writer is not None:
        writer.write(step, scalars)

    base_meta = {'class_names': list(task.class_names), **dict(task.meta)}

    def save(step, phase, metrics=None, latest=True):
      meta = {**base_meta, 'step': step, 'phase': phase, 'early_stopping': stopping}
      ckpt.save(step, state, meta=meta, metrics=metrics, latest=latest)

    eval_fn, _, _ = eval_setup(task, devices)

    # ------------------------------------------------------------- phases --
    step = start_step
    timed_steps, timed_s = 0, 0.0  # Training throughput, compile and evaluation left out.
    input_wait_s = 0.0  # Of timed_s: the host waiting for input batches.
    for p, phase in enumerate(phase_names):
      phase_end = schedule.phase_starts[p] + schedule.phase_epochs[p] * steps_per_epoch
      if stopping['stopped_at'] is not None:
        break  # Stopped early (maybe before a resume): the best checkpoint is the result.
      if step >= phase_end or schedule.phase_epochs[p] == 0:
        continue
      mask, tx = build_phase(p)
      frozen = freeze.frozen_blocks(mask)
      n_train, n_total = freeze.count(mask, params)
      log.info('phase %s: %d / %d parameters trainable; BatchNorm frozen in %s', phase, n_train,
               n_total, sorted(frozen))
      if p != state_phase:  # Keras-style recompile: new optimizer state per phase.
        state = dict(state, opt_state=jax.device_put(tx.init(state['params']), replicated))
        state_phase = p
      train_fn = jax.jit(
          steps.make_train_step(task.model.apply, tx, mask, frozen, task.preprocess,
                                config.train.get('label_smoothing', 0.0),
                                task.loss_fn), in_shardings=(replicated, data_sharding, replicated),
          out_shardings=(replicated, replicated), donate_argnums=0)
      bar = tqdm(total=phase_end - schedule.phase_starts[p],
                 initial=step - schedule.phase_starts[p],
                 desc=f'phase {p + 1}/{len(phase_names)} {phase}', unit='step', disable=not main)
      synced = None  # (time, step) of the last read-back; None until the step is compiled.
      pending = []  # Device measurements of the steps since the last read-back.
      while step < phase_end and stopping['stopped_at'] is None:
        batches = _ahead(
            (_put(b, data_sharding)
             for b in pipeline.iterate_steps(train_src, batch_size, seed=seed, start=step,
                                             stop=phase_end, rows=rows, workers=input_workers)),
            device_ahead)
        while True:
          # How long the host waits for the input (the answer to "is training
          # input-bound?"): counted in the timed windows, as the step time.
          waited = time.perf_counter()
          batch = next(batches, None)
          if batch is None:
            break
          if synced is not None:
            input_wait_s += time.perf_counter() - waited
          state, m = train_fn(state, batch, consts)
          pending.append(m)
          step += 1
          bar.update(1)
          epoch_end = step % steps_per_epoch == 0
          validate_now = epoch_end and (step // steps_per_epoch % eval_every == 0 or
                                        step >= phase_end)
          log_now = step % log_every == 0 or epoch_end
          save_now = (epoch_end and
                      (step // steps_per_epoch % save_every == 0 or step >= phase_end)) or bool(
                          checkpoint_every and step % checkpoint_every == 0)
          stop_now = interrupt_at_step is not None and step >= interrupt_at_step
          if not (log_now or save_now or stop_now or sync_every_step):
            continue  # The host queues the next step; the device never waits for it.
          # Before any checkpoint: a non-finite state is never saved.
          last = read_back(pending, step, phase, batch_at)
          pending = []
          now = time.perf_counter()
          if synced is not None:
            timed_steps, timed_s = timed_steps + step - synced[1], timed_s + now - synced[0]
            if log_now:
              shown = {k: f'{last[k]:.3f}' for k in ('loss', 'accuracy') if k in last}
              bar.set_postfix(**shown,
                              ex_per_s=f'{timed_steps * batch_size / max(timed_s, 1e-9):.0f}',
                              input_wait=f'{input_wait_s / max(timed_s, 1e-9):.0%}')
          synced = (now, step)
          if log_now:
            # The logged step's own measurements (as big_vision), so a resumed
            # run writes exactly the records an uninterrupted one writes.
            log_metrics(step, {**{f'train/{k}': v for k, v in last.items()}, 'train/phase': p})
          if validate_now:
            res = evaluate(eval_fn, state['params'], state['batch_stats'], val_src, eval_batch_size,
                           consts, data_sharding, desc='validation')
            val = {'val/loss': float(res['loss'].mean())}
            if task.loss_fn is None:
              val['val/accuracy'] = float(np.mean(res['preds'] == res['labels']))
            log_metrics(step, val)
            stopping = early_stopping.update(stopper, stopping, val, phase, step)
            if stopping['stopped_at'] is not None:
              log.info(
                  'early stopping at step %d: no %s improvement over %.4f (step %s) in %d '
                  'validations', step, stopper.monitor, stopping['best'], stopping['best_step'],
                  stopper.patience)
            # (The latest series also holds a stop, so that a re-run ends there too.)
            save(step, p, metrics=val, latest=save_now or stopping['stopped_at'] is not None)
          elif save_now:
            save(step, p)
          if save_now or validate_now:
            synced = (time.perf_counter(), step)  # Evaluation and saving are not training.
          if stop_now:
            raise KeyboardInterrupt(f'interrupted at step {step} (testing aid)')
          if step >= phase_end or stopping['stopped_at'] is not None:
            break
      bar.close()
    ckpt.wait()
    if writer is not None:
      writer.close()

    # --------------------------------------------------- final evaluation --
    best = ckpt.restore_best(abstract_for)
    final = state if best is None else best.state
  finally:
    ckpt.close()  # Finishes pending saves: the last good checkpoint stays intact.
    if writer is not None:
      writer.close()
    if bar is not None:
      bar.close()
  summary = {
      'workdir': os.path.abspath(workdir),
      'final_step': step,
      'best_step': None if best is None else best.step,
      'classes': list(task.class_names),
      'num_devices': len(devices),
      'phase_starts': list(schedule.phase_starts),
      'phases': list(phase_names),
      'train_steps_per_s': timed_steps / timed_s if timed_s else None,
      # Input-bound when the host waits for batches for much of the step time.
      'input_wait': {
          'seconds': input_wait_s, 'train_seconds': timed_s,
          'fraction': input_wait_s / timed_s if timed_s else None,
          'ms_per_step': 1e3 * input_wait_s / timed_steps if timed_steps else None
      },
      'early_stopped_at': stopping['stopped_at']
  }
  summary.update(evaluate_splits(config, workdir, task, final, devices=devices))
  summary.update(task.summary)
  if main:
    plots.save_curves_png(metrics_lib.read_metrics(writer.path),
                          os.path.join(workdir, 'curves.png'), schedule.phase_starts)
    files.write_json(os.path.join(workdir, 'summary.json'), summary)
  return summary


def evaluate_splits(config: ml_collections.ConfigDict, workdir: str, task: Task, state,
                    splits: Sequence[str] = ('validation', 'test'),
                    devices: Sequence[jax.Device] | None = None) -> dict:
  """Accuracy, per-class accuracy, confusion matrix (+ PNG) per split of `task`.

  With ``task.loss_fn`` set (not a classifier) only the mean loss and the
  number of examples per split.
  """
  eval_fn, replicated, data_sharding = eval_setup(task, devices)
  state = jax.device_put(state, replicated)
  consts = jax.device_put(task.consts, replicated)
  batch_size = config.train.get('eval_batch_size', config.train.batch_size)
  out = {}
  for split in splits:
    if split not in task.splits or len(task.splits[split]) == 0:
      continue
    res = evaluate(eval_fn, state['params'], state['batch_stats'], task.splits[split], batch_size,
                   consts, data_sharding, desc=split)
    if task.loss_fn is not None:
      out[split] = {'loss': float(res['loss'].mean()), 'num_examples': int(len(res['loss']))}
      continue
    cm = metrics_lib.confusion_matrix(res['labels'], res['preds'], len(task.class_names))
    report = metrics_lib.classification_report(cm, task.class_names)
    out[split] = {
        'accuracy': report['accuracy'], 'num_examples': report['num_examples'],
        'loss': float(res['loss'].mean()), 'per_class': report['per_class'],
        'confusion_matrix': cm.tolist()
    }
    if distributed.is_main():
      plots.save_confusion_png(cm, task.class_names,
                               os.path.join(workdir, f'confusion_matrix_{split}.png'),
                               title=f'Normalized confusion matrix ({split})')
  return out


def abstract_state(config: ml_collections.ConfigDict, params, batch_stats, phase: int):
  """The train state's tree (shapes only) in `phase` (index into ``config.phase_order``).

  The optimizer state depends on the phase's trainable mask (frozen leaves
  keep none), so a checkpoint is restored into the tree of its own phase.
  """
  rules = [tuple(r) for r in config.phases[config.phase_order[phase]].rules]
  # Only the optimizer state's structure matters here, not the schedule.
  tx = freeze.masked_optimizer(make_optimizer(config.optim, num_steps=1),
                               freeze.trainable_mask(rules, params))

  def shapes(tree):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), tree)

  return {
      'params': shapes(params), 'batch_stats': shapes(batch_stats),
      'opt_state': jax.eval_shape(tx.init, params), 'step': jax.ShapeDtypeStruct(
          (), jnp.int32), 'rng': jax.eval_shape(lambda: jax.random.PRNGKey(0))
  }


def restore_for_eval(config: ml_collections.ConfigDict, workdir: str, task: Task,
                     which: str = 'best'):
  """The best (or latest) checkpointed state of a finished or running run.

  Returns:
    (state, meta).

  Raises:
    FileNotFoundError: no such checkpoint.
    DamagedCheckpointError, ModelMismatchError (ValueErrors): see
      `gesture_jax.train.checkpoint`.
  """
  first = task.splits['train'][np.arange(min(2, len(task.splits['train'])))]
  inputs, _ = task.preprocess(None, first, task.consts, False)
  variables = jax.eval_shape(lambda: task.model.init(
      {'params': jax.random.PRNGKey(0), 'dropout': jax.random.PRNGKey(0)}, inputs, train=False))
  params, batch_stats = variables['params'], variables.get('batch_stats', {})

  def abstract_for(meta):
    return abstract_state(config, params, batch_stats, int(meta['phase']))

  ckpt = ckpt_lib.Checkpointer(workdir, keep=config.checkpoint.keep,
                               best_metric=config.checkpoint.best_metric,
                               best_mode=config.checkpoint.get('best_mode', 'max'))
  try:
    restored = (ckpt.restore_best(abstract_for)
                if which == 'best' else ckpt.restore_latest(abstract_for))
  finally:
    ckpt.close()
  if restored is None:
    raise FileNotFoundError(f'no {which} checkpoint under {workdir}')
  return restored.state, restored.meta
