"""Tests for the synthetic upper-body (IsoGD-style) gesture generator."""

import filecmp
import json
import os

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.data import isogd
from gesture_jax.data import splits
from gesture_jax.data.synthetic import body_pose
from gesture_jax.data.synthetic import motion
from gesture_jax.data.synthetic import subjects as subjects_lib
from gesture_jax.data.synthetic import upper_body as ub
from gesture_jax.kinematics import body
from gesture_jax.kinematics import fk
from gesture_jax.pose import openpose
from gesture_jax.pose import skeleton

SEED = 5
SUBJECTS = 5
CLASSES = ('wave', 'clap', 'swipe_left')  # one two-handed, one directional
FRAMES = (12, 16)  # short videos keep the suite fast
FOLDERS = ('train', 'valid', 'test')  # IsoGD's split folders


def _generate(out, seed=SEED, num_workers=1, **kw):
  args = dict(subjects=SUBJECTS, classes=CLASSES, videos_per_class=1, seed=seed,
              num_workers=num_workers, progress=False, frames=FRAMES)
  args.update(kw)
  return ub.generate_dynamic_dataset(out, **args)


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
  out = tmp_path_factory.mktemp('isogd') / 'a'
  return out, _generate(out)


def _files(root):
  return sorted(
      os.path.relpath(os.path.join(d, f), root) for d, _, names in os.walk(root) for f in names)


def _videos(root):
  """[(split, rel M path, rel K path, label 1-based, npz dict)] from the list files."""
  out = []
  for split in FOLDERS:
    with open(os.path.join(root, f'{split}_list.txt')) as f:
      for line in f.read().splitlines():
        m, k, label = line.split()
        gt = np.load(os.path.join(root, 'ground_truth', m[:-4] + '.npz'))
        out.append((split, m, k, int(label), gt))
  return out


def _subjects(root):
  with open(os.path.join(root, 'subjects.json')) as f:
    return {s['index']: s for s in json.load(f)['subjects']}


# ------------------------------------------------------------------ layout --


def test_layout_lists_and_labels(dataset):
  root, summary = dataset
  with open(os.path.join(root, 'classes.txt')) as f:
    classes = f.read().split()
  assert classes == list(CLASSES)
  videos = _videos(root)
  assert len(videos) == SUBJECTS * len(CLASSES) == summary['num_videos']
  for split in FOLDERS:
    names = [m for s, m, _, _, _ in videos if s == split]
    # IsoGD numbering: M_00001, M_00002, ... in folder 001.
    assert names == [f'{split}/001/M_{i:05d}.avi' for i in range(1, len(names) + 1)]
  for split, m, k, label, gt in videos:
    assert k == m.replace('/M_', '/K_')
    assert os.path.isfile(os.path.join(root, m)) and os.path.isfile(os.path.join(root, k))
    assert label == int(gt['label']) + 1  # 1-based like IsoGD
    assert str(gt['label_name']) == classes[label - 1]
  assert isogd.video_name(200) == ('001', 'M_00200', 'K_00200')
  assert isogd.video_name(201) == ('002', 'M_00201', 'K_00201')


def test_files_read_back_through_the_isogd_readers(dataset):
  root, summary = dataset
  assert tuple(summary['splits']) == tuple(summary['subjects']) == splits.SPLITS
  for split in splits.SPLITS:
    listing = isogd.read_list_file(isogd.list_path(root, split))
    assert not listing.skipped and len(listing.entries) == summary['splits'][split]
    for entry in listing.entries:
      assert entry.rgb.startswith(isogd.split_folder(split) + '/')
      gt = isogd.read_ground_truth(isogd.ground_truth_path(root, entry.rgb))
      assert int(gt['label']) + isogd.LABEL_BASE == entry.label
      assert int(gt['subject']) in summary['subjects'][split]
      assert os.path.isdir(isogd.openpose_dir(root, entry.rgb))


