"""Depth estimators f_n, f_l, f_r: scalers, box IoU, readers, training, the jitted loader.

The data are drawn from the kinematic body model: FK poses of subjects of
known height, projected with a Kinect-like pinhole camera at known
distances, so depth is learnable from the 2D scale. They are written in the
synthetic upper-body world's on-disk contract (list files, OpenPose JSON,
ground-truth .npz), which the reader under test consumes.
"""

import argparse
import collections
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax import config as config_lib
from gesture_jax import inference
from gesture_jax.cli import depth as depth_cli
from gesture_jax.data import frame_tables, scalers
from gesture_jax.tasks import depth_estimators as de
from gesture_jax.kinematics import body, camera, fk
from gesture_jax.pose import depth_features, features, filtering, focus, hands, openpose
from gesture_jax.train import checkpoint as ckpt_lib

EXPERIMENT = 'depth_estimators'
FOCAL = camera.KINECT_V2_FOCAL_PX

# ----------------------------------------------------------------- world --


def _fk_videos(num_videos, frames, seed, heights=(1.7, 1.8), distances=(1.5, 5.0)):
  """Smooth FK arm motions seen from a camera at a per-video distance.

  Returns uv [V, T, 14, 2] pixels, camera-frame joints [V, T, 14, 3] and the
  per-video angles [V, T, 19].
  """
  rng = np.random.default_rng(seed)
  lim = body.JOINT_LIMITS
  mid, half = lim.mean(1), 0.5 * (lim[:, 1] - lim[:, 0])
  amp = np.zeros(19)
  amp[list(body.ARM_ANGLES)] = 0.6
  amp[list(body.TRUNK_ANGLES)] = 0.1
  amp[list(body.NECK_ANGLES)] = 0.2
  a0 = rng.uniform(-1, 1, (num_videos, 1, 19))
  a1 = rng.uniform(-1, 1, (num_videos, 1, 19))
  s = np.linspace(0.0, 1.0, frames)[None, :, None]
  angles = np.clip(
      np.where(amp > 0, mid, 0.0) + half * amp * ((1 - s) * a0 + s * a1), lim[:, 0], lim[:, 1])
  h = rng.uniform(*heights, num_videos)[:, None].repeat(frames, 1)
  bones = body.Bones(*(jnp.asarray(h * f, jnp.float32) for f in body.HEIGHT_FRACTIONS))
  joints = np.asarray(fk.forward_kinematics(jnp.asarray(angles, jnp.float32), bones))
  R = camera.R_FACING_SUBJECT
  centre = np.stack([
      rng.uniform(*distances, num_videos),
      rng.uniform(-0.3, 0.3, num_videos), h[:, 0] * body.HEIGHT_FRACTIONS.trunk
  ], -1)
  t = (-(centre @ R.T))[:, None, :].repeat(frames, 1).astype(np.float32)
  K = camera.intrinsics(FOCAL, camera.KINECT_V2_PRINCIPAL_POINT)
  uv = np.asarray(camera.project(joints, K, R, t))
  cam_joints = joints @ R.T + t[..., None, :]
  return uv, cam_joints, angles


def _body25(uv14):
  kp = np.zeros(uv14.shape[:-2] + (25, 3), np.float32)
  kp[..., :8, :2] = uv14[..., :8, :]  # model keypoints 0..7 = BODY_25 0..7 = UPPER_8
  kp[..., :8, 2] = 0.9
  return kp


