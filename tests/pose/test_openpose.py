"""Tests for OpenPose JSON reading/writing on hand-written real-format files."""

import json

import numpy as np
import pytest

from gesture_jax.pose import openpose
from gesture_jax.pose import skeleton


def _person(pose_flat, left=(), right=()):
  return {
      'person_id': [-1], 'pose_keypoints_2d': list(pose_flat), 'face_keypoints_2d': [],
      'hand_left_keypoints_2d': list(left), 'hand_right_keypoints_2d': list(right),
      'pose_keypoints_3d': [], 'face_keypoints_3d': [], 'hand_left_keypoints_3d': [],
      'hand_right_keypoints_3d': []
  }


def _write(path, people, version=1.3):
  path.write_text(json.dumps({'version': version, 'people': people}))
  return path


def test_skeleton_constants():
  assert skeleton.BODY_25[skeleton.RELBOW] == 'RElbow' and skeleton.RELBOW == 3
  assert skeleton.BODY_25[skeleton.RWRIST] == 'RWrist' and skeleton.RWRIST == 4
  assert skeleton.BODY_25[skeleton.LELBOW] == 'LElbow' and skeleton.LELBOW == 6
  assert skeleton.BODY_25[skeleton.LWRIST] == 'LWrist' and skeleton.LWRIST == 7
  assert skeleton.BODY_25[skeleton.MIDHIP] == 'MidHip' and skeleton.MIDHIP == 8
  assert len(skeleton.BODY_25) == 25 and len(skeleton.COCO_18) == 18
  # COCO RHip (8) is BODY_25 RHip (9); COCO LEar (17) is BODY_25 LEar (18).
  assert skeleton.COCO18_TO_BODY25[8] == 9 and skeleton.COCO18_TO_BODY25[17] == 18


def test_round_trip(tmp_path):
  rng = np.random.default_rng(0)
  pose = np.concatenate([rng.uniform(0, 640, (25, 2)), rng.uniform(0, 1, (25, 1))], 1)
  pose[5] = 0.0  # an undetected joint
  left = np.concatenate([rng.uniform(0, 640, (21, 2)), rng.uniform(0, 1, (21, 1))], 1)
  path = tmp_path / openpose.frame_filename('clip', 3)
  openpose.write_frame(path, pose, hand_left=left)
  data = json.loads(path.read_text())
  assert data['version'] == 1.3
  person = data['people'][0]
  assert person['person_id'] == [-1] and len(person['pose_keypoints_2d']) == 75
  assert len(person['hand_left_keypoints_2d']) == 63
  assert person['hand_right_keypoints_2d'] == [] and person['face_keypoints_2d'] == []
  p, hl, hr = openpose.read_frame(path, thresholds=None)  # every point, however weak
  assert p.dtype == np.float32 and p.shape == (25, 3)
  np.testing.assert_array_equal(p, pose.astype(np.float32))  # exact float32 round trip
  np.testing.assert_array_equal(hl, left.astype(np.float32))
  np.testing.assert_array_equal(hr, np.zeros((21, 3)))


def test_body25_one_person_hand_written(tmp_path):
  flat = [0.0] * 75
  flat[3 * skeleton.RWRIST:3 * skeleton.RWRIST + 3] = [312.5, 201.25, 0.875]
  flat[3 * skeleton.NECK:3 * skeleton.NECK + 3] = [300, 100, 0.9]
  right = [float(i) for i in range(63)]
  path = _write(tmp_path / 'a_000000000000_keypoints.json', [_person(flat, right=right)])
  pose, left, hand_right = openpose.read_frame(path)
  np.testing.assert_allclose(pose[skeleton.RWRIST], [312.5, 201.25, 0.875])
  np.testing.assert_allclose(pose[skeleton.NECK], [300, 100, 0.9])
  assert np.count_nonzero(pose) == 6
  np.testing.assert_array_equal(left, 0)
  np.testing.assert_array_equal(hand_right[20], [60, 61, 62])


