"""Depth estimators f_n, f_l, f_r: neck and wrist depth from 2D pose (ch. 4.3.1-4.3.2).

    >>> config = load_config('depth_estimators:quick',
    ...                      ['--config.data.dir=data/upper_body'])
    >>> summary = train_depth_estimators(config, 'checkpoints/depth')
    >>> summary['neck']['mean_relative_error'], summary['box_iou']['median']
    >>> predict = gesture_jax.inference.load_depth_estimators('checkpoints/depth')
    >>> neck, left, right = predict(body25)            # [N, 25, 3] -> 3 x [N] metres

Three 9-layer MLPs (``models.depth_mlp.DepthMLP``) regress, per frame,
the depth of the Neck from the 97-component upper-body vector
(``features.upper_body_97``), and the depth of each wrist from that side's
54-component vector (``features.hand_54``). At run time they replace the
depth sensor: the neck depth scale-normalizes the pose (``focus.normalize_scale``),
the wrist depths size the hand crops (``focus.hand_box``).

Data become *frame tables* (``data.frame_tables``: per-frame keypoints with
neck and wrist depths, from the synthetic IsoGD-layout world or OpenSign
RGB-D frames).

A frame gives an example for an estimator when the joints it is anchored on
are detected (``depth_features.REQUIRED_JOINTS``) and its target depth is valid; the others
are skipped and counted (``summary.json`` lists the counts). The loaded
predictor returns NaN where the required joints are missing, which
``focus.hand_box`` and ``focus.normalize_scale`` read as "depth unknown".

Training augments in keypoint space inside the jitted step
(``depth_features.augment_pose``): a random apparent-size change s with the target depth
divided by s (what moving the person does under weak perspective), pixel
jitter, and mirrored frames (``depth_features.mirror_pose``: f_l also learns from mirrored
right arms). Without the size change the MLP learns who and what it sees in
the few training videos rather than how big the person looks.

Inputs and targets are standardized with training-split statistics
(``scalers.Standardizer``, ``scalers.TargetScaler``), saved with every checkpoint (its meta
JSON) and as ``scalers.json`` next to it. Each estimator is one run of the
shared engine (``train.loop``) with a squared-error ``Task.loss_fn``, in
``<run_dir>/{neck,left,right}``. Evaluation on the held-out subjects writes
``<run_dir>/summary.json`` (mean relative depth errors, hand-box IoU of the
box from the predicted vs the true depth), a scatter and an error histogram
PNG per estimator.
"""

from __future__ import annotations

import collections
import functools
import json
import logging
import math
import os
from collections.abc import Mapping

import jax.numpy as jnp
import ml_collections
import numpy as np

from gesture_jax import batching, files, precision
from gesture_jax import plots as plots_lib
from gesture_jax.data import frame_tables, pipeline, scalers
from gesture_jax.models import depth_mlp
from gesture_jax.pose import confidence, depth_features, filtering, focus, hands
from gesture_jax.train import loop

log = logging.getLogger(__name__)

# Host-side batch functions run on bucket-padded row chunks of at most this
# many rows, so each compiles a few times whatever the split sizes.
CHUNK_ROWS = 4096
# ch. 4.3.1 / 4.3.2: thesis MSE of f_n, f_l, f_r (on normalized depth).
THESIS_MSE = {'neck': 8.34e-4, 'left': 4.50e-4, 'right': 6.83e-4}
# Goals on held-out synthetic subjects (what `summary.json` reports as PASS or FAIL).
ACCEPTANCE = {
    'neck_mean_relative_error': 0.05, 'wrist_mean_relative_error': 0.08, 'box_iou_median': 0.7
}


def _rows(fn, *arrays):
  return batching.map_padded(fn, *arrays, chunk=CHUNK_ROWS)


# ---------------------------------------------------------------------------
# Examples per estimator
# ---------------------------------------------------------------------------


