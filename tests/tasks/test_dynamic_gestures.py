"""The dynamic-gesture task: curriculum, top-K, top-5, normalization, resume, config errors."""

import json
import math
import os

import jax
import numpy as np
import pytest

from gesture_jax import config as config_lib
from gesture_jax import plots
from gesture_jax.cli import main as cli_main
from gesture_jax.configs import dynamic_synthetic
from gesture_jax.data import dynamic_batches, dynamic_prepare
from gesture_jax.data import dynamic_records as dr
from gesture_jax.data import sequences
from gesture_jax.models import cnn_lstm
from gesture_jax.tasks import dynamic_gestures as dg
from gesture_jax.train import freeze, loop, steps

EMB = 8
HEAD_KEYS = [
    'params/classifier/bias', 'params/classifier/kernel', 'params/fc/bias', 'params/fc/kernel'
]


def _records(counts, seed, emb_dim=EMB, scale=1.0):
  """Learnable records: class-dependent means, random lengths (padded / trimmed to 40)."""
  rng = np.random.default_rng(seed)
  centers = np.random.default_rng(123).normal(size=(len(counts), dr.POSE_DIM + 2 * emb_dim))
  out = []
  for label, n in enumerate(counts):
    for _ in range(n):
      t = int(rng.integers(20, 50))
      x = (centers[label] + 0.3 * rng.normal(size=(t, centers.shape[1]))) * scale
      x40, mask = sequences.pad_or_trim(x.astype(np.float32), 40)
      out.append({
          'pose': x40[:, :dr.POSE_DIM], 'emb_left': x40[:, dr.POSE_DIM:dr.POSE_DIM + emb_dim],
          'emb_right': x40[:, dr.POSE_DIM + emb_dim:], 'hand_label': np.full(
              (40, 2), -1), 'mask': mask, 'label': label, 'subject': 0,
          'video_id': f'v{label}_{len(out)}', 'length': t
      })
  return out


def write_prepared(folder, counts, emb_dim=EMB, shards=2, seed=0):
  """A prepared folder as `gesture-jax prepare` writes it; counts: {split: [n per class]}."""
  os.makedirs(folder, exist_ok=True)
  splits, label_counts = {}, {}
  for k, (split, per_class) in enumerate(counts.items()):
    recs = _records(per_class, seed + k, emb_dim)
    order = np.random.default_rng(seed + 10 + k).permutation(len(recs))
    recs = [recs[i] for i in order]
    for s in range(shards):
      dr.write_shard(dr.shard_path(folder, split, s, shards), recs[s::shards])
    splits[split] = {'num_records': len(recs), 'num_shards': shards}
    label_counts[split] = {str(c): n for c, n in enumerate(per_class) if n}
  sequences.save_stats(os.path.join(folder, dr.STATS),
                       dynamic_prepare.compute_stats(folder, emb_dim), split='train')
  dr.write_manifest(
      folder, {
          'format_version': dr.FORMAT_VERSION, 'length': 40, 'embedding_dim': emb_dim, 'features': {
              'pose': {'shape': [40, dr.POSE_DIM], 'dtype': 'float32'}
          }, 'splits': splits, 'label_counts': label_counts, 'stats': dr.STATS
      })
  return str(folder)


def tiny_config(folder, **overrides):
  c = dynamic_synthetic.get_config('tiny')
  c.data.prepared_dir = str(folder)
  for key, value in overrides.items():
    node = c
    *parents, leaf = key.split('.')
    for p in parents:
      node = node[p]
    node[leaf] = value
  return c


# train: class 1 and 2 have 5 records, 0 and 3 have 4 (a tie), 4 has 2.
TRAIN_COUNTS = [4, 5, 5, 4, 2]
COUNTS = {'train': TRAIN_COUNTS, 'validation': [2, 2, 2, 2, 2], 'test': [2, 2, 2, 2, 2]}


@pytest.fixture(scope='module')
def folder(tmp_path_factory):
  return write_prepared(tmp_path_factory.mktemp('prepared'), COUNTS)


# ------------------------------------------------------------------------------------------------