def test_coco18_converted_to_body25(tmp_path):
  coco = np.zeros((18, 3))
  coco[0] = (10, 11, 0.5)  # Nose
  coco[4] = (40, 41, 0.6)  # RWrist
  coco[8] = (100, 200, 0.8)  # RHip
  coco[11] = (140, 210, 0.6)  # LHip
  coco[17] = (70, 71, 0.7)  # LEar
  path = _write(tmp_path / 'c_000000000000_keypoints.json', [_person(coco.reshape(-1))])
  pose, _, _ = openpose.read_frame(path)
  expected = np.zeros((25, 3))
  expected[0] = (10, 11, 0.5)
  expected[4] = (40, 41, 0.6)
  expected[9] = (100, 200, 0.8)  # RHip: COCO 8 -> BODY_25 9
  expected[12] = (140, 210, 0.6)  # LHip: COCO 11 -> BODY_25 12
  expected[18] = (70, 71, 0.7)  # LEar: COCO 17 -> BODY_25 18
  expected[8] = (120, 205, 0.6)  # MidHip: mean of the hips, min confidence
  np.testing.assert_allclose(pose, expected, rtol=0, atol=1e-5)


def test_coco18_midhip_missing_when_one_hip_missing():
  coco = np.zeros((18, 3))
  coco[8] = (100, 200, 0.8)
  body = skeleton.coco18_to_body25(coco)
  np.testing.assert_array_equal(body[skeleton.MIDHIP], 0)
  np.testing.assert_array_equal(body[skeleton.RHIP], (100, 200, 0.8))


def test_coco18_to_body25_batched_matches_single():
  rng = np.random.default_rng(0)
  batch = rng.uniform(0.1, 1, (4, 3, 18, 3))
  out = skeleton.coco18_to_body25(batch)
  assert out.shape == (4, 3, 25, 3)
  np.testing.assert_array_equal(out[2, 1], skeleton.coco18_to_body25(batch[2, 1]))


def test_no_person_gives_zeros(tmp_path):
  path = _write(tmp_path / 'n_000000000000_keypoints.json', [])
  pose, left, right = openpose.read_frame(path)
  assert pose.shape == (25, 3) and left.shape == (21, 3) and right.shape == (21, 3)
  assert not pose.any() and not left.any() and not right.any()


def test_all_zero_frame_is_written_without_people(tmp_path):
  path = tmp_path / 'z_000000000000_keypoints.json'
  openpose.write_frame(path, np.zeros((25, 3)))
  assert json.loads(path.read_text())['people'] == []


def test_two_people_pick_highest_summed_confidence(tmp_path):
  weak = np.zeros((25, 3))
  weak[:, 2] = 0.3  # sum 7.5, but many joints
  weak[:, :2] = 5.0
  strong = np.zeros((25, 3))
  strong[:10, 2] = 0.9  # sum 9.0
  strong[:10, :2] = 50.0
  strong_right = np.full((21, 3), 7.0)
  people = [_person(weak.reshape(-1)), _person(strong.reshape(-1), right=strong_right.reshape(-1))]
  path = _write(tmp_path / 't_000000000000_keypoints.json', people)
  pose, left, right = openpose.read_frame(path)
  np.testing.assert_allclose(pose, strong)
  np.testing.assert_allclose(right, strong_right)  # that person's hands
  assert not left.any()


def test_old_key_names_are_read(tmp_path):
  flat = np.arange(75, dtype=float)
  path = tmp_path / 'o_000000000000_keypoints.json'
  path.write_text(json.dumps({'version': 1.0, 'people': [{'pose_keypoints': flat.tolist()}]}))
  pose, _, _ = openpose.read_frame(path)
  np.testing.assert_array_equal(pose.reshape(-1), flat)


