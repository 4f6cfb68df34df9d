"""Static hand gestures on the built-in synthetic OpenSign-format data (CPU minutes).

    gesture-jax generate static --out data/static --subjects 20 --frames-per-class 12
    gesture-jax train --config static_synthetic:quick \
        --config.data.manual_dir=data/static --workdir checkpoints/static_synth

SmallCNN (the thesis's earlier LeNet-style model) on 64x64 crops, trained from
scratch in one phase, with the same augmentation (background substitution,
30/30/30/10 pre-processing mix, random affine) as the Inception V3 set-up.
This is what `gesture-jax demo` runs. Arg ``quick`` (default) is the demo;
``tiny`` is the unit-test size; ``inception`` swaps in Inception V3 at 224.
"""

from gesture_jax.tasks import static_gestures


def get_config(arg=None):
  arg = arg or 'quick'
  c = static_gestures.base_config()
  c.data.builder_config = 'crop64'
  c.model.name = 'small_cnn'
  c.model.dropout_rate = 0.3
  # Two 3x3 convs per block: validation 0.95 vs 0.87 after 900 steps with one
  # (40 synthetic subjects, measured).
  c.model.convs_per_block = 2
  c.model.batch_norm = False  # BatchNorm stalls training on these crops (see SmallCNN).
  c.train.batch_size = 64
  c.train.eval_batch_size = 128
  c.train.log_every_steps = 10
  # A validation of the 960 crops costs ~1.5 s (30 of them: ~45 s of the
  # demo); every 3rd epoch (and the last) still finds the best checkpoint
  # of the cosine schedule, which ends at the top.
  c.train.eval_every_epochs = 3
  # The latest checkpoint with each validation (and at the end), not every
  # epoch and every 200 steps: each save writes the weights and Adam's
  # moments (~30 MB).
  c.checkpoint.every_epochs = 3
  c.train.checkpoint_every_steps = 0
  # bfloat16 on CPUs with AMX-BF16 / AVX512-BF16 (Xeon: ~35% faster steps, same
  # accuracy) and accelerators, float32 elsewhere (AVX2 EPYC: bf16 is slower).
  c.model.dtype = 'auto'
  c.optim.learning_rate = 1e-3  # 2e-3 stalls at chance for 350+ steps (measured).
  c.optim.schedule = 'cosine'
  c.optim.warmup_steps = 50
  # Milder than the thesis's 224x224 settings: at 64x64 the same absolute
  # noise and shear destroy the fingers (measured: chance-level loss for
  # hundreds of steps with the defaults, 0.87 validation accuracy with these).
  c.augment.p_background = 0.5
  c.augment.noise_sigma = 10.0
  c.augment.salt_pepper_amount = 0.01
  c.augment.rotation_range = 10.0
  c.augment.shear_range = 5.0
  c.augment.channel_shift_range = 10.0
  c.phase_order = ('all',)
  c.phases = {'all': dict(epochs=30, rules=(('.*', True),))}
  if arg == 'tiny':
    c.train.batch_size = 16
    c.train.eval_batch_size = 32
    c.train.log_every_steps = 2
    c.train.checkpoint_every_steps = 4
    c.checkpoint.every_epochs = 1
    c.phases.all.epochs = 2
    c.train.eval_every_epochs = 1
    c.data.num_backgrounds = 8
  elif arg == 'inception':
    c.data.builder_config = 'crop224'
    c.model.name = 'inception_v3'
    c.train.batch_size = 16
    c.train.eval_batch_size = 32
  elif arg != 'quick':
    raise ValueError(f"static_synthetic: unknown variant {arg!r} (quick, tiny, inception)")
  return c