def estimator_examples(table: Mapping[str, np.ndarray], name: str,
                       skips: collections.Counter | None = None) -> dict:
  """Features, target depth and table row of every usable frame for ``name``.

  Returns:
    {'pose': float32 [M, 8, 3] UPPER_8 keypoints, 'x': float32 [M, D] their
    features, 'y': float32 [M] metres, 'row': int [M]}; frames whose
    required joints are missing ('<name>_joint_missing') or whose target is
    invalid ('<name>_no_depth') are counted in ``skips``.
  """
  skips = collections.Counter() if skips is None else skips
  pose = np.asarray(table['pose'], np.float32)
  target = (table['neck_depth'] if name == 'neck' else
            table['wrist_depth'][:, depth_features.SIDE_INDEX[name]]).astype(np.float32)
  has_joints = _rows(lambda p: depth_features.estimable(p, name), pose)
  has_depth = frame_tables.valid_depth(target)
  skips[f'{name}_joint_missing'] += int(np.sum(~has_joints))
  skips[f'{name}_no_depth'] += int(np.sum(has_joints & ~has_depth))
  rows = np.flatnonzero(has_joints & has_depth)
  x = _rows(lambda p: depth_features.estimator_features(p, name), pose[rows])
  if not np.all(np.isfinite(x)):
    raise FloatingPointError(f'{name}: non-finite features (a bug in gesture_jax.pose.features)')
  return {'pose': pose[rows, :8], 'x': x.astype(np.float32), 'y': target[rows], 'row': rows}


def training_examples(table: Mapping[str, np.ndarray], name: str, mirror: bool,
                      skips: collections.Counter | None = None) -> dict:
  """``estimator_examples``, plus mirrored copies when ``mirror`` (training data only).

  A mirrored frame is the same person at the same depth with left and right
  swapped: for the neck every frame is used twice; f_l also learns from
  mirrored right arms (target: the right wrist's depth) and f_r from
  mirrored left arms. Mirrored examples have row -1.
  """
  ex = estimator_examples(table, name, skips)
  if not mirror:
    return ex
  source = estimator_examples(table, name if name == 'neck' else
                              ('right' if name == 'left' else 'left'))
  pose = depth_features.mirror_pose(source['pose'])
  x = _rows(lambda p: depth_features.estimator_features(p, name), pose)
  return {
      'pose': np.concatenate([ex['pose'], pose]), 'x': np.concatenate([ex['x'], x]),
      'y': np.concatenate([ex['y'],
                           source['y']]), 'row': np.concatenate([ex['row'],
                                                                 np.full(len(pose), -1)])
  }


# ---------------------------------------------------------------------------
# Training (one engine run per estimator)
# ---------------------------------------------------------------------------


def squared_error(pred, target):
  """Per-example squared error [N] (the engine's ``Task.loss_fn``)."""
  return jnp.square(pred - target)


def make_preprocess(name: str, target_transform: str, scale: float = 0.0, jitter_px: float = 0.0):
  """(key, batch, consts, train) -> (standardized features, standardized target).

  The features are computed in the jitted step from the batch's UPPER_8
  keypoints, after ``depth_features.augment_pose`` when training.
  """
  encode = scalers.TargetScaler(target_transform, 0.0, 1.0).encode  # Statistics come from consts.

  def preprocess(key, batch, consts, train):
    pose, depth = jnp.asarray(batch['pose']), jnp.asarray(batch['y'])
    if train and (scale or jitter_px):
      pose, depth = depth_features.augment_pose(key, pose, depth, scale, jitter_px)
    x = (depth_features.estimator_features(pose, name) - consts['x_mean']) / consts['x_std']
    return x, (encode(depth) - consts['y_mean']) / consts['y_std']

  return preprocess


def build_model(config: ml_collections.ConfigDict) -> depth_mlp.DepthMLP:
  return depth_mlp.DepthMLP(widths=tuple(int(w) for w in config.model.widths),
                            dropout_rate=float(config.model.dropout_rate),
                            dtype=precision.compute_dtype(config.model.get('dtype', 'float32')))


