"""Tests for the synthetic static-hand generator and its hand model and renderer."""

import itertools
import json
import os
import re

import cv2
import numpy as np
import pytest

from gesture_jax.data import opensign_io
from gesture_jax.data.synthetic import canvas
from gesture_jax.data.synthetic import hand_model
from gesture_jax.data.synthetic import render_static
from gesture_jax.data.synthetic import static_hands as sh
from gesture_jax.data.synthetic import subjects as subjects_lib
from gesture_jax.pose import openpose
from gesture_jax.pose import skeleton

SEED = 3
SUBJECTS = 2
FRAMES = 2
ARMS = {'right': (skeleton.RELBOW, skeleton.RWRIST), 'left': (skeleton.LELBOW, skeleton.LWRIST)}


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
  out = tmp_path_factory.mktemp('synth') / 'a'
  summary = sh.generate_static_dataset(out, subjects=SUBJECTS, frames_per_class=FRAMES, seed=SEED,
                                       progress=False)
  return out, summary


def _files(root):
  return sorted(
      os.path.relpath(os.path.join(d, f), root) for d, _, names in os.walk(root) for f in names)


def _spec_box(pose, side, depth_mm, focal_px):
  """SPEC 3 box from keypoints, written out independently of the library.

  Returns (centre [2], side px, unit forearm direction [2]).
  """
  e, w = ARMS[side]
  elbow, wrist = pose[e, :2].astype(float), pose[w, :2].astype(float)
  centre = wrist + (wrist - elbow) / 3.0
  x, y = int(round(wrist[0])), int(round(wrist[1]))
  patch = depth_mm[max(y - 3, 0):y + 3, max(x - 3, 0):x + 3]
  valid = patch[np.isfinite(patch) & (patch >= 1)]
  side_px = focal_px * 0.25 / (valid.mean() / 1000.0)
  up = (wrist - elbow) / np.linalg.norm(wrist - elbow)
  return centre, side_px, up


def _inside_fraction(mask, centre, side_px, up):
  ys, xs = np.nonzero(mask)
  rel = np.stack([xs - centre[0], ys - centre[1]], 1)
  across = np.array([-up[1], up[0]])
  inside = (np.abs(rel @ up) <= side_px / 2) & (np.abs(rel @ across) <= side_px / 2)
  return inside.mean()


_ROOMS = {}


def _room(seed, subject_index):
  key = (seed, subject_index)
  if key not in _ROOMS:
    _ROOMS[key] = canvas.room_background(subjects_lib.static_subject(seed, subject_index), 240, 320)
  return _ROOMS[key]


def _render(seed, subject_index, class_index, frame_index, label=None):
  """One frame as the writer renders it, optionally with another label."""
  if label is None:
    return sh.render_dataset_frame(seed, subject_index, class_index, frame_index,
                                   room=_room(seed, subject_index))
  subject = subjects_lib.static_subject(seed, subject_index)
  rng = sh.frame_rng(seed, subject_index, class_index, frame_index)
  side = render_static.SIDES[int(rng.integers(0, 2))]
  return render_static.render_frame(rng, subject, label, side)


