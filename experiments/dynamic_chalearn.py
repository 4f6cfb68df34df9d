"""The CNN-LSTM on ChaLearn IsoGD, 249 classes: the thesis text (ch. 4.5-4.7) or the author's script.

    gesture-jax prepare isogd --manual-dir data/isogd --pose-dir data/isogd_openpose \
        --static-run checkpoints/static --protocol thesis --out data/isogd_thesis
    gesture-jax train-dynamic --config experiments/dynamic_chalearn.py:thesis \
        --config.data.prepared_dir=data/isogd_thesis --workdir checkpoints/isogd_thesis
    gesture-jax eval-dynamic --workdir checkpoints/isogd_thesis

``:official`` trains the same on the released split (``prepare isogd``
without ``--protocol``: the default). Each variant names the protocol its
prepared folder must have (``data.protocol``, checked against the
folder's manifest).

Variants (after ``:``):

  * ``thesis``: the thesis text on the thesis's re-shuffled split (``prepare
    --protocol thesis``: the author's model_eval_isogd.py:53-74 re-shuffle,
    35,930 / 6,000 / 6,000). Model (ch. 4.5.3, Fig. 4.7): pose 129 ->
    Dense(256), each hand's 1024-d embedding -> Dense(1024), BatchNorm,
    dropout 0.85 after these first layers, 3 stacked LSTMs of 1024, FC 1024,
    softmax over 249 classes; no masking (the thesis fed the padded zero
    steps as frames). Curriculum (ch. 4.6.2, 4.7): pretraining on the 47
    classes with the most training videos (12,210 videos, 34 %) at lr 1e-5
    for ~66,000 iterations, validated on a 0.2 hold-out of those training
    videos; the FC and softmax layers replaced for 249 classes; 4 phases:
    (1) the new head, (2) + the last LSTM, (3) + all LSTMs, (4) everything;
    Adam, lr 1e-3, Keras-style decay 1e-3; ~2,700 epochs in all (86.69 %
    validation, 86.75 % test).
  * ``official`` (or nothing): the same on the released split.
  * ``author_script``: the author's published training script,
    rnn_skeleton_3.py (``conv_lstm()`` at lines 113-157, built at line 305,
    trained at lines 308-346), on the re-shuffled split. It trains the 249
    classes from scratch in one ``fit`` (no top-K run, no phases) and its
    model differs from the text: the raw hand embeddings, a fusion
    Dense(1024), 3 GRUs, a 512-wide head with BatchNorm, dropout 0.7
    throughout (`cnn_lstm` module docstring).
  * ``author_script_curriculum``: the script's network trained as the text
    describes (the ``thesis`` variant's batch, top-47 run with the hold-out,
    head swap and 4 phases, on the GRU blocks).
  * ``quick``: a CPU smoke run of the thesis pipeline (narrow widths, batch
    16, a few epochs per phase, top-47 kept) to check a prepared folder of
    any protocol.
  * ``masked``: the thesis with masking on (padded steps leave the state unchanged).

Each number's source is on its line: a thesis section, a script line
(``rnn_skeleton_3.py:310``), or "ours" with the reason.

Sweeps: ``for s in 0 1 2; do gesture-jax train-dynamic ... --config.seed=$s; done``.
"""

import ml_collections

from gesture_jax.tasks import dynamic_gestures

NUM_CLASSES = 249  # ch. 4.2.1; rnn_skeleton_3.py:155 Dense(249).
TOP_K = 47  # ch. 4.6.2.
TOP_K_VIDEOS = 12210  # ch. 4.7: training videos of the top-47 classes.
VALIDATION_SPLIT = 0.2  # ch. 4.7: "pre-train our CNN-LSTM with a validation split of 0.2".
BATCH_SIZE = 100  # ours: ch. 4 gives none; ch. 3.3.2's (the static CNN's).
# ch. 4.7: "After approximately 66,000 iterations". With the hold-out the
# sub-run trains on int(12,210 x (1 - 0.2)) = 9,768 videos (2,442 validate);
# the engine drops the last partial batch: 9,768 // 100 = 97 steps an epoch,
# and 66,000 / 97 = 680.4, so 680 epochs = 65,960 iterations. (Keras counts
# the partial batch, 98 steps: 673 epochs = 65,954.) Before the hold-out the
# run trained on all 12,210: 675 x (12,210 // 100 = 122) = 82,350 iterations.
PRETRAIN_EPOCHS = 680
# ours: ch. 4.7 gives ~2,700 epochs in all, not their split over the 4
# phases; the last phase, which ends at the reported result, the longest.
PHASE_EPOCHS = (100, 200, 400, 2000)

