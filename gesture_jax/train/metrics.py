"""Metric writing (TensorBoard events + metrics.jsonl) and classification metrics.

    >>> writer = MetricWriter(workdir)          # resumable: drops records > step
    >>> writer.write(step, {'train/loss': 0.3})
    >>> cm = confusion_matrix(labels, preds, num_classes=10)
    >>> report = classification_report(cm, class_names)   # PNGs: gesture_jax.plots
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence

import numpy as np

from gesture_jax import files


class MetricWriter:
  """Appends scalars to `metrics.jsonl` and TensorBoard event files.

  On resume (`resume_step` given) records after that step are dropped from
  metrics.jsonl, so a resumed run's file equals an uninterrupted run's.
  """

  def __init__(self, workdir: str, resume_step: int | None = None, tensorboard: bool = True):
    os.makedirs(workdir, exist_ok=True)
    self.path = os.path.join(workdir, 'metrics.jsonl')
    records = read_metrics(self.path)
    if resume_step is not None:
      records = [r for r in records if r['step'] <= resume_step]
    else:
      records = []
    with files.atomic_write(self.path) as f:  # Nothing written before is lost.
      for r in records:
        f.write(json.dumps(r) + '\n')
    self._tb = None
    if tensorboard:
      from tensorboardX import SummaryWriter  # Light; no TensorFlow needed.
      self._tb = SummaryWriter(os.path.join(workdir, 'tensorboard'))

  def write(self, step: int, scalars: Mapping[str, float]) -> None:
    record = {'step': int(step)}
    record.update({k: float(v) for k, v in scalars.items()})
    with open(self.path, 'a') as f:
      f.write(json.dumps(record) + '\n')
    if self._tb is not None:
      for k, v in scalars.items():
        self._tb.add_scalar(k, float(v), int(step))

  def close(self) -> None:
    """Flushes and closes the TensorBoard writer (again: a no-op)."""
    if self._tb is not None:
      self._tb.flush()
      self._tb.close()
      self._tb = None


def read_metrics(path: str) -> list[dict]:
  """Reads metrics.jsonl; a torn last line (killed writer) is ignored."""
  if not os.path.exists(path):
    return []
  out = []
  with open(path) as f:
    for line in f:
      try:
        out.append(json.loads(line))
      except json.JSONDecodeError:
        break
  return out


def confusion_matrix(labels: np.ndarray, preds: np.ndarray, num_classes: int) -> np.ndarray:
  """Counts [true, predicted] as int64 [C, C]."""
  labels = np.asarray(labels, np.int64)
  preds = np.asarray(preds, np.int64)
  cm = np.zeros((num_classes, num_classes), np.int64)
  np.add.at(cm, (labels, preds), 1)
  return cm


def normalize_rows(cm: np.ndarray) -> np.ndarray:
  """Row-normalized confusion matrix (recall per true class, Fig. 3.11); empty rows stay 0."""
  totals = cm.sum(axis=1, keepdims=True)
  return np.divide(cm, totals, out=np.zeros(cm.shape, np.float64), where=totals > 0)


def classification_report(cm: np.ndarray, class_names: Sequence[str]) -> dict:
  """Accuracy, per-class accuracy (recall) and support from a confusion matrix."""
  total = int(cm.sum())
  per_class = {}
  for i, name in enumerate(class_names):
    support = int(cm[i].sum())
    per_class[name] = {
        'accuracy': (float(cm[i, i]) / support) if support else math.nan, 'support': support
    }
  return {
      'accuracy': float(np.trace(cm)) / total if total else math.nan, 'num_examples': total,
      'per_class': per_class
  }
