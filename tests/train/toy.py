"""A tiny two-block classifier with BatchNorm, honouring the model contract, and its task."""

import json
import os

import flax.linen as nn
import jax
import ml_collections
import numpy as np

from gesture_jax.data import pipeline
from gesture_jax.train import loop


class Block(nn.Module):
  features: int

  @nn.compact
  def __call__(self, x, train, frozen_bn):
    x = nn.Dense(self.features, use_bias=False)(x)
    x = nn.BatchNorm(use_running_average=not train or frozen_bn, momentum=0.9)(x)
    return nn.relu(x)


class ToyNet(nn.Module):
  num_classes: int = 3

  @nn.compact
  def __call__(self, x, train=False, frozen=frozenset()):
    x = Block(16, name='block1')(x, train, 'block1' in frozen)
    x = Block(16, name='block2')(x, train, 'block2' in frozen)
    emb = nn.Dropout(0.2, deterministic=not train)(x)
    logits = nn.Dense(self.num_classes, name='classifier')(emb)
    return logits, {'features': x, 'embedding': emb}


def blobs(n, seed, num_classes=3, dim=8):
  rng = np.random.default_rng(seed)
  centers = np.random.default_rng(123).normal(size=(num_classes, dim)) * 2.0
  labels = rng.integers(0, num_classes, n).astype(np.int32)
  x = (centers[labels] + rng.normal(size=(n, dim))).astype(np.float32)
  return pipeline.ArraySource({'x': x, 'label': labels})


def preprocess(key, batch, consts, train):
  x = batch['x'] * consts['scale']
  if train:
    x = x + 0.01 * jax.random.normal(key, x.shape)
  return x, batch['label']


def config(**overrides):
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.train = ml_collections.ConfigDict(
      dict(batch_size=16, eval_batch_size=16, log_every_steps=2, checkpoint_every_steps=3,
           label_smoothing=0.0))
  c.optim = ml_collections.ConfigDict(
      dict(name='adam', learning_rate=1e-2, decay=1e-3, momentum=0.0, grad_clip_norm=0.0))
  c.phase_order = ('head', 'all')
  c.phases = ml_collections.ConfigDict({
      'head': dict(epochs=2, rules=(('classifier/.*', True), ('.*', False))),
      'all': dict(epochs=2, rules=(('.*', True),)),
  })
  c.checkpoint = ml_collections.ConfigDict(dict(keep=2, best_metric='val/accuracy'))
  c.update_from_flattened_dict(overrides)
  return c


def task(nan: bool = False, num_classes: int = 3, **kwargs) -> loop.Task:
  """The toy blobs task; `nan` puts a NaN into training example 5."""
  train = blobs(64, seed=1)
  if nan:
    train.arrays['x'][5, 2] = np.nan
  return loop.Task(model=ToyNet(num_classes),
                   splits={'train': train, 'validation': blobs(32, 2), 'test': blobs(32, 3)},
                   preprocess=preprocess, class_names=('a', 'b', 'c', 'd')[:num_classes],
                   consts={'scale': np.float32(1.0)}, **kwargs)


def records(workdir: str) -> list[dict]:
  """The records of a run's metrics.jsonl."""
  with open(os.path.join(workdir, 'metrics.jsonl')) as f:
    return [json.loads(line) for line in f]