# --- Files and layout -------------------------------------------------------
def test_layout_and_names(dataset):
  out, summary = dataset
  assert summary['num_frames'] == SUBJECTS * len(sh.CLASSES) * FRAMES
  assert summary['subjects'] == ['subject_00', 'subject_01']
  camera = json.loads((out / 'camera.json').read_text())
  assert camera['width'] == 320 and camera['height'] == 240
  assert camera['focal_px'] == 336.0 and camera['cx'] == 160.0 and camera['cy'] == 120.0
  assert camera['depth_unit'] == 'mm'
  assert (out / 'classes.txt').read_text().split('\n')[:-1] == list(sh.CLASSES)
  assert sh.CLASSES == ('A', 'F', 'D', 'L', '7', '5', '2', 'W', 'Y', 'None')
  files = [f for f in _files(out) if f.endswith('.bin')]
  expected = [
      f'subject_{s:02d}/{label}/subject_{s:02d}_{label}_{i:012d}.bin' for s in range(SUBJECTS)
      for label in sh.CLASSES for i in range(FRAMES)
  ]
  assert sorted(files) == sorted(expected)
  for f in files:
    assert (out / f.replace('.bin', '_keypoints.json')).exists()
    video, index = openpose.parse_frame_filename(f.replace('.bin', '_keypoints.json'))
    assert re.fullmatch(r'subject_\d\d_(A|F|D|L|7|5|2|W|Y|None)', video)
  lines = [json.loads(r) for r in (out / 'ground_truth.jsonl').read_text().splitlines()]
  assert [r['bin'] for r in lines] == expected
  for r in lines:
    assert r['keypoints'] == r['bin'].replace('.bin', '_keypoints.json')
    assert r['subject'] == r['bin'].split('/')[0] and r['label'] == r['bin'].split('/')[1]
    assert sh.CLASSES[r['label_index']] == r['label'] and r['side'] in ('left', 'right')
    # hand_center_xy is wrist + (wrist - elbow) / 3 (ch. 3.2.2).
    w, e = np.array(r['wrist_xy']), np.array(r['elbow_xy'])
    np.testing.assert_allclose(r['hand_center_xy'], w + (w - e) / 3, atol=2e-3)
    np.testing.assert_allclose(r['hand_side_px'], 336.0 * 0.25 / r['hand_depth_m'], rtol=1e-4)
    np.testing.assert_allclose(r['hand_depth'], 1000 * r['hand_depth_m'], rtol=1e-5)
    assert 1.0 <= r['hand_depth_m'] <= 2.0
  # Both hands gesture.
  assert {r['side'] for r in lines} == {'left', 'right'}


def test_files_hold_the_rendered_frame(dataset):
  out, _ = dataset
  for s, c, f in [(0, 0, 0), (1, 9, 1), (0, 4, 1)]:
    frame = _render(SEED, s, c, f)
    stem = sh.frame_stem(f'subject_{s:02d}', sh.CLASSES[c], f)
    rgb, depth = opensign_io.read_bin(out / f'subject_{s:02d}' / sh.CLASSES[c] / f'{stem}.bin')
    np.testing.assert_array_equal(rgb, frame['rgb'])
    np.testing.assert_array_equal(depth, frame['depth'])
    pose, left, right = openpose.read_frame(out / f'subject_{s:02d}' / sh.CLASSES[c] /
                                            f'{stem}_keypoints.json')
    np.testing.assert_array_equal(pose, frame['pose'])
    np.testing.assert_array_equal(left, frame['hand_left'])
    np.testing.assert_array_equal(right, frame['hand_right'])


def test_same_seed_identical_bytes_other_seed_differs(dataset, tmp_path):
  out, _ = dataset
  again = tmp_path / 'b'
  sh.generate_static_dataset(again, subjects=SUBJECTS, frames_per_class=FRAMES, seed=SEED,
                             progress=False)
  assert _files(again) == _files(out)
  for f in _files(out):
    assert (again / f).read_bytes() == (out / f).read_bytes(), f
  other = tmp_path / 'c'
  sh.generate_static_dataset(other, subjects=1, frames_per_class=1, seed=SEED + 1, progress=False)
  name = 'subject_00/5/subject_00_5_000000000000.bin'
  assert (other / name).read_bytes() != (out / name).read_bytes()


def test_parallel_and_fewer_subjects_give_the_same_files(dataset, tmp_path):
  # Each (subject, class, frame) has its own RNG: neither worker count nor
  # the number of other subjects changes a frame.
  out, _ = dataset
  par = tmp_path / 'p'
  sh.generate_static_dataset(par, subjects=1, frames_per_class=FRAMES, seed=SEED, progress=False,
                             num_workers=2)
  for f in _files(par):
    if f.startswith('subject_00/'):
      assert (par / f).read_bytes() == (out / f).read_bytes(), f


