"""`gesture-jax export` and load_exported: same outputs as in-process, any N, bad files."""

import argparse
import json
import os
import subprocess
import sys
import zipfile

import jax
import numpy as np
import pytest

from gesture_jax import inference
from gesture_jax.cli import export as export_cli
from tests import run_fixtures
from tests.inference import fakes

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _parse(argv):
  parser = argparse.ArgumentParser()
  export_cli.add_parser(parser.add_subparsers())
  return parser.parse_args(argv)


@pytest.fixture(scope='module')
def exported(static_run, depth_run, tmp_path_factory):
  out = str(tmp_path_factory.mktemp('export') / 'gestures.gjx')
  args = _parse([
      'export', static_run, '--out', out, '--depth-run', depth_run, '--focal-px',
      str(run_fixtures.FOCAL_PX)
  ])
  return out, args.func(args)


@pytest.fixture(scope='module')
def in_process(static_run, depth_run):
  return inference.Exported(
      static=inference.load_static_classifier(static_run),
      depth=inference.load_depth_estimators(depth_run),
      frames=inference.load_frame_predictor(static_run, depth_run,
                                            focal_px=run_fixtures.FOCAL_PX), manifest={})


def _inputs(n, seed=0):
  rng = np.random.default_rng(seed)
  rgb = rng.integers(0, 256, (n, 120, 160, 3)).astype(np.uint8)
  poses = [
      fakes.pose(left=((100, 100), (100 + rng.uniform(-30, 30), 60 + rng.uniform(-50, 50))),
                 right=((50, 90), (40 + rng.uniform(-20, 20), 55)),
                 confidence=rng.uniform(0.3, 1.0)) for _ in range(n)
  ]
  return rgb, np.stack(poses), rng.uniform(0.8, 2.0, (n, 120, 160)).astype(np.float32)


def _assert_same(a, b, what):
  """Equal pytrees of arrays: floats to 1e-5, the rest exactly."""
  a, b = jax.tree.leaves(a), jax.tree.leaves(b)
  assert len(a) == len(b), what
  for x, y in zip(a, b):
    x, y = np.asarray(x), np.asarray(y)
    if x.dtype.kind == 'f':
      np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6, err_msg=what)
    else:
      np.testing.assert_array_equal(x, y, what)


def test_manifest_documents_the_functions(exported):
  path, manifest = exported
  assert manifest['class_names'][-1] == 'None' and manifest['input_size'] == 64
  assert manifest['focal_px'] == run_fixtures.FOCAL_PX and manifest['platforms'] == ['cpu', 'cuda']
  functions = manifest['functions']
  assert set(functions) == {
      'static', 'depth', 'frames_depth_map', 'frames_estimated', 'step_depth_map', 'step_estimated'
  }
  assert functions['static']['inputs'] == ['float32[b,64,64,3]']
  assert functions['depth']['inputs'] == ['float32[b,25,3]']
  assert functions['frames_depth_map']['inputs'] == [
      'uint8[b,h,w,3]', 'float32[b,25,3]', 'float32[b,h,w]'
  ]
  with zipfile.ZipFile(path) as z:
    assert {'manifest.json', 'params/static.npz', 'params/depth.npz',
            'static.jaxexport'} <= set(z.namelist())
    assert json.loads(z.read('manifest.json')) == manifest


@pytest.fixture(scope='module')
def loaded(exported):
  return inference.load_exported(exported[0])


def test_exported_equals_in_process_for_unseen_batch_sizes(loaded, in_process):
  # Exported with a symbolic batch; N = 1, 3, 17 run as buckets 1, 8, 24.
  for n in (1, 3, 17):
    rgb, kp, depth = _inputs(n, seed=n)
    _assert_same(loaded.static(rgb[:, :64, :64]), in_process.static(rgb[:, :64, :64]), 'static')
    _assert_same(loaded.depth(kp), in_process.depth(kp), 'depth')
    if n != 3:
      _assert_same(loaded.frames(rgb, kp, depth), in_process.frames(rgb, kp, depth), 'frames')
    else:
      _assert_same(loaded.frames(rgb, kp), in_process.frames(rgb, kp), 'frames, estimated')
      crops = rgb[:, :80, :80]  # resized to 64 x 64
      _assert_same(loaded.static(crops), in_process.static(crops), 'static, resized')


