"""The training loop shared by every model: phases, sharding, checkpoints, metrics.

    >>> task = Task(model=SmallCNN(10), splits={'train': tr, 'validation': va, 'test': te},
    ...             preprocess=preprocess, class_names=CLASSES)
    >>> summary = train_and_evaluate(config, workdir, task)

Config keys read here (see `experiments/static_synthetic.py`): ``seed``,
``train.{batch_size, eval_batch_size, log_every_steps, checkpoint_every_steps,
label_smoothing}``, ``optim.{name, learning_rate, decay, momentum,
grad_clip_norm}``, ``phase_order`` and ``phases.<name>.{epochs, rules}``,
``checkpoint.{keep, best_metric, best_mode}`` (best_mode 'max' by default;
'min' for a loss).

The loop, in the order things happen:
  1. setup: device mesh (data parallel over all local devices), writers;
  2. init or resume: variables from the model (or pretrained), or the latest
     checkpoint (exact resume: the step fixes phase, epoch and batch);
  3. phases: each builds its masked optimizer once and compiles its step;
     epochs of steps with a NaN guard, periodic logging and checkpoints,
     validation at each epoch end (best-by-metric checkpoint);
  4. final evaluation of the best checkpoint on validation and test.
"""

from __future__ import annotations

import dataclasses
import json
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