# --- Geometry consistent with the keypoints ---------------------------------
def test_hand_inside_spec_box_from_json_and_depth(dataset):
  out, _ = dataset
  lines = [json.loads(r) for r in (out / 'ground_truth.jsonl').read_text().splitlines()]
  inside, offsets = [], []
  for r in lines:
    s = int(r['subject'][-2:])
    frame = _render(SEED, s, r['label_index'], r['frame_index'])
    pose, _, _ = openpose.read_frame(out / r['keypoints'])
    _, depth = opensign_io.read_bin(out / r['bin'])
    e, w = ARMS[r['side']]
    # The gesturing wrist is above its elbow (image y smaller), confidently seen.
    assert pose[w, 1] < pose[e, 1] and min(pose[w, 2], pose[e, 2]) >= 0.6
    centre, side_px, up = _spec_box(pose, r['side'], depth, 336.0)
    # Keypoint jitter (1-2 px) moves the box centre only a few pixels.
    assert np.linalg.norm(centre - np.array(r['hand_center_xy'])) < 8
    inside.append(_inside_fraction(frame['hand_mask'], centre, side_px, up))
    ys, xs = np.nonzero(frame['hand_mask'])
    offsets.append(np.hypot(xs.mean() - centre[0], ys.mean() - centre[1]) / side_px)
  inside, offsets = np.array(inside), np.array(offsets)
  assert np.median(inside) > 0.97
  assert np.mean(inside > 0.9) >= 0.9
  # The extension rule finds the hand: its centroid is near the box centre.
  assert offsets.max() < 0.3 and offsets.mean() < 0.15


def test_open_hand_centroid_at_one_third_extension():
  # For open hands the 1/3 rule hits the hand's centroid to a few pixels
  # (true keypoints, no jitter); fists sit nearer the wrist.
  for label in ('5', 'W'):
    along = []
    for f in range(4):
      frame = _render(11, f % 2, sh.CLASSES.index(label), f)
      m = frame['meta']
      w, e = np.array(m['wrist_xy']), np.array(m['elbow_xy'])
      up = (w - e) / np.linalg.norm(w - e)
      ys, xs = np.nonzero(frame['hand_mask'])
      along.append((np.array([xs.mean(), ys.mean()]) - m['hand_center_xy']) @ up)
    assert abs(np.mean(along)) < 3.0, (label, along)


def test_depth_hand_near_background_far():
  for c in (0, 5, 9):
    frame = _render(5, 0, c, 0)
    depth, labels, meta = frame['depth'], frame['labels'], frame['meta']
    valid = opensign_io.valid_depth_mask(depth)
    hand = frame['hand_mask'] & valid
    assert hand.sum() > 100
    np.testing.assert_allclose(np.median(depth[hand]), meta['hand_depth'], rtol=0.03)
    # Every hand pixel is within the thesis mask band (+-18 %) of the hand depth.
    assert np.all(np.abs(depth[hand] - meta['hand_depth']) <= 0.18 * meta['hand_depth'])
    wall = (labels == render_static.PART_BACKGROUND) & valid
    assert depth[wall].min() > 2450 and depth[wall].max() < 4100  # 2.5-4 m + noise
    # Kinect-like holes: present, but sparse.
    holes = ~valid
    assert 0 < holes.mean() < 0.05
    assert np.any(depth[holes] == 0) and np.any(np.isinf(depth[holes]))
    # The person is between the hand and the wall.
    body = (labels == render_static.PART_BODY) & valid
    assert meta['hand_depth'] < np.median(depth[body]) < depth[wall].min()