@pytest.mark.parametrize('text, problem', [
    ('{"version":1.3,"people":[{"pose_keypoints_2d":[1,2', 'malformed JSON'),
    ('[1, 2, 3]', 'people'),
    ('{"version":1.3}', 'people'),
    ('{"people":[{"pose_keypoints_2d":[1,2,3,4]}]}', '4 values'),
    ('{"people":[{"pose_keypoints_2d":[], "hand_left_keypoints_2d":[1,2,3]}]}', '3 values'),
    ('{"people":[{"pose_keypoints_2d":["a","b","c"]}]}', 'non-numeric'),
    ('{"people":[3]}', 'not an object'),
])
def test_bad_files_raise_naming_the_file(tmp_path, text, problem):
  path = tmp_path / 'bad_000000000007_keypoints.json'
  path.write_text(text)
  with pytest.raises(ValueError) as info:
    openpose.read_frame(path)
  assert str(path) in str(info.value)
  assert problem in str(info.value)


def test_write_rejects_wrong_shapes(tmp_path):
  with pytest.raises(ValueError, match='w.json.*pose_keypoints_2d'):
    openpose.write_frame(tmp_path / 'w.json', np.zeros((18, 3)))
  with pytest.raises(ValueError, match='w.json.*non-finite'):
    openpose.write_frame(tmp_path / 'w.json', np.full((25, 3), np.nan))


def test_frame_filename():
  assert openpose.frame_filename('M_00001', 42) == 'M_00001_000000000042_keypoints.json'
  assert openpose.parse_frame_filename('a_b_000000000042_keypoints.json') == ('a_b', 42)
  # Webcam output has no video prefix; --image_dir output is named after the image.
  assert openpose.parse_frame_filename('000000000042_keypoints.json') == ('', 42)
  assert openpose.parse_frame_filename('COCO_val2014_000000000192_keypoints.json') == (
      'COCO_val2014', 192)
  assert openpose.parse_frame_filename('img7_keypoints.json') == ('img', 7)
  assert openpose.parse_frame_filename('frontal_keypoints.json') == ('frontal', None)
  assert openpose.parse_frame_filename('a_42.json') is None
  with pytest.raises(ValueError):
    openpose.frame_filename('x', -1)


def test_read_sequence_sorts_by_frame_number(tmp_path):
  # Written out of order; 2 must come before 10 (a string sort of unpadded
  # numbers would not do that) and the gap at 5 stays visible.
  for index in (10, 2, 0, 5):
    pose = np.zeros((25, 3))
    for joint, dx in ((skeleton.NECK, 0), (skeleton.RSHOULDER, -20), (skeleton.LSHOULDER, 20)):
      pose[joint] = (100 + index + dx, 2 * index + 1, 0.5)
    openpose.write_frame(tmp_path / openpose.frame_filename('vid', index), pose)
  (tmp_path / 'notes.txt').write_text('ignored')
  seq = openpose.read_sequence(tmp_path)
  np.testing.assert_array_equal(seq.frame_index, [0, 2, 5, 10])
  assert seq.pose.shape == (4, 25, 3) and seq.hand_left.shape == (4, 21, 3)
  np.testing.assert_array_equal(seq.pose[:, skeleton.NECK, 0], [100, 102, 105, 110])
  assert seq.video == 'vid' and seq.bad_files == ()


def test_read_sequence_several_videos_and_errors(tmp_path):
  openpose.write_frame(tmp_path / openpose.frame_filename('a', 0), np.ones((25, 3)))
  openpose.write_frame(tmp_path / openpose.frame_filename('b', 0), np.ones((25, 3)))
  with pytest.raises(ValueError, match='several videos'):
    openpose.read_sequence(tmp_path)
  assert openpose.read_sequence(tmp_path, video='b').pose.shape == (1, 25, 3)
  bad = tmp_path / openpose.frame_filename('b', 1)
  bad.write_text('{not json')
  with pytest.raises(ValueError, match=str(bad)):
    openpose.read_sequence(tmp_path, video='b')
  seq = openpose.read_sequence(tmp_path, video='b', strict=False)
  assert seq.bad_files == (str(bad),)
  assert seq.pose[0].any() and not seq.pose[1].any()
  with pytest.raises(ValueError, match='no OpenPose files'):
    openpose.read_sequence(tmp_path, video='c')