# The author's script (rnn_skeleton_3.py).
SCRIPT_DROPOUT = 0.7  # rnn_skeleton_3.py:257 drop_out = 0.7.
# rnn_skeleton_3.py:313-314, 346: BATCH_SIZE = 800 x NUM_GPU = 2 per fit batch
# (multi_gpu_model: each GPU's BatchNorm saw 800; ours sees the whole batch).
SCRIPT_BATCH_SIZE = 1600
SCRIPT_LEARNING_RATE = 1e-5  # rnn_skeleton_3.py:308 Adam(lr=0.00001, beta 0.9 / 0.999, ...
SCRIPT_DECAY = 1e-4  # ... decay=0.0001): Keras lr / (1 + decay x iterations).
SCRIPT_SEED = 7  # rnn_skeleton_3.py:256 np.random.seed(7).
# ours: rnn_skeleton_3.py:312 NUM_EPOCHS = 100000 ran until stopped by hand;
# we stop at the thesis's ~2,700 epochs (ch. 4.7).
SCRIPT_EPOCHS = 2700


def _thesis(c) -> None:
  c.data.normalize = 'standardize'  # ch. 4.5.3: "standardized augmented pose".
  c.model.streams = ('pose', 'left', 'right')  # ch. 4.5.3: pose and both hands' embeddings.
  # The text gives no widths (ch. 4.5.3: time-distributed FC layers, stacked
  # LSTM blocks, an FC layer, softmax). Ours: the script's pose Dense(256)
  # (rnn_skeleton_3.py:128), a Dense of the embedding's own width on each hand,
  # 3 recurrent layers of 1024 as the script's (rnn_skeleton_3.py:137-151; ch.
  # 4.7's phases 2-3 need at least 2) and an FC of 1024 (rnn_skeleton_3.py:101).
  c.model.pose_widths = (256,)
  c.model.hand_widths = (1024,)
  c.model.lstm_widths = (1024, 1024, 1024)
  c.model.head_width = 1024
  c.model.first_dropout = 0.85  # ch. 4.7: "a dropout layer immediately after this layer".
  c.model.dropout_rate = 0.5  # ours: ch. 4.5.3 puts dropout between layers, no rate.
  c.model.batch_norm = True  # ch. 4.5.3: "batch-normalization technique".
  c.model.use_mask = False  # ours: the thesis fed the padded steps as frames (SPEC 5).
  c.train.batch_size = BATCH_SIZE
  c.train.eval_batch_size = 200  # ours: inference only, any size.
  c.curriculum.top_k = TOP_K
  c.curriculum.pretrain.epochs = PRETRAIN_EPOCHS
  c.curriculum.pretrain.learning_rate = 1e-5  # ch. 4.7.
  c.curriculum.pretrain.decay = 0.0  # ours: ch. 4.7 names none for the pretraining.
  c.curriculum.pretrain.validation_split = VALIDATION_SPLIT
  c.optim.learning_rate = 1e-3  # ch. 4.7.
  c.optim.decay = 1e-3  # ch. 4.7: Keras-style decay.
  c.optim.schedule = 'inverse_time'  # Keras's lr / (1 + decay x iterations).
  dynamic_gestures.set_phases(c, PHASE_EPOCHS)


def _author_script_model(c) -> None:
  """The network of rnn_skeleton_3.py conv_lstm() (lines 113-157)."""
  m = c.model
  m.streams = ('pose', 'left', 'right')  # rnn_skeleton_3.py:116-118 three inputs.
  m.concat_order = ('left', 'pose', 'right')  # rnn_skeleton_3.py:132.
  m.pose_widths = (256,)  # rnn_skeleton_3.py:128 TimeDistributed(Dense(256, relu)).
  m.first_dropout = SCRIPT_DROPOUT  # rnn_skeleton_3.py:129 Dropout(drop_out) ...
  m.batch_norm_last = True  # ... then rnn_skeleton_3.py:130 BatchNormalization().
  m.hand_widths = ()  # rnn_skeleton_3.py:132: the raw 1024-d embeddings.
  m.fusion_widths = (1024,)  # rnn_skeleton_3.py:135 TimeDistributed(Dense(1024, relu)) ...
  m.fusion_batch_norm = False  # ... with no BatchNorm ...
  m.fusion_dropout = 0.0  # ... and no dropout after it.
  m.cell = 'gru'  # rnn_skeleton_3.py:137, 144, 151 GRU.
  m.lstm_widths = (1024, 1024, 1024)  # rnn_skeleton_3.py:137, 144, 151 units=1024.
  # Keras 2.2.x GRU defaults (the script passes neither): it ran on Keras <=
  # 2.2 with TF1 (keras.layers.embeddings and multi_gpu_model imports,
  # tf.ConfigProto, rnn_skeleton_3.py:10, 28, 250; its checkpoint name formats
  # '{val_acc}' with metrics=['accuracy'], rnn_skeleton_3.py:329, 341, which
  # Keras 2.3 renamed 'val_accuracy'), where reset_after=False and the gates
  # are hard_sigmoid (clip(0.2 x + 0.5, 0, 1); Keras 2.3 made them sigmoid).
  m.reset_after = False
  m.recurrent_activation = 'hard_sigmoid'
  m.recurrent_dropout = SCRIPT_DROPOUT  # rnn_skeleton_3.py:137, 144, 151.
  m.dropout_rate = SCRIPT_DROPOUT  # rnn_skeleton_3.py:139, 141, 146, 148, 153.
  m.rnn_batch_norm = True  # rnn_skeleton_3.py:139-141, 146-148 Dropout, BN, Dropout.
  m.last_state_dropout = False  # rnn_skeleton_3.py:151-152: GRU -> Dense directly.
  m.head_width = 512  # rnn_skeleton_3.py:152 Dense(512, relu) ...
  m.head_batch_norm = True  # ... rnn_skeleton_3.py:153-154 Dropout, BatchNormalization.
  m.batch_norm = True  # rnn_skeleton_3.py:130 and the above (Keras momentum 0.99, eps 1e-3).
  m.use_mask = False  # conv_lstm() has no Masking layer.
  # Not modelled: rnn_skeleton_3.py:138, 145 bias_regularizer=l2(0.001) on the
  # first two GRUs (the engine's loss has no per-parameter penalty; 1e-3 x
  # |b|^2 is small next to the cross-entropy), and Keras 2.2 Adam's epsilon
  # 1e-7 (optax's default 1e-8 is used).


