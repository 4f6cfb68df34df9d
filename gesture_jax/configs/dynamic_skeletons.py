"""Dynamic gestures from skeletons alone: the pose-only CNN-LSTM for anyone's keypoint clips.

    gesture-jax prepare index --index clips/index.csv --out prepared/clips
    gesture-jax train-dynamic --config dynamic_skeletons:quick \
        --config.data.prepared_dir=prepared/clips --workdir checkpoints/clips

The CNN-LSTM of ch. 4.5 on its pose stream only (``model.streams =
('pose',)``: records prepared without a static CNN have embedding_dim 0,
no hand streams), at small widths (pose 64, 2 x 64 LSTMs, FC 64), trained
in one phase with everything trainable (no top-K pretraining: a folder of
someone's clips may have only a few classes), Adam at 1e-3 with a cosine
decay, masking on (clips vary in length), label smoothing 0.1. Nothing is
mirrored: the class names of someone's clips do not say which classes
swap in a mirror image (``--config.augment.mirror_prob=0.5
--config.augment.mirror_swap="(('left', 'right'),)"`` turns it on).

Args (after ``:``): ``quick`` (default; a few hundred clips train in about a
minute on 2 CPU cores; batches of 16, so at least 16 training clips, else
``--config.train.batch_size=8``), ``tiny`` (unit tests: widths of 16, 2
epochs).
"""

from gesture_jax.tasks import dynamic_gestures


def get_config(arg=None):
  arg = arg or 'quick'
  c = dynamic_gestures.base_config()
  c.model.streams = ('pose',)
  c.model.pose_widths = (64,)
  c.model.lstm_widths = (64, 64)
  c.model.head_width = 64
  c.model.first_dropout = 0.0
  c.model.dropout_rate = 0.1
  c.model.use_mask = True
  c.curriculum.top_k = 0
  c.optim.schedule = 'cosine'
  c.train.label_smoothing = 0.1
  c.train.batch_size = 16  # A folder of a few dozen clips still fills a batch.
  c.train.eval_batch_size = 128
  c.train.log_every_steps = 10
  c.checkpoint.keep = 1
  c.checkpoint.every_epochs = 10
  epochs = 40
  if arg == 'tiny':
    c.model.pose_widths = (16,)
    c.model.lstm_widths = (16,)
    c.model.head_width = 16
    c.train.batch_size = 8
    c.train.eval_batch_size = 16
    c.train.log_every_steps = 2
    c.checkpoint.every_epochs = 1
    epochs = 2
  elif arg != 'quick':
    raise ValueError(f'dynamic_skeletons: unknown variant {arg!r} (quick, tiny)')
  c.phase_order = ('all',)
  c.phases = {'all': dict(epochs=epochs, rules=(('.*', True),))}
  return c
