"""Run in a subprocess with 8 host devices: 1-device vs 8-device training agree.

Prints one JSON line with the max abs differences (read by test_sharding.py).
"""

import json
import os
import sys
import tempfile

os.environ['XLA_FLAGS'] = (os.environ.get('XLA_FLAGS', '') +
                           ' --xla_force_host_platform_device_count=8')
import jax  # noqa: E402  (after XLA_FLAGS)
import numpy as np  # noqa: E402
from jax.sharding import NamedSharding, PartitionSpec as P  # noqa: E402

from gesture_jax.train import freeze, loop, steps  # noqa: E402
from tests.train import toy  # noqa: E402


def one_step(devices):
  mesh = jax.sharding.Mesh(np.asarray(devices), ('data',))
  rep, dat = NamedSharding(mesh, P()), NamedSharding(mesh, P('data'))
  model = toy.ToyNet(3)
  variables = model.init(jax.random.PRNGKey(0), np.ones((16, 8), np.float32))
  mask = freeze.trainable_mask((('.*', True),), variables['params'])
  tx = freeze.masked_optimizer(loop.make_optimizer(toy.config().optim), mask)
  state = {
      'params': variables['params'], 'batch_stats': variables['batch_stats'],
      'opt_state': tx.init(variables['params']), 'step': np.int32(0), 'rng': jax.random.PRNGKey(1)
  }
  fn = jax.jit(steps.make_train_step(model.apply, tx, mask, frozenset(), toy.preprocess),
               in_shardings=(rep, dat, rep), out_shardings=(rep, rep))
  batch = toy.blobs(16, seed=5)[np.arange(16)]
  state, m = fn(jax.device_put(state, rep), jax.device_put(batch, dat),
                jax.device_put({'scale': np.float32(1.0)}, rep))
  shards = len(state['params']['classifier']['kernel'].sharding.device_set)
  return jax.device_get(state), jax.device_get(m), shards


def main():
  assert len(jax.devices()) == 8, jax.devices()
  s1, m1, _ = one_step(jax.devices()[:1])
  s8, m8, shards = one_step(jax.devices())

  def diff(a, b):
    return max(
        float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))

  out = {
      'devices': len(jax.devices()), 'state_devices': shards,
      'step_params': diff(s1['params'],
                          s8['params']), 'step_stats': diff(s1['batch_stats'], s8['batch_stats']),
      'step_loss': abs(float(m1['loss']) - float(m8['loss']))
  }
  with tempfile.TemporaryDirectory() as d:
    r1 = loop.train_and_evaluate(toy.config(), os.path.join(d, 'one'), toy.task(),
                                 devices=jax.devices()[:1])
    r8 = loop.train_and_evaluate(toy.config(), os.path.join(d, 'eight'), toy.task())
  out['loop_devices'] = r8['num_devices']
  out['loop_test_loss'] = abs(r1['test']['loss'] - r8['test']['loss'])
  out['loop_test_acc'] = abs(r1['test']['accuracy'] - r8['test']['accuracy'])
  print('RESULT ' + json.dumps(out))


if __name__ == '__main__':
  sys.exit(main())
