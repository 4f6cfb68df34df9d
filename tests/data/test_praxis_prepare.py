"""`prepare praxis`: the thesis protocol's counts (ch. 4.6.3) on a fixture in the default
layout, mirrored keypoints and frames, and the command end to end on datasets/praxis/dummy_data."""

import json
import os

import numpy as np
import pytest

from gesture_jax import cli
from gesture_jax.data import dynamic_prepare as dp
from gesture_jax.data import praxis, praxis_prepare
from gesture_jax.data import dynamic_records as dr
from gesture_jax.pose import openpose

REPO = os.path.join(os.path.dirname(__file__), '..', '..')
DUMMY = os.path.join(REPO, 'datasets', 'praxis', 'dummy_data')
DYNAMIC = tuple(f'dyn{g:02d}' for g in range(14))
SUBJECTS = 64  # 60 subjects and 4 clinicians (ch. 4.2.2)
WIDTH = 96


def _kinect_line(rng):
  xy = rng.uniform(1, WIDTH - 2, (25, 2)).round(1)
  state = rng.integers(0, 3, (25, 1))
  return ' '.join(f'{v:g}' for v in np.concatenate([xy, state], 1).ravel())


@pytest.fixture(scope='module')
def thesis_sized(tmp_path_factory):
  """1,247 correct recordings of 14 dynamic gestures, plus incorrect and static ones."""
  root = tmp_path_factory.mktemp('praxis')
  rng = np.random.default_rng(0)
  takes = [(f's{i % SUBJECTS:02d}', DYNAMIC[i % 14], 'correct', i) for i in range(1247)]
  takes += [('s01', DYNAMIC[0], 'incorrect', 9000), ('s02', 'static03', 'correct', 9001)]
  for subject, gesture, rating, i in takes:
    folder = root / subject / gesture / rating
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f't{i}.avi').write_bytes(b'placeholder')  # check_videos='exists'
    (folder / f't{i}_skeleton.txt').write_text(_kinect_line(rng) + '\n')
  return praxis.make_config({'root': str(root), 'gestures': DYNAMIC, 'width': WIDTH})


def test_thesis_sizes():
  assert praxis_prepare.thesis_sizes(2494) == {'train': 1594, 'validation': 399, 'test': 501}
  # 8 x 501 / 2494 = 1.61 -> 2; (8 - 2) x 0.2 = 1.2 -> 1.
  assert praxis_prepare.thesis_sizes(8) == {'train': 5, 'validation': 1, 'test': 2}


def test_thesis_protocol_counts_and_mirrored_keypoints(thesis_sized, tmp_path):
  found = praxis_prepare.praxis_jobs(thesis_sized, str(tmp_path / 'kp'), protocol='thesis')
  assert found.bad == [] and found.gestures == DYNAMIC
  counts = {k: len(v) for k, v in found.jobs.items()}
  assert counts == {'train': 1594, 'validation': 399, 'test': 501}  # ch. 4.6.3
  jobs = [j for v in found.jobs.values() for j in v]
  assert len({j.video_id for j in jobs}) == 2494
  assert sum(j.mirror for j in jobs) == 1247 and {j.label for j in jobs} == set(range(14))
  assert not any('static' in j.video_id or 'incorrect' in j.video_id for j in jobs)
  # The thesis's split leaks: some recording is in train and its mirror in test.
  split_of = {j.video_id: s for s, v in found.jobs.items() for j in v}
  assert any(split_of[v] == 'train' and split_of[v + praxis_prepare.MIRROR_SUFFIX] == 'test'
             for v in split_of
             if not v.endswith(praxis_prepare.MIRROR_SUFFIX))
  job = next(j for j in jobs if j.mirror)
  original = next(j for j in jobs if j.video_id + praxis_prepare.MIRROR_SUFFIX == job.video_id)
  raw = praxis.kinect_v2_to_body25(
      praxis.read_kinect_v2(
          os.path.join(thesis_sized.root,
                       job.video_id.split('@')[0] + '_skeleton.txt')))
  kept = openpose.read_sequence(original.pose_dir, thresholds=None).pose
  flipped = openpose.read_sequence(job.pose_dir, thresholds=None).pose
  np.testing.assert_allclose(kept, raw, atol=1e-4)
  # x -> 95 - x and left <-> right: RShoulder (2) of the mirror is LShoulder (5) flipped.
  present = raw[0, 5, 2] > 0
  assert flipped[0, 2, 2] == raw[0, 5, 2]
  if present:
    assert flipped[0, 2, 0] == pytest.approx(WIDTH - 1 - raw[0, 5, 0], abs=1e-4)
  again = praxis_prepare.praxis_jobs(thesis_sized, str(tmp_path / 'kp'), protocol='thesis')
  assert again.jobs == found.jobs  # the same seed, the same split and files


