"""Thesis set-up (ch. 4.6.3, 4.7): the CNN-LSTM on the Praxis gestures, 14 classes, no top-K.

    gesture-jax prepare praxis --manual-dir /data/praxis --praxis-config praxis.json \
        --static-run checkpoints/static --out data/praxis_prepared   # + mirrored copies
    gesture-jax train-dynamic --config experiments/dynamic_praxis.py \
        --config.data.prepared_dir=data/praxis_prepared --workdir checkpoints/praxis

``prepare praxis`` keeps the correct performances of the 14 dynamic gestures
(name them in praxis.json's ``gestures``), adds each recording's mirror and
splits the 2 x 1,247 samples as ch. 4.6.3 did: 501 test at random, then a
0.2 validation hold-out of the 1,993 others (1,594 / 399 / 501;
``data.praxis_prepare``); ``--protocol subject`` splits by subject instead.

"Rather a straightforward procedure" (ch. 4.6.3): no pretraining, every
layer trainable from the start, the optimizer, learning rate and decay of
the ChaLearn run (Adam, 1e-3, Keras-style decay 1e-3), and smaller layers
against over-fitting the 1,247 videos (doubled by horizontal mirroring when
preparing). Thesis: 99.6 % on 501 test videos.

The thesis says the FC and LSTM widths were "reduced" without giving them;
ours: pose Dense(128), hands Dense(256), 2 LSTMs of 256, FC 256, dropout
0.85 after the first layers (as for ChaLearn), batch 32, 300 epochs with the
best validation checkpoint tested (also our choice; Fig. 4.9's axis is not
in the text). Variant ``quick``: a CPU smoke run (narrow, 3 epochs).
"""

from gesture_jax.tasks import dynamic_gestures

NUM_CLASSES = 14  # ch. 4.2.2: correctly performed dynamic gestures.


def get_config(arg=None):
  c = dynamic_gestures.base_config()
  c.data.num_classes = NUM_CLASSES
  c.model.pose_widths = (128,)
  c.model.hand_widths = (256,)
  c.model.lstm_widths = (256, 256)
  c.model.head_width = 256
  c.model.first_dropout = 0.85
  c.model.use_mask = False
  c.train.batch_size = 32
  c.train.eval_batch_size = 128
  c.train.log_every_steps = 20
  c.curriculum.top_k = 0
  c.phase_order = ('all',)
  c.phases = {'all': dict(epochs=300, rules=(('.*', True),))}
  if arg == 'quick':
    c.model.pose_widths = (32,)
    c.model.hand_widths = (64,)
    c.model.lstm_widths = (64, 64)
    c.model.head_width = 64
    c.train.batch_size = 16
    c.phases.all.epochs = 3
  elif arg not in (None, '', 'thesis'):
    raise ValueError(f"dynamic_praxis: unknown variant {arg!r} (nothing/'thesis', 'quick')")
  return c
