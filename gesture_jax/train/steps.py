"""Pure train and eval steps on a plain state pytree.

The state is a dict ``{'params', 'batch_stats', 'opt_state', 'step', 'rng'}``.
Steps are pure functions; `make_train_step` binds the static parts (model
apply, optimizer, trainable mask, frozen blocks, preprocessing) with
`functools.partial` and the caller jits it with donation and shardings:

    >>> step = make_train_step(model.apply, tx, mask, frozen, preprocess)
    >>> step = jax.jit(step, donate_argnums=0)
    >>> state, measurements = step(state, batch, consts)

Randomness: the per-step key is ``fold_in(state['rng'], state['step'])``, so
a resumed run draws exactly the keys an uninterrupted run draws.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

# preprocess(key, batch, consts, train) -> (model_inputs, labels)
Preprocess = Callable[..., tuple[jax.Array, jax.Array]]


def cross_entropy(logits: jax.Array, labels: jax.Array, label_smoothing: float = 0.0) -> jax.Array:
  """Mean softmax cross-entropy. logits: [N, C] float, labels: [N] int."""
  num_classes = logits.shape[-1]
  onehot = jax.nn.one_hot(labels, num_classes)
  if label_smoothing:
    onehot = optax.smooth_labels(onehot, label_smoothing)
  return optax.softmax_cross_entropy(logits.astype(jnp.float32), onehot).mean()


def _train_step(state, batch, consts, *, apply_fn, tx, mask, frozen, preprocess, label_smoothing,
                loss_fn=None):
  """One optimizer step.

  Args:
    state: the train state dict.
    batch: dict of arrays with a leading batch axis (sharded over devices).
    consts: pytree of constant arrays for `preprocess` (e.g. background pool).
    apply_fn: flax `Module.apply`.
    tx: the phase's optax transformation (frozen leaves get zero updates).
    mask: static pytree of Python bools, True = trainable.
    frozen: frozenset of top-level blocks whose BatchNorm runs in inference mode.
    preprocess: (key, batch, consts, train) -> (inputs, labels), pure.
    label_smoothing: float.
    loss_fn: optional ``(outputs, labels) -> per-example loss [N]`` replacing
      softmax cross-entropy (e.g. regression); no accuracy is measured then.

  Returns:
    (new_state, measurements) with loss, accuracy (classification only) and
    grad/param/update norms.
  """
  key = jax.random.fold_in(state['rng'], state['step'])
  aug_key, dropout_key = jax.random.split(key)
  inputs, labels = preprocess(aug_key, batch, consts, True)
  # Frozen leaves get stop_gradient so XLA drops their backward pass entirely.
  params = jax.tree.map(lambda p, m: p if m else jax.lax.stop_gradient(p), state['params'], mask)

  def objective(params):
    (logits, _), updates = apply_fn({'params': params, 'batch_stats': state['batch_stats']}, inputs,
                                    train=True, frozen=frozen, rngs={'dropout': dropout_key},
                                    mutable=['batch_stats'])
    if loss_fn is None:
      loss = cross_entropy(logits, labels, label_smoothing)
    else:
      loss = jnp.mean(loss_fn(logits, labels))
    return loss, (logits, updates['batch_stats'])

  (loss, (logits, new_stats)), grads = jax.value_and_grad(objective, has_aux=True)(params)
  updates, opt_state = tx.update(grads, state['opt_state'], state['params'])
  # Frozen parameters are passed through untouched (bitwise), not added to 0.
  new_params = jax.tree.map(lambda p, u, m: optax.apply_updates(p, u)
                            if m else p, state['params'], updates, mask)
  new_state = dict(state, params=new_params, batch_stats=new_stats, opt_state=opt_state,
                   step=state['step'] + 1)

  def trainable(t):
    return [x for x, m in zip(jax.tree.leaves(t), jax.tree.leaves(mask)) if m]

  measurements = {'loss': loss}
  if loss_fn is None:
    measurements['accuracy'] = jnp.mean(jnp.argmax(logits, -1) == labels)
  measurements.update({
      'grad_norm': optax.tree.norm(trainable(grads)),
      'update_norm': optax.tree.norm(trainable(updates)),
      'param_norm': optax.tree.norm(jax.tree.leaves(new_params)),
  })
  return new_state, measurements


def make_train_step(apply_fn, tx, mask, frozen, preprocess: Preprocess,
                    label_smoothing: float = 0.0, loss_fn=None):
  """Binds the static arguments of the train step (jit it with donate_argnums=0)."""
  return functools.partial(_train_step, apply_fn=apply_fn, tx=tx, mask=mask,
                           frozen=frozenset(frozen), preprocess=preprocess,
                           label_smoothing=label_smoothing, loss_fn=loss_fn)


def _eval_step(params, batch_stats, batch, consts, *, apply_fn, preprocess, loss_fn=None):
  inputs, labels = preprocess(None, batch, consts, False)  # No randomness at eval.
  logits, out = apply_fn({'params': params, 'batch_stats': batch_stats}, inputs, train=False)
  logits = logits.astype(jnp.float32)
  if loss_fn is None:
    loss = optax.softmax_cross_entropy_with_integer_labels(logits, labels)
  else:
    loss = loss_fn(logits, labels)
  return {'logits': logits, 'labels': labels, 'loss': loss}


def make_eval_step(apply_fn, preprocess: Preprocess, loss_fn=None):
  """eval(params, batch_stats, batch, consts) -> {'logits', 'labels', 'loss' per example}.

  ``loss_fn`` as in `make_train_step` (default: softmax cross-entropy).
  """
  return functools.partial(_eval_step, apply_fn=apply_fn, preprocess=preprocess, loss_fn=loss_fn)
