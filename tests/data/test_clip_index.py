"""Tests of the clip index (anyone's clips from a CSV) and its pose-only path to a trained model."""

import json
import os
import shutil

import numpy as np
import pytest

from gesture_jax.cli import main as cli_main
from gesture_jax.data import clip_index as ci
from gesture_jax.data import dynamic_prepare as dp
from gesture_jax.data import dynamic_records as dr
from gesture_jax.data import isogd, splits


def write(path, text):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, 'w') as f:
    f.write(text)
  return str(path)


def touch_clip(root, video=None, keypoints=None):
  if video:
    write(os.path.join(root, video), 'not read by the index')
  if keypoints:
    os.makedirs(os.path.join(root, keypoints), exist_ok=True)


def test_video_and_keypoint_rows_string_labels_and_job_ids(tmp_path):
  root = str(tmp_path)
  touch_clip(root, video='anna/wave_1.mp4', keypoints='openpose/anna/wave_1')  # looked up
  touch_clip(root, video='anna/stop_1.mp4', keypoints='kp/anna_stop_1')
  touch_clip(root, keypoints='ben/Stop_2')
  touch_clip(root, video='ben/circle.avi', keypoints='elsewhere/ben/circle')
  touch_clip(root, video='ben/depth.avi')
  path = write(
      tmp_path / 'index.csv', 'Label, subject ,video,keypoints,depth\n'
      'wave,anna,anna/wave_1.mp4,,\n'
      'stop,anna,anna/stop_1.mp4,kp/anna_stop_1,ben/depth.avi\n'
      '\n'
      ' Stop ,ben,,ben/Stop_2/,\n')
  index = ci.read_index(path)
  assert index.bad_rows == () and not index.has_split
  wave, stop, stop2 = index.clips
  assert (wave.line, stop.line, stop2.line) == (2, 3, 5)  # the blank line 4 is skipped
  assert wave.video == os.path.join(root, 'anna', 'wave_1.mp4')
  assert wave.keypoints == os.path.join(root, 'openpose', 'anna', 'wave_1')
  assert stop.keypoints == os.path.join(root, 'kp', 'anna_stop_1')
  assert stop.depth == os.path.join(root, 'ben', 'depth.avi')
  assert (stop2.label, stop2.video, stop2.clip_id) == ('Stop', '', 'ben/Stop_2')
  assert (wave.clip_id, stop.clip_id) == ('anna/wave_1', 'anna/stop_1')
  # --pose-dir moves the look-up of a video-only row.
  row = write(tmp_path / 'other.csv', 'label,subject,video\ncircle,ben,ben/circle.avi\n')
  (clip,) = ci.read_index(row, pose_dir=str(tmp_path / 'elsewhere')).clips
  assert clip.keypoints == os.path.join(root, 'elsewhere', 'ben', 'circle')
  # Class ids: the sorted unique label strings ('Stop' < 'stop' < 'wave'); no
  # split column and 2 subjects: too few for a subject split.
  built = ci.clip_jobs(index.clips + (clip._replace(subject='cleo'),), seed=0, fps=25.0)
  assert built.class_names == ('Stop', 'circle', 'stop', 'wave')
  assert built.subjects == ('anna', 'ben', 'cleo')
  jobs = {j.video_id: j for split in built.jobs.values() for j in split}
  assert jobs['ben/Stop_2'].label == 0 and jobs['anna/wave_1'].label == 3
  assert jobs['ben/Stop_2'].rgb_path == '' and jobs['ben/Stop_2'].fps == 25.0
  assert jobs['anna/stop_1'].subject == 0 and jobs['ben/circle'].subject == 2
  with pytest.raises(ValueError, match='need >= 3 subjects'):
    ci.clip_jobs(index.clips)