def test_keypoints_arms_and_hand_joints():
  necks = 0
  for c in range(len(sh.CLASSES)):
    frame = _render(2, 1, c, 0)
    side = frame['meta']['side']
    other = 'left' if side == 'right' else 'right'
    e, w = ARMS[other]
    pose = frame['pose']
    if pose[e, 2] > 0 and pose[w, 2] > 0:
      assert pose[w, 1] > pose[e, 1]
    present = pose[:, 2] > 0
    assert np.all((pose[present, 2] >= 0.6) & (pose[present, 2] <= 0.95))
    necks += pose[skeleton.NECK, 2] > 0
    # The gesturing hand's 21 keypoints are filled and lie on its pixels.
    hand = frame[f'hand_{side}']
    assert np.all(hand[:, 2] > 0)
    xy = np.round(hand[[0, 9], :2]).astype(int)
    dilated = cv2.dilate(frame['labels'], np.ones((7, 7), np.uint8))
    parts = [render_static.PART_HAND, render_static.PART_FOREARM]
    assert np.all(np.isin(dilated[xy[:, 1], xy[:, 0]], parts))
  assert necks >= 7  # the neck is usually in view and detected


# --- Hand shapes --------------------------------------------------------------
def test_classes_give_different_masks_in_the_same_scene():
  masks = {}
  for label in sh.CLASSES:
    frame = _render(7, 0, 0, 0, label=label)  # same RNG: same scene, other sign
    masks[label] = frame['hand_mask']
  again = _render(7, 0, 0, 0, label='W')['hand_mask']
  np.testing.assert_array_equal(again, masks['W'])
  for a, b in itertools.combinations(sh.CLASSES, 2):
    iou = (masks[a] & masks[b]).sum() / (masks[a] | masks[b]).sum()
    assert iou < 0.9, (a, b, iou)


def _template_mask(label, subject):
  surface = canvas.Canvas(np.zeros((160, 160, 3), np.uint8), np.zeros((160, 160), np.float32),
                          np.zeros((160, 160), np.uint8))
  template = hand_model.SIGN_POSES[label]
  pose = {'flex': template['flex'], 'spread': template['spread'], 'thumb': template['thumb']}
  hand_model.draw_hand(surface, hand_model.hand_geometry(pose, subject), np.array([80.0, 150.0]),
                       np.array([0.0, -1.0]), np.array([1.0, 0.0]), 600.0, 1.0,
                       np.array([200.0, 150.0, 120.0]), render_static.PART_HAND,
                       np.random.default_rng(0))
  return surface.labels == render_static.PART_HAND


@pytest.mark.parametrize('subject_index', [0, 1])
def test_look_alike_groups(subject_index):
  # The thesis chose look-alike signs on purpose (F, 7, W and A, L, Y, ch. 3.3):
  # within a group the shapes overlap more than across the groups.
  subject = subjects_lib.static_subject(0, subject_index)
  masks = {label: _template_mask(label, subject) for label in 'F7WALY'}

  def iou(a, b):
    return (masks[a] & masks[b]).sum() / (masks[a] | masks[b]).sum()

  within = [iou(a, b) for g in ('F7W', 'ALY') for a, b in itertools.combinations(g, 2)]
  across = [iou(a, b) for a in 'F7W' for b in 'ALY']
  assert min(within) > max(across)


def test_left_hand_is_mirror_of_right():
  subject = subjects_lib.static_subject(0, 0)
  pose = hand_model.sample_hand_pose(np.random.default_rng(0), 'L', subject)
  geometry = hand_model.hand_geometry(pose, subject)
  masks = []
  for thumb in (1.0, -1.0):
    surface = canvas.Canvas(np.zeros((160, 161, 3), np.uint8), np.zeros((160, 161), np.float32),
                            np.zeros((160, 161), np.uint8))
    hand_model.draw_hand(surface, geometry, np.array([80.0, 150.0]), np.array([0.0, -1.0]),
                         np.array([thumb, 0.0]), 600.0, 1.0, np.array([200.0, 150.0, 120.0]),
                         render_static.PART_HAND, np.random.default_rng(0))
    masks.append(surface.labels == render_static.PART_HAND)
  mirrored = masks[1][:, ::-1]
  assert (masks[0] & mirrored).sum() / (masks[0] | mirrored).sum() > 0.97
  # ... and not symmetric by itself (the L thumb points one way).
  assert (masks[0] & masks[1]).sum() / (masks[0] | masks[1]).sum() < 0.8


