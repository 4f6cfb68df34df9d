"""The static hand-gesture pipeline (thesis ch. 3): data set -> model -> train -> evaluate.

    >>> config = load_config('static_synthetic:quick')
    >>> summary = train_static(config, workdir)
    >>> summary['test']['accuracy']

`train_static` prepares the OpenSign-format TFDS data set from
``config.data.manual_dir`` (hand crops, `gesture_jax.data.opensign`; the
recordings ``config.data.path_filter`` selects), builds
the model named by ``config.model.name`` (``small_cnn`` or ``inception_v3``,
optionally initialized from a Keras .h5 file), and runs the shared training
loop with the thesis's augmentation inside the jitted step. Background
substitution draws from the photos in ``config.data.background_dir``
(`gesture_jax.data.background_photos`) or, by default, from procedural
textures; the ``*_thesis`` builder configs also use that pool for the
substituted copies they write when preparing.
"""

from __future__ import annotations

import dataclasses
import logging
import os

import ml_collections

import numpy as np

from gesture_jax import config as config_lib
from gesture_jax import files, precision
from gesture_jax.data import augment, background_photos, opensign, pipeline
from gesture_jax.models import classifier, preprocessing
from gesture_jax.train import distributed, early_stopping, loop

log = logging.getLogger(__name__)

INPUT_KEYS = ('image', 'depth', 'wrist_depth', 'label')
# A split whose decoded arrays fit this is read into memory once when the
# run starts; larger ones (e.g. OpenSign at 224x224) are decoded per batch.
IN_MEMORY_MAX_BYTES = 512 << 20


def build_model(config: ml_collections.ConfigDict, num_classes: int):
  """The classifier of ``config.model`` (``models.classifier.build_classifier``)."""
  return classifier.build_classifier(config.model, num_classes)


def augment_config(config: ml_collections.ConfigDict) -> augment.AugmentConfig:
  """``config.augment`` as the augmentation's dataclass (unknown keys: an error)."""
  fields = {f.name for f in dataclasses.fields(augment.AugmentConfig)}
  unknown = sorted(set(config.augment.keys()) - fields)
  if unknown:
    raise ValueError(f'config.augment has unknown keys {unknown}; valid: {sorted(fields)}')
  values = {k: tuple(v) if isinstance(v, list) else v for k, v in config.augment.items()}
  return augment.AugmentConfig(**values)


def make_preprocess(aug: augment.AugmentConfig):
  """(key, batch, consts, train) -> (inputs in [-1, 1], labels); pure, jit-able."""

  def preprocess(key, batch, consts, train):
    if train:
      x = augment.augment_batch(key, batch['image'], batch['depth'], batch['wrist_depth'],
                                consts['backgrounds'], aug)
    else:
      x = augment.eval_preprocess(batch['image'])
    return preprocessing.classifier_inputs(x), batch['label']

  return preprocess


MODEL_NAMES = ('small_cnn', 'inception_v3')

# Every key of ``config.data``, with its default.
DATA_KEYS = dict(
    manual_dir='',  # OpenSign-format frames (see gesture_jax.data.opensign).
    data_dir='',  # Where TFDS writes the prepared set ('' = ~/tensorflow_datasets).
    # crop224 | crop64 | crop224_frame_split | crop224_thesis | crop64_thesis.
    builder_config='crop224',
    # Regular expression searched in '<subject>/<label>/<name>.bin' ('' = all
    # recordings), e.g. the 1.5 m sessions of ch. 3.3.1; a prepared set of its own.
    path_filter='',
    # Folder of background photos (jpg/png/bmp/...; ch. 3.3.2: ~1100 pattern and
    # indoor images); '' = procedural textures (gesture_jax.data.backgrounds).
    background_dir='',
    num_backgrounds=64,  # Procedural textures only: the pool size.
    background_seed=1,  # The textures' seed, or the photos' random-crop seed.
    background_crops=1,  # Photos only: crop-size squares per photo (centre first).
)