def test_given_split_is_kept(tmp_path):
  rows = []
  for i, split in enumerate(['train', 'valid', 'test', 'Validation', 'val', 'train']):
    touch_clip(str(tmp_path), keypoints=f'c{i}')
    rows.append(f'g{i % 2},s{i % 2},c{i},{split}\n')
  path = write(tmp_path / 'i.csv', 'label,subject,keypoints,split\n' + ''.join(rows))
  index = ci.read_index(path)
  assert index.has_split
  jobs = ci.clip_jobs(index.clips).jobs
  assert {k: [j.video_id for j in v] for k, v in jobs.items()
         } == {'train': ['c0', 'c5'], 'validation': ['c1', 'c3', 'c4'], 'test': ['c2']}


def test_missing_split_is_subject_independent_3_1_1(tmp_path):
  rows = []
  for s in range(10):
    for k in range(3):
      touch_clip(str(tmp_path), keypoints=f'p{s}/t{k}')
      rows.append(f'person{s},p{s}/t{k},class{k}\n')  # (columns in any order)
  path = write(tmp_path / 'i.csv', 'subject,keypoints,label\n' + ''.join(rows))
  index = ci.read_index(path)
  built = ci.clip_jobs(index.clips, seed=3)
  names = built.subjects
  members = {k: {names[j.subject] for j in v} for k, v in built.jobs.items()}
  assert not members['train'] & members['validation']
  assert not members['train'] & members['test'] and not members['validation'] & members['test']
  assert {k: len(v) for k, v in members.items()} == {'train': 6, 'validation': 2, 'test': 2}
  assert {k: len(v) for k, v in built.jobs.items()} == {'train': 18, 'validation': 6, 'test': 6}
  expected = splits.split_subjects([f'person{s}' for s in range(10)], 3)
  assert {k: sorted(v) for k, v in members.items()} == expected
  other = ci.clip_jobs(index.clips, seed=4)
  assert other.jobs != built.jobs  # The seed picks the subjects.


def test_bad_rows_are_skipped_counted_and_named_by_line(tmp_path):
  root = str(tmp_path)
  touch_clip(root, video='a.mp4', keypoints='openpose/a')
  touch_clip(root, keypoints='kp')
  touch_clip(root, video='nokp.mp4')
  path = write(
      tmp_path / 'i.csv',
      'label,subject,video,keypoints,split\n'
      'wave,anna,a.mp4,,train\n'  # 2: good
      'wave,anna,missing.mp4,,train\n'  # 3: missing file
      'wave,anna,,no_such_folder,train\n'  # 4: missing folder
      'wave,anna,,kp,train,surplus\n'  # 5: a cell past the header
      ',anna,,kp,train\n'  # 6: empty label
      'wave,,,kp,train\n'  # 7: empty subject
      'wave,anna,,kp,training\n'  # 8: bad split
      'wave,anna,,,train\n'  # 9: neither
      'wave,anna,nokp.mp4,,test\n'  # 10: no keypoints for the video
      'stop,ben,,kp,test\n'  # 11: good
      'stop,ben,,kp/,test\n'  # 12: the same clip again
      'stop,ben,,kp,test,,\n')  # 13: empty trailing cells are fine, but a repeat
  index = ci.read_index(path)
  assert [c.line for c in index.clips] == [2, 11]
  got = {b['line']: b['problem'] for b in index.bad_rows}
  assert got == {
      3: 'missing_file', 4: 'missing_file', 5: 'unknown_column', 6: 'empty_label',
      7: 'empty_subject', 8: 'bad_split', 9: 'no_clip', 10: 'missing_keypoints', 12: 'duplicate',
      13: 'duplicate'
  }
  by_line = {b['line']: b['reason'] for b in index.bad_rows}
  assert by_line[3] == f'{path}:3: video {os.path.join(root, "missing.mp4")}: no such file'
  assert 'no_such_folder: no such folder' in by_line[4]
  assert "split 'training' is not one of" in by_line[8]
  assert 'mediapipe_openpose' in by_line[10] and 'is also on line 11' in by_line[12]
  assert all(b['list_file'] == path for b in index.bad_rows)