def test_coco18_to_body25_under_jit():
  import jax
  import jax.numpy as jnp
  coco = np.random.default_rng(1).uniform(0.1, 1.0, (2, 18, 3)).astype(np.float32)
  coco[1, 11, 2] = 0.0  # LHip missing in the second frame: no MidHip there
  out = jax.jit(skeleton.coco18_to_body25)(jnp.asarray(coco))
  np.testing.assert_allclose(np.asarray(out), skeleton.coco18_to_body25(coco), rtol=1e-6)
  assert float(out[1, skeleton.MIDHIP, 2]) == 0.0 and float(out[0, skeleton.MIDHIP, 2]) > 0


def _neck_pose(x):
  # Neck and shoulders: the 3 points a detection needs to be tracked.
  pose = np.zeros((25, 3))
  pose[skeleton.NECK] = (x, 10.0, 0.9)
  pose[skeleton.RSHOULDER] = (x - 20.0, 10.0, 0.9)
  pose[skeleton.LSHOULDER] = (x + 20.0, 10.0, 0.9)
  return pose


@pytest.mark.parametrize(
    'names, order',
    [
        # Webcam output: 12 digits, no prefix.
        (['000000000002', '000000000000', '000000000010'], [0, 2, 10]),
        # --image_dir output with numbered images: by number, not by string.
        (['img10', 'img2', 'img1'], [1, 2, 10]),
        # --image_dir output without numbers: by name.
        (['side', 'back', 'front'], None),
    ])
def test_every_openpose_naming_is_one_sequence_in_order(tmp_path, names, order):
  for i, stem in enumerate(names):
    openpose.write_frame(tmp_path / f'{stem}_keypoints.json', _neck_pose(100.0 + i))
  seq = openpose.read_sequence(tmp_path)
  assert seq.pose.shape == (3, 25, 3)
  by_stem = {stem: 100.0 + i for i, stem in enumerate(names)}
  if order is None:  # Natural order of the names, positions as indices.
    expected = [by_stem[n] for n in sorted(names)]
    np.testing.assert_array_equal(seq.frame_index, [0, 1, 2])
  else:
    number = {stem: int(''.join(c for c in stem if c.isdigit())) for stem in names}
    expected = [by_stem[n] for n in sorted(names, key=number.get)]
    np.testing.assert_array_equal(seq.frame_index, order)
  np.testing.assert_allclose(seq.pose[:, skeleton.NECK, 0], expected)


def test_video_selects_by_prefix(tmp_path):
  for video in ('clip', 'clip_b'):
    for t in range(2):
      openpose.write_frame(tmp_path / openpose.frame_filename(video, t), _neck_pose(t))
  assert openpose.read_sequence(tmp_path, video='clip').pose.shape == (2, 25, 3)  # Exact prefix.
  assert openpose.read_sequence(tmp_path, video='clip_b').video == 'clip_b'
  with pytest.raises(ValueError, match='several videos'):  # A name prefix of both.
    openpose.read_sequence(tmp_path, video='cl')
  other = tmp_path / 'other'
  other.mkdir()
  openpose.write_frame(other / openpose.frame_filename('session1', 0), _neck_pose(1.0))
  assert openpose.read_sequence(other, video='session').video == 'session1'  # Name prefix.