def validate_data(config: ml_collections.ConfigDict, check_data: bool = True) -> None:
  """Checks ``config.data``: known keys, builder config, filter, background photos.

  Args:
    config: the experiment config.
    check_data: also check the folders (``manual_dir`` and the frames the
      filter selects; ``background_dir`` has at least one readable image).

  Raises:
    ConfigError, FileNotFoundError: one line naming the key and the problem.
  """
  data = config.data
  unknown = sorted(set(data.keys()) - set(DATA_KEYS))
  if unknown:
    raise config_lib.ConfigError(f'config.data has unknown keys {unknown}; valid: '
                                 f'{sorted(DATA_KEYS)}')
  if data.builder_config not in opensign.CONFIG_NAMES:
    raise config_lib.ConfigError(f'config.data.builder_config must be one of '
                                 f'{opensign.CONFIG_NAMES}, got {data.builder_config!r}')
  opensign.compile_path_filter(data.get('path_filter', ''))
  for key, minimum in (('num_backgrounds', 1), ('background_seed', 0), ('background_crops', 1)):
    value = data.get(key, DATA_KEYS[key])
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
      raise config_lib.ConfigError(f'config.data.{key}={value!r} must be an integer >= {minimum}')
  background_dir = data.get('background_dir', '')
  if not isinstance(background_dir, str):
    raise config_lib.ConfigError(f'config.data.background_dir={background_dir!r} must be a '
                                 "folder path or '' (procedural textures)")
  if check_data:
    if background_dir:
      background_photos.check_background_dir(background_dir)
    opensign.check_manual_dir(data.manual_dir)
    opensign.find_frames(data.manual_dir, data.get('path_filter', ''))


def validate(config: ml_collections.ConfigDict, workdir: str, check_data: bool = True) -> None:
  """Checks everything a run can check before long work; raises a one-line error.

  Args:
    config: the experiment config.
    workdir: the run directory (created and checked for writing).
    check_data: also check the data folders (False when the caller
      generates the data after this check, as the demo does).
  """
  if config.model.name not in MODEL_NAMES:
    raise config_lib.ConfigError(f'config.model.name must be one of {MODEL_NAMES}, got '
                                 f'{config.model.name!r}')
  validate_data(config, check_data=False)
  precision.compute_dtype(config.model.get('dtype', 'float32'), key='model.dtype')
  augment_config(config)
  distributed.settings(config, environ={})  # its keys and values (the environment: at start)
  weights = config.model.get('keras_weights')
  if weights and not os.path.isfile(weights):
    raise FileNotFoundError(f'config.model.keras_weights={weights}: no such file')
  loop.validate_config(config)
  files.check_writable_dir(workdir, '--workdir')
  if check_data:
    validate_data(config)


def builder_config(config: ml_collections.ConfigDict) -> opensign.OpenSignConfig:
  """The OpenSign builder config of ``config.data`` (filter and background pool applied)."""
  data = config.data
  return opensign.builder_config(data.builder_config, path_filter=data.get('path_filter', ''),
                                 background_dir=data.get('background_dir',
                                                         ''), num_backgrounds=data.num_backgrounds,
                                 background_seed=data.background_seed,
                                 background_crops=data.get('background_crops', 1),
                                 mask_tolerance=config.augment.mask_tolerance,
                                 mask_dilation_px=config.augment.mask_dilation_px)


def prepare_dataset(config: ml_collections.ConfigDict):
  """Builds (once) and opens the OpenSign TFDS data set; returns (builder, splits).

  Splits up to IN_MEMORY_MAX_BYTES decoded are `pipeline.ArraySource`s read
  once; larger ones `pipeline.TfdsSource`s that decode every batch.
  """
  data = config.data
  # Several processes: the first builds the set, the others then open it.
  with distributed.main_first('static data set built'):
    builder = opensign.prepare(
        {
            'config': builder_config(config), 'data_dir': data.data_dir or None,
            'file_format': 'array_record'
        }, data.manual_dir)
  report = opensign.bad_sample_report(builder)
  if report['total']:
    log.warning('OpenSign: %d bad frames were skipped while preparing (%s)', report['total'],
                report['skipped'])
  sources = builder.as_data_source()
  splits = {}
  for name, data_source in sources.items():
    split = pipeline.TfdsSource(data_source, INPUT_KEYS)
    # Small sets (the 64x64 demo: ~140 MB) are decoded once, not every epoch.
    if len(split):
      split = pipeline.load_into_memory(split, max_bytes=IN_MEMORY_MAX_BYTES) or split
    splits[name] = split
  return builder, splits


def training_pool(config: ml_collections.ConfigDict, size: int) -> tuple[np.ndarray, int]:
  """The training-time background pool [N, size, size, 3] and the unreadable photos' count."""
  data = config.data
  if not config.augment.p_background:
    # No substitution in the step (e.g. the thesis protocol, which substituted
    # offline): one blank image keeps the step's inputs the same.
    return np.zeros((1, size, size, 3), np.uint8), 0
  if data.get('background_dir'):
    pool, skipped = background_photos.load_background_photos(
        data.background_dir, size, crops_per_photo=data.get('background_crops', 1),
        seed=data.background_seed)
    return pool, len(skipped)
  return background_photos.substitution_pool(size, num_backgrounds=data.num_backgrounds,
                                             seed=data.background_seed), 0