@pytest.mark.parametrize('text, message', [
    ('', 'empty file'),
    ('label,subject,video,fps\n', r"unknown column\(s\) \['fps'\]"),
    ('label,video\n', 'lacks the subject column'),
    ('label,subject,depth\n', 'lacks the video and / or keypoints column'),
    ('label,subject,video,Video\n', r"\['video'\] named twice"),
    ('label,subject,keypoints\n,a,kp\nb,a,missing\n', r'no usable row \(2 bad: .*:2: empty label'),
    ('label,subject,keypoints\n', r'no usable row \(0 bad: no rows after the header'),
])
def test_header_and_all_bad_errors_name_the_file(tmp_path, text, message):
  path = write(tmp_path / 'bad.csv', text)
  with pytest.raises(ci.IndexFileError, match=message) as e:
    ci.read_index(path)
  assert str(e.value).startswith(f'{path}: ') and '\n' not in str(e.value)


def test_an_index_that_is_not_utf8_names_the_file_and_line(tmp_path, capsys):
  path = tmp_path / 'latin1.csv'
  # Line 3 holds a Latin-1 e-acute (0xe9): not UTF-8.
  path.write_bytes(b'label,subject,keypoints\nwave,anna,a\nwave,ren\xe9,b\n' + b'x,y,z\n' * 3000)
  with pytest.raises(ci.IndexFileError, match=rf'^{path}:3: not UTF-8 text'):
    ci.read_index(str(path))
  assert cli_main(['prepare', 'index', '--index', str(path), '--out', str(tmp_path / 'out')]) == 2
  assert f'{path}:3: not UTF-8 text' in capsys.readouterr().err


def test_cli_exits_nonzero_when_every_row_is_bad(tmp_path, capsys):
  path = write(tmp_path / 'bad.csv', 'label,subject,keypoints\nwave,anna,missing\n')
  code = cli_main(['prepare', 'index', '--index', path, '--out', str(tmp_path / 'out')])
  assert code == 2
  err = capsys.readouterr().err
  assert 'no usable row (1 bad' in err and path in err
  assert cli_main(['prepare', 'index', '--out', str(tmp_path / 'out')]) == 2
  assert 'needs --index' in capsys.readouterr().err
  assert cli_main(['prepare', 'isogd', '--out', str(tmp_path / 'out')]) == 2
  assert 'needs --manual-dir' in capsys.readouterr().err


# ---------------------------------------------------------------- end to end --


@pytest.fixture(scope='module')
def clips(tmp_path_factory):
  """Synthetic clips as someone's folder: <root>/<label>/<subject>_<take>/ OpenPose JSON only."""
  from gesture_jax.data.synthetic import upper_body
  world = str(tmp_path_factory.mktemp('world') / 'dyn')
  upper_body.generate_dynamic_dataset(world, subjects=5, classes=3, videos_per_class=3,
                                      frames=(24, 40), width=160, height=120, focal_px=145.0,
                                      num_workers=1, progress=False)
  root = str(tmp_path_factory.mktemp('clips'))
  rows = []
  for split in splits.SPLITS:
    for entry in isogd.read_list_file(isogd.list_path(world, split)).entries:
      gt = isogd.read_ground_truth(isogd.ground_truth_path(world, entry.rgb),
                                   keys=('subject', 'label_name'))
      take = os.path.basename(isogd.video_stem(entry.rgb))
      folder = f'{gt["label_name"]}/person{int(gt["subject"])}_{take}'
      shutil.copytree(isogd.openpose_dir(world, entry.rgb), os.path.join(root, folder))
      rows.append(f'{gt["label_name"]},person{int(gt["subject"])},{folder}')
  bad = ['wave,person0,wave/no_such_clip', ',person1,' + rows[0].split(',')[2]]
  path = write(os.path.join(root, 'index.csv'),
               'label,subject,keypoints\n' + '\n'.join(rows + bad) + '\n')
  return world, root, path, len(rows)


