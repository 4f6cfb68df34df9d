"""Thesis set-up (ch. 3.3.3): Inception V3 on 224x224 OpenSign hand crops.

    gesture-jax train --config experiments/static_opensign.py \
        --config.data.manual_dir=/data/opensign \
        --config.data.background_dir=/data/background_photos \
        --config.model.keras_weights=/weights/inception_v3_weights_tf_dim_ordering_tf_kernels_notop.h5 \
        --workdir checkpoints/opensign

Batch 100 (ch. 3.3.2); three phases (ch. 3.3.3): the new head only, then +
the last 2 inception blocks (mixed9, mixed10), then + the last 4 (mixed7 ..
mixed10), 10 epochs each; split 3:1:1 by subject; background substitution
at training time from the photos in ``data.background_dir`` (or procedural
textures when it is ''). Thesis: 98.9 % test, on its own protocol below.

Variants (the part after ``:``):
  ``thesis``: the thesis's protocol and schedule. Data: ``crop224_thesis``,
    the originals plus background-substituted copies written when preparing
    (12,304 per 8,646 frames, ch. 3.3.1), split 3:1:1 at random over all
    images (recordings and copies leak across the splits: a warning says
    so; numbers are not subject-independent), no substitution at training
    time (the thesis substituted offline). Schedule: 10 + 10 epochs, then the
    last phase until validation accuracy stops improving: the thesis's best
    validation accuracy (99.12 %) came at epoch 745 of ~748 (27 h at 130 s an
    epoch), so the last phase may run 980 epochs (1,000 in all) and stops
    after 50 validations (epochs) without improvement (ours); the best
    validation checkpoint is the one tested. Ch. 3 gives no optimizer or
    learning rate; the base config's Adam at 1e-3 is kept. Select the thesis's
    1.5 m sessions with ``--config.data.path_filter=REGEX`` on your copy's
    file names (``<subject>/<label>/<name>.bin``).
  ``quick``: a CPU-sized smoke run of the default pipeline (224x224, batch
    8, one epoch per phase).

Sweeps: ``for lr in 1e-3 3e-4 1e-4; do gesture-jax train ... --config.optim.learning_rate=$lr; done``.
"""

from gesture_jax.tasks import static_gestures

HEAD = r'(embedding|classifier)/.*'  # GAP -> Dense(1024) -> dropout -> Dense(10).


def phases(head_epochs=10, top2_epochs=10, top4_epochs=10):
  """ch. 3.3.3: head, + the last 2 inception blocks, + the last 4 (Keras names)."""
  return {
      'head':
          dict(epochs=head_epochs, rules=((HEAD, True), ('.*', False))),
      'top2':
          dict(epochs=top2_epochs,
               rules=((r'(mixed9|mixed10)/.*', True), (HEAD, True), ('.*', False))),
      'top4':
          dict(epochs=top4_epochs,
               rules=((r'(mixed7|mixed8|mixed9|mixed10)/.*', True), (HEAD, True), ('.*', False))),
  }


def get_config(arg=None):
  c = static_gestures.base_config()
  c.data.builder_config = 'crop224'
  c.model.name = 'inception_v3'
  c.train.batch_size = 100  # ch. 3.3.2.
  c.train.eval_batch_size = 100
  c.phase_order = ('head', 'top2', 'top4')
  c.phases = phases()
  c.checkpoint.best_metric = 'val/accuracy'  # ch. 3.3.3: the best validation weights are tested.
  if arg == 'thesis':
    c.data.builder_config = 'crop224_thesis'
    c.augment.p_background = 0.0  # Substituted offline, in the prepared set.
    c.phases = phases(10, 10, 980)
    c.train.early_stopping.patience = 50
    c.train.early_stopping.monitor = 'val/accuracy'
    c.train.early_stopping.mode = 'max'
    c.train.early_stopping.phases = ('top4',)
  elif arg == 'quick':
    c.train.batch_size = 8
    c.train.eval_batch_size = 8
    c.phases = phases(1, 1, 1)
  elif arg not in (None, '', 'full'):
    raise ValueError(f"static_opensign: unknown variant {arg!r} (use 'thesis', 'quick' or "
                     'nothing)')
  return c