def test_top_k_classes_ties_and_label_remapping():
  labels = [0] * 4 + [1] * 5 + [2] * 5 + [3] * 4 + [4] * 2 + [-1]  # -1: a bad record.
  # Counts 4, 5, 5, 4, 2: top-2 = {1, 2}; top-3 adds class 0 (ties with 3, lower id first).
  np.testing.assert_array_equal(dg.top_k_classes(labels, 2), [1, 2])
  np.testing.assert_array_equal(dg.top_k_classes(labels, 3), [0, 1, 2])
  np.testing.assert_array_equal(dg.top_k_classes([3, 3, 0, 2, 0, 2], 2), [0, 2])
  np.testing.assert_array_equal(dg.label_map([0, 1, 2], 5), [0, 1, 2, -1, -1])
  np.testing.assert_array_equal(dg.label_map([1, 4], 5), [-1, 0, -1, -1, 1])
  with pytest.raises(ValueError, match='only 5 classes'):
    dg.top_k_classes(labels, 6)


def test_holdout_split_sizes_as_keras_validation_split_and_seeded():
  # Keras's validation_split: the first int(n x (1 - f)) rows train, the rest validate.
  for n, f, sizes in ((10, 0.2, (8, 2)), (12210, 0.2, (9768, 2442)), (7, 0.5, (3, 4))):
    rows, held = dg.holdout_split(n, f, seed=0)
    assert (len(rows), len(held)) == sizes
    assert np.array_equal(np.sort(np.concatenate([rows, held])), np.arange(n))
    assert np.all(np.diff(rows) > 0) and np.all(np.diff(held) > 0)
  again = dg.holdout_split(100, 0.2, seed=3)
  assert all(np.array_equal(a, b) for a, b in zip(again, dg.holdout_split(100, 0.2, seed=3)))
  assert not np.array_equal(again[1], dg.holdout_split(100, 0.2, seed=4)[1])
  # A random subset, not the last rows.
  assert not np.array_equal(again[1], np.arange(80, 100))
  with pytest.raises(ValueError, match='leaves 0 to train and 1 to validate'):
    dg.holdout_split(1, 0.2, seed=0)


def test_top5_accuracy_hand_computed():
  logits = np.array(
      [
          [9, 8, 7, 6, 5, 4, 3],  # label 4: rank 4 -> in the top 5
          [9, 8, 7, 6, 5, 4, 3],  # label 5: rank 5 -> out
          [0, 1, 2, 3, 4, 5, 6],  # label 6: rank 0 -> in
          [1, 1, 1, 1, 1, 1, 0],  # label 6: 6 logits larger -> out
          [2, 2, 2, 2, 2, 2, 2],  # label 3: all tie -> in
      ],
      np.float32)
  labels = np.array([4, 5, 6, 6, 3])
  assert dg.top_k_accuracy(logits, labels, 5) == pytest.approx(3 / 5)
  assert dg.top_k_accuracy(logits, labels, 1) == pytest.approx(2 / 5)  # rows 2 and 4.
  assert dg.top_k_accuracy(logits, labels, 7) == 1.0


def test_record_source_random_access_and_bad_records(tmp_path, folder):
  source = dr.RecordSource(folder, 'train')
  assert len(source) == sum(TRAIN_COUNTS)
  every = dr.read_split(folder, 'train')  # Shard by shard, in order: the global index order.
  batch = source[[7, 0, 7, 19]]
  for key in ('pose', 'emb_left', 'mask', 'label'):
    np.testing.assert_array_equal(batch[key], every[key][[7, 0, 7, 19]])
  assert batch['emb_left'].dtype == np.float32 and 'video_id' not in batch
  index = source.scan()
  np.testing.assert_array_equal(index.labels, every['label'])
  assert index.valid_steps == int(every['mask'].sum()) and not index.bad
  # A NaN record and an empty one are listed (file and problem) and skipped.
  recs = _records([3], seed=5)
  recs[1]['pose'][recs[1]['mask'].argmax()] = np.nan
  recs[2]['mask'][:] = False
  bad_dir = tmp_path / 'bad'
  os.makedirs(bad_dir)
  dr.write_shard(dr.shard_path(bad_dir, 'train', 0, 1), recs)
  index = dr.RecordSource(bad_dir, 'train', emb_dim=EMB).scan()
  assert [i for i, _ in index.bad] == [1, 2]
  assert 'train-00000-of-00001.array_record[1]: pose has NaN' in index.bad[0][1]
  assert 'empty sequence' in index.bad[1][1]
  np.testing.assert_array_equal(index.good, [0])


