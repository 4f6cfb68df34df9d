"""Predictors loaded from real run folders: agreement with slow references, bad folders."""

import glob
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax import inference
from gesture_jax.data.synthetic import static_hands
from gesture_jax.inference import frames
from gesture_jax.pose import features, hands
from gesture_jax.train import checkpoint as ckpt_lib
from tests import run_fixtures
from tests.inference import fakes


def _crops(n, size, seed=0):
  return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3)).astype(np.uint8)


def test_static_classifier_equals_the_model_applied_by_hand(static_run):
  from gesture_jax.models import classifier
  predict = inference.load_static_classifier(static_run)
  assert predict.class_names == tuple(static_hands.CLASSES) and predict.input_size == 64
  state, meta = ckpt_lib.restore_variables(os.path.join(static_run, 'best'))
  model = classifier.build_classifier(meta['model'], len(meta['class_names']))
  variables = {k: v for k, v in state.items() if k in ('params', 'batch_stats') and v}
  apply = jax.jit(lambda v, x: model.apply(v, x, train=False))
  for n, size in ((1, 64), (5, 64), (3, 80)):
    x = _crops(n, size, seed=n)
    labels, probs = predict(x)
    resized = jax.image.resize(jnp.asarray(x, jnp.float32), (n, 64, 64, 3), 'bilinear')
    logits, _ = apply(variables, resized / 127.5 - 1.0)
    want = jax.nn.softmax(logits.astype(jnp.float32), -1)
    # The tiny config computes in bfloat16: eager and jitted round differently.
    np.testing.assert_allclose(probs, want, atol=2e-3)
    np.testing.assert_array_equal(labels, np.argmax(probs, -1))
  assert inference.load_static_classifier(static_run, 'latest').input_size == 64


def test_depth_estimators_equal_a_numpy_mlp(depth_run):
  predict = inference.load_depth_estimators(depth_run)
  with np.load(os.path.join(depth_run, 'frames', 'test.npz')) as z:
    pose = z['pose'][:7]
  out = predict(pose)
  for name, got in zip(('neck', 'left', 'right'), out):
    state, _ = ckpt_lib.restore_variables(os.path.join(depth_run, name, 'best'))
    with open(os.path.join(depth_run, name, 'scalers.json')) as f:
      sc = json.load(f)
    x = features.upper_body_97(pose) if name == 'neck' else features.hand_54(pose, name)
    h = (np.asarray(x, np.float64) - sc['input']['mean']) / np.asarray(sc['input']['std'])
    p = state['params']
    for i in range(8):  # the 9-layer ReLU MLP in numpy
      h = np.maximum(h @ p[f'dense{i}']['kernel'] + p[f'dense{i}']['bias'], 0.0)
    z = (h @ p['output']['kernel'] + p['output']['bias'])[:, 0]
    want = np.exp(z * sc['target']['std'] + sc['target']['mean'])  # log-depth target
    np.testing.assert_allclose(got, want, rtol=1e-4, err_msg=name)
  # UPPER_8 (x, y) input gives the same depths; missing anchors give NaN.
  for a, b in zip(predict(pose[:, :8, :2]), out):
    np.testing.assert_allclose(a, b, rtol=1e-5)
  bad = pose.copy()
  bad[0, 1] = np.nan  # neck
  bad[1, 4, :2] = 0.0  # right wrist not detected
  neck, left, right = predict(bad)
  assert np.isnan([neck[0], left[0], right[0], right[1]]).all()
  assert np.isfinite([neck[1], left[1]]).all() and np.isfinite(neck[2:]).all()
  # The job evaluated itself with this predictor.
  with open(os.path.join(depth_run, 'summary.json')) as f:
    assert json.load(f)['neck']['num_predicted'] == 32


def test_missing_and_foreign_run_folders(static_run, depth_run, tmp_path):
  with pytest.raises(FileNotFoundError, match=f'{tmp_path}/nope: no such run folder'):
    inference.load_static_classifier(str(tmp_path / 'nope'))
  with pytest.raises(FileNotFoundError, match='holds no checkpoints'):
    inference.load_static_classifier(str(tmp_path))
  with pytest.raises(FileNotFoundError, match='holds no checkpoints'):
    inference.load_static_classifier(depth_run)
  with pytest.raises(ValueError, match='lacks input_size, model; not a static-gesture run'):
    inference.load_static_classifier(os.path.join(depth_run, 'neck'))
  with pytest.raises(FileNotFoundError, match='not a depth run'):
    inference.load_depth_estimators(static_run)
  with pytest.raises(ValueError, match="which must be one of"):
    inference.load_static_classifier(static_run, 'newest')