def test_split_by_subject(dataset):
  root, _ = dataset
  videos = _videos(root)
  subjects = {
      split: {int(gt['subject']) for s, _, _, _, gt in videos if s == split} for split in FOLDERS
  }
  assert [len(subjects[s]) for s in FOLDERS] == [3, 1, 1]  # 3:1:1
  assert not (subjects['train'] & subjects['valid'])
  assert not (subjects['train'] & subjects['test'])
  assert not (subjects['valid'] & subjects['test'])
  for split in FOLDERS:
    labels = {label for s, _, _, label, _ in videos if s == split}
    assert labels == set(range(1, len(CLASSES) + 1)), split
  for index, subject in _subjects(root).items():
    assert index in subjects[subject['split']]
    assert 1.5 <= subject['height_m'] <= 1.95
  split = ub.subject_split(0, 10)
  assert [len(split[s]) for s in splits.SPLITS] == [6, 2, 2]
  assert sorted(sum(split.values(), [])) == list(range(10))


def test_subject_heights_follow_the_stature_model():
  subjects = [subjects_lib.dynamic_subject(3, i) for i in range(2000)]
  heights = {
      sex: np.array([s['height_m'] for s in subjects if s['sex'] == sex])
      for sex in ('female', 'male')
  }
  assert abs(len(heights['female']) / 2000 - 0.5) < 0.05
  for sex, h in heights.items():
    mean, sd = subjects_lib.STATURE_M[sex]
    assert h.min() >= subjects_lib.HEIGHT_M[0] and h.max() <= subjects_lib.HEIGHT_M[1]
    # Truncation at 1.5 / 1.95 m is > 2 SD away: it barely moves the moments.
    assert abs(h.mean() - mean) < 0.01, sex
    assert abs(h.std() - sd) < 0.01, sex
  for s in subjects[:50]:
    assert s == subjects_lib.dynamic_subject(3, s['index'])  # a pure function of (seed, index)
    np.testing.assert_allclose(s['bones']['trunk'] / body.bone_lengths(s['height_m']).trunk, 1.0)


# ------------------------------------------------------------------ videos --


def test_videos_read_back_with_depth_of_the_body(dataset):
  root, _ = dataset
  near_neck = []
  for split, m, k, _, gt in _videos(root):
    frames = len(gt['angles'])
    assert FRAMES[0] <= frames <= FRAMES[1]
    for rel in (m, k):
      cap = cv2.VideoCapture(os.path.join(root, rel))
      assert cap.isOpened(), rel
      assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(motion.FPS)
      images = []
      while True:
        ok, image = cap.read()
        if not ok:
          break
        images.append(image)
      cap.release()
      assert len(images) == frames, rel
      assert images[0].shape == (motion.HEIGHT, motion.WIDTH, 3), rel
    # Depth video: the grey value at the (visible) neck decodes to the neck's
    # depth minus the neck's radius (the front surface), within the 25 mm
    # step and JPEG noise; the wall is farther than the body.
    for i, image in enumerate(images):
      x, y = np.round(gt['joints2d'][i, body.Keypoint.NECK]).astype(int)
      if not (1 <= x < motion.WIDTH - 1 and 1 <= y < motion.HEIGHT - 1):
        continue
      patch = image[y - 1:y + 2, x - 1:x + 2, 0]
      valid = patch[patch > 0]
      if len(valid) >= 5:
        near_neck.append(float(isogd.decode_depth(np.median(valid))) - gt['neck_depth'][i])
    corner = image[:6, :6, 0]
    assert float(isogd.decode_depth(np.median(corner))) > gt['neck_depth'].max() + 0.5
  near_neck = np.array(near_neck)
  assert len(near_neck) > 50
  assert np.median(np.abs(near_neck + 0.04)) < 0.05
  assert np.mean(np.abs(near_neck) < 0.2) > 0.9


def test_depth_encoding_hand_computed():
  # 0.5 m -> 255, 1.0 m -> 255 - 20 = 235 (25 mm steps), 6.85 m -> 1, none -> 0.
  grey = isogd.encode_depth([0.5, 1.0, 6.85, 9.0, 0.0, np.nan, np.inf, 0.2])
  np.testing.assert_array_equal(grey, [255, 235, 1, 1, 0, 0, 0, 255])
  np.testing.assert_allclose(isogd.decode_depth([255, 235, 1]), [0.5, 1.0, 6.85], atol=1e-6)
  assert np.isnan(isogd.decode_depth(0))


# ---------------------------------------------------------------- openpose --