def test_subject_protocol_keeps_people_and_mirrors_together(thesis_sized, tmp_path):
  found = praxis_prepare.praxis_jobs(thesis_sized, str(tmp_path / 'kp'), protocol='subject')
  subjects = {k: {j.subject for j in v} for k, v in found.jobs.items()}
  assert not subjects['train'] & subjects['test'] and not subjects['train'] & subjects['validation']
  assert {k: len(v) for k, v in subjects.items()} == {'train': 38, 'validation': 13, 'test': 13}
  split_of = {j.video_id: s for s, v in found.jobs.items() for j in v}
  assert all(
      split_of[v] == split_of[v.removesuffix(praxis_prepare.MIRROR_SUFFIX)] for v in split_of)
  with pytest.raises(ValueError, match='protocol must be one of'):
    praxis_prepare.split_samples([], 'official')


class _RowEmbedder:
  """Stands in for the CNN: each frame's embedding is its first row's red channel."""
  embedding_dim = 8

  def __call__(self, frames, center, side, angle):
    out = frames[:, 0, :self.embedding_dim, 0].astype(np.float32)[:, None].repeat(2, 1)
    return out, np.zeros(out.shape[:2], np.int32)


def test_a_mirrored_job_flips_its_frames_before_the_crops():
  config = praxis.make_config({'root': DUMMY, 'width': WIDTH})
  sample = praxis.read_praxis(config).samples[0]
  video = os.path.join(DUMMY, sample.path)
  rgb, count, _ = dp.open_video(video, decode=True)
  part = dp.PosePart({'length': count}, [], count, np.arange(count), (0, count), (np.zeros(
      (count, 2, 2)), np.ones((count, 2)), np.zeros((count, 2)), np.ones((count, 2), bool)))
  base = dict(video_id='v', rgb_path=video, pose_dir='', label=0, subject=0, split='train')
  part = part._replace(
      record={
          'pose': np.zeros((40, 129)), 'mask': np.zeros(40, bool), 'label': 0, 'subject': 0,
          'video_id': 'v', 'length': count
      })
  config_dp = dp.PrepareConfig()
  models = dp.Models(_RowEmbedder(), None)
  plain = dp.embed_part(part, dp.VideoJob(**base), config_dp, models)
  mirrored = dp.embed_part(part, dp.VideoJob(**base, mirror=True), config_dp, models)
  front = (40 - count) // 2
  np.testing.assert_array_equal(plain['emb_left'][front:front + count], rgb[:, 0, :8, 0])
  np.testing.assert_array_equal(mirrored['emb_left'][front:front + count], rgb[:, 0, ::-1][:, :8,
                                                                                           0])
  assert not np.array_equal(plain['emb_left'], mirrored['emb_left'])


def test_prepare_praxis_then_train_one_step(tmp_path, capsys):
  (tmp_path / 'praxis.json').write_text(json.dumps({'width': WIDTH}))
  out, run = str(tmp_path / 'prepared'), str(tmp_path / 'run')
  argv = [
      'prepare', 'praxis', '--manual-dir', DUMMY, '--praxis-config',
      str(tmp_path / 'praxis.json'), '--out', out, '--shards', '1'
  ]
  assert cli.main(argv) == 0
  manifest = json.load(open(os.path.join(out, 'manifest.json')))
  assert manifest['dataset'] == 'praxis'
  assert {
      k: len(dr.read_shard(p)) for k in ('train', 'validation', 'test')
      for p in dr.list_shards(out, k)
  } == {'train': 5, 'validation': 1, 'test': 2}
  assert manifest['class_names'] == ['gesture01', 'gesture02']
  assert cli.main(argv[:-2] + ['--protocol', 'official']) == 2
  assert "--protocol must be one of ('thesis', 'subject')" in capsys.readouterr().err
  assert cli.main([
      'train-dynamic', '--config',
      os.path.join(REPO, 'experiments', 'dynamic_praxis.py:quick'), '--workdir', run,
      f'--config.data.prepared_dir={out}', "--config.model.streams=('pose',)",
      '--config.data.num_classes=0', '--config.train.batch_size=4', '--config.phases.all.epochs=1'
  ]) == 0
  summary = json.load(open(os.path.join(run, 'summary.json')))
  assert 0.0 <= summary['test']['accuracy'] <= 1.0 and summary['test']['num_examples'] == 2