def write_world(root, subjects=(('train', 4), ('valid', 1), ('test', 1)), videos=6, frames=24,
                seed=0):
  """The synthetic upper-body world's on-disk contract, from FK poses."""
  n = 0
  lists = collections.defaultdict(list)
  for split, count in subjects:
    for _ in range(count):
      subject = np.int64(n // videos)  # The schema's subject index.
      uv, cam_joints, angles = _fk_videos(videos, frames, seed=seed + n)
      for v in range(videos):
        n += 1
        folder, name = f'{(n - 1) // 100 + 1:03d}', f'M_{n:05d}'
        kp = _body25(uv[v])
        kp_dir = os.path.join(root, 'openpose', split, folder, name)
        os.makedirs(kp_dir, exist_ok=True)
        for t in range(frames):
          openpose.write_frame(os.path.join(kp_dir, openpose.frame_filename(name, t)), kp[t])
        depth = cam_joints[v, :, :, 2]
        wrist_depth = depth[:, [body.Keypoint.LWRIST, body.Keypoint.RWRIST]]
        boxes = []
        for e, w, k in ((body.Keypoint.LELBOW, body.Keypoint.LWRIST, 0), (body.Keypoint.RELBOW,
                                                                          body.Keypoint.RWRIST, 1)):
          c, side, ang = hands.forearm_box(uv[v, :, e], uv[v, :, w], wrist_depth[:, k], FOCAL)
          boxes.append(
              np.concatenate([np.asarray(c),
                              np.asarray(side)[:, None],
                              np.asarray(ang)[:, None]], -1))
        gt_dir = os.path.join(root, 'ground_truth', split, folder)
        os.makedirs(gt_dir, exist_ok=True)
        np.savez(os.path.join(gt_dir, name + '.npz'), joints3d=cam_joints[v], joints2d=uv[v],
                 neck_depth=depth[:, body.Keypoint.NECK], wrist_depth=wrist_depth,
                 hand_boxes=np.stack(boxes, 1), angles=angles[v], subject=subject, label=1,
                 label_name='wave', fps=10.0, focal_px=FOCAL, handedness='right')
        lists[split].append(f'{split}/{folder}/{name}.avi {split}/{folder}/K_{n:05d}.avi 1')
  for split, lines in lists.items():
    with open(os.path.join(root, f'{split}_list.txt'), 'w') as f:
      f.write('\n'.join(lines) + '\n')
  return root


# --------------------------------------------------------------- scalers --


def test_standardizer_hand_computed_and_json_round_trip(tmp_path):
  x = np.array([[1.0, 10.0, 5.0], [3.0, 10.0, 7.0]], np.float32)
  s = scalers.Standardizer.fit(x)
  np.testing.assert_allclose(s.mean, [2.0, 10.0, 6.0])
  np.testing.assert_allclose(s.std, [1.0, 1.0, 1.0])  # the constant column keeps std 1
  np.testing.assert_allclose(s.transform(x), [[-1.0, 0.0, -1.0], [1.0, 0.0, 1.0]])
  np.testing.assert_allclose(s.inverse(s.transform(x)), x)
  y = scalers.Standardizer.fit(np.array([[0.0], [4.0]])).transform(np.array([[6.0]]))
  np.testing.assert_allclose(y, [[2.0]])  # mean 2, std 2
  t = scalers.TargetScaler.fit(np.array([1.0, math.e**2]), 'log_depth')  # log: 0, 2
  assert (t.mean, t.std) == pytest.approx((1.0, 1.0))
  np.testing.assert_allclose(t.encode(np.array([1.0, math.e**2])), [-1.0, 1.0], atol=1e-12)
  np.testing.assert_allclose(t.decode(jnp.asarray([-1.0, 1.0])), [1.0, math.e**2], rtol=1e-6)
  lin = scalers.TargetScaler.fit(np.array([2.0, 4.0]), 'depth')
  np.testing.assert_allclose(lin.encode(np.array([2.0, 4.0, 5.0])), [-1.0, 1.0, 2.0])
  path = str(tmp_path / 'scalers.json')
  scalers.save_scalers(path, s, t, estimator='neck', feature='upper_body_97')
  s2, t2 = scalers.load_scalers(path)
  np.testing.assert_array_equal(s2.mean, s.mean)
  np.testing.assert_array_equal(s2.std, s.std)
  assert t2 == t
  with open(path) as f:
    assert json.load(f)['feature'] == 'upper_body_97'


@pytest.mark.parametrize('bad, match', [
    (lambda: scalers.Standardizer.fit(np.array([[np.nan]])), 'NaN'),
    (lambda: scalers.TargetScaler.fit(np.array([1.0, 0.0])), 'positive'),
    (lambda: scalers.TargetScaler.fit(np.array([1.0]), 'inverse'), 'transform'),
    (lambda: scalers.Standardizer.from_json({'mean': [0.0], 'std': [0.0]}), 'std > 0'),
])
def test_scaler_errors(bad, match):
  with pytest.raises(ValueError, match=match):
    bad()


# ------------------------------------------------------------------- IoU --


@pytest.mark.parametrize(
    'a, b, expected',
    [
        ((10, 10, 4, 0.3), (10, 10, 4, 0.3), 1.0),  # identical
        ((0, 0, 2, 0.0), (10, 0, 2, 0.0), 0.0),  # disjoint
        ((0, 0, 2, 0.0), (1, 0, 2, 0.0), 1.0 / 3.0),  # half of each: 2 / (4 + 4 - 2)
        ((0, 0, 2, 0.0), (0, 0, 2, math.pi / 4), 1.0 / math.sqrt(2)),  # octagon 2(sqrt2-1)s^2
        ((0, 0, 2, 0.0), (0, 0, 2, math.pi / 2), 1.0),  # a square turned by 90 deg
        ((0, 0, 4, 0.0), (0, 0, 2, 0.7), 0.25),  # nested: 4 / 16
        ((0, 0, 0, 0.0), (0, 0, 2, 0.0), 0.0),  # invalid (side 0)
        ((np.nan, 0, 2, 0.0), (0, 0, 2, 0.0), 0.0),  # invalid (NaN)
    ])
def test_rotated_box_iou_hand_computed(a, b, expected):
  # OpenCV intersects the rectangles in float32: ~1e-7 relative error.
  assert focus.rotated_box_iou(np.array(a, float),
                               np.array(b, float)) == pytest.approx(expected, abs=1e-6)


def _corners(box):
  c, s = math.cos(box[3]), math.sin(box[3])
  u, v = np.array([c, s]) * box[2] / 2, np.array([-s, c]) * box[2] / 2
  centre = np.asarray(box[:2], float)
  return np.stack([centre - u - v, centre + u - v, centre + u + v, centre - u + v])


def _area(poly):
  x, y = poly[:, 0], poly[:, 1]
  return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _clip(subject, clipper):
  """Sutherland-Hodgman: the part of convex ``subject`` inside convex ``clipper``."""
  out = subject
  for i in range(len(clipper)):
    if len(out) == 0:
      break
    a, b = clipper[i], clipper[(i + 1) % len(clipper)]
    side = (b - a)[0] * (out[:, 1] - a[1]) - (b - a)[1] * (out[:, 0] - a[0])
    new = []
    for k in range(len(out)):
      p, q, sp, sq = out[k], out[(k + 1) % len(out)], side[k], side[(k + 1) % len(out)]
      if sp >= 0:
        new.append(p)
      if (sp >= 0) != (sq >= 0):
        new.append(p + (q - p) * (sp / (sp - sq)))
    out = np.asarray(new).reshape(-1, 2)
  return out


def test_rotated_box_iou_matches_polygon_clipping():
  # Independent reference: exact convex-polygon clipping in plain numpy.
  rng = np.random.default_rng(0)
  a = np.stack([
      rng.uniform(0, 20, 200),
      rng.uniform(0, 20, 200),
      rng.uniform(3, 15, 200),
      rng.uniform(-3, 3, 200)
  ], -1)
  b = a + np.stack([
      rng.normal(0, 3, 200),
      rng.normal(0, 3, 200),
      rng.normal(0, 2, 200),
      rng.normal(0, 0.5, 200)
  ], -1)
  b[:, 2] = np.abs(b[:, 2]) + 1.0
  ours = focus.rotated_box_iou(a, b)
  assert ours.shape == (200,)
  for i in range(200):
    inter = _area(_clip(_corners(a[i]), _corners(b[i])))
    ref = inter / (a[i, 2]**2 + b[i, 2]**2 - inter)
    assert ours[i] == pytest.approx(ref, abs=1e-4), i


# ---------------------------------------------------------- depth patches --


def test_patch_median_depth():
  depth = np.zeros((6, 8))
  depth[1:4, 2:5] = [[1.0, 2.0, np.nan], [3.0, 0.0, 4.0], [np.inf, 5.0, 9.0]]
  # 3x3 at (3, 2): valid 1, 2, 3, 4, 5, 9 -> median 3.5 (0, NaN, inf dropped).
  assert frame_tables.patch_median_depth(depth, np.array([3.0, 2.0]), 3) == pytest.approx(3.5)
  assert frame_tables.patch_median_depth(depth, np.array([3.4, 1.6]),
                                         3) == pytest.approx(3.5)  # rounded
  out = frame_tables.patch_median_depth(depth, np.array([[7.0, 5.0], [np.nan, 1.0], [0.0, 0.0]]), 3)
  assert np.isnan(out[0]) and np.isnan(out[1])  # no valid values / NaN joint
  assert np.isnan(out[2])  # clipped corner: zeros only
  with pytest.raises(ValueError, match='odd'):
    frame_tables.patch_median_depth(depth, np.zeros(2), 4)


# --------------------------------------------------- readers, bad input --


def test_read_opensign_depth_at_joints_and_counted_skips(tmp_path):
  from gesture_jax.data import opensign_io
  root = tmp_path / 'opensign'
  pose = np.zeros((25, 3), np.float32)
  pose[1] = (40, 30, 0.9)  # Neck
  pose[7] = (20, 50, 0.8)  # LWrist
  pose[4] = (60, 50, 0.8)  # RWrist (on a hole)
  depth = np.full((80, 100), 3000.0, np.float32)  # mm
  depth[28:33, 38:43] = 2000.0  # the 5x5 at the neck
  depth[30, 40] = np.inf  # one bad pixel: median ignores it
  depth[48:53, 18:23] = 1500.0
  depth[45:56, 55:66] = 0.0  # no reading at the right wrist
  rgb = np.zeros((80, 100, 3), np.uint8)
  frames = {('s1', 'A', 'f0'): depth, ('s1', 'A', 'f1'): np.zeros_like(depth),
            ('s2', 'L', 'f0'): depth, ('s2', 'L', 'f1'): depth, ('s3', 'A', 'f0'): depth}
  for (subject, label, name), d in frames.items():
    folder = root / subject / label
    folder.mkdir(parents=True, exist_ok=True)
    opensign_io.write_bin(str(folder / f'{name}.bin'), rgb, d)
    openpose.write_frame(str(folder / f'{name}_keypoints.json'), pose)
  with open(root / 's2' / 'L' / 'f1.bin', 'r+b') as f:  # truncated .bin
    f.truncate(100)
  os.remove(root / 's3' / 'A' / 'f0_keypoints.json')
  skips = collections.Counter()
  table = frame_tables.read_opensign(str(root), skips=skips)
  assert skips == {'no_valid_depth': 1, 'bad_bin': 1, 'missing_keypoints': 1}
  assert list(table['subject']) == ['s1', 's2']
  np.testing.assert_allclose(table['neck_depth'], [2.0, 2.0])
  np.testing.assert_allclose(table['wrist_depth'][:, 0], [1.5, 1.5])
  assert np.all(np.isnan(table['wrist_depth'][:, 1]))
  assert np.all(np.isnan(table['hand_boxes']))
  ex_skips = collections.Counter()
  assert len(de.estimator_examples(table, 'right', ex_skips)['y']) == 0
  assert ex_skips['right_no_depth'] == 2


@pytest.fixture(scope='module')
def small_world(tmp_path_factory):
  root = str(tmp_path_factory.mktemp('small_world'))
  return write_world(root, subjects=(('train', 2), ('valid', 1), ('test', 1)), videos=2, frames=9,
                     seed=100)


def test_read_synthetic_rows_match_the_ground_truth(small_world):
  skips = collections.Counter()
  table = frame_tables.read_synthetic(small_world, 'test', filter_window=1, skips=skips)
  assert not skips
  assert table['pose'].shape == (18, 25, 3) and table['wrist_depth'].shape == (18, 2)
  assert set(table['subject']) == {'3'}
  with np.load(os.path.join(small_world, 'ground_truth', 'test', '001', 'M_00007.npz')) as z:
    np.testing.assert_allclose(table['neck_depth'][:9], z['neck_depth'], rtol=1e-6)
    np.testing.assert_allclose(table['pose'][:9, :8, :2], z['joints2d'][:, :8], atol=1e-3)
  # With filtering, each video is filtered on its own (eqs. 4.1-4.2).
  filtered = frame_tables.read_synthetic(small_world, 'test', filter_window=7)
  for v in (slice(0, 9), slice(9, 18)):
    np.testing.assert_allclose(filtered['pose'][v], filtering.filter_sequence(table['pose'][v], 7),
                               atol=1e-4)
  assert np.abs(filtered['pose'] - table['pose']).max() > 0.1


def test_missing_and_corrupt_ground_truth_are_skipped_and_counted(small_world, tmp_path):
  import shutil
  root = str(tmp_path / 'world')
  shutil.copytree(small_world, root)
  os.remove(os.path.join(root, 'ground_truth', 'train', '001', 'M_00001.npz'))
  with open(os.path.join(root, 'ground_truth', 'train', '001', 'M_00002.npz'), 'wb') as f:
    f.write(b'not a zip file')
  with np.load(os.path.join(root, 'ground_truth', 'train', '001', 'M_00003.npz')) as z:
    arrays = {k: z[k] for k in z.files if k != 'wrist_depth'}
  np.savez(os.path.join(root, 'ground_truth', 'train', '001', 'M_00003.npz'), **arrays)
  skips = collections.Counter()
  table = frame_tables.read_synthetic(root, 'train', filter_window=1, skips=skips)
  assert skips == {'missing_ground_truth': 1, 'bad_ground_truth': 2}
  assert len(table['pose']) == 9  # the one intact video
  with pytest.raises(FileNotFoundError, match='no list file'):
    frame_tables.read_synthetic(str(tmp_path), 'train')


def test_frames_without_depth_or_joints_are_skipped_and_counted(small_world):
  table = frame_tables.read_synthetic(small_world, 'validation', filter_window=1)
  table['neck_depth'][[0, 1]] = [np.nan, 0.0]
  table['wrist_depth'][2, 0] = np.inf
  table['pose'][3, 1] = np.nan  # NaN neck: not estimable
  table['pose'][4, 7, :2] = 0.0  # undetected left wrist
  skips = collections.Counter()
  neck = de.estimator_examples(table, 'neck', skips)
  left = de.estimator_examples(table, 'left', skips)
  assert skips['neck_no_depth'] == 2 and skips['neck_joint_missing'] == 1
  assert skips['left_no_depth'] == 1 and skips['left_joint_missing'] == 2  # rows 3 and 4
  assert set(neck['row']) == set(range(18)) - {0, 1, 3}
  assert set(left['row']) == set(range(18)) - {2, 3, 4}
  assert np.all(np.isfinite(neck['x'])) and neck['x'].shape == (15, 97)
  assert left['x'].shape == (15, 54)


def test_empty_validation_split_is_a_clear_error():
  config = config_lib.load_config(EXPERIMENT + ':tiny')
  ex = {
      'pose': np.ones((4, 8, 3), np.float32), 'x': np.zeros((4, 97), np.float32),
      'y': np.ones(4, np.float32), 'row': np.arange(4)
  }
  empty = {k: v[:0] for k, v in ex.items()}
  with pytest.raises(ValueError, match='validation split has no usable frames'):
    de.build_task(config, 'neck', {'train': ex, 'validation': empty})


def test_scale_augmentation_keeps_size_times_depth():
  """Pinhole (weak perspective): apparent size x depth is what identifies a person."""
  uv, cam_joints, _ = _fk_videos(2, 4, seed=3)
  pose = jnp.asarray(_body25(uv.reshape(8, 14, 2))[:, :8])
  pose = pose.at[0, 7].set(0.0)  # an undetected wrist
  depth = jnp.asarray(cam_joints.reshape(8, 14, 3)[:, body.Keypoint.NECK, 2])
  aug, aug_depth = depth_features.augment_pose(jax.random.PRNGKey(0), pose, depth, 0.25, 0.0)
  shoulders = lambda p: np.linalg.norm(np.asarray(p[:, 2, :2] - p[:, 5, :2]), axis=-1)
  s = np.asarray(depth / aug_depth)
  assert np.all((s >= 1 / 1.25 - 1e-6) & (s <= 1.25 + 1e-6)) and np.ptp(s) > 0.05
  np.testing.assert_allclose(
      shoulders(aug) * np.asarray(aug_depth),
      shoulders(pose) * np.asarray(depth), rtol=1e-5)
  np.testing.assert_array_equal(np.asarray(aug[0, 7]), 0.0)  # missing stays missing
  np.testing.assert_array_equal(np.asarray(aug[..., 2]), np.asarray(pose[..., 2]))
  # The train-time preprocess applies it; evaluation sees the plain features.
  config = config_lib.load_config(EXPERIMENT + ':tiny')
  ex = de.estimator_examples(
      {
          'pose': np.asarray(pose), 'neck_depth': np.asarray(depth), 'wrist_depth': np.ones(
              (8, 2), np.float32)
      }, 'neck')
  task, inputs, target = de.build_task(config, 'neck', {'train': ex, 'validation': ex})
  batch = task.splits['train'][np.arange(8)]
  x, t = task.preprocess(None, batch, task.consts, False)
  np.testing.assert_allclose(np.asarray(x), inputs.transform(ex['x']), rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(np.asarray(t), target.encode(ex['y']), rtol=1e-4, atol=1e-5)
  x_aug, t_aug = task.preprocess(jax.random.PRNGKey(1), batch, task.consts, True)
  assert not np.allclose(np.asarray(t_aug), np.asarray(t))


def test_mirroring_swaps_the_hands():
  uv, cam_joints, _ = _fk_videos(1, 5, seed=4)
  pose = _body25(uv[0])
  np.testing.assert_allclose(features.hand_54(depth_features.mirror_pose(pose), 'left'),
                             features.hand_54(pose, 'right') * features.MIRROR_SIGN_54, rtol=1e-4,
                             atol=1e-3)
  # The 28 pair lengths of the upper body are only permuted (left <-> right).
  lengths = lambda p: np.sort(np.asarray(features.upper_body_97(p))[:, 56:84], axis=-1)
  np.testing.assert_allclose(lengths(depth_features.mirror_pose(pose[:, :8])), lengths(pose),
                             atol=1e-3)
  np.testing.assert_allclose(depth_features.mirror_pose(depth_features.mirror_pose(pose)), pose)
  depth = cam_joints[0, :, :, 2]
  table = {
      'pose': pose, 'neck_depth': depth[:, body.Keypoint.NECK],
      'wrist_depth': depth[:, [body.Keypoint.LWRIST, body.Keypoint.RWRIST]]
  }
  left = de.training_examples(table, 'left', mirror=True)
  assert len(left['y']) == 10 and list(left['row']) == list(range(5)) + [-1] * 5
  np.testing.assert_allclose(left['y'][5:], depth[:, body.Keypoint.RWRIST])  # mirrored right arms
  np.testing.assert_allclose(left['x'][5:],
                             features.hand_54(pose, 'right') * features.MIRROR_SIGN_54, rtol=1e-4,
                             atol=1e-3)


# ------------------------------------------------------ train end to end --


@pytest.fixture(scope='module')
def trained(tmp_path_factory):
  """`gesture-jax train-depth` (tiny widths) on an FK world of 6 subjects."""
  root = tmp_path_factory.mktemp('depth')
  data = write_world(str(root / 'world'), frames=16)
  parser = argparse.ArgumentParser()
  depth_cli.add_parser(parser.add_subparsers())
  args = parser.parse_args(
      ['train-depth', '--config', EXPERIMENT + ':tiny', '--workdir',
       str(root / 'run')])
  summary = args.func(
      args,
      [f'--config.data.dir={data}', '--config.phases.all.epochs=2', '--config.train.batch_size=8'])
  return str(root / 'run'), data, summary


def test_training_beats_the_predict_the_mean_baseline(trained):
  run_dir, _, summary = trained
  assert summary['frames'] == {'train': 384, 'validation': 96, 'test': 96}
  assert summary['subjects']['test'] == ['5'] and '5' not in summary['subjects']['train']
  for name in ('neck', 'left', 'right'):
    r = summary[name]
    assert r['num_predicted'] == r['num_examples'] == 96
    # Depth is 1.5-5 m: the mean is ~35 % off; the 2D scale tells the depth.
    assert r['mean_relative_error'] < 0.35 * r['baseline_mean_relative_error'], (name, r)
  assert summary['box_iou']['median_with_true_depth'] == pytest.approx(1.0, abs=0.02)
  assert summary['box_iou']['median'] > 0.6
  assert set(summary['acceptance']) == {
      'neck_mean_relative_error', 'wrist_mean_relative_error', 'box_iou_median'
  }
  for name in ('neck', 'left', 'right'):
    for png in (f'depth_scatter_{name}.png', f'depth_error_hist_{name}.png'):
      assert os.path.getsize(os.path.join(run_dir, png)) > 1000
    assert os.path.exists(os.path.join(run_dir, name, 'best'))
  assert json.load(open(os.path.join(run_dir, 'summary.json')))['neck'] == summary['neck']
  text = depth_cli.format_summary(summary)
  assert 'neck_mean_relative_error' in text and 'hand box IoU' in text


def test_loader_is_one_jitted_function_equal_to_the_pieces(trained):
  run_dir, data, _ = trained
  predict = inference.load_depth_estimators(run_dir)
  assert hasattr(predict.jitted, 'lower')  # a jax.jit function
  pose = frame_tables.read_synthetic(data, 'test', filter_window=1)['pose'][:20]
  out = predict(pose)
  assert len(out) == 3 and all(o.shape == (20,) for o in out)
  for name, got in zip(('neck', 'left', 'right'), out):
    state, _ = ckpt_lib.restore_variables(os.path.join(run_dir, name, 'best'))
    with open(os.path.join(run_dir, name, 'scalers.json')) as f:
      sc = json.load(f)
    x = (features.upper_body_97(pose) if name == 'neck' else features.hand_54(pose, name))
    h = (np.asarray(x, np.float64) - sc['input']['mean']) / np.asarray(sc['input']['std'])
    p = state['params']
    for i in range(8):  # the 9-layer ReLU MLP in numpy
      h = np.maximum(h @ p[f'dense{i}']['kernel'] + p[f'dense{i}']['bias'], 0.0)
    z = (h @ p['output']['kernel'] + p['output']['bias'])[:, 0]
    expected = np.exp(z * sc['target']['std'] + sc['target']['mean'])  # log-depth target
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-4, err_msg=name)
  # UPPER_8 (x, y)-only input gives the same depths; NaN / missing anchors give NaN.
  for a, b in zip(predict(pose[:, :8, :2]), out):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5)
  bad = pose.copy()
  bad[0, 1] = np.nan  # neck
  bad[1, 4, :2] = 0.0  # right wrist undetected
  neck, left, right = (np.asarray(o) for o in predict(bad))
  assert np.isnan(neck[0]) and np.isnan(left[0]) and np.isnan(right[0])
  assert np.isfinite(neck[1]) and np.isfinite(left[1]) and np.isnan(right[1])
  assert np.all(np.isfinite(neck[2:]))
  with pytest.raises(ValueError, match=r'\[N, 25 \| 8, 2 \| 3\]'):
    predict(np.zeros((3, 21, 3), np.float32))
  with pytest.raises(FileNotFoundError, match='not a depth run'):
    inference.load_depth_estimators(data)