def _runs(mask):
  """Longest run of True along axis 0, per column."""
  best = np.zeros(mask.shape[1:], int)
  run = np.zeros(mask.shape[1:], int)
  for row in mask:
    run = np.where(row, run + 1, 0)
    best = np.maximum(best, run)
  return best


def test_openpose_json_matches_ground_truth(dataset):
  root, _ = dataset
  present_all, dropped_inside = [], []
  for split, m, _, _, gt in _videos(root):
    folder = os.path.join(root, 'openpose', m[:-4])
    seq = openpose.read_sequence(folder)
    frames = len(gt['angles'])
    assert seq.video == os.path.basename(m)[:-4]
    np.testing.assert_array_equal(seq.frame_index, np.arange(frames))
    sigma = float(gt['keypoint_jitter_px'])
    assert 1.0 <= sigma <= 3.0
    pose = seq.pose[:, list(body.BODY25_INDEX)]
    present = pose[..., 2] > 0
    # Jitter sigma * (1 .. 1.5 for fast joints): 6.5 sigma is a bound a wrong
    # mapping of joints to BODY_25 slots breaks immediately.
    err = np.abs(pose[..., :2] - gt['joints2d'])
    assert np.all(err[present] < 6.5 * 1.5 * sigma + 0.01), m
    rms = np.sqrt(np.mean(err[present]**2))
    assert 0.7 * sigma < rms < 1.6 * sigma
    # Dropped joints are exactly (0, 0, 0); confidences are in [0.3, 0.95].
    assert np.all(pose[~present] == 0)
    assert np.all((pose[..., 2][present] >= 0.3) & (pose[..., 2][present] <= 0.95))
    # Drops of joints inside the image come in short bursts (<= 6 frames).
    xy = gt['joints2d']
    inside = ((xy[..., 0] >= 3 * sigma) & (xy[..., 0] <= motion.WIDTH - 1 - 3 * sigma) &
              (xy[..., 1] >= 3 * sigma) & (xy[..., 1] <= motion.HEIGHT - 1 - 3 * sigma))
    assert np.all(_runs(inside & ~present)[inside.all(axis=0)] <= 6)
    present_all.append(present[inside])
    dropped_inside.append(~present[inside])
    # MidHip sits between the hips; the feet are never detected.
    both = (seq.pose[:, skeleton.RHIP, 2] > 0) & (seq.pose[:, skeleton.LHIP, 2] > 0)
    mid = 0.5 * (gt['joints2d'][:, body.Keypoint.RHIP] + gt['joints2d'][:, body.Keypoint.LHIP])
    ok = both & (seq.pose[:, skeleton.MIDHIP, 2] > 0)
    assert np.all(np.abs(seq.pose[ok, skeleton.MIDHIP, :2] - mid[ok]) < 6.5 * sigma)
    assert np.all(seq.pose[:, skeleton.LBIGTOE:] == 0)
    # Hands: 21 points near the true hand joints (jitter 0.6 sigma).
    for s_i, hand in enumerate((seq.hand_left, seq.hand_right)):
      seen = hand[..., 2] > 0
      herr = np.abs(hand[..., :2] - gt['hand_joints2d'][:, s_i])[seen]
      assert np.all(herr < 6.5 * 0.6 * sigma + 0.01)
      assert np.all(hand[~seen] == 0)
  present_all = np.concatenate(present_all)
  assert 0.75 < present_all.mean() < 0.995  # mostly detected, some drops
  assert np.concatenate(dropped_inside).sum() > 0


# ------------------------------------------------------------ ground truth --