def test_none_poses_stay_away_from_signs():
  subject = subjects_lib.static_subject(0, 0)
  rng = np.random.default_rng(0)
  for _ in range(50):
    pose = hand_model.sample_hand_pose(rng, 'None', subject)
    curl = pose['flex'].sum(axis=1) / sum(hand_model.CURLED)
    distance = np.abs(curl[None] - hand_model.SIGN_CURL).max(axis=1)
    assert distance.min() >= hand_model.NONE_MIN_CURL_DISTANCE


def test_shapes_are_learnable_across_subjects():
  # A nearest-class-mean classifier on 24x24 upright hand-mask crops, trained
  # on 3 subjects and tested on 2 others, beats chance (0.1) by far: the
  # classes differ by hand shape, and the shape survives subject changes.
  features, labels, subjects = [], [], []
  for s in range(5):
    subject = subjects_lib.static_subject(0, s)
    room = canvas.room_background(subject, 240, 320)
    for c, label in enumerate(sh.CLASSES):
      for f in range(3):
        rng = sh.frame_rng(0, s, c, f)
        side = render_static.SIDES[int(rng.integers(0, 2))]
        frame = render_static.render_frame(rng, subject, label, side, room=room)
        centre, side_px, up = _spec_box(frame['pose'], side, frame['depth'], 336.0)
        angle = np.degrees(np.arctan2(up[0], -up[1]))
        m = cv2.getRotationMatrix2D((float(centre[0]), float(centre[1])), float(angle),
                                    24 / side_px)
        m[:, 2] += (12 - centre[0], 12 - centre[1])
        crop = cv2.warpAffine(frame['hand_mask'].astype(np.float32), m, (24, 24))
        features.append(crop[:, ::-1] if side == 'left' else crop)
        labels.append(c)
        subjects.append(s)
  x = np.array(features).reshape(len(features), -1)
  y, subjects = np.array(labels), np.array(subjects)
  train, test = subjects < 3, subjects >= 3
  means = np.stack([x[train & (y == k)].mean(0) for k in range(len(sh.CLASSES))])
  pred = np.argmin(((x[test][:, None] - means[None])**2).sum(-1), axis=1)
  assert (pred == y[test]).mean() > 0.35


def test_refuses_to_mix_with_existing_files(tmp_path):
  out = tmp_path / 'o'
  small = dict(width=160, height=120, focal_px=168.0, progress=False)
  sh.generate_static_dataset(out, subjects=2, frames_per_class=1, seed=0, **small)
  with pytest.raises(ValueError, match='not empty'):
    sh.generate_static_dataset(out, subjects=1, frames_per_class=1, seed=0, **small)
  # overwrite replaces the old set entirely: no stale subject survives.
  sh.generate_static_dataset(out, subjects=1, frames_per_class=1, seed=0, overwrite=True, **small)
  rgb, depth = opensign_io.read_bin(out / 'subject_00/A/subject_00_A_000000000000.bin')
  assert rgb.shape == (120, 160, 3) and depth.shape == (120, 160)
  assert sorted(
      os.listdir(out)) == ['camera.json', 'classes.txt', 'ground_truth.jsonl', 'subject_00']
  assert len((out / 'ground_truth.jsonl').read_text().splitlines()) == len(sh.CLASSES)
  (out / 'notes.txt').write_text('mine')
  with pytest.raises(ValueError, match='other files'):
    sh.generate_static_dataset(out, subjects=1, frames_per_class=1, progress=False, overwrite=True)
  assert (out / 'notes.txt').read_text() == 'mine'


def test_bad_arguments():
  subject = subjects_lib.static_subject(0, 0)
  with pytest.raises(ValueError, match='unknown label'):
    render_static.render_frame(np.random.default_rng(0), subject, 'Q', 'left')
  with pytest.raises(ValueError, match='side'):
    render_static.render_frame(np.random.default_rng(0), subject, 'A', 'middle')
  with pytest.raises(ValueError, match='frames_per_class'):
    sh.generate_static_dataset('/nonexistent', frames_per_class=0, progress=False)


