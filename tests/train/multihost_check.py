"""Run as a subprocess: the toy task trained by one process of 8 devices, or one of 2 of 4.

    python -m tests.train.multihost_check single WORKDIR
    python -m tests.train.multihost_check worker PROCESS_ID PORT WORKDIR   # (twice, 0 and 1)

Prints ``RESULT {json}`` (process 0) with the summary's losses and accuracies
and the metrics.jsonl records, read by test_multihost.py.
"""

import json
import logging
import os
import sys

MODE = sys.argv[1]
DEVICES = 8 if MODE == 'single' else 4
os.environ['XLA_FLAGS'] = (os.environ.get('XLA_FLAGS', '') +
                           f' --xla_force_host_platform_device_count={DEVICES}')
if MODE == 'worker':
  os.environ.update(JAX_COORDINATOR_ADDRESS=f'localhost:{sys.argv[3]}', JAX_NUM_PROCESSES='2',
                    JAX_PROCESS_ID=sys.argv[2])

import jax  # noqa: E402  (after XLA_FLAGS)

from gesture_jax.train import distributed, loop  # noqa: E402
from tests.train import toy  # noqa: E402


def main():
  logging.basicConfig(level=logging.WARNING)
  logging.getLogger('gesture_jax').setLevel(logging.INFO)  # 'resumed from step N'
  workdir = sys.argv[-1]
  config = toy.config(**{'train.batch_size': 16, 'train.eval_batch_size': 16})
  assert distributed.initialize(config) == (MODE == 'worker')
  assert jax.device_count() == 8 and jax.local_device_count() == DEVICES
  interrupt = int(os.environ.get('INTERRUPT_AT_STEP', '0')) or None
  summary = loop.train_and_evaluate(config, workdir, toy.task(), interrupt_at_step=interrupt)
  if distributed.is_main():
    with open(os.path.join(workdir, 'metrics.jsonl')) as f:
      records = [json.loads(line) for line in f]
    result = {
        'processes': jax.process_count(), 'final_step': summary['final_step'],
        'best_step': summary['best_step'], 'splits': {
            s: {k: summary[s][k] for k in ('loss', 'accuracy')} for s in ('validation', 'test')
        }, 'metrics': records
    }
    print('RESULT ' + json.dumps(result), flush=True)


if __name__ == '__main__':
  main()
