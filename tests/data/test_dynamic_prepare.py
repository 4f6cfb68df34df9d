"""Tests of the dynamic-gesture preparation on a tiny synthetic IsoGD-style world."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.data import dynamic_prepare as dp
from gesture_jax.data import dynamic_records as dr
from gesture_jax.data import isogd, sequences
from gesture_jax.models import preprocessing, small_cnn
from gesture_jax.pose import filtering, focus, hands, openpose, skeleton

FOCAL = 67.2
SIZE = 16


@pytest.fixture(scope='module')
def world(tmp_path_factory):
  from gesture_jax.data.synthetic import upper_body
  root = str(tmp_path_factory.mktemp('world') / 'dyn')
  upper_body.generate_dynamic_dataset(root, subjects=5, classes=2, videos_per_class=1,
                                      frames=(10, 14), width=64, height=48, focal_px=FOCAL,
                                      num_workers=1, progress=False)
  with open(isogd.list_path(root, 'train'), 'a') as f:
    f.write('train/001/M_09999.avi only-two-columns\n')
  corrupt = isogd.read_list_file(isogd.list_path(root, 'validation')).entries[0].rgb
  with open(os.path.join(root, corrupt), 'wb') as f:
    f.write(b'not a video at all')
  return root, isogd.video_stem(corrupt)


@pytest.fixture(scope='module')
def cnn():
  model = small_cnn.SmallCNN(num_classes=3, widths=(4,), batch_norm=False, stem_block=1,
                             pooling='avg')
  variables = model.init(jax.random.PRNGKey(1), jnp.zeros((1, SIZE, SIZE, 3)))
  return model, variables


@pytest.fixture(scope='module')
def prepared(world, cnn, tmp_path_factory):
  root, _ = world
  jobs, bad = dp.read_jobs(root, with_ground_truth=True)
  out = str(tmp_path_factory.mktemp('prepared'))
  config = dp.PrepareConfig(focal_px=FOCAL, depth_source='ground_truth')
  models = dp.Models(dp.embedder_from_model(*cnn, SIZE), None)
  summary = dp.prepare(jobs, out, config, models=models, bad_lines=bad, num_shards=2,
                       progress=False)
  return out, jobs, summary


def test_bad_line_and_corrupt_video_are_reported_not_fatal(world, prepared):
  _, corrupt = world
  out, jobs, summary = prepared
  assert summary['report']['num_bad_lines'] == 1
  assert summary['report']['bad_video_reasons'] == {'bad_video': 1}
  with open(os.path.join(out, dr.REPORT)) as f:
    report = json.load(f)
  assert report['bad_videos'][0]['video_id'] == corrupt
  assert 'only-two-columns' in report['bad_lines'][0]['reason']
  assert summary['splits']['validation']['num_records'] == len(jobs['validation']) - 1
  assert summary['splits']['train']['num_records'] == len(jobs['train'])


def test_records_labels_subjects_lengths_masks(world, prepared):
  root, _ = world
  out, jobs, _ = prepared
  data = dr.read_split(out, 'train')
  manifest = dr.read_manifest(out)
  assert data['pose'].shape == (len(jobs['train']), 40, 129)
  assert data['emb_left'].shape == (len(jobs['train']), 40, 1024)
  assert manifest['embedding_dim'] == 1024
  for i, entry in enumerate(
      isogd.read_list_file(isogd.list_path(root, 'train'), on_error='skip').entries):
    stem = isogd.video_stem(entry.rgb)
    gt = isogd.read_ground_truth(isogd.ground_truth_path(root, entry.rgb), keys=('subject',))
    frames = len(openpose.list_frames(isogd.openpose_dir(root, entry.rgb)))
    assert data['video_id'][i] == stem
    assert data['label'][i] == entry.label - 1
    assert data['subject'][i] == int(gt['subject'])
    assert data['length'][i] == frames
    front = (40 - frames) // 2
    np.testing.assert_array_equal(np.flatnonzero(data['mask'][i]), np.arange(front, front + frames))
    assert not data['pose'][i][~data['mask'][i]].any()
    assert (data['hand_label'][i][~data['mask'][i]] == -1).all()
  counts = sequences.label_counts(data['label'])
  assert manifest['label_counts']['train'] == {str(k): v for k, v in counts.items()}


def test_stats_are_training_valid_steps(prepared):
  out, _, _ = prepared
  data = dr.read_split(out, 'train')
  stats = sequences.load_stats(os.path.join(out, dr.STATS))
  valid = data['pose'][data['mask']]
  np.testing.assert_allclose(stats['pose'].mean, valid.mean(0), rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(stats['emb_right'].max, data['emb_right'][data['mask']].max(0),
                             rtol=1e-6)


def test_embedding_equals_classifier_on_hand_crop_of_one_frame(world, prepared, cnn):
  import cv2
  root, _ = world
  out, jobs, _ = prepared
  job = jobs['train'][0]
  record = dr.read_shard(dr.list_shards(out, 'train')[0])[0]
  seq = openpose.read_sequence(job.pose_dir)
  joints = np.concatenate([seq.pose, seq.hand_left, seq.hand_right], 1)
  joints = np.asarray(skeleton.clean_keypoints(filtering.filter_sequence(joints, 7)))
  gt = isogd.read_ground_truth(job.ground_truth, keys=('wrist_depth',))
  capture = cv2.VideoCapture(job.rgb_path)
  frames = []
  while True:
    ok, frame = capture.read()
    if not ok:
      break
    frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
  front = (40 - len(frames)) // 2
  model, variables = cnn
  checked = 0
  for t in range(len(frames)):
    box = focus.hand_box(joints[t, 46:], joints[t, :25], 'right', gt['wrist_depth'][t, 1], FOCAL)
    if not bool(box.valid):
      assert not record['emb_right'][front + t].any()
      continue
    crop = hands.crop_rotated(frames[t], np.asarray(box.center, np.float64), float(box.side),
                              float(box.angle), SIZE)
    _, aux = model.apply(variables, preprocessing.classifier_inputs(crop[None]), train=False)
    want = np.asarray(aux['embedding'][0])
    np.testing.assert_allclose(record['emb_right'][front + t], want, rtol=0.05,
                               atol=0.02 * np.abs(want).max() + 1e-3)
    checked += 1
  assert checked > 0


def test_pose_only_resume_and_killed_shard(world, tmp_path):
  root, _ = world
  jobs, bad = dp.read_jobs(root, with_ground_truth=True)
  config = dp.PrepareConfig(focal_px=FOCAL, depth_source='ground_truth')
  out = str(tmp_path / 'p')
  first = dp.prepare(jobs, out, config, bad_lines=bad, num_shards=2, progress=False)
  assert first['shards_written'] == 6
  data = dr.read_split(out, 'test')
  assert data['emb_left'].shape == (len(jobs['test']), 40, 0)
  assert dr.read_manifest(out)['embedding_dim'] == 0
  shards = dr.list_shards(out, 'train')
  mtimes = {s: os.stat(s).st_mtime_ns for s in shards}
  again = dp.prepare(jobs, out, config, bad_lines=bad, num_shards=2, progress=False)
  assert again['shards_written'] == 0 and again['shards_skipped'] == 6
  assert {s: os.stat(s).st_mtime_ns for s in shards} == mtimes
  # A killed run: the marker of shard 1 is gone and a half-written temporary file is left.
  os.unlink(dr.done_path(shards[1]))
  with open(shards[0] + '.tmp123', 'wb') as f:
    f.write(b'half')
  before = dr.read_shard(shards[1])
  redo = dp.prepare(jobs, out, config, bad_lines=bad, num_shards=2, progress=False)
  assert redo['shards_written'] == 1
  assert os.stat(shards[0]).st_mtime_ns == mtimes[shards[0]]
  assert os.stat(shards[1]).st_mtime_ns != mtimes[shards[1]]
  after = dr.read_shard(shards[1])
  np.testing.assert_array_equal(np.stack([r['pose'] for r in before]),
                                np.stack([r['pose'] for r in after]))  # deterministic
  with pytest.raises(FileExistsError, match='overwrite'):
    dp.prepare(jobs, out, dp.PrepareConfig(focal_px=FOCAL, depth_source='reference'), num_shards=2,
               progress=False)


def test_pose_cache_gives_the_records_of_one_pass(world, prepared, cnn, tmp_path, monkeypatch,
                                                  caplog):
  root, corrupt = world
  one_pass, jobs, summary = prepared
  _, bad = dp.read_jobs(root, with_ground_truth=True)
  config = dp.PrepareConfig(focal_px=FOCAL, depth_source='ground_truth')
  out = str(tmp_path / 'two_pass')
  ahead = dp.prepare_poses(jobs, out, config, models=dp.Models(), num_shards=2, progress=False)
  assert ahead['shards_written'] == 6
  assert dp.prepare_poses(jobs, out, config, models=dp.Models(), num_shards=2,
                          progress=False)['shards_written'] == 0  # resumable
  cache = os.path.join(out, dp.POSE_CACHE)
  names = sorted(os.listdir(cache))
  with open(os.path.join(cache, names[0]), 'wb') as f:  # A damaged cache file is redone.
    f.write(b'\x00garbled')
  calls = []
  pose_part = dp.pose_part
  monkeypatch.setattr(dp, 'pose_part', lambda *a, **k: calls.append(a[0]) or pose_part(*a, **k))
  models = dp.Models(dp.embedder_from_model(*cnn, SIZE), None)
  two = dp.prepare(jobs, out, config, models=models, bad_lines=bad, num_shards=2, progress=False)
  # Only the damaged shard's videos went through steps 1-6 again.
  damaged = next(t for t in dp.plan_shards(jobs, 2, '')
                 if dr.shard_name(t.split, t.index, t.num_shards) + '.msgpack' == names[0])
  assert [j.video_id for j in calls] == [j.video_id for j in damaged.jobs]
  assert 'unreadable pose cache' in caplog.text
  for split in dp.SPLITS:
    a, b = dr.read_split(one_pass, split), dr.read_split(out, split)
    assert a.keys() == b.keys()
    for key in a:
      np.testing.assert_array_equal(a[key], b[key], err_msg=f'{split} {key}')
  assert two['report'] == summary['report']  # The corrupt video: skipped in the cache too.
  assert two['report']['bad_video_reasons'] == {'bad_video': 1}
  assert not os.path.exists(cache)  # Served its shards.
  # A re-run (the demo's, resumed) finds the shards done and writes no cache.
  assert dp.prepare_poses(jobs, out, config, models=dp.Models(), num_shards=2,
                          progress=False)['shards_written'] == 0
  assert not os.path.exists(cache)


def test_worker_processes_write_the_records_of_one_process(world, tmp_path):
  root, _ = world
  jobs, bad = dp.read_jobs(root, with_ground_truth=True)
  config = dp.PrepareConfig(focal_px=FOCAL, depth_source='ground_truth')
  here, there = str(tmp_path / 'one'), str(tmp_path / 'two')
  dp.prepare(jobs, here, config, bad_lines=bad, num_shards=2, progress=False)
  assert dp.prepare_poses(jobs, there, config, workers=2, num_shards=2,
                          progress=False)['shards_written'] == 6
  dp.prepare(jobs, there, config, bad_lines=bad, workers=2, num_shards=2, progress=False)
  for split in dp.SPLITS:
    a, b = dr.read_split(here, split), dr.read_split(there, split)
    for key in a:
      np.testing.assert_array_equal(a[key], b[key], err_msg=f'{split} {key}')


@pytest.mark.parametrize('t', [1, 9])
def test_filter_padded_equals_filter_sequence(t):
  rng = np.random.default_rng(t)
  x = rng.uniform(1, 50, (t, 4, 3)).astype(np.float32)
  x[rng.random((t, 4)) < 0.3] = 0.0  # missing joints, also at the end
  x[-1, 0] = 0.0
  padded = np.concatenate([x, rng.uniform(1, 50, (16 - t, 4, 3)).astype(np.float32)])
  got = np.asarray(dp.filter_padded(padded, t, 7))[:t]
  want = np.asarray(skeleton.clean_keypoints(filtering.filter_sequence(x, 7)))
  np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


def _blank(folder, keep=0, zeros=False):
  """Every keypoint file of `folder` after the first `keep`: no people, or an all-zero person."""
  for k, name in enumerate(sorted(os.listdir(folder))):
    if k < keep:
      continue
    path = os.path.join(folder, name)
    with open(path) as f:
      doc = json.load(f)
    if zeros:
      for person in doc['people']:
        for key in person:
          if key.endswith('_2d'):
            person[key] = [0.0] * len(person[key])
    else:
      doc['people'] = []
    with open(path, 'w') as f:
      json.dump(doc, f)


@pytest.fixture
def world_copy(world, tmp_path):
  import shutil
  root = str(tmp_path / 'world')
  shutil.copytree(world[0], root)
  return root


def _prepare(root, out, *extra):
  from gesture_jax.cli import main as cli_main
  return cli_main([
      'prepare', 'synthetic', '--manual-dir', root, '--out', out, '--no-cnn', '--shards', '1',
      '--focal-px',
      str(FOCAL), *extra
  ])


def test_videos_without_a_detected_person_are_skipped_and_counted(world_copy, tmp_path):
  jobs = dp.read_jobs(world_copy, with_ground_truth=True)[0]
  folders = [j.pose_dir for j in jobs['train']]
  _blank(folders[0])  # {"people": []} in every frame
  _blank(folders[1], zeros=True)  # an all-zero person in every frame
  _blank(folders[2], keep=2)  # detected in 2 frames
  out = str(tmp_path / 'out')
  assert _prepare(world_copy, out, '--min-detected-frames', '3') == 0
  with open(os.path.join(out, dr.REPORT)) as f:
    report = json.load(f)
  assert report['bad_video_reasons'] == {'bad_video': 1, 'few_detections': 1, 'no_person': 2}
  skipped = {b['video_id']: b for b in report['bad_videos']}
  assert skipped[jobs['train'][2].video_id]['message'].endswith('detected in 2 of ' +
                                                                str(len(os.listdir(folders[2]))) +
                                                                ' frames, fewer than '
                                                                'min_detected_frames 3')
  manifest = dr.read_manifest(out)
  assert manifest['splits']['train']['num_records'] == len(folders) - 3
  # The same videos with the default minimum (1): only the never-detected ones are skipped.
  again = str(tmp_path / 'again')
  assert _prepare(world_copy, again) == 0
  with open(os.path.join(again, dr.REPORT)) as f:
    assert json.load(f)['bad_video_reasons'] == {'bad_video': 1, 'no_person': 2}


def test_an_empty_result_exits_nonzero_with_the_reasons(world_copy, tmp_path, capsys):
  out = str(tmp_path / 'out')
  assert _prepare(world_copy, out, '--pose-dir', str(tmp_path / 'nope')) == 2
  err = capsys.readouterr().err
  jobs = dp.read_jobs(world_copy, with_ground_truth=True)[0]
  assert f'all {sum(map(len, jobs.values()))} videos were skipped (' in err
  assert 'keypoints ' in err
  assert os.path.isfile(os.path.join(out, dr.REPORT))  # what was written stays
  # One split empty: every test video's person lost.
  for job in jobs['test']:
    _blank(job.pose_dir)
  assert _prepare(world_copy, str(tmp_path / 'out2')) == 2
  err = capsys.readouterr().err
  assert 'split test ended empty' in err and 'no_person' in err


def test_a_damaged_shard_is_named_skipped_on_request_and_redone_on_resume(
    world_copy, tmp_path, caplog, capfd):
  from gesture_jax.configs import dynamic_skeletons
  from gesture_jax.tasks import dynamic_gestures as dg
  out = str(tmp_path / 'out')
  assert _prepare(world_copy, out, '--shards', '2') == 0
  manifest = dr.read_manifest(out)
  recorded = manifest['splits']['train']['checksums']
  shards = dr.list_shards(out, 'train')
  assert sorted(recorded) == [os.path.basename(p) for p in shards]
  assert [recorded[os.path.basename(p)]['sha256'] for p in shards
         ] == [dr.file_digest(p) for p in shards]
  config = dynamic_skeletons.get_config('tiny')
  config.data.prepared_dir = out
  prepared = dg.read_prepared(config)
  sources, _ = dg.open_splits(prepared)
  full = len(sources['train'])
  records = dr.read_shard(shards[0])
  before = [dr.read_shard(p) for p in shards]
  # Truncated to half: one line naming the shard and the command; nothing is read.
  with open(shards[0], 'r+b') as f:
    f.truncate(os.path.getsize(shards[0]) // 2)
  with pytest.raises(dr.RecordError) as e:
    dg.open_splits(prepared)
  message = str(e.value)
  assert message.startswith(f'{shards[0]}: damaged shard (') and 'when it was written' in message
  assert 'gesture-jax prepare' in message and 'skip_damaged_shards=True' in message
  assert '\n' not in message
  from gesture_jax.cli import main as cli_main
  assert cli_main([
      'train-dynamic', '--config', 'dynamic_skeletons:tiny', f'--config.data.prepared_dir={out}',
      '--workdir',
      str(tmp_path / 'run')
  ]) == 2
  err = capfd.readouterr().err
  assert 'damaged shard' in err and 'Exception ignored' not in err
  assert not os.path.exists(tmp_path / 'run' / 'summary.json')
  # Opted in: left out and counted.
  sources, indexes = dg.open_splits(prepared, skip_damaged=True)
  assert len(sources['train']) == full - len(records)
  (skipped,) = sources['train'].skipped_shards
  assert skipped['path'] == shards[0] and skipped['num_records'] == len(records)
  task = dg.build_task(config, prepared, sources, indexes)
  assert task.summary['damaged_shards']['train'][0]['num_records'] == len(records)
  # Deleted: named as missing.
  os.remove(shards[1])
  assert [d.problem for d in dr.check_shards(out, 'train', manifest)][1] == 'missing'
  with pytest.raises(dr.RecordError, match='2 damaged train shard'):
    dg.open_splits(prepared, skip_damaged=False)
  # Re-running prepare redoes the damaged and the missing shard (with a warning), to the
  # same records.
  with caplog.at_level('WARNING'):
    assert _prepare(world_copy, out, '--shards', '2') == 0
  assert any('damaged' in m and 'preparing it again' in m for m in caplog.messages)
  for p, want in zip(shards, before):
    got = dr.read_shard(p)
    assert [r['video_id'] for r in got] == [r['video_id'] for r in want]
    np.testing.assert_array_equal(got[0]['pose'], want[0]['pose'])
  assert dg.open_splits(dg.read_prepared(config))[0]['train'].skipped_shards == []
