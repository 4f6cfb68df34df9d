"""Batching across epochs, in a thread or in grain worker processes: the same batches."""

import pickle

import numpy as np
import pytest

from gesture_jax.data import dynamic_records as dr
from gesture_jax.data import pipeline
from gesture_jax.data import sequences


def _reference(n, batch_size, seed, start, stop, rows=None):
  """The batches of steps start..stop-1, epoch by epoch, from `epoch_order` (a slow loop)."""
  per_epoch = n // batch_size
  out = []
  for step in range(start, stop):
    epoch, b = divmod(step, per_epoch)
    idx = pipeline.epoch_order(n, seed, epoch)[b * batch_size:(b + 1) * batch_size]
    out.append(idx if rows is None else idx[rows])
  return out


def _ids(batches):
  return [b['i'].tolist() for b in batches]


@pytest.fixture(scope='module')
def source():
  return pipeline.ArraySource({'i': np.arange(37), 'x': np.arange(37 * 3.).reshape(37, 3)})


def test_steps_cross_epochs_in_each_epochs_own_order(source):
  # 37 examples, batches of 8: 4 steps an epoch (5 examples dropped); steps 6..13
  # cover the end of epoch 1, epoch 2 and the start of epoch 3.
  got = list(pipeline.iterate_steps(source, 8, seed=5, start=6, stop=14))
  assert _ids(got) == [r.tolist() for r in _reference(37, 8, 5, 6, 14)]
  np.testing.assert_array_equal(got[0]['x'][:, 0], 3 * got[0]['i'])
  # The step's batch is the one iterate_batches yields in that epoch.
  epoch2 = list(pipeline.iterate_batches(source, 8, seed=5, epoch=2, prefetch=0))
  assert _ids(got[2:6]) == _ids(epoch2)
  assert pipeline.StepBatches(source, 8, 5)(9)['i'].tolist() == got[3]['i'].tolist()


def test_worker_processes_give_the_same_batches_in_the_same_order(source):
  rows = slice(4, 8)  # process 1 of 2
  threaded = list(pipeline.iterate_steps(source, 8, seed=5, start=3, stop=17, rows=rows))
  workers = list(pipeline.iterate_steps(source, 8, seed=5, start=3, stop=17, rows=rows, workers=2))
  assert _ids(workers) == _ids(threaded) == [r.tolist() for r in _reference(37, 8, 5, 3, 17, rows)]
  for a, b in zip(workers, threaded):
    np.testing.assert_array_equal(a['x'], b['x'])


def _write_records(folder, n, shards=3):
  rng = np.random.default_rng(0)
  records = []
  for k in range(n):
    pose, mask = sequences.pad_or_trim(rng.normal(size=(30, dr.POSE_DIM)).astype(np.float32), 40)
    records.append({
        'pose': pose, 'emb_left': np.full((40, 4), k, np.float32), 'emb_right': np.zeros(
            (40, 4)), 'hand_label': np.full((40, 2), -1), 'mask': mask, 'label': k % 5,
        'subject': 0, 'video_id': f'v{k}', 'length': 30
    })
  for s in range(shards):
    dr.write_shard(dr.shard_path(folder, 'train', s, shards), records[s::shards])
  return records


def test_record_source_reopens_its_shards_when_pickled(tmp_path):
  _write_records(tmp_path, 20)
  source = dr.RecordSource(tmp_path, 'train', length=40, emb_dim=4)
  copy = pickle.loads(pickle.dumps(source))
  assert len(copy) == len(source) == 20 and copy.shards == source.shards
  a, b = source[[7, 0, 19, 7]], copy[[7, 0, 19, 7]]
  assert a.keys() == b.keys()
  for key in a:
    np.testing.assert_array_equal(a[key], b[key])
  source.close()  # The copy has readers of its own.
  np.testing.assert_array_equal(copy[[0]]['pose'], a['pose'][1:2])
  copy.close()


def test_workers_read_array_record_shards_as_the_thread_does(tmp_path):
  _write_records(tmp_path, 24)
  source = dr.RecordSource(tmp_path, 'train', length=40, emb_dim=4)
  threaded = list(pipeline.iterate_steps(source, 6, seed=1, start=2, stop=10))
  workers = list(pipeline.iterate_steps(source, 6, seed=1, start=2, stop=10, workers=2))
  assert len(workers) == len(threaded) == 8
  for a, b in zip(workers, threaded):
    assert a.keys() == b.keys()
    for key in a:
      np.testing.assert_array_equal(a[key], b[key])
  # The embeddings were written as the record's number: the order is the reference's.
  got = [w['emb_left'][:, 0, 0].astype(int).tolist() for w in workers]
  order = [[_global_to_record(i, 24, 3) for i in r] for r in _reference(24, 6, 1, 2, 10)]
  assert got == order
  source.close()


def _global_to_record(index, n, shards):
  """The record number at global `index` when records k were written to shard k % shards."""
  sizes = [len(range(s, n, shards)) for s in range(shards)]
  for s, size in enumerate(sizes):
    if index < size:
      return s + shards * index
    index -= size
  raise IndexError(index)


class _Failing:
  """A source whose example 11 is a bad file."""

  def __init__(self, n):
    self.n = n

  def __len__(self):
    return self.n

  def __getitem__(self, indices):
    indices = np.asarray(indices)
    if 11 in indices:
      raise ValueError('/data/hands/0011.png: not a PNG file (truncated)')
    return {'i': indices}


@pytest.mark.parametrize('workers', [0, 2])
def test_an_error_in_a_batch_reaches_the_training_process_with_its_message(workers):
  with pytest.raises(Exception, match=r'0011\.png: not a PNG file'):
    list(
        pipeline.iterate_steps(_Failing(16), 4, seed=0, shuffle=False, start=0, stop=4,
                               workers=workers))


def test_bad_arguments_are_errors(source):
  with pytest.raises(ValueError, match='workers must be an integer >= 0'):
    pipeline.iterate_steps(source, 8, stop=3, workers=-1)
  with pytest.raises(ValueError, match='larger than the data source'):
    pipeline.iterate_steps(source, 64, stop=3)
  with pytest.raises(ValueError, match='empty data source'):
    pipeline.iterate_steps(pipeline.ArraySource({'i': np.zeros(0)}), 8, stop=3)