def test_ground_truth_consistent_with_the_body_model(dataset):
  root, _ = dataset
  subjects = _subjects(root)
  body_frame = []
  for split, m, _, _, gt in _videos(root):
    frames = len(gt['angles'])
    shapes = {
        'joints3d': (frames, 14, 3), 'joints2d': (frames, 14, 2), 'neck_depth': (frames,),
        'wrist_depth': (frames, 2), 'hand_boxes': (frames, 2, 4), 'angles': (frames, 19)
    }
    for key, shape in shapes.items():
      assert gt[key].shape == shape and gt[key].dtype == np.float32, key
    j3 = gt['joints3d']
    np.testing.assert_array_equal(gt['neck_depth'], j3[:, body.Keypoint.NECK, 2])
    np.testing.assert_array_equal(gt['wrist_depth'],
                                  j3[:, [body.Keypoint.LWRIST, body.Keypoint.RWRIST], 2])
    # Joint limits of Table 5.1.
    assert np.all(gt['angles'] >= body.JOINT_LIMITS[:, 0])
    assert np.all(gt['angles'] <= body.JOINT_LIMITS[:, 1])
    subject = subjects[int(gt['subject'])]
    R, t = gt['camera_R'], gt['camera_t']
    body_frame.append((gt['angles'], subject['bones'], R, t, j3))
    # The camera faces the subject from 1.5-5 m in front of the hip centre.
    centre = -R.T @ t
    assert 1.5 <= centre[0] <= 5.0
    # joints2d: pinhole projection, f x / z + c (principal point at the centre).
    f = float(gt['focal_px'])
    assert f == motion.FOCAL_PX and gt['camera_K'][0, 0] == f
    u = f * j3[..., 0] / j3[..., 2] + (motion.WIDTH - 1) / 2
    v = f * j3[..., 1] / j3[..., 2] + (motion.HEIGHT - 1) / 2
    np.testing.assert_allclose(gt['joints2d'], np.stack([u, v], -1), atol=1e-3)
    # Hand boxes: centre = mean of the true hand joints, side = f 0.25 / z,
    # angle = forearm direction in the image.
    boxes = gt['hand_boxes']
    np.testing.assert_allclose(boxes[..., :2], gt['hand_joints2d'].mean(axis=2), atol=1e-4)
    np.testing.assert_allclose(boxes[..., 2], f * 0.25 / gt['wrist_depth'], rtol=1e-5)
    fore = (gt['joints2d'][:, [body.Keypoint.LWRIST, body.Keypoint.RWRIST]] -
            gt['joints2d'][:, [body.Keypoint.LELBOW, body.Keypoint.RELBOW]])
    np.testing.assert_allclose(boxes[..., 3], np.arctan2(fore[..., 1], fore[..., 0]), atol=1e-5)
    # The hand is drawn at its wrist, about a hand length long.
    hand_len = np.linalg.norm(gt['hand_joints2d'][:, :, 12] - gt['hand_joints2d'][:, :, 0], axis=-1)
    expected = f * subject['hand_length_m'] / gt['wrist_depth']
    assert np.all((hand_len > 0.4 * expected) & (hand_len < 1.2 * expected))
    assert str(gt['handedness']) in ('left', 'right')
    assert float(gt['fps']) == motion.FPS
  # joints3d = R fk(angles, subject bones) + t, recomputed independently (one
  # batched fk call: bone lengths per frame).
  angles = np.concatenate([a for a, _, _, _, _ in body_frame])
  bones = body.Bones(
      *(np.concatenate([np.full(len(a), b[name], np.float32)
                        for a, b, _, _, _ in body_frame])
        for name in body.Bones._fields))
  joints = np.asarray(fk.forward_kinematics(jnp.asarray(angles), bones))
  start = 0
  for a, _, R, t, j3 in body_frame:
    np.testing.assert_allclose(joints[start:start + len(a)] @ R.T + t, j3, atol=1e-5)
    start += len(a)


def test_hand_shapes_follow_the_class(dataset):
  root, _ = dataset
  with open(os.path.join(root, 'info.json')) as f:
    info = json.load(f)
  for split, m, _, _, gt in _videos(root):
    name = str(gt['label_name'])
    active = gt['envelope'] >= 0.6
    assert active.any(), m
    gesturing = [0, 1] if name in info['two_handed'] else [('left',
                                                            'right').index(str(gt['handedness']))]
    for s_i in (0, 1):
      shapes = gt['hand_shape'][:, s_i]
      if s_i in gesturing:
        assert np.all(shapes[active] == info['hand_shapes'][name]), (m, s_i)
        assert np.all(shapes[~active] == 'None')
      else:
        assert np.all(shapes == 'None')


# ------------------------------------------------------------- determinism --