def _copy_run(run, tmp_path):
  copy = str(tmp_path / 'run')
  shutil.copytree(run, copy, ignore=shutil.ignore_patterns('tensorboard', '*.png'))
  return copy


def test_damaged_checkpoint_is_one_line_naming_the_folder(static_run, tmp_path):
  run = _copy_run(static_run, tmp_path)
  damaged = 0
  for series in ('best', 'checkpoints'):
    for path in glob.glob(os.path.join(run, series, '*', 'state', '**', '*'), recursive=True):
      if os.path.isfile(path):
        with open(path, 'r+b') as f:
          f.write(b'\x00garbage' * 8)
        damaged += 1
  assert damaged
  with pytest.raises(ValueError) as e:
    inference.load_static_classifier(run)
  message = str(e.value)
  # The series' newest step and the cause's innermost detail, once (not wrapped twice and cut).
  assert message.startswith(os.path.join(run, 'best', '')) and 'checkpoint is damaged' in message
  assert message.count('checkpoint is damaged') == 1 and not message.endswith('...')
  assert '\n' not in message and len(message) < 500
  # From the command line: that line, and nothing from TensorStore's destructors.
  import subprocess
  import sys
  proc = subprocess.run([
      sys.executable, '-c', 'import sys; from gesture_jax.cli import main; sys.exit(main())',
      'export', run, '--out',
      str(tmp_path / 'x.gjx')
  ], capture_output=True, text=True, timeout=300, check=False)
  assert proc.returncode == 2
  assert proc.stderr.strip().splitlines() == [f'gesture-jax export: error: {message}']


def test_checkpoint_of_another_model_names_the_parameters(static_run, tmp_path):
  run = _copy_run(static_run, tmp_path)
  changed = 0
  for path in glob.glob(os.path.join(run, '*', '*', 'meta', '**', '*'), recursive=True):
    if not os.path.isfile(path):
      continue
    try:
      with open(path) as f:
        meta = json.load(f)
    except (UnicodeDecodeError, json.JSONDecodeError):
      continue
    if isinstance(meta, dict) and 'model' in meta:
      meta['model']['widths'] = [w * 2 for w in meta['model']['widths']]
      with open(path, 'w') as f:
        json.dump(meta, f)
      changed += 1
  assert changed
  with pytest.raises(
      ValueError, match=r'does not fit the model in its metadata: .*kernel is '
      r'\(.*\), the model wants'):
    inference.load_static_classifier(run)


def test_frame_predictor_agrees_with_opencv_crops(static_run, depth_run):
  classify = inference.load_static_classifier(static_run)
  estimate = inference.load_depth_estimators(depth_run)
  predict = inference.load_frame_predictor(static_run, depth_run, focal_px=run_fixtures.FOCAL_PX)
  rng = np.random.default_rng(0)
  rgb = rng.integers(0, 256, (2, 120, 160, 3)).astype(np.uint8)
  rgb = np.asarray(jax.image.resize(rgb.astype(np.float32), (2, 120, 160, 3), 'linear'))
  rgb = np.clip(rgb, 0, 255).astype(np.uint8)
  kp = np.stack([
      fakes.pose(left=((100, 100), (110, 60)), right=((50, 90), (40, 55))),
      fakes.pose(left=((100, 60), (100, 90)), right=((60, 80), (70, 45)))
  ])
  depth = np.full((2, 120, 160), 1.2, np.float32)
  out = predict(rgb, kp, depth)
  assert out.names[1, 0] == 'None'
  for i, h in ((0, 0), (0, 1), (1, 1)):
    crop = hands.crop_rotated(rgb[i], out.center[i, h], float(out.side[i, h]),
                              float(out.angle[i, h]), 64)
    labels, probs = classify(crop[None])
    np.testing.assert_allclose(out.probs[i, h], probs[0], atol=0.02)
    assert out.label[i, h] == labels[0] or probs[0].max() - np.sort(probs[0])[-2] < 0.05
  # No depth map: the boxes are sized with the estimators' wrist depths.
  out = predict(rgb, kp)
  _, left, right = estimate(kp)
  np.testing.assert_allclose(out.wrist_depth, np.stack([left, right], 1), rtol=1e-6)
  np.testing.assert_allclose(out.side, run_fixtures.FOCAL_PX * 0.25 / out.wrist_depth, rtol=1e-5)
  assert set(out.label.ravel().tolist()) <= set(range(10)) | {frames.NO_DEPTH}
