"""Tests for gesture_jax.train.distributed: where the settings come from, and one process's rows."""

import ml_collections
import numpy as np
import pytest

from gesture_jax.config import ConfigError
from gesture_jax.data import pipeline
from gesture_jax.train import distributed


def _config(**values):
  return ml_collections.ConfigDict({'distributed': dict(distributed.CONFIG, **values)})


def test_settings_come_from_the_config_then_the_environment():
  env = {'JAX_COORDINATOR_ADDRESS': 'h0:1234', 'JAX_NUM_PROCESSES': '4', 'JAX_PROCESS_ID': '2'}
  assert distributed.settings(_config(), {}) is None  # one process
  assert distributed.settings(None, {}) is None
  assert distributed.settings(_config(), env) == ('h0:1234', 4, 2, False)
  # The config wins, and a process id of 0 is an id, not "unset".
  assert distributed.settings(_config(coordinator_address='h9:99', process_id=0),
                              env) == ('h9:99', 4, 0, False)
  # Cluster detection fills in the rest.
  assert distributed.settings(_config(auto=True), {}) == (None, None, None, True)


@pytest.mark.parametrize('values, env, match', [
    ({}, {'JAX_NUM_PROCESSES': '2'}, 'missing JAX_COORDINATOR_ADDRESS, JAX_PROCESS_ID'),
    ({'coordinator_address': 'nohost'}, {}, "distributed.coordinator_address = 'nohost' must be"),
    ({}, {'JAX_COORDINATOR_ADDRESS': 'h:1', 'JAX_NUM_PROCESSES': 'two', 'JAX_PROCESS_ID': '0'
         }, "JAX_NUM_PROCESSES = 'two' must be an integer"),
    ({'num_processes': 0}, {}, 'distributed.num_processes = 0 must be >= 1'),
    ({'coordinator_address': 'h:1', 'num_processes': 2, 'process_id': 2
     }, {}, 'process id 2 must be < the process count 2'),
    ({'port': 5}, {}, 'unknown config keys distributed.port'),
])
def test_bad_settings_name_the_key(values, env, match):
  with pytest.raises(ConfigError, match=match):
    distributed.settings(_config(**values), env)


def test_each_process_reads_only_its_rows_of_the_global_batches():
  """The processes' rows, in order, are the one-process batches; each reads only its own."""
  source = pipeline.ArraySource({'x': np.arange(40) * 10})
  read = []

  class Counting:

    def __len__(self):
      return len(source)

    def __getitem__(self, idx):
      read.append(np.asarray(idx).copy())
      return source[idx]

  whole = list(pipeline.iterate_batches(source, 8, seed=3, epoch=1, prefetch=0))
  parts = []
  for rows in (slice(0, 4), slice(4, 8)):
    parts.append(
        list(pipeline.iterate_batches(Counting(), 8, seed=3, epoch=1, prefetch=0, rows=rows)))
  for b, batch in enumerate(whole):
    np.testing.assert_array_equal(np.concatenate([parts[0][b]['x'], parts[1][b]['x']]), batch['x'])
  assert all(len(idx) == 4 for idx in read)  # never a whole batch
  # The last, padded eval batch: each process's valid rows are the global batch's.
  small = pipeline.ArraySource({'x': np.arange(13)})
  whole = list(pipeline.iterate_batches(small, 8, shuffle=False, drop_remainder=False, prefetch=0))
  half = list(
      pipeline.iterate_batches(small, 8, shuffle=False, drop_remainder=False, prefetch=0,
                               rows=slice(4, 8)))
  np.testing.assert_array_equal(half[-1]['valid'], whole[-1]['valid'][4:])


def test_local_rows_of_one_process():
  assert distributed.local_rows(16) == slice(0, 16)
  assert distributed.is_main()
