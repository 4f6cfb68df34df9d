"""Dynamic-gesture ablations on the quick synthetic set: streams, filtering, scale, masking.

    gesture-jax sweep experiments/ablation_dynamic.py --out runs/ablation
    gesture-jax sweep experiments/ablation_dynamic.py --out runs/ablation --seeds 0 \\
        --only pose+hands pose --static-run checkpoints/demo/static
    gesture-jax sweep experiments/ablation_dynamic.py --out runs/precision \\
        --only pose+hands bfloat16      # bfloat16 against float32 compute, 3 seeds

`get_config(arg)` is the base of every setting: ``dynamic_synthetic:quick``
(the CNN-LSTM with the top-K curriculum) plus two blocks the sweep reads
and removes before training: ``world`` (``dynamic_pipeline.synthetic_world``
arguments: the demo-sized world, 12 classes x 20 subjects x 2 videos) and
``prepare`` (``dynamic_prepare.PrepareConfig`` fields over the world's
camera: the skeleton filter of ch. 4.4.1 with K = 7, the scale normalization
of ch. 4.4.1 on).

`SWEEP` lists the settings in table order. Each changes the base in one
place: ``overrides`` (dotted config keys) change the training only, so
those settings share the base's prepared folder; ``prepare`` changes the
preparation, so the setting gets a prepared folder of its own, named after
its options. `SEEDS` are the training seeds (``config.seed``); the world
and its preparation are the same for every seed.

Args (after ``:``): ``quick`` (default: the epochs of
``dynamic_synthetic:quick``, pretraining 8 + phases 2 / 2 / 3 / 30), ``short``
(half the epochs, for a loaded machine), ``tiny`` (unit-test widths).
"""

import ml_collections

from gesture_jax.configs import dynamic_synthetic
from gesture_jax.tasks import dynamic_gestures

SEEDS = (0, 1, 2)

SWEEP = [
    {
        'name': 'pose+hands', 'description': 'all three streams (the base)', 'overrides': {},
        'prepare': {}
    },
    {
        'name': 'pose', 'description': 'pose stream only',
        'overrides': {'model.streams': ('pose',)}, 'prepare': {}
    },
    {
        'name': 'hands', 'description': 'left + right hand embeddings only',
        'overrides': {'model.streams': ('left', 'right')}, 'prepare': {}
    },
    {
        'name': 'no_filter', 'description': 'pose + hands, no skeleton filtering (K = 1)',
        'overrides': {}, 'prepare': {'filter_window': 1}
    },
    {
        'name': 'no_scale_norm', 'description': 'pose + hands, no scale normalization',
        'overrides': {}, 'prepare': {'scale_normalization': False}
    },
    {
        'name': 'no_mask', 'description': 'pose + hands, padded steps fed to the LSTMs',
        'overrides': {'model.use_mask': False}, 'prepare': {}
    },
    {
        # Mixed precision parity (SPEC 8): `--only pose+hands bfloat16`.
        'name': 'bfloat16',
        'description': 'pose + hands, bfloat16 compute, float32 parameters',
        'overrides': {'model.dtype': 'bfloat16'},
        'prepare': {}
    },
]


def get_config(arg=None):
  """The base config of every setting (module docstring).

  Args:
    arg: 'quick' (default), 'short' or 'tiny'.

  Returns:
    ``dynamic_synthetic`` config with ``world`` and ``prepare`` blocks.
  """
  arg = arg or 'quick'
  if arg not in ('quick', 'short', 'tiny'):
    raise ValueError(f'ablation_dynamic: unknown variant {arg!r} (quick, short, tiny)')
  c = dynamic_synthetic.get_config('tiny' if arg == 'tiny' else 'quick')
  if arg == 'short':
    c.curriculum.pretrain.epochs = 4
    dynamic_gestures.set_phases(c, (1, 1, 2, 15))
  c.world = ml_collections.ConfigDict(dict(subjects=20, classes=12, videos_per_class=2, seed=0))
  c.prepare = ml_collections.ConfigDict(dict(filter_window=7, scale_normalization=True))
  return c