def test_keypoints_only_record_equals_the_video_record(clips):
  world, _, _, _ = clips
  config = dp.PrepareConfig(depth_source='reference')
  job = dp.read_jobs(world)[0]['train'][0]
  with_video, _ = dp.prepare_video(job, config, dp.Models())
  alone, _ = dp.prepare_video(job._replace(rgb_path=''), config, dp.Models())
  assert alone['emb_left'].shape == (40, 0) and (alone['hand_label'] == -1).all()
  for key in ('pose', 'mask', 'length', 'label'):
    np.testing.assert_array_equal(alone[key], with_video[key])
  assert np.abs(alone['pose']).sum() > 0
  # At another fps the velocities change: the job's fps is used without a video.
  slow, _ = dp.prepare_video(job._replace(rgb_path='', fps=5.0), config, dp.Models())
  assert not np.allclose(slow['pose'], alone['pose'])
  # The hand embeddings need the frames: a keypoints-only job is skipped, named.
  embedder = dp.HandEmbedder(16, 4, None, None, 'test')
  with pytest.raises(dp.SkippedVideo, match='keypoints only') as e:
    dp.prepare_video(job._replace(rgb_path=''), config, dp.Models(embedder))
  assert e.value.reason == 'no_video'


def test_prepare_index_then_train_pose_only_to_test_accuracy(clips, tmp_path, capsys):
  _, root, path, num_good = clips
  out, run = str(tmp_path / 'prepared'), str(tmp_path / 'run')
  assert cli_main(['prepare', 'index', '--index', path, '--out', out, '--shards', '2']) == 0
  assert 'skipped 2 index rows' in capsys.readouterr().out
  manifest = dr.read_manifest(out)
  assert manifest['embedding_dim'] == 0 and manifest['dataset'] == 'index'
  assert sum(s['num_records'] for s in manifest['splits'].values()) == num_good
  with open(os.path.join(out, 'classes.txt')) as f:
    assert f.read() == 'circle\nswipe_left\nwave\n'
  assert manifest['class_names'] == ['circle', 'swipe_left', 'wave']
  with open(os.path.join(out, dr.REPORT)) as f:
    report = json.load(f)
  assert [(b['line'], b['problem']) for b in report['bad_lines']] == [(num_good + 2,
                                                                       'missing_file'),
                                                                      (num_good + 3, 'empty_label')]
  train = dr.read_split(out, 'train')
  assert train['emb_left'].shape == (len(train['label']), 40, 0)
  with open(path) as f:
    lines = f.read().splitlines()[1:num_good + 1]
  label_of = {line.split(',')[2]: line.split(',')[0] for line in lines}
  for video_id, label in zip(train['video_id'], train['label']):
    assert manifest['class_names'][label] == label_of[video_id]
  assert cli_main([
      'train-dynamic', '--config', 'dynamic_skeletons:quick', f'--config.data.prepared_dir={out}',
      '--workdir', run
  ]) == 0
  with open(os.path.join(run, 'summary.json')) as f:
    summary = json.load(f)
  test = summary['test']
  assert test['num_examples'] == manifest['splits']['test']['num_records']
  assert test['accuracy'] >= 0.6  # 3 classes: chance is 1/3.


def test_a_full_disk_while_writing_shards_is_one_line(clips, tmp_path):
  """``ulimit -f`` (as a full disk would) while ArrayRecord writes a shard: its C++ RuntimeError
  becomes one line naming the shard and the cause, exit 1, and no shard is left half written."""
  import resource
  import subprocess
  import sys
  _, _, path, _ = clips
  out = tmp_path / 'prepared'

  def limit():
    resource.setrlimit(resource.RLIMIT_FSIZE, (4_000, 4_000))

  proc = subprocess.run([
      sys.executable, '-c', 'import sys; from gesture_jax.cli import main; sys.exit(main())',
      'prepare', 'index', '--index', path, '--out',
      str(out), '--shards', '1'
  ], preexec_fn=limit, capture_output=True, text=True, timeout=300, check=False)
  assert proc.returncode == 1, proc.stderr[-2000:]
  errors = [line for line in proc.stderr.splitlines() if 'error' in line]
  assert len(errors) == 1 and errors[0].startswith('gesture-jax prepare: error: writing under'), \
      proc.stderr[-2000:]
  assert 'array_record: cannot write the shard: File too large' in errors[0]
  assert 'Traceback' not in proc.stderr
  assert not list(out.glob('*.array_record*'))