def build_task(
    config: ml_collections.ConfigDict, name: str,
    examples: Mapping[str, dict]) -> tuple[loop.Task, scalers.Standardizer, scalers.TargetScaler]:
  """The engine Task of estimator ``name`` and its training-split scalers."""
  for split in ('train', 'validation'):
    if split not in examples or len(examples[split]['y']) == 0:
      raise ValueError(f'depth estimator {name!r}: the {split} split has no usable frames '
                       '(check the data source and the skip counts)')
  inputs = scalers.Standardizer.fit(examples['train']['x'])
  target = scalers.TargetScaler.fit(examples['train']['y'], config.model.target_transform)
  splits = {
      s: pipeline.ArraySource({'pose': e['pose'], 'y': e['y']})
      for s, e in examples.items()
      if len(e['y'])
  }
  consts = {
      'x_mean': inputs.mean, 'x_std': inputs.std, 'y_mean': np.float32(target.mean),
      'y_std': np.float32(target.std)
  }
  meta = {
      'depth_estimator':
          scalers.scalers_record(
              inputs, target, estimator=name, feature=depth_features.FEATURE_NAME[name],
              required_joints=list(depth_features.REQUIRED_JOINTS[name]), model={
                  'widths': [int(w) for w in config.model.widths],
                  'dropout_rate': float(config.model.dropout_rate)
              }, num_train=int(len(examples['train']['y'])))
  }
  model = build_model(config)
  aug = config.augment
  preprocess = make_preprocess(name, target.transform, float(aug.scale), float(aug.jitter_px))
  task = loop.Task(model=model, splits=splits, preprocess=preprocess, class_names=(), consts=consts,
                   init_variables=functools.partial(depth_mlp.host_init,
                                                    model), meta=meta, loss_fn=squared_error)
  return task, inputs, target


def train_estimator(config: ml_collections.ConfigDict, workdir: str, name: str,
                    examples: Mapping[str, dict], **kwargs) -> dict:
  """Trains one estimator with the shared engine (resumes from ``workdir``)."""
  task, inputs, target = build_task(config, name, examples)
  os.makedirs(workdir, exist_ok=True)
  scalers.save_scalers(os.path.join(workdir, 'scalers.json'), inputs, target, estimator=name,
                       feature=depth_features.FEATURE_NAME[name])
  log.info('depth estimator %s: %s examples', name, {k: len(v) for k, v in task.splits.items()})
  return loop.train_and_evaluate(config, workdir, task, **kwargs)


# ---------------------------------------------------------------------------
# Data loading for a config
# ---------------------------------------------------------------------------


def load_frames(config: ml_collections.ConfigDict, run_dir: str,
                skips: collections.Counter) -> dict[str, dict[str, np.ndarray]]:
  """{'train', 'validation', 'test'} frame tables of ``config.data`` (cached in run_dir)."""
  data = config.data
  cache = os.path.join(run_dir, 'frames')
  names = ('train', 'validation', 'test')
  if all(os.path.exists(os.path.join(cache, f'{s}.npz')) for s in names):
    with open(os.path.join(cache, 'skips.json')) as f:
      skips.update(json.load(f))
    out = {}
    for s in names:
      with np.load(os.path.join(cache, f'{s}.npz')) as z:
        out[s] = {k: z[k] for k in frame_tables.TABLE_KEYS}
    return out
  thresholds = confidence.from_config(data.confidence, 'config.data.confidence')
  if data.source == 'synthetic':
    root = data.dir or os.path.join(run_dir, 'data', 'synthetic')
    if not data.dir and not os.path.exists(os.path.join(root, 'test_list.txt')):
      generate_synthetic(config, root)
    tables = {
        s:
            frame_tables.read_synthetic(root, s, int(data.filter_window), skips,
                                        thresholds=thresholds)
        for s in ('train', 'validation', 'test')
    }
  elif data.source == 'opensign':
    from gesture_jax.data import opensign
    if not data.dir:
      raise ValueError("config.data.dir is empty: point it at OpenSign-format frames "
                       "(<subject>/<label>/*.bin + *_keypoints.json)")
    table = frame_tables.read_opensign(data.dir, int(data.depth_patch), float(data.min_confidence),
                                       skips, thresholds=thresholds)
    if len(table['pose']) == 0:
      raise ValueError(f'{data.dir}: no usable OpenSign frames (skips: {dict(skips)})')
    tables = frame_tables.split_by_subject(
        table, opensign.split_subjects(table['subject'], int(data.split_seed)))
  else:
    raise ValueError(f'config.data.source must be one of {SOURCES}, got {data.source!r}')
  os.makedirs(cache, exist_ok=True)
  for s, t in tables.items():
    with files.atomic_write(os.path.join(cache, f'{s}.npz'), 'wb') as f:
      np.savez(f, **t)
  files.write_json(os.path.join(cache, 'skips.json'), dict(skips))
  return tables