@pytest.mark.parametrize('token', ['-nan', 'nan', 'NaN', 'inf', '-inf', '-nan(ind)'])
def test_nan_in_a_file_loses_only_those_points(tmp_path, caplog, token):
  flat = _neck_pose(320.0).reshape(-1).tolist()
  body = ','.join(str(v) for v in flat)
  body = body.replace('0.0,0.0,0.0', f'{token},{token},0', 1) if token != '-nan(ind)' else body
  # OpenPose with 3D off writes -nan inside pose_keypoints_3d.
  text = ('{"version":1.3,"people":[{"person_id":[-1],"pose_keypoints_2d":[' + body +
          '],"pose_keypoints_3d":[-nan,-nan,-nan,0],"hand_left_keypoints_2d":[],'
          '"hand_right_keypoints_2d":[]}]}')
  if token == '-nan(ind)':  # Not a number token OpenPose writes: still malformed.
    path = tmp_path / '000000000000_keypoints.json'
    path.write_text(text.replace('-nan,-nan,-nan', '-nan(ind)'))
    with pytest.raises(ValueError, match='malformed JSON'):
      openpose.read_frame(path)
    return
  path = tmp_path / '000000000000_keypoints.json'
  path.write_text(text)
  pose, _, _ = openpose.read_frame(path)
  np.testing.assert_allclose(pose[skeleton.NECK], (320.0, 10.0, 0.9))  # 2D data survives.
  assert not pose[0].any()  # The point that held NaN / inf is undetected.
  assert np.all(np.isfinite(pose))
  openpose.write_frame(tmp_path / '000000000001_keypoints.json', _neck_pose(5.0))
  with caplog.at_level('WARNING'):
    seq = openpose.read_sequence(tmp_path)
  assert seq.nonfinite_files == (str(path),) and seq.bad_files == ()
  assert '1 of 2 frames held NaN or inf' in caplog.text


def test_old_hand_keys_are_read(tmp_path):
  hand = np.arange(63, dtype=float).reshape(21, 3) + 1.0
  path = tmp_path / 'old_000000000000_keypoints.json'
  path.write_text(
      json.dumps({
          'version':
              1.0, 'people': [{
                  'pose_keypoints': _neck_pose(50.0).reshape(-1).tolist(),
                  'hand_left_keypoints': hand.reshape(-1).tolist(), 'hand_right_keypoints': []
              }]
      }))
  pose, left, right = openpose.read_frame(path)
  np.testing.assert_allclose(pose[skeleton.NECK], (50.0, 10.0, 0.9))
  np.testing.assert_allclose(left, hand)
  assert not right.any()


def _upper_body(x, conf):
  pose = np.zeros((skeleton.NUM_BODY_25, 3), np.float32)
  pose[:8] = (x, 100.0, conf)
  pose[:8, 0] += np.arange(8)
  return pose


def test_one_file_per_person_is_one_frame_of_several_people(tmp_path):
  # Some wrappers write <image>_keypoints_<N>.json, one file per person N.
  for t in range(5):
    openpose.write_people(tmp_path / f'img{t}_keypoints_0.json', _upper_body(10.0 + t, 0.9)[None])
    if t != 2:  # person 1 is missing in frame 2
      openpose.write_people(tmp_path / f'img{t}_keypoints_1.json', _upper_body(200.0, 0.5)[None])
  assert [i for i, _ in openpose.list_frames(tmp_path)] == [0, 1, 2, 3, 4]
  assert openpose.frame_files(tmp_path / 'img3_keypoints_0.json') == [
      str(tmp_path / 'img3_keypoints_0.json'),
      str(tmp_path / 'img3_keypoints_1.json')
  ]
  people = openpose.read_people(tmp_path)
  assert [len(p) for p in people.pose] == [2, 2, 1, 2, 2]
  assert people.pose[3][1, 0, 0] == 200.0  # person 1 second, by its number
  seq = openpose.read_sequence(tmp_path)
  np.testing.assert_array_equal(seq.pose[:, 0, 0], [10, 11, 12, 13, 14])  # one person throughout
  pose, _, _ = openpose.read_frame(tmp_path / 'img4_keypoints_1.json')
  assert pose[0, 0] == 14.0  # the most confident over the frame's files
