"""The dynamic-gesture pipeline (thesis ch. 4.4-4.7): prepared records -> CNN-LSTM -> curriculum.

    >>> config = load_config('dynamic_synthetic:quick',
    ...                      ['--config.data.prepared_dir=data/dynamic_prepared'])
    >>> summary = train_dynamic(config, 'checkpoints/dynamic')
    >>> summary['test']['accuracy'], summary['test']['top5_accuracy']
    >>> summary['curriculum']['not_loaded']     # ['params/classifier/bias', ..., 'params/fc/kernel']
    >>> result = evaluate_run('checkpoints/dynamic')          # again, from the run folder

`train_dynamic` reads a folder made by ``gesture-jax prepare``
(`gesture_jax.data.dynamic_records`: 40-step records of the 129-d pose and
the two hands' embeddings, ``manifest.json``, ``stats.json`` of the
training split) through random-access sources (nothing is loaded whole),
normalizes the pose with the TRAINING statistics inside the jitted step
(padded steps stay 0), optionally mirrors training videos left-right
(``config.augment``: `gesture_jax.data.dynamic_batches`, with the
direction-dependent classes relabelled) and trains
`gesture_jax.models.cnn_lstm.CNNLSTM` with the shared engine
(`gesture_jax.train.loop`).

The curriculum of ch. 4.6.2 / 4.7, all of it in the config:

  1. ``curriculum.top_k`` = K > 0: a sub-run in ``<workdir>/pretrain_top<K>/``
     on the K classes with the most training records (ties: the lower class
     id first; labels remapped to 0..K-1 in class-id order, the mapping in
     ``top_k.json``), one phase with everything trainable at
     ``curriculum.pretrain.learning_rate`` (thesis 1e-5) for
     ``curriculum.pretrain.epochs``, validated on a hold-out of
     ``curriculum.pretrain.validation_split`` (thesis 0.2) of the top-K
     TRAINING records (`holdout_split`, drawn from ``config.seed``; saved in
     ``top_k.json``), not on the validation split. A finished sub-run (its
     ``summary.json`` exists) is not redone; an unfinished one resumes.
  2. The main run in ``<workdir>/``: all classes, initialized from the
     sub-run's best checkpoint by ``models.common.merge_params(...,
     dont_load=cnn_lstm.HEAD_DONT_LOAD)``: the FC layer and the classifier
     are new (ch. 4.7), the keys not loaded are logged and saved in
     ``summary.json`` (``curriculum.not_loaded``). Then the phases of
     ``phase_order`` (thesis: the 4 unfreezing phases of
     ``cnn_lstm.phase_rules``) with Adam, lr 1e-3, Keras-style decay 1e-3.
     ``top_k`` = 0 trains from scratch through the same phases.

Evaluation of the best checkpoint on validation and test: top-1, top-5,
per-class accuracy, ``confusion_matrix_<split>.png`` (readable at 249
classes), ``curves.png`` with the phase boundaries (Fig. 4.10), the
sub-run's own curves and ``curves_curriculum.png`` (pretraining, then the
phases, on one step axis).

Bad records (undecodable, wrong shapes, NaN, empty) are found by one scan of
each split (cached in ``<workdir>/record_index.json``), skipped and counted
(``summary.json``: ``bad_records``).

Why one module: like big_vision's ``train.py``, the task reads top to
bottom in the order a run happens: config check, the prepared folder and
its sources, normalization, the model, the top-K pretraining, the head
swap, the phases, evaluation and the curves. The helpers are steps of that
run; only its entry points (`base_config`, `set_phases`, `validate_config`,
`train_dynamic`, `evaluate_run`) are used elsewhere. The shared engine is
`gesture_jax.train.loop`, and what happens to a batch inside the step
(mirroring, replay speed, normalization) is `gesture_jax.data.dynamic_batches`.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import logging
import os
import re
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from gesture_jax import config as config_lib
from gesture_jax import files, plots, precision
from gesture_jax.data import dynamic_batches
from gesture_jax.data import dynamic_records as records_lib
from gesture_jax.data import sequences
from gesture_jax.models import cnn_lstm, common
from gesture_jax.train import distributed, early_stopping, freeze, loop
from gesture_jax.train import metrics as metrics_lib

log = logging.getLogger(__name__)

SPLITS = ('train', 'validation', 'test')
TOP5 = 5
INDEX_FILE = 'record_index.json'
TOP_K_FILE = 'top_k.json'
PRETRAIN_PHASE = 'pretrain'
HOLDOUT_STREAM = 0x686f6c64  # 'hold': the hold-out's random stream of config.seed.

# Every key of each config block, with its default (`base_config`).
DATA_KEYS = dict(
    prepared_dir='',  # The folder of `gesture-jax prepare` (manifest.json, stats.json, shards).
    normalize='standardize',  # Pose features: 'standardize' | 'minmax' (training statistics).
    normalize_embeddings=False,  # Also standardize / min-max the hand embeddings.
    num_classes=0,  # 0 = from the class names, else from the manifest's largest label.
    classes_file='',  # One class name a line; '' = <prepared_dir>/classes.txt if present.
    # A shard that is not as prepare wrote it (missing, truncated, altered) stops
    # the run; True trains without it, counted in summary.json (damaged_shards).
    skip_damaged_shards=False,
    # The split protocol the folder must have been prepared with (its manifest's
    # 'protocol': `prepare --protocol`), e.g. 'thesis'; '' = any.
    protocol='',
    # A split whose decoded records fit in this many GiB stays in memory after
    # its first epoch (the demo's: ~0.1 GiB; IsoGD's ~12 GiB train split is
    # read from disk each epoch unless this is raised); 0 = always from disk.
    cache_gib=2.0,
)
MODEL_KEYS = dict(
    streams=cnn_lstm.STREAMS,
    pose_widths=(256,),  # Dense(256) on the pose (as the author's script) ...
    hand_widths=(1024,),  # ... and Dense(1024) on each hand (the script has none: ()).
    fusion_widths=(),
    lstm_widths=(1024, 1024, 1024),  # ch. 4.5.3: 3 stacked LSTMs (GRUs with cell='gru').
    head_width=1024,
    first_dropout=0.85,  # ch. 4.7.
    dropout_rate=0.5,
    batch_norm=True,
    bn_momentum=0.99,
    use_mask=False,  # Off reproduces the thesis (padded steps are frames).
    dtype='float32',
    unroll=1,
    # Inference averages each video's and its mirror image's class
    # log-probabilities (``cnn_lstm.CNNLSTM.mirror_labels``, the pairs of
    # ``augment.mirror_swap``); the pose statistics are then symmetrized.
    mirror_average=False,
    # The author's script's architecture (``cnn_lstm.CNNLSTM``'s attributes;
    # experiments/dynamic_chalearn.py:author_script sets them); these
    # defaults are the thesis text's.
    cell='lstm',
    reset_after=False,
    recurrent_activation='sigmoid',
    recurrent_dropout=0.0,
    concat_order=(),
    batch_norm_last=False,
    fusion_batch_norm=None,  # None: batch_norm.
    fusion_dropout=None,  # None: dropout_rate.
    rnn_batch_norm=False,
    last_state_dropout=True,
    head_batch_norm=False,
)
PRETRAIN_KEYS = dict(
    epochs=10,
    learning_rate=1e-5,  # ch. 4.7: the top-47 run.
    decay=0.0,
    early_stopping_patience=0,  # Validations without improvement; 0 = off.
    # ch. 4.7: "pre-train our CNN-LSTM with a validation split of 0.2": the
    # sub-run validates on this fraction of the top-K TRAINING records (a
    # random subset drawn from config.seed, `holdout_split`) and trains on the
    # rest; the main validation split is not used. 0 = train on all of them
    # and validate on the main validation split's top-K records.
    validation_split=0.2,
)
AUGMENT_KEYS = dict(
    # Training videos mirrored left-right with this probability (thesis: Praxis
    # mirroring): the pose vectors by `features.mirror_dynamic_129`, the hand
    # embeddings swapped (the static CNN trains with horizontal flips, so a
    # mirrored hand embeds about as the other hand does).
    mirror_prob=0.0,
    # Pairs of class names whose meaning swaps in a mirror image (e.g.
    # ('swipe_left', 'swipe_right')); every other class keeps its label.
    mirror_swap=(),
    # Training videos replayed at a random speed
    # (`dynamic_batches.time_warp_batch`): rates log-uniform in
    # [1 / (1 + w), 1 + w] for this w; 0 = off. People perform a gesture at
    # different speeds; the records hold one speed per video.
    time_warp=0.0,
)
TOP_LEVEL_KEYS = ('seed', 'data', 'model', 'curriculum', 'augment', 'train', 'optim', 'phase_order',
                  'phases', 'checkpoint', 'distributed')


@dataclasses.dataclass(frozen=True)
class Prepared:
  """What a prepared folder holds, checked against the config (`read_prepared`).

  Attributes:
    folder: the prepared folder.
    manifest: its manifest.json.
    stats: training-split ``FeatureStats`` by feature name (stats.json).
    class_names: one per class.
    pose_dim: width of the pose vectors (129).
    emb_dim: width of the hand embeddings (0: pose-only data).
    length: steps per record (40).
  """
  folder: str
  manifest: dict
  stats: dict
  class_names: tuple[str, ...]
  pose_dim: int
  emb_dim: int
  length: int

  @property
  def num_classes(self) -> int:
    return len(self.class_names)


# ------------------------------------------------------------------------------------------------
# Config and data checks: before any long work.
# ------------------------------------------------------------------------------------------------


def _check_keys(block, valid: Sequence[str], where: str) -> None:
  unknown = sorted(set(block.keys()) - set(valid))
  if unknown:
    raise config_lib.ConfigError(f'{where} has unknown keys {unknown}; valid: {sorted(valid)}')


def validate_config(config: ml_collections.ConfigDict) -> None:
  """Checks the keys and values of a dynamic-gesture config (no files are read).

  Raises:
    ConfigError: one line naming the key and the problem.
  """
  _check_keys(config, TOP_LEVEL_KEYS, 'config')
  for name in ('data', 'model', 'curriculum'):
    if name not in config:
      raise config_lib.ConfigError(f'config.{name} is missing')
  _check_keys(config.data, DATA_KEYS, 'config.data')
  _check_keys(config.model, MODEL_KEYS, 'config.model')
  _check_keys(config.curriculum, ('top_k', 'pretrain'), 'config.curriculum')
  _check_keys(config.curriculum.get('pretrain', {}), PRETRAIN_KEYS, 'config.curriculum.pretrain')
  _check_augment(config.get('augment', {}))
  distributed.settings(config, environ={})  # its keys and values (the environment: at start)
  cache = config.data.get('cache_gib', DATA_KEYS['cache_gib'])
  if isinstance(cache, bool) or not isinstance(cache, (int, float)) or not cache >= 0:
    raise config_lib.ConfigError(f'config.data.cache_gib={cache!r} must be a number >= 0')
  if config.data.get('normalize', 'standardize') not in sequences.KINDS:
    raise config_lib.ConfigError(f'config.data.normalize must be one of {sequences.KINDS}, got '
                                 f'{config.data.normalize!r}')
  streams = tuple(config.model.get('streams', cnn_lstm.STREAMS))
  if (not streams or set(streams) - set(cnn_lstm.STREAMS) or
      streams != tuple(s for s in cnn_lstm.STREAMS if s in streams)):
    raise config_lib.ConfigError(f'config.model.streams must be distinct names from '
                                 f'{cnn_lstm.STREAMS}, in that order, got {streams}')
  if not tuple(config.model.get('lstm_widths', MODEL_KEYS['lstm_widths'])):
    raise config_lib.ConfigError('config.model.lstm_widths is empty; at least one LSTM is needed')
  if config.model.get('cell', 'lstm') not in cnn_lstm.CELLS:
    raise config_lib.ConfigError(f'config.model.cell must be one of {cnn_lstm.CELLS}, got '
                                 f'{config.model.cell!r}')
  precision.compute_dtype(config.model.get('dtype', 'float32'), key='model.dtype')
  top_k = config.curriculum.get('top_k', 0)
  if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 0 or top_k == 1:
    raise config_lib.ConfigError(f'config.curriculum.top_k={top_k!r} must be 0 (no pretraining) '
                                 'or an integer >= 2')
  if top_k:
    pre = config.curriculum.pretrain
    for key in ('epochs', 'early_stopping_patience'):
      value = pre.get(key, PRETRAIN_KEYS[key])
      if isinstance(value, bool) or not isinstance(value, int) or value < (key == 'epochs'):
        raise config_lib.ConfigError(f'config.curriculum.pretrain.{key}={value!r} must be an '
                                     f'integer >= {int(key == "epochs")}')
    lr = pre.get('learning_rate', PRETRAIN_KEYS['learning_rate'])
    if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not lr > 0:
      raise config_lib.ConfigError(f'config.curriculum.pretrain.learning_rate={lr!r} must be a '
                                   'positive number')
    split = pre.get('validation_split', PRETRAIN_KEYS['validation_split'])
    if isinstance(split, bool) or not isinstance(split, (int, float)) or not 0 <= split < 1:
      raise config_lib.ConfigError(f'config.curriculum.pretrain.validation_split={split!r} must '
                                   'be a number in [0, 1) (the thesis: 0.2)')
    loop.validate_config(pretrain_config(config))
  loop.validate_config(config)


def _check_augment(augment) -> None:
  _check_keys(augment, AUGMENT_KEYS, 'config.augment')
  p = augment.get('mirror_prob', 0.0)
  if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0 <= p <= 1:
    raise config_lib.ConfigError(f'config.augment.mirror_prob={p!r} must be a number in [0, 1]')
  pairs = augment.get('mirror_swap', ())
  if isinstance(pairs, str) or not all(
      isinstance(pair, (list, tuple)) and len(pair) == 2 and all(isinstance(n, str)
                                                                 for n in pair)
      for pair in pairs):
    raise config_lib.ConfigError(f'config.augment.mirror_swap={pairs!r} must be pairs of class '
                                 "names, e.g. (('swipe_left', 'swipe_right'),)")
  names = [n for pair in pairs for n in pair]
  if len(set(names)) != len(names):
    raise config_lib.ConfigError(f'config.augment.mirror_swap={pairs!r} names a class twice')
  w = augment.get('time_warp', 0.0)
  if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0 <= w <= 1:
    raise config_lib.ConfigError(f'config.augment.time_warp={w!r} must be a number in [0, 1] '
                                 '(0.25: speeds 0.8x-1.25x)')


def mirror_labels(class_names: Sequence[str], swap: Sequence[Sequence[str]],
                  classes: Sequence[int] | None = None) -> np.ndarray:
  """int32 [K]: the label of each label's mirror image, or -1 where it has none.

  Args:
    class_names: the names of all classes, by class id.
    swap: pairs of names whose meaning swaps in a mirror image; every other
      class is its own mirror image.
    classes: the class ids of a top-K subset (labels 0..K-1 in this order),
      or None for all classes. A class whose partner is outside the subset
      gets -1 (its videos are never mirrored).

  Raises:
    ConfigError: a name in `swap` that is not a class.
  """
  index = {n: i for i, n in enumerate(class_names)}
  partner = np.arange(len(class_names))
  for pair in swap:
    unknown = [n for n in pair if n not in index]
    if unknown:
      raise config_lib.ConfigError(f'config.augment.mirror_swap: {unknown} not among the classes '
                                   f'{list(class_names)}')
    a, b = index[pair[0]], index[pair[1]]
    partner[a], partner[b] = b, a
  if classes is None:
    return partner.astype(np.int32)
  new = label_map(classes, len(class_names))
  return new[partner[np.asarray(classes, np.int64)]].astype(np.int32)


def _class_names(folder: str, manifest: Mapping, data) -> tuple[str, ...] | None:
  if manifest.get('class_names'):
    return tuple(str(n) for n in manifest['class_names'])
  path = data.get('classes_file', '') or os.path.join(folder, 'classes.txt')
  if not os.path.isfile(path):
    if data.get('classes_file', ''):
      raise FileNotFoundError(f'config.data.classes_file={path}: no such file')
    return None
  with open(path) as f:
    names = tuple(line.strip() for line in f if line.strip())
  if not names:
    raise ValueError(f'{path}: no class names')
  return names


def read_prepared(config: ml_collections.ConfigDict) -> Prepared:
  """Reads and checks the prepared folder of ``config.data.prepared_dir`` against the config.

  Checks: manifest (format, feature shapes, train and validation splits),
  stats.json (present, the pose's dimension; the embeddings' when they are
  normalized), the model's streams against the stored features (hand
  streams need embeddings), the labels against the class count.

  Raises:
    ConfigError, FileNotFoundError, ValueError: one line naming the file or
      key and the problem.
  """
  data = config.data
  folder = data.get('prepared_dir', '')
  if not folder:
    raise config_lib.ConfigError('config.data.prepared_dir is empty: point it at a folder made '
                                 'by `gesture-jax prepare`')
  if not os.path.isdir(folder):
    raise FileNotFoundError(f'config.data.prepared_dir={folder}: no such folder')
  manifest = records_lib.read_manifest(folder)
  where = os.path.join(folder, records_lib.MANIFEST)
  try:
    feats = manifest['features']
    pose_shape = tuple(feats['pose']['shape'])
    length, pose_dim = int(pose_shape[0]), int(pose_shape[1])
    emb_dim = int(manifest['embedding_dim'])
  except (KeyError, TypeError, ValueError, IndexError) as e:
    raise ValueError(f'{where}: malformed features / embedding_dim ({e!r})') from None
  if pose_dim != cnn_lstm.POSE_DIM:
    raise ValueError(f'{where}: features.pose.shape {list(pose_shape)}, the model reads '
                     f'[T, {cnn_lstm.POSE_DIM}]')
  wanted, made = data.get('protocol', ''), manifest.get('protocol', '')
  if wanted and made != wanted:
    raise config_lib.ConfigError(
        f'config.data.protocol={wanted!r} but {where} was prepared with protocol '
        f'{made or "(not recorded)"!r}: prepare the data set again with --protocol {wanted}')
  splits = manifest.get('splits', {})
  for split in ('train', 'validation'):
    if not splits.get(split, {}).get('num_records'):
      raise ValueError(f'{where}: splits.{split} has no records (have: {sorted(splits)})')
  streams = tuple(config.model.streams)
  hands = [s for s in streams if s != 'pose']
  if hands and emb_dim == 0:
    raise config_lib.ConfigError(
        f'config.model.streams={streams} needs hand embeddings, but {where} has embedding_dim 0 '
        "(prepared without a static CNN); use --config.model.streams=\"('pose',)\" or prepare "
        'with --static-run')
  stats_path = os.path.join(folder, manifest.get('stats', records_lib.STATS))
  if not os.path.isfile(stats_path):
    raise FileNotFoundError(f'{stats_path}: no training statistics (re-run `gesture-jax prepare` '
                            'on this folder)')
  stats = sequences.load_stats(stats_path)
  needed = {'pose': pose_dim} if 'pose' in streams else {}
  if data.get('normalize_embeddings', False):
    needed.update({dynamic_batches.STREAM_FIELDS[h]: emb_dim for h in hands})
  for key, dim in needed.items():
    if key not in stats:
      raise ValueError(f'{stats_path}: no statistics of {key!r} (has {sorted(stats)})')
    if stats[key].dim != dim:
      raise ValueError(f'{stats_path}: {key} statistics have dimension {stats[key].dim}, '
                       f'{where} says {dim}')
  counts = manifest.get('label_counts', {})
  labels = [int(k) for split in counts.values() for k in split]
  largest = max(labels, default=-1)
  names = _class_names(folder, manifest, data)
  num_classes = int(data.get('num_classes', 0)) or (len(names) if names else largest + 1)
  if names is not None and len(names) != num_classes:
    raise config_lib.ConfigError(f'config.data.num_classes={num_classes} but there are '
                                 f'{len(names)} class names (manifest / classes file)')
  if largest >= num_classes:
    raise config_lib.ConfigError(f'{where}: label_counts has label {largest}, outside 0..'
                                 f'{num_classes - 1} (config.data.num_classes={num_classes})')
  if num_classes < 2:
    raise ValueError(f'{where}: {num_classes} class(es); a classifier needs at least 2')
  top_k = int(config.curriculum.top_k)
  if top_k and top_k >= num_classes:
    raise config_lib.ConfigError(f'config.curriculum.top_k={top_k} must be smaller than the '
                                 f'{num_classes} classes')
  names = names or tuple(f'class_{i}' for i in range(num_classes))
  mirror_labels(names, config.get('augment', {}).get('mirror_swap', ()))  # Names are classes.
  return Prepared(folder, manifest, stats, names, pose_dim, emb_dim, length)


def check_phases(config: ml_collections.ConfigDict, prepared: Prepared) -> None:
  """Compiles every phase's freeze rules on the model's parameters.

  Raises:
    ValueError: a rule set that leaves a parameter unmatched, or trains
      nothing (names ``config.phases.<name>.rules``). A phase that trains
      exactly what the one before it trained is logged as a warning (e.g.
      rules for 3 LSTMs on a 2-LSTM model).
  """
  model = build_model(config, prepared.num_classes, prepared)
  params = jax.eval_shape(lambda x: model.init(jax.random.key(0), x),
                          example_inputs(model, prepared.length))['params']
  previous = None
  for name in config.phase_order:
    try:
      mask = freeze.trainable_mask([tuple(r) for r in config.phases[name].rules], params)
    except ValueError as e:
      raise config_lib.ConfigError(f'config.phases.{name}.rules: {e}') from None
    trainable = frozenset(
        common.path_str(p) for p, m in jax.tree_util.tree_flatten_with_path(mask)[0] if m)
    if not trainable:
      raise config_lib.ConfigError(f'config.phases.{name}.rules train no parameter of the model '
                                   f'(blocks: {sorted(model.block_names())})')
    if previous is not None and trainable == previous:
      log.warning(
          'config.phases.%s trains the same parameters as the phase before it; do its '
          'rules name blocks the model lacks (blocks: %s)?', name, sorted(model.block_names()))
    previous = trainable


def validate(config: ml_collections.ConfigDict, workdir: str) -> Prepared:
  """Everything a run can check before long work; returns the checked `Prepared`."""
  validate_config(config)
  prepared = read_prepared(config)
  check_phases(config, prepared)
  files.check_writable_dir(workdir, '--workdir')
  return prepared


# ------------------------------------------------------------------------------------------------
# Data: sources, the record index, the top-K subset, normalization.
# ------------------------------------------------------------------------------------------------


class SubsetSource:
  """A random-access source restricted to `indices`, labels optionally remapped.

  Args:
    source: ``len`` and ``source[indices] -> dict`` (e.g. `RecordSource`).
    indices: the records of `source` to keep, in order.
    label_map: optional int array: new label = ``label_map[old label]``.
  """

  def __init__(self, source, indices, label_map: np.ndarray | None = None):
    self.source = source
    self.indices = np.asarray(indices, np.int64)
    self.label_map = None if label_map is None else np.asarray(label_map, np.int64)

  def __len__(self) -> int:
    return len(self.indices)

  def __getitem__(self, indices) -> dict[str, np.ndarray]:
    batch = self.source[self.indices[np.asarray(indices)]]
    if self.label_map is not None:
      batch['label'] = self.label_map[batch['label']].astype(np.int32)
    else:
      batch['label'] = np.asarray(batch['label'], np.int32)
    return batch


def _folder_fingerprint(prepared: Prepared) -> str:
  doc = {'manifest': prepared.manifest, 'shards': []}
  for split in SPLITS:
    for shard in records_lib.list_shards(prepared.folder, split):
      st = os.stat(shard)
      doc['shards'].append([os.path.basename(shard), st.st_size, st.st_mtime_ns])
  return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def _intact_shards(prepared: Prepared, split: str, skip_damaged: bool) -> tuple[list, list]:
  """(the split's shards to read, the damaged ones left out as dicts); raises on damage."""
  damaged = records_lib.check_shards(prepared.folder, split, prepared.manifest)
  if damaged and not skip_damaged:
    first, lost = damaged[0], sum(d.num_records for d in damaged)
    raise records_lib.RecordError(
        f'{first.path}: damaged shard ({first.problem}; {len(damaged)} damaged {split} '
        f'shard(s), {lost} records): run the `gesture-jax prepare` command that made '
        f'{prepared.folder} again (it redoes damaged shards), or pass '
        '--config.data.skip_damaged_shards=True to train without them')
  bad = {d.path for d in damaged}
  for d in damaged:
    log.warning('%s: damaged (%s); its %d records are left out', d.path, d.problem, d.num_records)
  kept = [p for p in records_lib.list_shards(prepared.folder, split) if p not in bad]
  return kept, [d._asdict() for d in damaged]


def open_splits(prepared: Prepared, workdir: str | None = None, cache_gib: float = 0.0,
                skip_damaged: bool = False):
  """Random-access sources and record indices of the prepared splits.

  Every shard is checked against the manifest's checksums first.

  Args:
    prepared: the checked folder.
    workdir: where the index is cached (``record_index.json``; a changed
      folder is scanned again); None scans without a cache.
    cache_gib: splits whose decoded records fit are kept in memory
      (``RecordSource``'s cache_bytes).
    skip_damaged: leave damaged shards out (noted in each source's
      ``skipped_shards``) instead of raising.

  Returns:
    ({split: RecordSource}, {split: SplitIndex}).

  Raises:
    RecordError: a damaged shard (without `skip_damaged`), naming it.
  """
  sources = {}
  for s in SPLITS:
    shards, skipped = _intact_shards(prepared, s, skip_damaged)
    if shards:
      sources[s] = records_lib.RecordSource(prepared.folder, s, length=prepared.length,
                                            emb_dim=prepared.emb_dim,
                                            cache_bytes=int(cache_gib * 2**30), shards=shards)
      sources[s].skipped_shards = skipped
  fingerprint = _folder_fingerprint(prepared)
  path = None if workdir is None else os.path.join(workdir, INDEX_FILE)
  if path and os.path.isfile(path):
    try:
      with open(path) as f:
        doc = json.load(f)
      if doc.get('fingerprint') == fingerprint and set(doc['splits']) == set(sources):
        return sources, {
            s:
                records_lib.SplitIndex(np.asarray(v['labels'], np.int64), int(v['valid_steps']),
                                       tuple((int(i), str(m)) for i, m in v['bad']))
            for s, v in doc['splits'].items()
        }
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError):
      log.warning('%s: unreadable record index; scanning the records again', path)
  indexes = {}
  for split, source in sources.items():
    log.info('scanning %d %s records of %s', len(source), split, prepared.folder)
    indexes[split] = source.scan()
    for i, message in indexes[split].bad[:20]:
      log.warning('skipping bad %s record %d: %s', split, i, message)
  if path:
    files.write_json(
        path, {
            'fingerprint': fingerprint, 'splits': {
                s: {
                    'labels': v.labels.tolist(), 'valid_steps': v.valid_steps,
                    'bad': [list(b) for b in v.bad]
                } for s, v in indexes.items()
            }
        }, indent=None)
  return sources, indexes