class _CountingReader:
  """An ArrayRecord reader that counts the records read through it."""

  def __init__(self, reader, counts):
    self.reader, self.counts = reader, counts

  def read(self, indices):
    self.counts.append(len(indices))
    return self.reader.read(indices)

  def close(self):
    self.reader.close()


@pytest.mark.parametrize('cache', [True, False])
def test_record_source_memory_cache(folder, cache):
  every = dr.read_split(folder, 'train')
  n = len(every['label'])
  size = n * 4 * 40 * (dr.POSE_DIM + 2 * EMB + 2) + n * 256  # The split's decoded size.
  source = dr.RecordSource(folder, 'train', cache_bytes=size if cache else size - 1)
  counts = []
  source._readers = [_CountingReader(r, counts) for r in source._readers]
  first = source[[3, 1, 3, 5]]
  second = source[[5, 3, 0]]  # 5 and 3 again, 0 new.
  for key in ('pose', 'emb_left', 'emb_right', 'mask', 'label'):
    np.testing.assert_array_equal(first[key], every[key][[3, 1, 3, 5]])
    np.testing.assert_array_equal(second[key], every[key][[5, 3, 0]])
  # Cached, only record 0 is read again; else every requested record is read.
  assert sum(counts) == (4 + 1 if cache else 4 + 3)
  second['pose'][:] = np.nan  # A batch is a copy: the cache is not changed through it.
  np.testing.assert_array_equal(source[[5]]['pose'], every['pose'][[5]])


