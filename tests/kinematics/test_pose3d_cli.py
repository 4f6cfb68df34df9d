"""`gesture-jax pose3d` on a tiny folder of OpenPose JSON files."""

import argparse
import json
import os

import numpy as np
import pytest

from gesture_jax.cli import pose3d as pose3d_cli
from gesture_jax.kinematics import body, camera, fk
from gesture_jax.pose import openpose, skeleton


def _parse(argv):
  parser = argparse.ArgumentParser(prog='gesture-jax')
  pose3d_cli.add_parser(parser.add_subparsers(dest='command', required=True))
  return parser.parse_args(argv)


def _write_clip(directory, t=6):
  cam = camera.kinect_v2_camera(distance_m=3.0)
  rng = np.random.default_rng(0)
  angles = np.zeros((t, 19), np.float32)
  angles[:, body.LSHOULDER_X] = np.linspace(0.2, 1.4, t)  # raising the left arm
  angles[:, body.RELBOW_X] = 0.5
  uv = np.asarray(camera.project(fk.forward_kinematics(angles), cam.K, cam.R, cam.t))
  for i in range(t):
    pose = np.zeros((25, 3), np.float32)
    pose[list(body.BODY25_INDEX), :2] = uv[i] + rng.normal(0, 1.0, uv[i].shape)
    pose[list(body.BODY25_INDEX), 2] = 0.8
    pose[skeleton.MIDHIP] = [*(0.5 * (uv[i, body.Keypoint.RHIP] + uv[i, body.Keypoint.LHIP])), 0.8]
    if i == 2:
      pose[:] = 0.0  # nobody in this frame
    openpose.write_frame(directory / openpose.frame_filename('clip', 10 + i), pose)
  (directory / openpose.frame_filename('clip', 10 + t)).write_text('{"people": [')  # corrupt
  return t + 1


def test_pose3d_writes_json_npz_and_plots(tmp_path, capsys):
  clip = tmp_path / 'json'
  clip.mkdir()
  t = _write_clip(clip)
  out = tmp_path / 'out'
  args = _parse([
      'pose3d', '--keypoints',
      str(clip), '--out',
      str(out), '--mode', 'full', '--no-multi-start', '--max-plots', '2'
  ])
  assert args.func is pose3d_cli.run
  summary = args.func(args, ())
  assert summary['frames'] == t and summary['bad_files'] == 1
  assert summary['status_counts']['NOT_FITTABLE'] == 2  # the empty and the corrupt frame

  doc = json.loads((out / 'pose3d.json').read_text())
  assert doc['mode'] == 'full' and doc['angle_names'] == list(body.ANGLE_NAMES)
  frames = doc['frames']
  assert [f['frame_index'] for f in frames] == list(range(10, 10 + t))
  assert [f['status'] for f in frames][2] == 'NOT_FITTABLE' and frames[2]['joints3d'] is None
  assert frames[-1]['status'] == 'NOT_FITTABLE'
  for f in frames[:2] + frames[3:-1]:
    assert f['status'] in ('OK', 'NOT_CONVERGED')
    assert np.array(f['joints3d']).shape == (14, 3) and len(f['angles']) == 19
    assert f['reprojection_rmse_px'] < 3.0
  assert doc['bad_files'] and doc['bad_files'][0].endswith('_000000000016_keypoints.json')

  npz = np.load(out / 'pose3d.npz')
  assert npz['joints3d'].shape == (t, 14, 3) and npz['angles'].shape == (t, 19)
  assert npz['projected'].shape == (t, 14, 2) and npz['keypoints'].shape == (t, 25, 3)
  np.testing.assert_array_equal(npz['frame_index'], np.arange(10, 10 + t))
  assert npz['status'][2] == 1 and npz['status'][-1] == 1
  assert np.all(np.isfinite(npz['joints3d'])) and np.all(np.isfinite(npz['loss']))
  assert np.all(npz['angles'] >= body.JOINT_LIMITS[:, 0])
  assert np.all(npz['angles'] <= body.JOINT_LIMITS[:, 1])
  # The raised left arm: its wrist climbs from frame to frame (body z up).
  ok = [0, 1, 3, 4, 5]
  assert np.all(np.diff(npz['joints3d'][ok, body.Keypoint.LWRIST, 2]) > 0)

  pngs = sorted(os.listdir(out / 'plots'))
  assert len(pngs) == 2 and pngs[0] == 'frame_000000000010.png'
  assert (out / 'plots' / pngs[0]).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
  assert 'not fittable' in capsys.readouterr().out