def top_k_classes(labels, k: int) -> np.ndarray:
  """The `k` classes with the most records, as ascending class ids.

  Classes are ranked by count, descending; equal counts rank the lower class
  id first. Negative labels (bad records) are ignored.

  Args:
    labels: int [N] labels of the training records.
    k: how many classes.

  Returns:
    int64 [k] class ids, sorted ascending.

  Raises:
    ValueError: fewer than k classes have any record.
  """
  labels = np.asarray(labels, np.int64)
  counts = np.bincount(labels[labels >= 0])
  present = int(np.sum(counts > 0))
  if present < k:
    raise ValueError(f'top-{k} pretraining: only {present} classes have training records')
  ids = np.arange(len(counts))
  order = np.lexsort((ids, -counts))  # The last key sorts first: count desc, then id asc.
  return np.sort(order[:k])


def holdout_split(num_records: int, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
  """Rows 0..n-1 split into training rows and a seeded random hold-out of `fraction`.

  The sizes are Keras's ``validation_split`` (ch. 4.7: 0.2): the first
  ``int(n * (1 - fraction))`` rows of a permutation train, the rest
  validate. The permutation is drawn from `seed` alone (Keras takes the
  last rows in the arrays' own order, which the author's script shuffled
  with np.random.seed(7), rnn_skeleton_3.py:256-279); not stratified by class.

  Args:
    num_records: n.
    fraction: the held-out fraction, in (0, 1).
    seed: the run's seed (``config.seed``).

  Returns:
    (training rows, hold-out rows): int64, ascending, disjoint, together 0..n-1.

  Raises:
    ValueError: either part would be empty.
  """
  order = np.random.default_rng([int(seed), HOLDOUT_STREAM]).permutation(num_records)
  cut = int(num_records * (1.0 - fraction))
  if cut < 1 or cut >= num_records:
    raise ValueError(f'validation split {fraction} of {num_records} records leaves '
                     f'{cut} to train and {num_records - cut} to validate; both must be >= 1')
  return np.sort(order[:cut]), np.sort(order[cut:])


def label_map(classes: Sequence[int], num_classes: int) -> np.ndarray:
  """[num_classes] int64: the new label (0..K-1, in the order of `classes`) or -1."""
  out = np.full(num_classes, -1, np.int64)
  out[np.asarray(classes, np.int64)] = np.arange(len(classes))
  return out


def normalization_consts(prepared: Prepared, config: ml_collections.ConfigDict) -> dict:
  """{'shift': {field: [D]}, 'scale': {field: [D]}} from the training statistics.

  x' = (x - shift) / scale, with (mean, std) for 'standardize' and (min,
  max - min) for 'minmax' (``config.data.normalize``); constant features
  (scale < ``sequences.MIN_SCALE``) are only shifted, as in
  ``sequences.normalize``. The pose is always normalized, the embeddings
  only with ``config.data.normalize_embeddings``.

  With mirroring (``augment.mirror_prob`` > 0 or ``model.mirror_average``)
  the statistics are those of the training split together with its mirror
  image (`dynamic_batches.mirrored_stats`): the distribution the model
  trains on, and symmetric, so that mirroring commutes with the
  normalization.
  """
  kind = config.data.get('normalize', 'standardize')
  streams = tuple(config.model.streams)
  fields = ['pose'] if 'pose' in streams else []
  if config.data.get('normalize_embeddings', False):
    fields += [dynamic_batches.STREAM_FIELDS[s] for s in streams if s != 'pose']
  stats = dict(prepared.stats)
  if config.get('augment', {}).get('mirror_prob', 0.0) > 0 or config.model.get(
      'mirror_average', False):
    stats = dynamic_batches.mirrored_stats(stats)
  shift, scale = {}, {}
  for field in fields:
    st = stats[field]
    lo, width = (st.mean, st.std) if kind == 'standardize' else (st.min, st.max - st.min)
    shift[field] = np.asarray(lo, np.float32)
    scale[field] = np.where(width < sequences.MIN_SCALE, 1.0, width).astype(np.float32)
  return {'shift': shift, 'scale': scale}


# ------------------------------------------------------------------------------------------------
# Model, tasks and the curriculum.
# ------------------------------------------------------------------------------------------------


def build_model(config: ml_collections.ConfigDict, num_classes: int, prepared: Prepared,
                classes: Sequence[int] | None = None) -> cnn_lstm.CNNLSTM:
  """The CNN-LSTM of ``config.model`` for `num_classes` on the prepared feature widths.

  ``cnn_lstm.from_config`` with `MODEL_KEYS`' defaults for absent keys; the
  inference loader builds the same model from the saved copy of the config
  (`_meta`). With ``model.mirror_average`` the model's ``mirror_labels`` come
  from ``augment.mirror_swap`` over the class names (of the top-K subset
  `classes`, if given); a subset holding a class but not its mirror class
  gets no mirror averaging (logged).
  """
  model_config = {**MODEL_KEYS, **config.model.to_dict()}
  if model_config.pop('mirror_average', False):
    swap = config.get('augment', {}).get('mirror_swap', ())
    names = prepared.class_names
    if classes is None and len(names) != num_classes:
      raise config_lib.ConfigError(
          f'config.model.mirror_average needs a name for each of the {num_classes} classes; '
          f'{prepared.folder} names {len(names)}')
    perm = mirror_labels(names, swap, classes)
    if np.all(perm >= 0):
      model_config['mirror_labels'] = tuple(int(p) for p in perm)
    else:
      log.info('mirror averaging off for classes %s: %s lack their mirror class', list(classes),
               [names[int(classes[i])] for i in np.flatnonzero(perm < 0)])
  return cnn_lstm.from_config(model_config, num_classes, prepared.pose_dim, prepared.emb_dim)


def example_inputs(model: cnn_lstm.CNNLSTM, length: int, batch: int = 2) -> dict:
  """Shape-only model inputs for init / eval_shape."""
  out = {cnn_lstm.MASK_KEY: jax.ShapeDtypeStruct((batch, length), jnp.bool_)}
  for s in model.streams:
    out[s] = jax.ShapeDtypeStruct((batch, length, model.input_dim(s)), jnp.float32)
  return out


def not_loaded_keys(initialized, dont_load: Sequence[str] = cnn_lstm.HEAD_DONT_LOAD) -> list[str]:
  """The '/'-joined paths of `initialized` that `merge_params` keeps at their initial value."""
  patterns = [re.compile(p) for p in dont_load]
  return sorted(
      n for n in common.flatten_with_paths(initialized) if any(p.fullmatch(n) for p in patterns))


def load_pretrained(pretrained: Mapping, initialized: Mapping,
                    dont_load: Sequence[str] = cnn_lstm.HEAD_DONT_LOAD) -> tuple[dict, list[str]]:
  """The head swap: `initialized` with every variable but the head from `pretrained`.

  Args:
    pretrained: {'params', 'batch_stats'} of the top-K run.
    initialized: fresh {'params', 'batch_stats'} of the all-classes model.
    dont_load: regexes of the swapped variables (``cnn_lstm.HEAD_DONT_LOAD``).

  Returns:
    (merged variables, the paths that were not loaded).

  Raises:
    ParamsMismatchError: any other key or shape differs (names them).
  """
  pretrained = {k: pretrained[k] for k in ('params', 'batch_stats') if k in pretrained}
  merged = common.merge_params(pretrained, dict(initialized), dont_load=dont_load)
  return dict(merged), not_loaded_keys(initialized, dont_load)


def _meta(config, prepared: Prepared, consts, model: cnn_lstm.CNNLSTM) -> dict:
  return {
      'dynamic': {
          'model': {**config.model.to_dict(), 'mirror_labels': list(model.mirror_labels)},
          'normalize': config.data.get('normalize', 'standardize'), 'normalization': {
              'shift': {k: v.tolist() for k, v in consts['shift'].items()},
              'scale': {k: v.tolist() for k, v in consts['scale'].items()}
          }, 'pose_dim': prepared.pose_dim, 'embedding_dim': prepared.emb_dim,
          'length': prepared.length
      }
  }


def build_task(config: ml_collections.ConfigDict, prepared: Prepared, sources: Mapping,
               indexes: Mapping, classes: Sequence[int] | None = None, init_variables=None,
               validation_split: float = 0.0) -> loop.Task:
  """The engine Task: all classes, or the subset `classes` (remapped to 0..K-1).

  Args:
    config: the experiment config.
    prepared: the checked folder.
    sources: {split: RecordSource}.
    indexes: {split: SplitIndex} (bad records are left out).
    classes: None, or the class ids of a top-K run.
    init_variables: ``(rng, inputs) -> variables``; default ``cnn_lstm.host_init``.
    validation_split: > 0: the task's validation split is this fraction of
      its training records (`holdout_split` of ``config.seed``), which then
      train on the rest; the prepared validation split is not used.
  """
  if classes is None:
    mapping, names = None, prepared.class_names
  else:
    mapping = label_map(classes, prepared.num_classes)
    names = tuple(prepared.class_names[int(c)] for c in classes)
  splits = {}
  for split, source in sources.items():
    labels = indexes[split].labels
    keep = labels >= 0 if mapping is None else (labels >= 0) & (mapping[np.maximum(labels, 0)] >= 0)
    if split in ('train', 'validation') and not keep.any():
      raise ValueError(f'{prepared.folder}: no usable {split} records'
                       f'{"" if classes is None else f" of classes {list(classes)}"}')
    splits[split] = SubsetSource(source, np.flatnonzero(keep), mapping)
  if validation_split:
    train = splits['train']
    try:
      rows, held = holdout_split(len(train), validation_split, config.get('seed', 0))
    except ValueError as e:
      raise ValueError(f'{prepared.folder}: {e}') from None
    splits['train'] = SubsetSource(train.source, train.indices[rows], mapping)
    splits['validation'] = SubsetSource(train.source, train.indices[held], mapping)
  model = build_model(config, len(names), prepared, classes)
  consts = normalization_consts(prepared, config)
  augment = config.get('augment', {})
  mirror_prob = float(augment.get('mirror_prob', 0.0))
  if mirror_prob:
    consts['mirror_label'] = mirror_labels(prepared.class_names, augment.get('mirror_swap', ()),
                                           classes)
  if init_variables is None:
    init_variables = lambda rng, x: cnn_lstm.host_init(model, rng, x)
  return loop.Task(
      model=model, splits=splits,
      preprocess=dynamic_batches.make_preprocess(model.streams, mirror_prob,
                                                 float(augment.get('time_warp', 0.0))),
      class_names=names, consts=consts, init_variables=init_variables,
      meta=_meta(config, prepared, consts, model), summary={
          'bad_records': {s: len(v.bad) for s, v in indexes.items()},
          'damaged_shards': {s: v.skipped_shards for s, v in sources.items() if v.skipped_shards}
      })


def pretrain_config(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """The top-K sub-run's engine config: one phase, everything trainable, its own lr and decay."""
  pre = config.curriculum.pretrain
  c = ml_collections.ConfigDict(copy.deepcopy(config.to_dict()))
  c.optim.learning_rate = float(pre.get('learning_rate', PRETRAIN_KEYS['learning_rate']))
  c.optim.decay = float(pre.get('decay', PRETRAIN_KEYS['decay']))
  c.phase_order = (PRETRAIN_PHASE,)
  c.phases = ml_collections.ConfigDict(
      {PRETRAIN_PHASE: dict(epochs=int(pre.get('epochs', 1)), rules=(('.*', True),))})
  c.train.early_stopping = ml_collections.ConfigDict(
      dict(early_stopping.DEFAULTS, patience=int(pre.get('early_stopping_patience', 0)),
           monitor=c.checkpoint.best_metric, mode=c.checkpoint.get('best_mode', 'max'), phases=()))
  return c


def pretrain_dir(workdir: str, top_k: int) -> str:
  return os.path.join(workdir, f'pretrain_top{top_k}')


def run_pretraining(config: ml_collections.ConfigDict, workdir: str, prepared: Prepared,
                    sources: Mapping, indexes: Mapping, **kwargs) -> dict:
  """The top-K sub-run (skipped when finished); returns its facts and its best variables.

  Returns:
    {'dir', 'classes' (ids), 'class_names', 'counts', 'summary' (the
    sub-run's), 'reused' (bool), 'variables' ({'params', 'batch_stats'} of
    its best checkpoint)}.
  """
  top_k = int(config.curriculum.top_k)
  sub = pretrain_dir(workdir, top_k)
  labels = indexes['train'].labels
  classes = top_k_classes(labels, top_k)
  counts = np.bincount(labels[labels >= 0], minlength=prepared.num_classes)
  pre_config = pretrain_config(config)
  split = float(config.curriculum.pretrain.get('validation_split', 0.0))
  task = build_task(pre_config, prepared, sources, indexes, classes=classes, validation_split=split)
  mapping = {
      'k': top_k,
      'classes': [int(c) for c in classes],
      'class_names': [prepared.class_names[int(c)] for c in classes],
      'train_counts': [int(counts[c]) for c in classes],
      'new_label': {str(int(c)): i for i, c in enumerate(classes)},
      # The hold-out (ch. 4.7), as indices of the prepared training records.
      'validation_split': split,
      'holdout_records': task.splits['validation'].indices.tolist() if split else []
  }
  os.makedirs(sub, exist_ok=True)
  map_path = os.path.join(sub, TOP_K_FILE)
  if os.path.isfile(map_path):
    with open(map_path) as f:
      saved = json.load(f)
    for key in ('classes', 'validation_split', 'holdout_records'):
      if key in saved and saved[key] != mapping[key]:
        raise ValueError(f'{map_path}: this run pretrained with {key} {saved[key]}, the data '
                         f'and config now give {mapping[key]}; use another --workdir')
  elif distributed.is_main():
    files.write_json(map_path, mapping)
  summary_path = os.path.join(sub, 'summary.json')
  reused = os.path.isfile(summary_path)
  if reused:
    log.info('top-%d pretraining in %s is finished; not redone', top_k, sub)
    with open(summary_path) as f:
      summary = json.load(f)
  else:
    log.info('top-%d pretraining on classes %s (%d training records, %d validation: %s) in %s',
             top_k, mapping['classes'], len(task.splits['train']), len(task.splits['validation']),
             f'a {split} hold-out of the training records' if split else 'the validation split',
             sub)
    summary = loop.train_and_evaluate(pre_config, sub, task, **kwargs)
  state, _ = loop.restore_for_eval(pre_config, sub, task, 'best')
  return {
      'dir': sub, **mapping, 'summary': summary, 'reused': reused,
      'variables': {'params': state['params'], 'batch_stats': state['batch_stats']}
  }


# ------------------------------------------------------------------------------------------------
# Evaluation.
# ------------------------------------------------------------------------------------------------


def top_k_accuracy(logits, labels, k: int = TOP5) -> float:
  """Fraction of examples whose label is among the `k` highest logits.

  A label counts as within the top k when fewer than k logits are strictly
  larger than its own (ties resolve in the label's favour).

  Args:
    logits: [N, C].
    labels: int [N].
    k: the rank limit.
  """
  logits, labels = np.asarray(logits), np.asarray(labels, np.int64)
  if not len(labels):
    return float('nan')
  own = logits[np.arange(len(labels)), labels]
  rank = np.sum(logits > own[:, None], axis=1)
  return float(np.mean(rank < k))


def predict_split(config: ml_collections.ConfigDict, task: loop.Task, state,
                  split: str) -> dict[str, np.ndarray]:
  """{'labels', 'logits', ...} of `state` on ``task.splits[split]`` (the engine's eval step)."""
  eval_fn, replicated, data_sharding = loop.eval_setup(task)
  state = jax.device_put(state, replicated)
  batch_size = config.train.get('eval_batch_size', config.train.batch_size)
  return loop.evaluate(eval_fn, state['params'],
                       state['batch_stats'], task.splits[split], batch_size,
                       jax.device_put(task.consts,
                                      replicated), data_sharding, desc=f'{split} (top-{TOP5})')


def add_top5(config, task: loop.Task, state, result: dict, splits=('validation', 'test')) -> dict:
  """Adds ``top5_accuracy`` to each split's entry of `result` (in place; returned)."""
  for split in splits:
    if split in result and split in task.splits and len(task.splits[split]):
      res = predict_split(config, task, state, split)
      result[split]['top5_accuracy'] = top_k_accuracy(res['logits'], res['labels'], TOP5)
  return result


def save_curriculum_curves(workdir: str, pre_dir: str | None, phase_starts: Sequence[int]) -> None:
  """``curves_curriculum.png``: the top-K run, then the main run's phases on one step axis."""
  main = metrics_lib.read_metrics(os.path.join(workdir, 'metrics.jsonl'))
  if pre_dir is None:
    plots.save_curves_png(main, os.path.join(workdir, 'curves_curriculum.png'), phase_starts,
                          title='Training curves (phases)')
    return
  pre = metrics_lib.read_metrics(os.path.join(pre_dir, 'metrics.jsonl'))
  offset = max((r['step'] for r in pre), default=0)
  records = pre + [dict(r, step=r['step'] + offset) for r in main]
  starts = [0, offset] + [offset + s for s in list(phase_starts)[1:]]
  plots.save_curves_png(records, os.path.join(workdir, 'curves_curriculum.png'), starts,
                        title='Top-K pretraining, then the phases (vertical lines: boundaries)')


# ------------------------------------------------------------------------------------------------
# The whole job.
# ------------------------------------------------------------------------------------------------


def train_dynamic(config: ml_collections.ConfigDict, workdir: str, **kwargs) -> dict:
  """Validates, pretrains on the top-K classes (if configured), trains the phases, evaluates.

  Re-running with the same `workdir` resumes (a finished pretraining is not
  redone). Extra keyword arguments go to `loop.train_and_evaluate` of both
  runs (e.g. ``interrupt_at_step`` in tests).

  Returns:
    The summary (also ``<workdir>/summary.json``): the engine's (validation
    and test accuracy, per-class accuracy, confusion matrices, ...) plus
    ``validation/test.top5_accuracy``, ``num_classes``, ``num_test``,
    ``bad_records`` and ``curriculum`` (top_k, classes, not_loaded, ...).
  """
  prepared = validate(config, workdir)
  sources, indexes = open_splits(prepared, workdir,
                                 cache_gib=config.data.get('cache_gib', DATA_KEYS['cache_gib']),
                                 skip_damaged=bool(config.data.get('skip_damaged_shards', False)))
  top_k = int(config.curriculum.top_k)
  curriculum = {'top_k': top_k}
  init_variables = None
  if top_k:
    pre = run_pretraining(config, workdir, prepared, sources, indexes, **kwargs)
    pre_summary = pre['summary']
    curriculum.update({
        'pretrain_dir': pre['dir'], 'classes': pre['classes'], 'class_names': pre['class_names'],
        'train_counts': pre['train_counts'], 'pretrain_reused': pre['reused'],
        'pretrain_best_step': pre_summary.get('best_step'),
        'pretrain_validation_accuracy': pre_summary.get('validation', {}).get('accuracy'),
        'pretrain_test_accuracy': pre_summary.get('test', {}).get('accuracy'),
        'learning_rate': float(config.curriculum.pretrain.learning_rate)
    })
    not_loaded: list[str] = []
    main_model = build_model(config, prepared.num_classes, prepared)

    def init_variables(rng, inputs):
      merged, keys = load_pretrained(pre['variables'], cnn_lstm.host_init(main_model, rng, inputs))
      not_loaded[:] = keys
      log.info('head swap: %d variables not loaded from %s: %s', len(keys), pre['dir'], keys)
      return merged

  task = build_task(config, prepared, sources, indexes, init_variables=init_variables)
  summary = loop.train_and_evaluate(config, workdir, task, **kwargs)
  state, _ = loop.restore_for_eval(config, workdir, task, 'best')
  add_top5(config, task, state, summary)
  if top_k:
    curriculum['not_loaded'] = not_loaded
  summary.update({
      'num_classes': prepared.num_classes, 'num_test': summary.get('test',
                                                                   {}).get('num_examples', 0),
      'curriculum': curriculum, 'prepared_dir': os.path.abspath(prepared.folder)
  })
  if distributed.is_main():  # (one writer when several processes train)
    save_curriculum_curves(workdir, curriculum.get('pretrain_dir'), summary['phase_starts'])
    files.write_json(os.path.join(workdir, 'summary.json'), summary)
  return summary


def evaluate_run(workdir: str, which: str = 'best',
                 splits: Sequence[str] = ('validation', 'test')) -> dict:
  """Evaluates a run folder again: top-1, top-5, per-class accuracy, confusion PNGs.

  Reads the run's ``config.json`` (and its prepared folder), restores the
  best (or latest) checkpoint and writes ``<workdir>/eval_<which>.json``.
  """
  config = read_run_config(workdir)
  prepared = read_prepared(config)
  sources, indexes = open_splits(prepared, workdir,
                                 skip_damaged=bool(config.data.get('skip_damaged_shards', False)))
  task = build_task(config, prepared, sources, indexes)
  state, meta = loop.restore_for_eval(config, workdir, task, which)
  result = loop.evaluate_splits(config, workdir, task, state, splits=splits)
  add_top5(config, task, state, result, splits)
  result = {'checkpoint_step': int(meta['step']), 'which': which, **result}
  files.write_json(os.path.join(workdir, f'eval_{which}.json'), result)
  return result


def read_run_config(workdir: str) -> ml_collections.ConfigDict:
  """The config a dynamic-gesture run saved (``config.json``); errors name the folder."""
  path = os.path.join(workdir, 'config.json')
  if not os.path.isdir(workdir):
    raise FileNotFoundError(f'--workdir {workdir}: no such folder')
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{workdir} is not a run directory (no config.json)')
  try:
    with open(path) as f:
      config = ml_collections.ConfigDict(json.load(f))
  except json.JSONDecodeError as e:
    raise ValueError(f'{path}: not valid JSON ({e})') from None
  if 'curriculum' not in config or 'prepared_dir' not in config.get('data', {}):
    raise ValueError(f'{workdir} is not a dynamic-gesture run (config.json has no curriculum / '
                     'data.prepared_dir)')
  return config


def base_config() -> ml_collections.ConfigDict:
  """Every key the dynamic pipeline reads, with the thesis's settings (ch. 4.5-4.7)."""
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.data = ml_collections.ConfigDict(DATA_KEYS)
  c.model = ml_collections.ConfigDict(MODEL_KEYS)
  c.curriculum = ml_collections.ConfigDict(
      dict(top_k=47, pretrain=ml_collections.ConfigDict(PRETRAIN_KEYS)))
  c.augment = ml_collections.ConfigDict(AUGMENT_KEYS)
  c.train = ml_collections.ConfigDict(
      dict(
          batch_size=100,
          eval_batch_size=200,
          log_every_steps=50,
          checkpoint_every_steps=0,
          eval_every_epochs=1,
          label_smoothing=0.0,
          prefetch_to_device=loop.DEVICE_PREFETCH,
          input_workers=0,  # grain worker processes for the batches (0: a thread)
          early_stopping=ml_collections.ConfigDict(early_stopping.DEFAULTS)))
  c.optim = ml_collections.ConfigDict(
      dict(name='adam', learning_rate=1e-3, schedule='inverse_time', decay=1e-3, warmup_steps=0,
           final_lr_fraction=0.0, momentum=0.9, grad_clip_norm=0.0))
  set_phases(c, (10, 10, 10, 10))
  # every_epochs: the latest checkpoint at every N-th epoch end and each phase end.
  c.checkpoint = ml_collections.ConfigDict(dict(keep=2, best_metric='val/accuracy', every_epochs=1))
  c.distributed = ml_collections.ConfigDict(distributed.CONFIG)
  return c


PHASE_NAMES = ('head', 'last_lstm', 'lstms', 'all')


def set_phases(config: ml_collections.ConfigDict, epochs: Sequence[int]) -> None:
  """The thesis's 4 unfreezing phases (``cnn_lstm.phase_rules``) with these epochs, in place.

  The rules are written for ``len(config.model.lstm_widths)`` recurrent
  layers of ``config.model.cell``: call this again after changing either.
  """
  rules = cnn_lstm.phase_rules(len(config.model.lstm_widths), config.model.get('cell', 'lstm'))
  config.phase_order = PHASE_NAMES
  config.phases = ml_collections.ConfigDict({
      name: dict(epochs=int(e), rules=tuple(tuple(r) for r in rule))
      for name, e, rule in zip(PHASE_NAMES, epochs, rules)
  })