@pytest.mark.parametrize('kwargs, message', [
    ({'width': 0}, 'width must be > 0'),
    ({'height': -1}, 'height must be > 0'),
    ({'focal_px': 0.0}, 'focal_px must be > 0'),
    ({'width': 40}, 'width 40 is too small for a hand'),
    ({'height': 150}, 'height 150 is too small for a hand'),
    ({'subjects': 0}, 'subjects must be an integer >= 1'),
    ({'frames_per_class': 0}, 'frames_per_class must be an integer >= 1'),
    ({'num_workers': 0}, 'num_workers must be an integer >= 1'),
    ({'seed': -1}, 'seed must be a non-negative integer'),
])
def test_bad_arguments_are_rejected_before_writing(tmp_path, kwargs, message):
  out = tmp_path / 'o'
  args = dict(subjects=1, frames_per_class=1, progress=False)
  args.update(kwargs)
  with pytest.raises(ValueError, match=message):
    sh.generate_static_dataset(out, **args)
  assert not out.exists()


def test_smallest_camera_that_fits_a_hand():
  # The bound of check_camera, worked out for focal_px = 168: the nearest hand
  # (1.0 m) has a box side 168 x 0.25 = 42 px (margin 0.55 x 42 = 23.1 px) and
  # its centre lies 4/3 x 0.21 x 1.45 x 168 = 68.2 px from the elbow, so the
  # image needs height >= 23.1 + 8 + 68.2 = 99.3 and width >= 23.1 + 8 +
  # sin(40 deg) x 68.2 = 74.9.
  render_static.check_camera(75, 100, 168.0)
  with pytest.raises(ValueError, match='height 99 is too small.*width >= 75 and height >= 100'):
    render_static.check_camera(75, 99, 168.0)
  with pytest.raises(ValueError, match='width 74 is too small'):
    render_static.check_camera(74, 100, 168.0)
  # At that size every frame places its hand.
  for s in range(2):
    for c in range(len(sh.CLASSES)):
      frame = sh.render_dataset_frame(1, s, c, 0, width=75, height=100, focal_px=168.0)
      assert frame['hand_mask'].any()


def test_overwrite_replaces_what_a_failed_run_left(tmp_path, monkeypatch):
  out = tmp_path / 'o'
  small = dict(width=160, height=120, focal_px=168.0, progress=False, subjects=1,
               frames_per_class=1, seed=4)
  write_bin = opensign_io.write_bin
  written = []

  def failing(path, rgb, depth):
    if len(written) == 3:
      raise OSError('disk full')
    written.append(path)
    write_bin(path, rgb, depth)

  monkeypatch.setattr(opensign_io, 'write_bin', failing)
  with pytest.raises(OSError, match='disk full'):
    sh.generate_static_dataset(out, **small)
  monkeypatch.setattr(opensign_io, 'write_bin', write_bin)
  # The debris: the frames written before the failure, and no metadata.
  left = _files(out)
  assert len([f for f in left if f.endswith('.bin')]) == 3 and 'camera.json' not in left
  with pytest.raises(ValueError, match='not empty'):
    sh.generate_static_dataset(out, **small)
  # The metadata of an older failed run blocks nothing either.
  (out / 'camera.json').write_text('{}')
  (out / 'classes.txt').write_text('A\n')
  sh.generate_static_dataset(out, overwrite=True, **small)
  fresh = tmp_path / 'fresh'
  sh.generate_static_dataset(fresh, **small)
  assert _files(out) == _files(fresh)
  for f in _files(fresh):
    assert (out / f).read_bytes() == (fresh / f).read_bytes(), f


def test_subject_params_vary_and_repeat():
  a, b = subjects_lib.static_subject(0, 0), subjects_lib.static_subject(0, 1)
  assert a == subjects_lib.static_subject(0, 0)
  assert a['skin_rgb'] != b['skin_rgb'] and a['hand_length_m'] != b['hand_length_m']
  lengths = [subjects_lib.static_subject(0, s)['hand_length_m'] for s in range(20)]
  assert 0.17 <= min(lengths) and max(lengths) <= 0.21