@pytest.mark.parametrize('kind', ['standardize', 'minmax'])
def test_normalization_uses_training_statistics(tmp_path, kind):
  from gesture_jax.pose import features
  root = write_prepared(tmp_path / 'p', COUNTS, shards=1)
  config = tiny_config(
      root, **{'data.normalize': kind, 'augment.mirror_prob': 0.0, 'model.mirror_average': False})
  train = dr.read_split(root, 'train')
  valid = train['mask']
  rows = train['pose'][valid].astype(np.float64)  # Valid training steps only, by numpy.
  if kind == 'standardize':
    shift, scale = rows.mean(0), rows.std(0)
  else:
    shift, scale = rows.min(0), rows.max(0) - rows.min(0)
  consts = dg.normalization_consts(dg.read_prepared(config), config)
  assert sorted(consts['shift']) == ['pose']  # Embeddings as stored by default.
  np.testing.assert_allclose(consts['shift']['pose'], shift, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(consts['scale']['pose'], scale, rtol=1e-5, atol=1e-5)
  # Mirrored training videos: the statistics of the valid steps and their mirror images.
  both = np.concatenate([rows, np.asarray(features.mirror_dynamic_129(rows))])
  mirrored = dg.normalization_consts(dg.read_prepared(config),
                                     tiny_config(root, **{'data.normalize': kind}))
  np.testing.assert_allclose(mirrored['shift']['pose'],
                             both.mean(0) if kind == 'standardize' else both.min(0), rtol=1e-4,
                             atol=1e-4)
  np.testing.assert_allclose(mirrored['scale']['pose'],
                             both.std(0) if kind == 'standardize' else both.max(0) - both.min(0),
                             rtol=1e-4, atol=1e-4)
  # A validation batch is normalized with the TRAINING statistics; padded steps stay 0.
  val = dr.read_split(root, 'validation')
  batch = {k: val[k] for k in dr.TRAIN_FIELDS}
  inputs, labels = jax.jit(dynamic_batches.make_preprocess(('pose', 'left', 'right')),
                           static_argnums=3)(None, batch, consts, False)
  want = (val['pose'] - shift) / scale
  want[~val['mask']] = 0.0
  np.testing.assert_allclose(inputs['pose'], want, rtol=1e-4, atol=1e-4)
  np.testing.assert_array_equal(inputs['left'], val['emb_left'])
  np.testing.assert_array_equal(labels, val['label'])
  # Other validation data (and the statistics recomputed as `prepare` does): same normalization.
  other = _records(COUNTS['validation'], seed=99, scale=10.0)
  dr.write_shard(dr.shard_path(root, 'validation', 0, 1), other)
  sequences.save_stats(os.path.join(root, dr.STATS), dynamic_prepare.compute_stats(root, EMB))
  again = dg.normalization_consts(dg.read_prepared(config), config)
  for part in ('shift', 'scale'):
    assert again[part]['pose'].tobytes() == consts[part]['pose'].tobytes()


def _perturbed(variables, seed):
  """Every leaf moved off its initial value (BatchNorm variances kept positive)."""
  rng = np.random.default_rng(seed)

  def move(path, x):
    x = np.asarray(x)
    noise = 0.05 * rng.normal(size=x.shape).astype(np.float32)
    return x * np.exp(noise) if path[-1].key == 'var' else x + noise

  return jax.tree_util.tree_map_with_path(move, variables)


def test_curriculum_head_swap_then_phase_1_and_phase_4_steps(folder):
  # One LSTM keeps the phase-4 compilation short; phases 1 and 4 do not depend on the count.
  config = tiny_config(folder, **{'model.lstm_widths': (16,)})
  prepared = dg.read_prepared(config)
  sources, indexes = dg.open_splits(prepared)
  classes = dg.top_k_classes(indexes['train'].labels, 2)
  pre_task = dg.build_task(config, prepared, sources, indexes, classes=classes)
  task = dg.build_task(config, prepared, sources, indexes)
  assert pre_task.model.num_classes == 2 and task.model.num_classes == 5
  inputs = dg.example_inputs(task.model, 40, batch=8)
  # "Trained" top-K variables: every leaf moved off its initial value.
  pretrained = _perturbed(cnn_lstm.host_init(pre_task.model, jax.random.key(1), inputs), 0)
  fresh = cnn_lstm.host_init(task.model, jax.random.key(2), inputs)
  merged, not_loaded = dg.load_pretrained(pretrained, fresh)
  assert not_loaded == HEAD_KEYS
  flat = lambda t: {k: np.asarray(v) for k, v in dg.common.flatten_with_paths(t).items()}
  got, pre, new = flat(merged), flat(pretrained), flat(fresh)
  for name, value in got.items():
    source = new if name in HEAD_KEYS else pre
    assert value.tobytes() == source[name].tobytes(), name
  # One step of phase 1 and of phase 4, built as the engine builds them from the config.
  batch = task.splits['train'][np.arange(8)]

  def one_step(phase):
    rules = [tuple(r) for r in config.phases[phase].rules]
    mask = freeze.trainable_mask(rules, merged['params'])
    tx = freeze.masked_optimizer(loop.make_optimizer(config.optim, num_steps=10), mask)
    state = {
        'params': merged['params'], 'batch_stats': merged['batch_stats'],
        'opt_state': tx.init(merged['params']), 'step': np.int32(0), 'rng': jax.random.PRNGKey(0)
    }
    step = jax.jit(
        steps.make_train_step(task.model.apply, tx, mask, freeze.frozen_blocks(mask),
                              task.preprocess))
    new_state, _ = step(state, batch, task.consts)
    return flat(jax.device_get(new_state['params'])), flat(jax.device_get(new_state['batch_stats']))

  before_p = flat(merged['params'])
  before_s = flat(merged['batch_stats'])
  params, stats = one_step('head')
  for name, value in params.items():
    changed = value.tobytes() != before_p[name].tobytes()
    assert changed == name.startswith(('fc/', 'classifier/')), name
  for name, value in stats.items():  # Every BatchNorm is in a frozen block.
    assert value.tobytes() == before_s[name].tobytes(), name
  params, stats = one_step('all')
  for name, value in params.items():
    assert value.tobytes() != before_p[name].tobytes(), name
  for name, value in stats.items():
    assert value.tobytes() != before_s[name].tobytes(), name


def test_train_dynamic_curriculum_end_to_end_and_pretraining_not_redone(
    tmp_path, folder, monkeypatch):
  # One LSTM and the head phase only (the step test checks the phases): few slow compilations.
  config = tiny_config(folder, phase_order=('head',), **{'model.lstm_widths': (16,)})
  workdir = str(tmp_path / 'run')
  summary = dg.train_dynamic(config, workdir)
  cur = summary['curriculum']
  # The real top-2 checkpoint: exactly the swapped head is not loaded.
  assert cur['not_loaded'] == HEAD_KEYS and cur['classes'] == [1, 2]
  assert cur['train_counts'] == [5, 5] and not cur['pretrain_reused']
  pre_dir = os.path.join(workdir, 'pretrain_top2')
  with open(os.path.join(pre_dir, 'top_k.json')) as f:
    top_k = json.load(f)
  assert top_k['new_label'] == {'1': 0, '2': 1}
  with open(os.path.join(pre_dir, 'summary.json')) as f:
    pre_summary = json.load(f)
  assert pre_summary['classes'] == ['class_1', 'class_2']
  # The sub-run saw only the 10 training records of classes 1 and 2 (ch. 4.7): a 0.2 hold-out
  # of them (2) validates, 8 train (1 step of 8); the validation split is not used.
  train_labels = dr.read_split(folder, 'train')['label']
  held = top_k['holdout_records']
  assert top_k['validation_split'] == 0.2 and len(held) == 2
  assert set(train_labels[held]) <= {1, 2}
  assert pre_summary['validation']['num_examples'] == 2 and pre_summary['final_step'] == 1
  assert summary['num_classes'] == 5 and summary['num_test'] == 10
  test = summary['test']
  assert test['top5_accuracy'] == 1.0  # 5 classes: every label is within the top 5.
  assert 0.0 <= test['accuracy'] <= 1.0 and len(test['per_class']) == 5
  assert summary['phases'] == ['head'] and summary['final_step'] == 2  # 20 // 8 steps.
  for name in ('curves.png', 'curves_curriculum.png', 'confusion_matrix_test.png'):
    assert os.path.getsize(os.path.join(workdir, name)) > 0
  assert os.path.isfile(os.path.join(pre_dir, 'curves.png'))
  with open(os.path.join(workdir, 'summary.json')) as f:
    saved = json.load(f)
  assert saved['curriculum']['not_loaded'] == HEAD_KEYS
  assert saved['test']['top5_accuracy'] == 1.0
  # The run as robot code loads it: the best checkpoint with the training normalization,
  # against the model applied by hand to the pose standardized in numpy from stats.json.
  from gesture_jax import inference
  from gesture_jax.inference import runs
  clf = inference.load_dynamic_classifier(workdir)
  records = dr.read_split(folder, 'test')
  labels, probs = clf(records['pose'], records['emb_left'], records['emb_right'], records['mask'])
  assert clf.class_names == tuple(summary['classes'])
  assert np.mean(labels == records['label']) == pytest.approx(test['accuracy'])
  with open(os.path.join(folder, dr.STATS)) as f:
    pose_stats = sequences.FeatureStats(
        **{
            k: np.asarray(v, np.float32)
            for k, v in json.load(f)['features']['pose'].items()
            if k != 'count'
        }, count=0)
  # The tiny config mirrors training videos: the statistics with the mirror images.
  pose_stats = dynamic_batches.mirrored_stats({'pose': pose_stats})['pose']
  std = pose_stats.std
  pose = (records['pose'] - pose_stats.mean) / np.where(std < sequences.MIN_SCALE, 1.0, std)
  pose = np.where(records['mask'][..., None], pose, 0.0)
  variables, _ = runs.read_run(workdir)
  model = dg.build_model(config, 5, dg.read_prepared(config))
  logits, _ = model.apply(
      variables, {
          'pose': pose, 'left': records['emb_left'].astype(np.float32),
          'right': records['emb_right'].astype(np.float32), 'mask': records['mask']
      })
  np.testing.assert_allclose(probs, jax.nn.softmax(logits, -1), rtol=1e-4, atol=1e-6)
  # Again: the finished pretraining is not redone (its best checkpoint is only restored).
  ran = []
  monkeypatch.setattr(loop, 'train_and_evaluate', lambda *a, **k: ran.append(a[1]))
  prepared = dg.read_prepared(config)
  sources, indexes = dg.open_splits(prepared, workdir)
  again = dg.run_pretraining(config, workdir, prepared, sources, indexes)
  assert ran == [] and again['reused'] and again['summary'] == pre_summary
  assert set(again['variables']) == {'params', 'batch_stats'}


def test_mirror_labels_swap_pairs_and_respect_the_top_k_subset():
  names = ('wave', 'swipe_left', 'swipe_right', 'clap', 'point')
  swap = (('swipe_left', 'swipe_right'),)
  np.testing.assert_array_equal(dg.mirror_labels(names, swap), [0, 2, 1, 3, 4])
  # Top-K subset [1, 2, 4] (labels 0, 1, 2): the swipes swap inside the subset.
  np.testing.assert_array_equal(dg.mirror_labels(names, swap, [1, 2, 4]), [1, 0, 2])
  # Partner outside the subset: -1, never mirrored.
  np.testing.assert_array_equal(dg.mirror_labels(names, swap, [0, 1, 3]), [0, -1, 2])
  with pytest.raises(config_lib.ConfigError, match=r"\['swipe_up'\] not among the classes"):
    dg.mirror_labels(names, (('swipe_left', 'swipe_up'),))


def test_mirror_average_builds_the_label_permutation(folder):
  config = tiny_config(
      folder, **{'model.mirror_average': True, 'augment.mirror_swap': (('class_1', 'class_3'),)})
  prepared = dg.read_prepared(config)
  model = dg.build_model(config, prepared.num_classes, prepared)
  assert model.mirror_labels == (0, 3, 2, 1, 4)
  # A top-K subset with class_1 but not class_3: no averaging (the pretraining).
  assert dg.build_model(config, 3, prepared, classes=[1, 2, 0]).mirror_labels == ()
  assert dg.build_model(config, 2, prepared, classes=[3, 1]).mirror_labels == (1, 0)
  assert dg.build_model(tiny_config(folder, **{'model.mirror_average': False}), 5,
                        prepared).mirror_labels == ()
  # The normalization is symmetrized with mirror averaging (and with mirror_prob).
  sym = dg.normalization_consts(prepared, config)['shift']['pose']
  plain = dg.normalization_consts(
      prepared, tiny_config(folder, **{'augment.mirror_prob': 0.0,
                                       'model.mirror_average': False}))['shift']['pose']
  np.testing.assert_allclose(sym,
                             dynamic_batches.mirrored_stats(prepared.stats)['pose'].mean, rtol=1e-6)
  assert not np.allclose(sym, plain)


def test_config_and_folder_errors_name_the_key_or_file(tmp_path, folder):
  config = tiny_config(folder)
  config.curriculum.topk = 3  # A typo in an experiment file.
  with pytest.raises(config_lib.ConfigError,
                     match=r"config.curriculum has unknown keys \['topk'\]"):
    dg.validate_config(config)
  for key, value, message in (('augment.mirror_prob', 1.5, 'mirror_prob=1.5 must be a number'),
                              ('augment.mirror_swap', ('a', 'b'), 'must be pairs of class names'),
                              ('augment.mirror_swap', (('a', 'b'), ('b', 'c')),
                               'names a class twice'), ('augment.time_warp', -0.1,
                                                        r'time_warp=-0.1 must be a number'),
                              ('data.cache_gib', -1.0, r'cache_gib=-1.0 must be a number >= 0')):
    with pytest.raises(config_lib.ConfigError, match=message):
      dg.validate_config(tiny_config(folder, **{key: value}))
  with pytest.raises(config_lib.ConfigError, match=r"\['swipe'\] not among the classes"):
    dg.read_prepared(tiny_config(folder, **{'augment.mirror_swap': (('class_0', 'swipe'),)}))
  pose_only = write_prepared(tmp_path / 'pose_only', COUNTS, emb_dim=0, shards=1)
  with pytest.raises(config_lib.ConfigError,
                     match=r'config.model.streams=.*manifest.json has embedding_dim 0'):
    dg.validate(tiny_config(pose_only), str(tmp_path / 'w'))
  dg.validate(tiny_config(pose_only, **{'model.streams': ('pose',)}), str(tmp_path / 'w'))
  with pytest.raises(config_lib.ConfigError, match='config.curriculum.top_k=5 must be smaller'):
    dg.read_prepared(tiny_config(folder, **{'curriculum.top_k': 5}))
  with pytest.raises(config_lib.ConfigError, match=r'label_counts has label 4, outside 0..3'):
    dg.read_prepared(tiny_config(folder, **{'data.num_classes': 4}))
  os.remove(os.path.join(pose_only, dr.STATS))
  with pytest.raises(FileNotFoundError, match='stats.json: no training statistics'):
    dg.read_prepared(tiny_config(pose_only, **{'model.streams': ('pose',)}))
  # The command line: one line naming the key, exit status 2, before any work.
  code = cli_main([
      'train-dynamic', '--config', 'dynamic_synthetic:tiny', f'--config.data.prepared_dir={folder}',
      '--config.curriculum.top_kk=3', '--workdir',
      str(tmp_path / 'cli')
  ])
  assert code == 2


def test_confusion_png_readable_at_249_classes(tmp_path):
  from PIL import Image
  ticks = plots.confusion_ticks(249)
  np.testing.assert_array_equal(ticks, np.arange(0, 249, 5))  # ceil(249 / 50) = 5: 50 labels.
  np.testing.assert_array_equal(plots.confusion_ticks(30), np.arange(30))
  rng = np.random.default_rng(0)
  cm = rng.integers(0, 3, (249, 249)) + np.diag(rng.integers(10, 30, 249))
  path = str(tmp_path / 'cm249.png')
  plots.save_confusion_png(cm, [f'class_{i}' for i in range(249)], path)
  assert Image.open(path).size == (12 * 150, 11 * 150)  # Not 0.6 inch a class (~18,000 px).
  small = str(tmp_path / 'cm10.png')
  plots.save_confusion_png(np.eye(10, dtype=int), [str(i) for i in range(10)], small)
  assert Image.open(small).size == (math.floor(
      (0.6 * 10 + 2) * 120), math.floor((0.6 * 10 + 1.5) * 120))


def test_a_checkpoint_write_failure_is_one_line(tmp_path):
  """A file size limit (``ulimit -f``, as a full disk would) when the first checkpoint is written:
  one line naming the checkpoint folder and the cause, exit 1, none of orbax's threads' reports,
  and no unfinished step folder left (issue 27 item 8)."""
  import resource
  import subprocess
  import sys
  folder = write_prepared(tmp_path / 'prep', COUNTS)
  workdir = tmp_path / 'run'

  def limit():
    resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

  proc = subprocess.run([
      sys.executable, '-c', 'import sys; from gesture_jax.cli import main; sys.exit(main())',
      'train-dynamic', '--config', 'dynamic_synthetic:tiny', f'--config.data.prepared_dir={folder}',
      '--workdir',
      str(workdir)
  ], preexec_fn=limit, capture_output=True, text=True, timeout=600, check=False)
  assert proc.returncode == 1, proc.stderr[-3000:]
  errors = [line for line in proc.stderr.splitlines() if 'error' in line.lower()]
  assert len(errors) == 1, proc.stderr[-3000:]
  assert errors[0].startswith('gesture-jax train-dynamic: error: writing under')
  assert 'cannot write the checkpoint: File too large (EFBIG)' in errors[0]
  assert 'Traceback' not in proc.stderr and 'Event loop is closed' not in proc.stderr
  assert not [p for p in workdir.rglob('*') if '.orbax-checkpoint-tmp' in p.name]
