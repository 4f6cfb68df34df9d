"""Thesis set-up (ch. 3.3.3): Inception V3 on 224x224 OpenSign hand crops.

    gesture-jax train --config experiments/static_opensign.py \
        --config.data.manual_dir=/data/opensign \
        --config.model.keras_weights=/weights/inception_v3_weights_tf_dim_ordering_tf_kernels_notop.h5 \
        --workdir checkpoints/opensign

Batch 100, split 3:1:1 by subject (``--config.data.builder_config=
crop224_frame_split`` for the thesis's random split of images), phases head
-> +2 inception blocks -> +4 blocks, 10 epochs each. Thesis: 98.9 % test.
Arg ``quick``: a CPU-sized smoke run of the same pipeline (224x224, batch 8,
one epoch per phase).

Sweeps: ``for lr in 1e-3 3e-4 1e-4; do gesture-jax train ... --config.optim.learning_rate=$lr; done``.
"""

from gesture_jax.tasks import static_gestures


def get_config(arg=None):
  c = static_gestures.base_config()
  c.data.builder_config = 'crop224'
  c.model.name = 'inception_v3'
  if arg == 'quick':
    c.train.batch_size = 8
    c.train.eval_batch_size = 8
    for name in c.phase_order:
      c.phases[name].epochs = 1
  elif arg not in (None, '', 'full'):
    raise ValueError(f"static_opensign: unknown variant {arg!r} (use 'quick' or nothing)")
  return c