def test_same_seed_same_bytes_any_workers_different_seed_differs(dataset, tmp_path):
  root, _ = dataset
  again = tmp_path / 'again'
  _generate(again, num_workers=2)
  files = _files(root)
  assert files == _files(again)
  assert any(f.endswith('.json') and 'openpose' in f for f in files)
  match, mismatch, errors = filecmp.cmpfiles(root, again, files, shallow=False)
  assert not mismatch and not errors
  other = tmp_path / 'other'
  _generate(other, seed=SEED + 1, classes=CLASSES[:1])
  gt = 'ground_truth/train/001/M_00001.npz'
  assert not filecmp.cmp(root / gt, other / gt, shallow=False)
  a, b = np.load(root / gt), np.load(other / gt)
  assert a['angles'].shape != b['angles'].shape or not np.array_equal(a['angles'], b['angles'])


def test_overwrite_replaces_only_own_files(tmp_path):
  out = tmp_path / 'set'
  _generate(out, classes=('push',), frames=(3, 4))
  with pytest.raises(ValueError, match='not empty'):
    _generate(out, classes=('push',), frames=(3, 4))
  _generate(out, seed=SEED + 2, classes=('push', 'pull'), frames=(3, 4), overwrite=True)
  with open(out / 'classes.txt') as f:
    assert f.read().split() == ['push', 'pull']
  (out / 'notes.txt').write_text('mine')
  with pytest.raises(ValueError, match='other files'):
    _generate(out, overwrite=True, frames=(3, 4))
  assert (out / 'notes.txt').read_text() == 'mine'


@pytest.mark.parametrize('kwargs, message', [
    ({'subjects': 4}, 'subjects must be >= 5'),
    ({'classes': 99}, f'between 1 and {len(motion.GESTURES)}'),
    ({'classes': 0}, 'between 1 and'),
    ({'classes': ('wave', 'jump')}, "unknown gesture classes \\['jump'\\]"),
    ({'classes': ('wave', 'wave')}, 'duplicates'),
    ({'videos_per_class': 0}, 'videos_per_class must be >= 1'),
    ({'seed': -1}, 'seed must be non-negative'),
    ({'frames': (10, 5)}, 'frames must be'),
    ({'distance_m': (0.0, 2.0)}, 'distance_m'),
])
def test_bad_arguments_give_clear_errors(tmp_path, kwargs, message):
  with pytest.raises(ValueError, match=message):
    _generate(tmp_path / 'x', **kwargs)
  assert not (tmp_path / 'x').exists()


# ------------------------------------------------------------------ motion --


def test_mirror_angles_mirrors_the_skeleton():
  rng = np.random.default_rng(0)
  lo, hi = body.JOINT_LIMITS[:, 0], body.JOINT_LIMITS[:, 1]
  angles = rng.uniform(lo, hi, (16, 19)).astype(np.float32)
  angles[:, [body.LHIP_Y, body.RHIP_Y]] = rng.uniform(0, 1.5, (16, 2))  # asymmetric limits
  np.testing.assert_array_equal(body_pose.mirror_angles(body_pose.mirror_angles(angles)), angles)
  joints = np.asarray(fk.forward_kinematics(jnp.asarray(angles)))
  mirrored = np.asarray(fk.forward_kinematics(jnp.asarray(body_pose.mirror_angles(angles))))
  expected = joints[:, list(body_pose.MIRROR_KEYPOINTS)] * np.array([1.0, -1.0, 1.0])
  np.testing.assert_allclose(mirrored, expected, atol=1e-5)


def test_left_handed_video_is_the_mirror_of_the_right_handed_one():
  subject = subjects_lib.dynamic_subject(0, 2)
  right = motion.sample_motion(0, subject, 'wave', 0, handedness='right')
  left = motion.sample_motion(0, subject, 'wave', 0, handedness='left')
  np.testing.assert_allclose(left['angles'], body_pose.mirror_angles(right['angles']), atol=1e-6)
  # The right hand waves: its wrist goes above the shoulder, the left stays low.
  j = right['joints_body']
  assert j[:, body.Keypoint.RWRIST, 2].max() > j[:, body.Keypoint.RSHOULDER, 2].max()
  assert j[:, body.Keypoint.LWRIST, 2].max() < j[:, body.Keypoint.LSHOULDER, 2].min()
  # Directional classes keep their direction: the hand moves towards the
  # subject's left (+y) in both versions.
  for hand in ('right', 'left'):
    swipe = motion.sample_motion(0, subject, 'swipe_left', 0, handedness=hand)
    k = body.Keypoint.RWRIST if hand == 'right' else body.Keypoint.LWRIST
    wrist = swipe['joints_body'][:, k, 1]
    start = np.argmax(swipe['envelope'] >= 0.999)
    fast = np.argmax(np.abs(np.diff(wrist[start:])))
    assert np.diff(wrist[start:])[fast] > 0, hand