def test_pose3d_empty_folder_is_a_clear_error(tmp_path):
  args = _parse(['pose3d', '--keypoints', str(tmp_path), '--out', str(tmp_path / 'o')])
  with pytest.raises(ValueError, match='no OpenPose files'):
    pose3d_cli.run(args)


def test_pose3d_reads_webcam_names_and_nan_values(tmp_path):
  clip = tmp_path / 'json'
  clip.mkdir()
  _write_clip(clip)
  # As OpenPose's webcam demo names them (no video prefix), with -nan in the
  # 3D block and in one 2D point (the nose) of frame 11.
  for path in sorted(clip.iterdir()):
    _, number = openpose.parse_frame_filename(path.name)
    text = path.read_text()
    if number == 11:
      data = json.loads(text)
      data['people'][0]['pose_keypoints_2d'][:3] = [0.5, 0.5, 0.5]
      text = json.dumps(data).replace('0.5, 0.5, 0.5', '-nan, -nan, 0.5',
                                      1).replace('"pose_keypoints_3d": []',
                                                 '"pose_keypoints_3d": [-nan, -nan, -nan, 0]')
    path.unlink()
    (clip / f'{number:012d}_keypoints.json').write_text(text)
  out = tmp_path / 'out'
  summary = pose3d_cli.run(
      _parse([
          'pose3d', '--keypoints',
          str(clip), '--out',
          str(out), '--mode', 'upper', '--no-multi-start', '--max-plots', '0'
      ]))
  doc = json.loads((out / 'pose3d.json').read_text())
  assert [f['frame_index'] for f in doc['frames']] == list(range(10, 17))
  assert summary['nonfinite_files'] == 1 and summary['bad_files'] == 1
  assert doc['video'] == ''
  # Frame 11 kept its 2D data (only the nose was lost) and was fitted.
  assert doc['frames'][1]['status'] in ('OK', 'NOT_CONVERGED')
  assert doc['frames'][1]['reprojection_rmse_px'] < 3.0


def test_pose3d_on_a_crowd_follows_one_person(tmp_path):
  # The user (the model, raising an arm) and two more confident bystanders,
  # listed in a different order in every file, as OpenPose does.
  from tests.pose import crowds
  user_dir = tmp_path / 'user'
  user_dir.mkdir()
  t = _write_clip(user_dir, t=8) - 1
  rng = np.random.default_rng(7)
  clip = tmp_path / 'crowd'
  clip.mkdir()
  for i in range(t):
    user, _, _ = openpose.read_frame(user_dir / openpose.frame_filename('clip', 10 + i))
    people = [
        crowds.person((200.0 + 3 * i, 400.0), 60.0, 0.95, rng, 1.0),
        crowds.person((1700.0, 380.0), 70.0, 0.95, rng, 1.0)
    ]
    if user.any():
      people.append(user)
    order = rng.permutation(len(people))
    openpose.write_people(clip / openpose.frame_filename('crowd', i),
                          np.stack([people[k] for k in order]))
  out = tmp_path / 'out'
  summary = pose3d_cli.run(
      _parse([
          'pose3d', '--keypoints',
          str(clip), '--out',
          str(out), '--mode', 'upper', '--no-multi-start', '--max-plots', '0'
      ]))
  doc = json.loads((out / 'pose3d.json').read_text())
  present = [f['person_present'] for f in doc['frames']]
  assert present == [i != 2 for i in range(t)]  # nobody stands in for the user in frame 2
  assert doc['person']['rule'] == 'largest_confident' and doc['person']['max_people_in_view'] == 3
  assert summary['status_counts']['NOT_FITTABLE'] == 1
  npz = np.load(out / 'pose3d.npz')
  expected = np.stack([
      openpose.read_frame(user_dir / openpose.frame_filename('clip', 10 + i))[0] for i in range(t)
  ])
  np.testing.assert_allclose(npz['keypoints'], expected)  # the user's points, every frame
  for i in (0, 1, 3, 4, 5, 6, 7):
    assert doc['frames'][i]['reprojection_rmse_px'] < 3.0
  # --person picks a bystander by the pixel near their neck instead.
  other = pose3d_cli.run(
      _parse([
          'pose3d', '--keypoints',
          str(clip), '--out',
          str(tmp_path / 'out2'), '--person', '1700,380', '--no-multi-start', '--max-plots', '0'
      ]))
  assert other['person_frames'] == t and other['track_id'] != summary['track_id']
  with pytest.raises(SystemExit):
    _parse(['pose3d', '--keypoints', str(clip), '--out', str(out), '--person', 'left'])