def generate_synthetic(config: ml_collections.ConfigDict, root: str) -> None:
  """Writes the synthetic upper-body world of ``config.data.generate`` to ``root``."""
  from gesture_jax.data.synthetic import upper_body  # The generator; imported on demand.
  g = config.data.generate
  log.info('generating the synthetic upper-body world in %s (%s)', root, g.to_dict())
  upper_body.generate_dynamic_dataset(root, subjects=int(g.subjects), classes=int(g.classes),
                                      videos_per_class=int(g.videos_per_class), seed=int(g.seed),
                                      num_workers=int(g.num_workers), progress=False,
                                      overwrite=True)


# ---------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------


def depth_errors(pred, true, baseline: float | None = None,
                 normalizer: tuple[float, float] | None = None, subject=None) -> dict:
  """Relative / absolute error statistics of depth predictions (metres).

  With ``subject`` [N], also per subject: the bias (mean signed relative
  error) and the mean relative error once each subject's own median ratio
  pred / true is divided out. From 2D pose alone a person's depth is only
  known up to their size (a tall person far away looks like a short one
  nearby; ch. 4.3.1 says as much), so the per-subject bias is the part no
  pose feature can remove, the rest is per-frame error.
  """
  pred, true = np.asarray(pred, np.float64), np.asarray(true, np.float64)
  ok = np.isfinite(pred)
  rel = np.abs(pred[ok] - true[ok]) / true[ok]
  out = {
      'num_examples': int(len(true)), 'num_predicted': int(ok.sum()),
      'mean_relative_error': float(rel.mean()) if rel.size else math.nan,
      'median_relative_error': float(np.median(rel)) if rel.size else math.nan,
      'p90_relative_error': float(np.percentile(rel, 90)) if rel.size else math.nan,
      'rmse_m': float(np.sqrt(np.mean((pred[ok] - true[ok])**2))) if rel.size else math.nan
  }
  if baseline is not None and len(true):
    out['baseline_mean_relative_error'] = float(np.mean(np.abs(baseline - true) / true))
  if normalizer is not None and rel.size:
    lo, hi = normalizer  # Thesis-comparable MSE of min-max normalized depth.
    scale = max(hi - lo, 1e-9)
    out['mse_normalized'] = float(np.mean(((pred[ok] - true[ok]) / scale)**2))
  if subject is not None and rel.size:
    subject = np.asarray(subject)[ok]
    ratio = pred[ok] / true[ok]
    per, rescaled = {}, np.empty_like(ratio)
    for name in sorted(set(subject.tolist())):
      m = subject == name
      rescaled[m] = np.abs(ratio[m] / np.median(ratio[m]) - 1.0)
      per[str(name)] = {
          'bias': float(np.mean(ratio[m] - 1.0)),
          'mean_relative_error': float(np.mean(np.abs(ratio[m] - 1.0))),
          'num_examples': int(m.sum())
      }
    out['per_subject'] = per
    out['mean_relative_error_subject_scale_removed'] = float(rescaled.mean())
  return out


