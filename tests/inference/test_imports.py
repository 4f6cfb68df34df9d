"""gesture_jax.inference stays light: what importing it and using the predictors imports."""

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Never imported by importing gesture_jax.inference.
NOT_AT_IMPORT = ('flax', 'orbax', 'gesture_jax.models', 'tensorflow_datasets', 'matplotlib',
                 'gesture_jax.train.loop', 'gesture_jax.train.steps', 'gesture_jax.tasks',
                 'gesture_jax.data.synthetic', 'gesture_jax.data.opensign')
# Never imported by loading and calling the predictors (the models and orbax may be).
NOT_AFTER_USE = ('tensorflow_datasets', 'matplotlib', 'gesture_jax.train.loop',
                 'gesture_jax.train.steps', 'gesture_jax.tasks', 'gesture_jax.data.synthetic',
                 'gesture_jax.data.opensign')

SCRIPT = """
import json, sys
import numpy as np

def imported(names):
  return sorted(m for m in sys.modules if any(m == n or m.startswith(n + '.') for n in names))

from gesture_jax import inference
report = {'at_import': imported(%(at_import)r)}
classify = inference.load_static_classifier(%(static_run)r)
labels, probs = classify(np.zeros((2, 64, 64, 3), np.uint8))
estimate = inference.load_depth_estimators(%(depth_run)r)
neck, left, right = estimate(np.ones((3, 25, 3), np.float32))
frames = inference.load_frame_predictor(%(static_run)r, %(depth_run)r, focal_px=168.0)
kp = np.zeros((1, 25, 3), np.float32)
kp[0, [1, 3, 4], :] = [[80, 30, 1], [60, 80, 1], [60, 50, 1]]
out = frames(np.zeros((1, 120, 160, 3), np.uint8), kp)
report['after_use'] = imported(%(after_use)r)
report['models_used'] = 'gesture_jax.models' in sys.modules
print('REPORT' + json.dumps(report))
"""


def test_import_and_use_stay_off_the_training_pipelines(static_run, depth_run):
  code = SCRIPT % {
      'at_import': NOT_AT_IMPORT, 'after_use': NOT_AFTER_USE, 'static_run': static_run,
      'depth_run': depth_run
  }
  result = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)
  assert result.returncode == 0, result.stderr[-3000:]
  line = [l for l in result.stdout.splitlines() if l.startswith('REPORT')][0]
  report = json.loads(line[len('REPORT'):])
  assert report['at_import'] == []
  assert report['after_use'] == []
  assert report['models_used']  # The check above did load the real models.