def _author_script_training(c) -> None:
  c.seed = SCRIPT_SEED
  c.data.normalize = 'standardize'  # ours: rnn_skeleton_3.py:265 reads pre-normalized data.
  c.train.batch_size = SCRIPT_BATCH_SIZE
  c.train.eval_batch_size = SCRIPT_BATCH_SIZE  # rnn_skeleton_3.py:344 (Keras's fit).
  c.optim.name = 'adam'  # rnn_skeleton_3.py:308.
  c.optim.learning_rate = SCRIPT_LEARNING_RATE
  c.optim.decay = SCRIPT_DECAY
  c.optim.schedule = 'inverse_time'  # Keras 2's decay: lr / (1 + decay x iterations).
  # rnn_skeleton_3.py:331 ModelCheckpoint(monitor='val_loss', mode='min').
  c.checkpoint.best_metric = 'val/loss'
  c.checkpoint.best_mode = 'min'


def _one_phase(c, epochs: int) -> None:
  """One phase with everything trainable: the script's single fit (rnn_skeleton_3.py:341-346)."""
  c.phase_order = ('all',)
  c.phases = ml_collections.ConfigDict({'all': dict(epochs=int(epochs), rules=(('.*', True),))})


def get_config(arg=None):
  c = dynamic_gestures.base_config()
  c.data.num_classes = NUM_CLASSES
  c.train.log_every_steps = 50  # ours.
  c.checkpoint.best_metric = 'val/accuracy'  # ours: the best validation checkpoint is tested.
  _thesis(c)
  if arg in ('thesis', 'masked'):
    c.data.protocol = 'thesis'  # ch. 4.7: the re-shuffled 35,930 / 6,000 / 6,000.
    c.model.use_mask = arg == 'masked'
  elif arg in (None, '', 'official'):
    c.data.protocol = 'official'  # ChaLearn's released train / valid / test lists.
  elif arg == 'quick':
    c.model.pose_widths = (32,)
    c.model.hand_widths = (64,)
    c.model.lstm_widths = (64, 64, 64)
    c.model.head_width = 64
    c.train.batch_size = 16
    c.train.eval_batch_size = 64
    c.train.log_every_steps = 10
    c.curriculum.pretrain.epochs = 2
    c.curriculum.pretrain.learning_rate = 1e-3
    dynamic_gestures.set_phases(c, (1, 1, 1, 2))
  elif arg == 'author_script':
    _author_script_model(c)
    _author_script_training(c)
    c.data.protocol = 'thesis'  # model_eval_isogd.py:53-74, the script's evaluation split.
    c.curriculum.top_k = 0  # rnn_skeleton_3.py:265: all 249 classes from the start.
    _one_phase(c, SCRIPT_EPOCHS)
  elif arg == 'author_script_curriculum':
    _author_script_model(c)  # The thesis's training (batch, curriculum, phases) kept.
    c.data.protocol = 'thesis'
    dynamic_gestures.set_phases(c, PHASE_EPOCHS)  # The GRU blocks' rules (model.cell).
  else:
    raise ValueError(f"dynamic_chalearn: unknown variant {arg!r} ('thesis', nothing / "
                     "'official', 'author_script', 'author_script_curriculum', 'quick', "
                     "'masked')")
  return c