def build_task(config: ml_collections.ConfigDict) -> loop.Task:
  builder, splits = prepare_dataset(config)
  class_names = tuple(builder.info.features['label'].names)
  size = builder.builder_config.crop_size
  model = build_model(config, len(class_names))
  pool, bad_backgrounds = training_pool(config, size)
  init_variables = None
  if config.model.get('keras_weights'):
    from gesture_jax.models import inception_v3

    def init_variables(rng, x):
      del rng, x  # ImageNet weights from the file; the fresh head from config.seed.
      return inception_v3.load_keras_weights(config.model.keras_weights, len(class_names),
                                             seed=int(config.seed))

  report = opensign.bad_sample_report(builder)
  return loop.Task(model=model, splits=splits, preprocess=make_preprocess(augment_config(config)),
                   class_names=class_names, consts={'backgrounds': pool},
                   init_variables=init_variables,
                   meta={'input_size': size, 'model': config.model.to_dict()},
                   summary={'bad_samples': report['total'], 'bad_backgrounds': bad_backgrounds})


def train_static(config: ml_collections.ConfigDict, workdir: str, **kwargs) -> dict:
  """Trains and evaluates the static gesture classifier; returns the summary."""
  task = build_task(config)
  log.info('OpenSign splits: %s', {k: len(v) for k, v in task.splits.items()})
  return loop.train_and_evaluate(config, workdir, task, **kwargs)


def base_config() -> ml_collections.ConfigDict:
  """Every key the static pipeline reads, with the thesis's defaults (ch. 3.3)."""
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.data = ml_collections.ConfigDict(DATA_KEYS)
  c.model = ml_collections.ConfigDict(
      dict(
          name='inception_v3',
          dropout_rate=0.5,
          dtype='float32',
          widths=(32, 64, 128),  # SmallCNN only.
          convs_per_block=1,  # SmallCNN only.
          batch_norm=True,  # SmallCNN only.
          keras_weights='',  # inception_v3_weights_tf_dim_ordering_tf_kernels_notop.h5
      ))
  c.augment = ml_collections.ConfigDict(
      {f.name: f.default for f in dataclasses.fields(augment.AugmentConfig)})
  c.train = ml_collections.ConfigDict(
      dict(
          batch_size=100,  # ch. 3.3.3 / SPEC 3.
          eval_batch_size=100,
          log_every_steps=20,
          checkpoint_every_steps=200,
          eval_every_epochs=1,  # Validation (and the best checkpoint) every N epochs.
          label_smoothing=0.0,
          prefetch_to_device=loop.DEVICE_PREFETCH,  # Batches on the devices ahead of the step.
          # Batches decoded by that many grain worker processes (0: one thread of
          # this process). For splits too large for memory, decoded from PNG every
          # batch: see README, "Is training input-bound?".
          input_workers=0,
          # Off (patience 0); see gesture_jax.train.early_stopping.
          early_stopping=ml_collections.ConfigDict(early_stopping.DEFAULTS)))
  c.optim = ml_collections.ConfigDict(
      dict(
          name='adam',
          learning_rate=1e-3,
          schedule='inverse_time',
          decay=0.0,  # Keras lr / (1 + decay * step), SPEC 5.
          warmup_steps=0,
          final_lr_fraction=0.0,  # schedule='cosine' only.
          momentum=0.9,
          grad_clip_norm=0.0))
  # ch. 3.3.3: new head only, then + the last 2, then + the last 4 inception blocks.
  head = r'(embedding|classifier)/.*'
  c.phase_order = ('head', 'top2', 'top4')
  c.phases = ml_collections.ConfigDict({
      'head':
          dict(epochs=10, rules=((head, True), ('.*', False))),
      'top2':
          dict(epochs=10, rules=((r'(mixed9|mixed10)/.*', True), (head, True), ('.*', False))),
      'top4':
          dict(epochs=10,
               rules=((r'(mixed7|mixed8|mixed9|mixed10)/.*', True), (head, True), ('.*', False))),
  })
  # every_epochs: the latest checkpoint at every N-th epoch end and each phase end.
  c.checkpoint = ml_collections.ConfigDict(dict(keep=3, best_metric='val/accuracy', every_epochs=1))
  c.distributed = ml_collections.ConfigDict(distributed.CONFIG)
  return c