def test_exported_step_equals_in_process(loaded, in_process):
  rgb, kp, depth = _inputs(4, seed=5)
  for use_map in (True, False):
    a, b = loaded.frames.init_state(), in_process.frames.init_state()
    for t in range(4):
      d = depth[t] if use_map else None
      a, out_a = loaded.frames.step(a, rgb[t], kp[t], d)
      b, out_b = in_process.frames.step(b, rgb[t], kp[t], d)
      _assert_same(out_a.hands, out_b.hands, 'step hands')
      _assert_same(out_a[1:], out_b[1:], 'step activation')
    _assert_same(a, b, 'state')


def test_loads_in_an_interpreter_without_models_or_flax(exported, in_process, tmp_path):
  rgb, kp, depth = _inputs(3, seed=7)
  np.savez(tmp_path / 'inputs.npz', rgb=rgb, kp=kp, depth=depth)
  script = f"""
import sys
import numpy as np
from gesture_jax import inference
z = np.load({str(tmp_path / 'inputs.npz')!r})
e = inference.load_exported({exported[0]!r})
labels, probs = e.static(z['rgb'][:, :64, :64])
neck, left, right = e.depth(z['kp'])
out = e.frames(z['rgb'], z['kp'], z['depth'])
state, step = e.frames.step(e.frames.init_state(), z['rgb'][0], z['kp'][0])
np.savez({str(tmp_path / 'out.npz')!r}, probs=probs, neck=neck, frame_probs=out.probs,
         label=out.label, step_label=step.hands.label)
bad = [m for m in sys.modules if m.split('.')[0] in ('flax', 'orbax', 'tensorflow_datasets')
       or m == 'gesture_jax.models' or m.startswith('gesture_jax.models.')]
print('IMPORTED', bad)
"""
  result = subprocess.run([sys.executable, '-c', script], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)
  assert result.returncode == 0, result.stderr[-3000:]
  assert 'IMPORTED []' in result.stdout, result.stdout
  got = np.load(tmp_path / 'out.npz')
  np.testing.assert_allclose(got['probs'],
                             in_process.static(rgb[:, :64, :64])[1], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(got['neck'], in_process.depth(kp)[0], rtol=1e-5)
  out = in_process.frames(rgb, kp, depth)
  np.testing.assert_allclose(got['frame_probs'], out.probs, rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(got['label'], out.label)


def test_truncated_or_damaged_files_are_one_line_errors(exported, tmp_path):
  data = open(exported[0], 'rb').read()
  with zipfile.ZipFile(exported[0]) as z:
    info = z.getinfo('static.jaxexport')
  cases = {
      'truncated.gjx': data[:len(data) // 2], 'empty.gjx': b'', 'text.gjx': b'not an export file\n'
  }
  flipped = bytearray(data)
  start = info.header_offset + 30 + len(info.filename) + 100  # inside the member's bytes
  flipped[start:start + 64] = bytes(64)
  cases['flipped.gjx'] = bytes(flipped)
  for name, content in cases.items():
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ValueError) as e:
      inference.load_exported(str(path))
    assert str(e.value).startswith(f'{path}: ') and '\n' not in str(e.value), name
  foreign = tmp_path / 'foreign.zip'
  with zipfile.ZipFile(foreign, 'w') as z:
    z.writestr('manifest.json', '{"format": "something else"}')
  with pytest.raises(ValueError, match='is not a gesture_jax.export manifest'):
    inference.load_exported(str(foreign))
  with pytest.raises(FileNotFoundError, match='no such export file'):
    inference.load_exported(str(tmp_path / 'missing.gjx'))


def test_command_line_errors_before_any_work(static_run, tmp_path, capsys):
  from gesture_jax import cli
  cases = [
      (['export', static_run, '--out', str(tmp_path)], 'is a folder'),
      (['export',
        str(tmp_path / 'nope'), '--out',
        str(tmp_path / 'x.gjx'), '--focal-px', '100'], 'no such run folder'),
      (['export', static_run, '--out',
        str(tmp_path / 'x.gjx'), '--focal-px', '-1'], '--focal-px must be > 0'),
      (['export', static_run, '--out',
        str(tmp_path / 'x.gjx'), '--platforms', 'gpu'], "unknown platform(s) ['gpu']")
  ]
  for argv, message in cases:
    assert cli.main(argv) == 2, argv
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
  assert not os.path.exists(tmp_path / 'x.gjx')
  # Without --focal-px: the camera of the data set the run was trained on.
  assert export_cli.focal_from_run(static_run) == run_fixtures.FOCAL_PX