def predicted_boxes(table: Mapping[str, np.ndarray], rows: np.ndarray, side: str, depth,
                    hand_extent_m: float = hands.HAND_EXTENT_M) -> np.ndarray:
  """[M, 4] (cx, cy, side_px, angle) of ``focus.hand_box`` at the given wrist depths."""
  hand = table['hand_left' if side == 'left' else 'hand_right'][rows]
  box = _rows(lambda h, p, d, f: focus.hand_box(h, p, side, d, f, hand_extent_m), hand,
              table['pose'][rows], np.asarray(depth, np.float32), table['focal_px'][rows])
  out = np.concatenate([box.center, box.side[:, None], box.angle[:, None]], axis=-1)
  return np.where(box.valid[:, None], out, np.nan)


def evaluate_tables(predict, tables: Mapping[str, Mapping[str, np.ndarray]], run_dir: str,
                    hand_extent_m: float = hands.HAND_EXTENT_M, split: str = 'test',
                    plots: bool = True) -> dict:
  """Depth errors and hand-box IoU of ``predict`` on ``tables[split]``; writes PNGs.

  Args:
    predict: ``inference.load_depth_estimators`` output.
    tables: frame tables; 'train' gives the predict-the-mean baseline and the
      normalization range of ``mse_normalized``.
    run_dir: where the PNGs go.
    hand_extent_m: physical hand box side (must match the data's boxes).
    split: the evaluated split.

  Returns:
    {'neck', 'left', 'right': depth_errors, 'wrist_mean_relative_error',
    'box_iou': {...}} for the split.
  """
  test, train = tables[split], tables['train']
  out = {}
  if len(test['pose']) == 0:
    raise ValueError(f'the {split} split has no frames')
  neck, left, right = _rows(predict, test['pose'])
  preds = {'neck': neck, 'left': left, 'right': right}
  ious, ious_true, rel_wrist = [], [], []
  for name in depth_features.ESTIMATORS:
    ex = estimator_examples(test, name)
    tr = estimator_examples(train, name)
    rows, true = ex['row'], ex['y']
    pred = preds[name][rows]
    base = float(np.mean(tr['y'])) if len(tr['y']) else None
    rng = (float(tr['y'].min()), float(tr['y'].max())) if len(tr['y']) else None
    out[name] = depth_errors(pred, true, baseline=base, normalizer=rng,
                             subject=test['subject'][rows])
    if name != 'neck':
      ok = np.isfinite(pred)
      rel_wrist.append(np.abs(pred[ok] - true[ok]) / true[ok])
      gt = test['hand_boxes'][rows, depth_features.SIDE_INDEX[name]].astype(np.float64)
      box_true = predicted_boxes(test, rows, name, true, hand_extent_m)
      # Without ground-truth boxes (OpenSign) the reference is the box at the measured depth.
      ref = np.where(np.all(np.isfinite(gt), -1, keepdims=True), gt, box_true)
      iou = focus.rotated_box_iou(predicted_boxes(test, rows, name, pred, hand_extent_m), ref)
      iou_true = focus.rotated_box_iou(box_true, ref)
      out[name]['box_iou_median'] = float(np.median(iou)) if iou.size else math.nan
      ious.append(iou)
      ious_true.append(iou_true)
    if plots:
      plots_lib.save_depth_plots(pred, true, name, run_dir, split)
  rel_wrist = np.concatenate(rel_wrist)
  out['wrist_mean_relative_error'] = float(rel_wrist.mean()) if rel_wrist.size else math.nan
  iou, iou_true = np.concatenate(ious), np.concatenate(ious_true)
  out['box_iou'] = {
      'median': float(np.median(iou)) if iou.size else math.nan,
      'mean': float(np.mean(iou)) if iou.size else math.nan,
      'fraction_above_0.5': float(np.mean(iou > 0.5)) if iou.size else math.nan,
      # Same pipeline with the true wrist depth: what the box centre and angle
      # alone cost (an upper bound for any depth estimator).
      'median_with_true_depth': float(np.median(iou_true)) if iou.size else math.nan,
      'num_boxes': int(iou.size)
  }
  return out