def test_arm_ik_reaches_its_targets():
  bones = body.bone_lengths(1.8)
  rng = np.random.default_rng(1)
  reached = 0
  kp = body.Keypoint
  for side, (sh, el, wr) in ((1.0, (kp.LSHOULDER, kp.LELBOW, kp.LWRIST)),
                             (-1.0, (kp.RSHOULDER, kp.RELBOW, kp.RWRIST))):
    targets = rng.normal(size=(200, 3))
    targets /= np.linalg.norm(targets, axis=1, keepdims=True)
    targets *= rng.uniform(0.75, 0.98, (200, 1)) * (bones.upper_arm + bones.forearm)
    upper, fore = body_pose.two_bone_ik(targets, rng.normal(size=(200, 3)), bones.upper_arm,
                                        bones.forearm)
    np.testing.assert_allclose(np.linalg.norm(upper, axis=1), 1, atol=1e-9)
    np.testing.assert_allclose(upper * bones.upper_arm + fore * bones.forearm, targets, atol=1e-9)
    # Each frame solved on its own (previous=None): no continuity help.
    a = np.stack([body_pose.arm_angles(u[None], f[None], side)[0] for u, f in zip(upper, fore)])
    limits = body.JOINT_LIMITS[list(body_pose.ARM_ANGLES[side])]
    assert np.all((a >= limits[:, 0]) & (a <= limits[:, 1]))
    # Clipped at a limit: that target is out of reach; the others are exact.
    free = ~np.any(np.isclose(a, limits[:, 0]) | np.isclose(a, limits[:, 1]), axis=1)
    m = np.zeros((len(a), 19), np.float32)
    m[:, list(body_pose.ARM_ANGLES[side])] = a
    j = np.asarray(fk.forward_kinematics(jnp.asarray(m[free]), bones))
    np.testing.assert_allclose(j[:, el] - j[:, sh], upper[free] * bones.upper_arm, atol=1e-5)
    np.testing.assert_allclose(j[:, wr] - j[:, sh], targets[free], atol=1e-5)
    reached += free.sum()
  assert reached > 50


def test_classes_are_distinguishable_on_held_out_subjects():
  """Nearest class centroid of the (handedness-normalized) wrist paths."""
  names = motion.CLASS_NAMES[:12]
  split = ub.subject_split(0, 12)

  def features(m):
    j = m['joints2d']
    kp = body.Keypoint
    width = np.linalg.norm(j[:, kp.RSHOULDER] - j[:, kp.LSHOULDER], axis=-1).mean()
    wrists = (j[:, [kp.RWRIST, kp.LWRIST]] - j[:, kp.NECK][:, None]) / width
    if m['handedness'] == 'left':
      wrists = wrists[:, ::-1] * np.array([-1.0, 1.0])  # gesturing hand first
    steps = np.linspace(0, len(j) - 1, 16)
    return np.stack([
        np.interp(steps, np.arange(len(j)), wrists[:, h, c]) for h in range(2) for c in range(2)
    ]).ravel()

  data = {
      s: [
          features(motion.sample_motion(0, subjects_lib.dynamic_subject(0, s), name, 0))
          for name in names
      ] for s in range(12)
  }
  train = np.array([data[s] for s in split['train']])  # [S, C, F]
  centroids = train.mean(axis=0)
  held_out = split['validation'] + split['test']
  test = np.array([data[s] for s in held_out]).reshape(-1, train.shape[-1])
  labels = np.tile(np.arange(len(names)), len(held_out))
  predicted = np.argmin(((test[:, None] - centroids[None])**2).sum(-1), axis=1)
  accuracy = np.mean(predicted == labels)
  assert accuracy > 3.5 / len(names), accuracy  # chance is 1 / 12