def test_confidence_thresholds_are_validated_before_any_work(tmp_path):
  from gesture_jax.configs import depth_estimators as configs
  config = configs.get_config('tiny')
  config.data.confidence.body_joints = {'RHand': 0.3}  # not a BODY_25 name
  with pytest.raises(config_lib.ConfigError, match="config.data.confidence.body_joints: unknown "
                     "joint 'RHand'"):
    de.validate(config, str(tmp_path / 'run'))
  config.data.confidence.body_joints = {}
  config.data.confidence.hand = 2.0
  with pytest.raises(config_lib.ConfigError, match=r'config.data.confidence.hand must be in'):
    de.validate(config, str(tmp_path / 'run'))
  assert not os.path.exists(tmp_path / 'run')  # nothing was started


def test_the_depth_estimators_compute_in_the_configured_dtype(tmp_path):
  """model.dtype: bfloat16 matmuls, float32 parameters; a bad value names the key."""
  config = config_lib.load_config(EXPERIMENT + ':tiny', ['--config.model.dtype=bfloat16'])
  model = de.build_model(config)
  x = jnp.ones((4, 12), jnp.float32)
  variables = model.init(jax.random.PRNGKey(0), x)
  assert {leaf.dtype for leaf in jax.tree.leaves(variables)} == {jnp.dtype(jnp.float32)}
  y16 = np.asarray(model.apply(variables, x)[0])
  f32 = de.build_model(config_lib.load_config(EXPERIMENT + ':tiny'))
  y32 = np.asarray(f32.apply(variables, x)[0])
  assert y16.dtype == y32.dtype == np.float32  # the output in float32, either way
  # ...computed in bfloat16: its values are bfloat16 numbers, near but not equal float32's.
  np.testing.assert_array_equal(y16, y16.astype(jnp.bfloat16).astype(np.float32))
  assert not np.array_equal(y16, y32)
  np.testing.assert_allclose(y16, y32, rtol=0.05, atol=0.02)
  bad = config_lib.load_config(EXPERIMENT + ':tiny', ['--config.model.dtype=float16'])
  with pytest.raises(config_lib.ConfigError, match='model.dtype'):
    de.validate(bad, str(tmp_path / 'run'))