from gesture_jax import plots
from gesture_jax.data import pipeline
from gesture_jax.train import checkpoint as ckpt_lib
from gesture_jax.train import freeze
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
  """

  model: Any
  splits: Mapping[str, Any]
  preprocess: Callable
  class_names: Sequence[str]
  consts: Any = dataclasses.field(default_factory=dict)
  init_variables: Callable | None = None
  meta: Mapping[str, Any] = dataclasses.field(default_factory=dict)
  loss_fn: Callable | None = None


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
    schedule = lambda count: lr / (1.0 + decay * count)
  elif kind == 'cosine':
    warmup = int(config.get('warmup_steps', 0))
    if num_steps is None:
      raise ValueError("optim.schedule='cosine' needs the phase length (num_steps)")
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0 if warmup else lr, peak_value=lr, warmup_steps=warmup,
        decay_steps=max(int(num_steps), warmup + 1),
        end_value=lr * config.get('final_lr_fraction', 0.0))
  else:
    raise ValueError(f"optim.schedule must be 'inverse_time' or 'cosine', got {kind!r}")
  if config.name == 'adam':
    tx = optax.adam(schedule)
  elif config.name == 'sgd':
    tx = optax.sgd(schedule, momentum=config.get('momentum', 0.0) or None)
  else:
    raise ValueError(f"optim.name must be 'adam' or 'sgd', got {config.name!r}")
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


def _check_finite(measurements: Mapping[str, np.ndarray], batch: Mapping[str, np.ndarray],
                  step: int, phase: str) -> None:
  loss = float(measurements['loss'])
  if np.isfinite(loss) and np.isfinite(float(measurements['grad_norm'])):
    return
  bad = [k for k, v in batch.items()
         if np.issubdtype(np.asarray(v).dtype, np.floating) and not np.all(np.isfinite(v))]
  cause = (f'the input batch has non-finite values in {bad}' if bad else
           'the inputs were finite: the model diverged; lower the learning rate')
  raise NonFiniteError(f'non-finite loss ({loss}) at step {step} in phase {phase!r}: {cause}. '
                       'Training stopped; the last good checkpoint is kept.')


def evaluate(eval_fn, params, batch_stats, source, batch_size: int, consts, batch_sharding,
             desc: str = 'eval') -> dict[str, np.ndarray]:
  """Runs eval over a whole source; returns per-example labels, preds, probs, loss."""
  labels, logits, losses = [], [], []
  total = pipeline.num_batches(len(source), batch_size, drop_remainder=False)
  for batch in tqdm(pipeline.iterate_batches(source, batch_size, shuffle=False,
                                             drop_remainder=False),
                    total=total, desc=desc, leave=False, disable=total < 2):
    valid = batch.pop('valid')
    out = eval_fn(params, batch_stats, jax.device_put(batch, batch_sharding), consts)
    out = jax.device_get(out)
    labels.append(out['labels'][valid])
    logits.append(out['logits'][valid])
    losses.append(out['loss'][valid])
  logits = np.concatenate(logits)
  # Class predictions for classifiers ([N, C] logits); regressors' outputs as they are.
  preds = logits.argmax(-1) if logits.ndim == 2 else logits
  return {'labels': np.concatenate(labels), 'logits': logits, 'preds': preds,
          'loss': np.concatenate(losses)}


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, task: Task, *,
                       devices: Sequence[jax.Device] | None = None,
                       interrupt_at_step: int | None = None) -> dict:
  """Trains through all phases (resuming if `workdir` has checkpoints), then evaluates.

  Args:
    config: the experiment config (keys in the module docstring).
    workdir: run directory; checkpoints, metrics and plots go here.
    task: model, data and preprocessing.
    devices: devices to shard the batch over (default: all local devices).
    interrupt_at_step: testing aid that simulates a kill: raises
      KeyboardInterrupt once this global step is reached (after any
      checkpoint of that step).

  Returns:
    The summary dict (also written to ``workdir/summary.json``).
  """
  # ---------------------------------------------------------------- setup --
  os.makedirs(workdir, exist_ok=True)
  with open(os.path.join(workdir, 'config.json'), 'w') as f:
    f.write(config.to_json_best_effort(indent=2))
  devices = list(devices or jax.devices())
  mesh = jax.sharding.Mesh(np.asarray(devices), ('data',))
  replicated = NamedSharding(mesh, P())
  data_sharding = NamedSharding(mesh, P('data'))
  batch_size = config.train.batch_size
  eval_batch_size = config.train.get('eval_batch_size', batch_size)
  for name, b in (('train.batch_size', batch_size), ('train.eval_batch_size', eval_batch_size)):
    if b % len(devices):
      raise ValueError(f'config.{name}={b} must be divisible by the {len(devices)} devices')
  train_src, val_src = task.splits['train'], task.splits['validation']
  if len(train_src) < batch_size:
    raise ValueError(f'the training split has {len(train_src)} examples, fewer than '
                     f'config.train.batch_size={batch_size}')
  steps_per_epoch = pipeline.num_batches(len(train_src), batch_size)
  phase_names = tuple(config.phase_order)
  for name in phase_names:
    if name not in config.phases:
      raise ValueError(f"config.phase_order names '{name}' but config.phases has no such entry "
                       f'(has: {", ".join(config.phases.keys())})')
  schedule = Schedule(phase_names, tuple(int(config.phases[n].epochs) for n in phase_names),
                      steps_per_epoch)
  seed = int(config.seed)
  consts = jax.device_put(task.consts, replicated)
  ckpt = ckpt_lib.Checkpointer(workdir, keep=config.checkpoint.keep,
                               best_metric=config.checkpoint.best_metric,
                               best_mode=config.checkpoint.get('best_mode', 'max'))
  log.info('devices: %d (%s); %d steps/epoch; phases %s', len(devices),
           devices[0].platform, steps_per_epoch, dict(zip(phase_names, schedule.phase_epochs)))

  # -------------------------------------------------------- init / resume --
  first = train_src[np.arange(min(batch_size, len(train_src)))]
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

  def fresh_state(p, params, batch_stats, step):
    _, tx = build_phase(p)
    return {'params': params, 'batch_stats': batch_stats, 'opt_state': tx.init(params),
            'step': jnp.asarray(step, jnp.int32), 'rng': state_rng}

  meta = ckpt.latest_meta()
  if meta is None:
    start_step, state_phase = 0, schedule.phase_of(0)
    state = fresh_state(state_phase, params, batch_stats, 0)
  else:
    start_step, state_phase = int(meta['step']), int(meta['phase'])
    abstract = jax.eval_shape(lambda: fresh_state(state_phase, params, batch_stats, 0))
    state = ckpt.restore_latest(abstract)
    log.info('resumed from step %d (phase %s)', start_step, phase_names[state_phase])
  state = jax.device_put(state, replicated)
  writer = metrics_lib.MetricWriter(workdir, resume_step=start_step if meta else None)
  base_meta = {'class_names': list(task.class_names), **dict(task.meta)}

  def save(step, phase, metrics=None):
    ckpt.save(step, state, meta={**base_meta, 'step': step, 'phase': phase}, metrics=metrics)

  eval_fn = jax.jit(steps.make_eval_step(task.model.apply, task.preprocess, task.loss_fn),
                    in_shardings=(replicated, replicated, data_sharding, replicated))

  # --------------------------------------------------------------- phases --
  step = start_step
  for p, phase in enumerate(phase_names):
    phase_end = schedule.phase_starts[p] + schedule.phase_epochs[p] * steps_per_epoch
    if step >= phase_end or schedule.phase_epochs[p] == 0:
      continue
    mask, tx = build_phase(p)
    frozen = freeze.frozen_blocks(mask)
    n_train, n_total = freeze.count(mask, params)
    log.info('phase %s: %d / %d parameters trainable; BatchNorm frozen in %s', phase,
             n_train, n_total, sorted(frozen))
    if p != state_phase:  # Keras-style recompile: new optimizer state per phase.
      state = dict(state, opt_state=jax.device_put(tx.init(state['params']), replicated))
      state_phase = p
    train_fn = jax.jit(
        steps.make_train_step(task.model.apply, tx, mask, frozen, task.preprocess,
                              config.train.get('label_smoothing', 0.0), task.loss_fn),
        in_shardings=(replicated, data_sharding, replicated), out_shardings=(replicated, replicated),
        donate_argnums=0)
    bar = tqdm(total=phase_end - schedule.phase_starts[p], initial=step - schedule.phase_starts[p],
               desc=f'phase {p + 1}/{len(phase_names)} {phase}', unit='step')
    while step < phase_end:
      epoch = step // steps_per_epoch
      start_batch = step - epoch * steps_per_epoch
      t0, t0_step = time.perf_counter(), step
      for batch in pipeline.iterate_batches(train_src, batch_size, seed=seed, epoch=epoch,
                                            start_batch=start_batch):
        state, m = train_fn(state, jax.device_put(batch, data_sharding), consts)
        m = jax.device_get(m)
        try:
          _check_finite(m, batch, step, phase)
        except NonFiniteError:
          ckpt.close()  # Finish pending saves: the last good checkpoint stays intact.
          writer.close()
          bar.close()
          raise
        step += 1
        bar.update(1)
        if step % config.train.log_every_steps == 0 or step % steps_per_epoch == 0:
          # The logged step's own measurements (as big_vision), so a resumed
          # run writes exactly the records an uninterrupted one writes.
          agg = {f'train/{k}': float(v) for k, v in m.items()}
          agg['train/phase'] = p
          writer.write(step, agg)
          dt = time.perf_counter() - t0
          postfix = {'loss': f"{agg['train/loss']:.3f}"}
          if 'train/accuracy' in agg:
            postfix['acc'] = f"{agg['train/accuracy']:.3f}"
          bar.set_postfix(**postfix,
                          ex_per_s=f'{(step - t0_step) * batch_size / max(dt, 1e-9):.0f}')
          t0, t0_step = time.perf_counter(), step
        if step % steps_per_epoch == 0:
          res = evaluate(eval_fn, state['params'], state['batch_stats'], val_src,
                         eval_batch_size, consts, data_sharding, desc='validation')
          val = {'val/loss': float(res['loss'].mean())}
          if task.loss_fn is None:
            val['val/accuracy'] = float(np.mean(res['preds'] == res['labels']))
          writer.write(step, val)
          save(step, p, metrics=val)
        elif config.train.checkpoint_every_steps and step % config.train.checkpoint_every_steps == 0:
          save(step, p)
        if interrupt_at_step is not None and step >= interrupt_at_step:
          ckpt.close()
          writer.close()
          bar.close()
          raise KeyboardInterrupt(f'interrupted at step {step} (testing aid)')
        if step >= phase_end:
          break
    bar.close()
  ckpt.wait()
  writer.close()

  # ----------------------------------------------------- final evaluation --
  best_step = ckpt.best_step()
  final = ckpt.restore_best(jax.eval_shape(lambda: state)) if best_step is not None else state
  ckpt.close()
  summary = {'workdir': os.path.abspath(workdir), 'final_step': step, 'best_step': best_step,
             'classes': list(task.class_names), 'num_devices': len(devices),
             'phase_starts': list(schedule.phase_starts), 'phases': list(phase_names)}
  summary.update(evaluate_splits(config, workdir, task, final, devices=devices))
  plots.save_curves_png(metrics_lib.read_metrics(writer.path),
                              os.path.join(workdir, 'curves.png'), schedule.phase_starts)
  with open(os.path.join(workdir, 'summary.json'), 'w') as f:
    json.dump(summary, f, indent=2)
  return summary


def evaluate_splits(config: ml_collections.ConfigDict, workdir: str, task: Task, state,
                    splits: Sequence[str] = ('validation', 'test'),
                    devices: Sequence[jax.Device] | None = None) -> dict:
  """Accuracy, per-class accuracy, confusion matrix (+ PNG) per split of `task`.

  With ``task.loss_fn`` set (not a classifier) only the mean loss and the
  number of examples per split.
  """
  devices = list(devices or jax.devices())
  mesh = jax.sharding.Mesh(np.asarray(devices), ('data',))
  replicated, data_sharding = NamedSharding(mesh, P()), NamedSharding(mesh, P('data'))
  eval_fn = jax.jit(steps.make_eval_step(task.model.apply, task.preprocess, task.loss_fn),
                    in_shardings=(replicated, replicated, data_sharding, replicated))
  state = jax.device_put(state, replicated)
  consts = jax.device_put(task.consts, replicated)
  batch_size = config.train.get('eval_batch_size', config.train.batch_size)
  out = {}
  for split in splits:
    if split not in task.splits or len(task.splits[split]) == 0:
      continue
    res = evaluate(eval_fn, state['params'], state['batch_stats'], task.splits[split],
                   batch_size, consts, data_sharding, desc=split)
    if task.loss_fn is not None:
      out[split] = {'loss': float(res['loss'].mean()), 'num_examples': int(len(res['loss']))}
      continue
    cm = metrics_lib.confusion_matrix(res['labels'], res['preds'], len(task.class_names))
    report = metrics_lib.classification_report(cm, task.class_names)
    out[split] = {'accuracy': report['accuracy'], 'num_examples': report['num_examples'],
                  'loss': float(res['loss'].mean()), 'per_class': report['per_class'],
                  'confusion_matrix': cm.tolist()}
    plots.save_confusion_png(cm, task.class_names,
                                   os.path.join(workdir, f'confusion_matrix_{split}.png'),
                                   title=f'Normalized confusion matrix ({split})')
  return out


def restore_for_eval(config: ml_collections.ConfigDict, workdir: str, task: Task,
                     which: str = 'best'):
  """The best (or latest) checkpointed state of a finished or running run."""
  ckpt = ckpt_lib.Checkpointer(workdir, keep=config.checkpoint.keep,
                               best_metric=config.checkpoint.best_metric,
                               best_mode=config.checkpoint.get('best_mode', 'max'))
  meta = ckpt.best_meta() if which == 'best' else ckpt.latest_meta()
  if meta is None:
    raise FileNotFoundError(f'no {which} checkpoint under {workdir}')
  first = task.splits['train'][np.arange(min(2, len(task.splits['train'])))]
  inputs, _ = task.preprocess(None, first, task.consts, False)
  variables = jax.eval_shape(
      lambda: task.model.init({'params': jax.random.PRNGKey(0), 'dropout': jax.random.PRNGKey(0)},
                              inputs, train=False))
  rules = [tuple(r) for r in config.phases[config.phase_order[int(meta['phase'])]].rules]
  # Only the optimizer state's structure matters here, not the schedule.
  tx = freeze.masked_optimizer(make_optimizer(config.optim, num_steps=1),
                               freeze.trainable_mask(rules, variables['params']))
  abstract = {'params': variables['params'], 'batch_stats': variables.get('batch_stats', {}),
              'opt_state': jax.eval_shape(tx.init, variables['params']),
              'step': jax.ShapeDtypeStruct((), jnp.int32),
              'rng': jax.eval_shape(lambda: jax.random.PRNGKey(0))}
  state = ckpt.restore_best(abstract) if which == 'best' else ckpt.restore_latest(abstract)
  ckpt.close()
  return state, meta