def acceptance(summary: Mapping) -> dict:
  """The issue's targets against a summary: {'name': (value, threshold, ok)}."""
  values = {
      'neck_mean_relative_error': summary['neck']['mean_relative_error'],
      'wrist_mean_relative_error': summary['wrist_mean_relative_error'],
      'box_iou_median': summary['box_iou']['median']
  }
  out = {}
  for k, v in values.items():
    limit = ACCEPTANCE[k]
    ok = (v >= limit) if k == 'box_iou_median' else (v <= limit)
    out[k] = {'value': v, 'threshold': limit, 'ok': bool(ok)}
  return out


# ---------------------------------------------------------------------------
# The whole job
# ---------------------------------------------------------------------------

SOURCES = ('synthetic', 'opensign')


def is_depth_run(config: ml_collections.ConfigDict) -> bool:
  """Whether a run's saved config is a depth-estimator run (it lists ``estimators``)."""
  return 'estimators' in config and 'model' in config and 'widths' in config.model


def validate(config: ml_collections.ConfigDict, run_dir: str) -> None:
  """Checks config, data folder and run folder before any generation or training."""
  from gesture_jax import config as config_lib
  unknown = [n for n in config.estimators if n not in depth_features.ESTIMATORS]
  if unknown or not config.estimators:
    raise config_lib.ConfigError(f'config.estimators must be a non-empty subset of '
                                 f'{depth_features.ESTIMATORS}, got {tuple(config.estimators)}')
  if config.data.source not in SOURCES:
    raise config_lib.ConfigError(f'config.data.source must be one of {SOURCES}, got '
                                 f'{config.data.source!r}')
  precision.compute_dtype(config.model.get('dtype', 'float32'), key='model.dtype')
  if config.model.target_transform not in scalers.TARGET_TRANSFORMS:
    raise config_lib.ConfigError(f'config.model.target_transform must be one of '
                                 f'{scalers.TARGET_TRANSFORMS}, got '
                                 f'{config.model.target_transform!r}')
  try:
    confidence.from_config(config.data.confidence, 'config.data.confidence')
  except ValueError as e:
    raise config_lib.ConfigError(str(e)) from None
  if config.data.dir and not os.path.isdir(config.data.dir):
    raise FileNotFoundError(f'config.data.dir={config.data.dir}: no such folder')
  if config.data.source == 'opensign' and not config.data.dir:
    raise config_lib.ConfigError("config.data.dir is empty: point it at OpenSign-format frames "
                                 "(<subject>/<label>/*.bin + *_keypoints.json)")
  loop.validate_config(config)
  files.check_writable_dir(run_dir, '--workdir')


def train_depth_estimators(config: ml_collections.ConfigDict, run_dir: str, **kwargs) -> dict:
  """Reads the data, trains f_n, f_l, f_r, evaluates on the test subjects.

  Re-running with the same ``run_dir`` resumes (cached frame tables, engine
  checkpoints). Returns the summary (also ``run_dir/summary.json``).
  """
  from gesture_jax import inference
  validate(config, run_dir)
  with files.atomic_write(os.path.join(run_dir, 'config.json')) as f:
    f.write(config.to_json_best_effort(indent=2))
  skips = collections.Counter()
  tables = load_frames(config, run_dir, skips)
  log.info('frames per split: %s', {k: len(v['pose']) for k, v in tables.items()})
  engine = {}
  for name in config.estimators:
    example_skips = collections.Counter()
    examples = {
        s: training_examples(t, name,
                             bool(config.augment.mirror) and s == 'train',
                             example_skips) for s, t in tables.items()
    }
    s = train_estimator(config, os.path.join(run_dir, name), name, examples, **kwargs)
    engine[name] = {
        'best_step': s['best_step'], 'final_step': s['final_step'],
        'validation_loss': s.get('validation', {}).get('loss'), 'test_loss': s.get('test',
                                                                                   {}).get('loss'),
        'num_examples': {k: len(v['y']) for k, v in examples.items()}, 'skipped': dict(example_skips)
    }
  summary = {
      'run_dir': os.path.abspath(run_dir), 'source': config.data.source,
      'frames': {k: int(len(v['pose'])) for k, v in tables.items()},
      'subjects': {k: sorted(set(v['subject'].tolist())) for k, v in tables.items()},
      'skipped': dict(skips), 'engine': engine
  }
  if tuple(config.estimators) == depth_features.ESTIMATORS:
    predict = inference.load_depth_estimators(run_dir)
    summary['validation'] = evaluate_tables(predict, tables, run_dir,
                                            float(config.eval.hand_extent_m), 'validation',
                                            plots=False)
    test = evaluate_tables(predict, tables, run_dir, float(config.eval.hand_extent_m), 'test')
    summary.update(test)
    summary['acceptance'] = acceptance(test)
    summary['thesis_mse_normalized'] = THESIS_MSE
  files.write_json(os.path.join(run_dir, 'summary.json'), summary)
  return summary