def test_pose3d_on_a_hipless_upper_body_folder_fits_upper_frames(tmp_path):
  # A sign-language framing: the hips (and everything below) are out of the picture.
  clip = tmp_path / 'json'
  clip.mkdir()
  _write_clip(clip)
  for path in sorted(clip.iterdir()):
    try:
      pose, _, _ = openpose.read_frame(path)
    except ValueError:
      continue  # the corrupt file stays corrupt
    pose[[
        skeleton.MIDHIP, skeleton.RHIP, skeleton.LHIP, skeleton.RKNEE, skeleton.LKNEE,
        skeleton.RANKLE, skeleton.LANKLE
    ] + list(range(19, 25))] = 0.0
    openpose.write_frame(path, pose)
  out = tmp_path / 'upper'
  summary = pose3d_cli.run(
      _parse([
          'pose3d', '--keypoints',
          str(clip), '--out',
          str(out), '--mode', 'upper', '--max-plots', '0'
      ]))
  assert summary['status_counts']['NOT_FITTABLE'] == 2  # the empty and the corrupt frame only
  doc = json.loads((out / 'pose3d.json').read_text())
  fitted = [f for f in doc['frames'] if f['status'] != 'NOT_FITTABLE']
  assert len(fitted) == 5
  for f in fitted:
    assert f['reprojection_rmse_px'] < 3.0 and np.array(f['joints3d']).shape == (14, 3)
  npz = np.load(out / 'pose3d.npz')
  ok = npz['status'] != 1
  # The raised left arm is recovered without hips: its wrist climbs (body z up).
  assert np.all(np.diff(npz['joints3d'][ok, body.Keypoint.LWRIST, 2]) > 0)
  full = pose3d_cli.run(
      _parse([
          'pose3d', '--keypoints',
          str(clip), '--out',
          str(tmp_path / 'full'), '--mode', 'full', '--max-plots', '0'
      ]))
  assert full['status_counts']['NOT_FITTABLE'] == 7  # lower / full need the hips


def test_pose3d_estimate_bones_reports_bounded_bones(tmp_path):
  clip = tmp_path / 'json'
  clip.mkdir()
  _write_clip(clip)
  out = tmp_path / 'out'
  pose3d_cli.run(
      _parse([
          'pose3d', '--keypoints',
          str(clip), '--out',
          str(out), '--mode', 'upper', '--max-plots', '0'
      ]))
  doc = json.loads((out / 'pose3d.json').read_text())
  assert doc['bones_source'] == 'estimated on 5 frames'  # the default; the 5 fittable of 7
  reference = body.bone_lengths(1.75)
  for name, value in doc['bones_m'].items():
    assert 0.75 * getattr(reference, name) - 1e-5 <= value <= 1.25 * getattr(reference, name) + 1e-5
  assert doc['bones_m']['trunk'] == pytest.approx(reference.trunk, abs=1e-5)  # the scale reference
  for f in doc['frames']:
    if f['status'] != 'NOT_FITTABLE':
      assert f['reprojection_rmse_px'] < 3.0


def test_pose3d_status_is_relative_to_the_trunk_and_bones_can_stay_the_height_s(tmp_path, capsys):
  clip = tmp_path / 'json'
  clip.mkdir()
  _write_clip(clip)
  runs = {}
  for name, extra in (('height', ['--no-estimate-bones']), ('strict', ['--tolerance', '0.001'])):
    out = tmp_path / name
    pose3d_cli.run(
        _parse(['pose3d', '--keypoints',
                str(clip), '--out',
                str(out), '--max-plots', '0'] + extra))
    runs[name] = json.loads((out / 'pose3d.json').read_text())
  assert runs['height']['bones_source'] == 'height'
  assert runs['strict']['tolerance']['trunk_fraction'] == 0.001
  for doc in runs.values():
    fitted = [f for f in doc['frames'] if f['status'] != 'NOT_FITTABLE']
    assert len(fitted) == 5
    for f in fitted:
      # 3 m from a Kinect V2: a 0.5 m trunk is ~180 px.
      assert f['trunk_px'] == pytest.approx(1081.37 * body.bone_lengths(1.75).trunk / 3.0, rel=0.1)
      limit = doc['tolerance']['trunk_fraction'] * f['trunk_px']
      assert (f['status'] == 'OK') == (f['reprojection_rmse_px'] <= limit)
  assert all(f['status'] == 'OK' for f in runs['height']['frames'] if f['trunk_px'])
  assert not any(f['status'] == 'OK' for f in runs['strict']['frames'])  # 0.18 px: none within
  assert '% of the trunk (OK: <= 0.1 %)' in capsys.readouterr().out
  with pytest.raises(ValueError, match='--tolerance'):
    pose3d_cli.run(
        _parse(
            ['pose3d', '--keypoints',
             str(clip), '--out',
             str(tmp_path / 'x'), '--tolerance', '-1']))