def base_config() -> ml_collections.ConfigDict:
  """Every key the depth-estimator job reads (engine keys included)."""
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.estimators = depth_features.ESTIMATORS
  c.data = ml_collections.ConfigDict(
      dict(
          source='synthetic',  # 'synthetic' (generator output) | 'opensign' (manual_dir).
          dir='',  # Data root; '' with 'synthetic' generates into the run dir.
          filter_window=filtering.DEFAULT_WINDOW,  # ch. 4.3.1 K = 7; 1 = off (synthetic).
          depth_patch=frame_tables.DEPTH_PATCH,  # OpenSign: median over this square at the joint.
          min_confidence=0.0,  # OpenSign: joints at or below this have no depth.
          # Per-joint thresholds (pose.confidence): weaker points are missing
          # everywhere (filtering, features); defaults: OpenPose's display ones.
          confidence=confidence.default_config(),
          split_seed=0,  # OpenSign: subject split 3:1:1.
          generate=ml_collections.ConfigDict(
              dict(  # Synthetic world when dir is ''.
                  subjects=20, classes=12, videos_per_class=2, seed=0, num_workers=1)),
      ))
  c.model = ml_collections.ConfigDict(
      dict(
          widths=depth_mlp.DEFAULT_WIDTHS,
          dropout_rate=0.0,
          target_transform='log_depth',  # 'depth' | 'log_depth' (scalers.TargetScaler).
          dtype='float32'))  # compute dtype: 'auto' | 'float32' | 'bfloat16' (params: float32)
  c.augment = ml_collections.ConfigDict(
      dict(
          scale=0.25,  # Apparent size x log-uniform [1/1.25, 1.25], depth / s.
          jitter_px=0.5,  # Extra Gaussian keypoint noise (pixels).
          mirror=True))  # Train on mirrored frames too (other arm for f_l / f_r).
  c.train = ml_collections.ConfigDict(
      dict(batch_size=256, eval_batch_size=1024, log_every_steps=100, checkpoint_every_steps=0,
           eval_every_epochs=1, label_smoothing=0.0, prefetch_to_device=loop.DEVICE_PREFETCH,
           input_workers=0))
  c.optim = ml_collections.ConfigDict(
      dict(name='adam', learning_rate=1e-3, schedule='cosine', decay=0.0, warmup_steps=100,
           final_lr_fraction=0.01, momentum=0.9, grad_clip_norm=1.0))
  c.phase_order = ('all',)
  c.phases = ml_collections.ConfigDict({'all': dict(epochs=60, rules=(('.*', True),))})
  c.checkpoint = ml_collections.ConfigDict(
      dict(keep=2, best_metric='val/loss', best_mode='min', every_epochs=1))
  c.eval = ml_collections.ConfigDict(dict(hand_extent_m=hands.HAND_EXTENT_M))
  return c
