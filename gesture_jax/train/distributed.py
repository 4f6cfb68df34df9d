"""Several processes, one training run: JAX's distributed runtime (SPEC 8).

Every process runs the same program. ``initialize`` connects it to the
others (``jax.distributed.initialize``); from then on ``jax.devices()`` is
every process's devices, the loop's mesh spans them all, and each process
feeds its own devices: ``local_rows`` is its part of each global batch
(contiguous, in process order, as ``jax.devices()`` orders the devices),
which ``global_array`` joins into one array sharded over the mesh. So each
process reads only its rows of the data files, and the batches, hence the
result, are those of one process with all the devices (tested against 8
devices in one process). Metrics, plots and summaries are written by
process 0 (``is_main``); orbax saves the checkpoints from every process, as
it expects.

Where the settings come from, first found wins:

  1. the config: ``distributed.coordinator_address`` ('host:port'),
     ``distributed.num_processes``, ``distributed.process_id``;
  2. the environment: ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``,
     ``JAX_PROCESS_ID`` (and ``JAX_LOCAL_DEVICE_IDS``, read by JAX);
  3. JAX's cluster detection (SLURM, Open MPI, Cloud TPU, Kubernetes) when
     ``distributed.auto`` is True.

Nothing set: one process, as before. On CPUs the processes' collectives go
through gloo (``jax_cpu_collectives_implementation``), which is what the
tests use: two processes of 4 forced host devices each on one machine.

Example (two processes on one machine, or one per host with the first
host's address)::

    JAX_COORDINATOR_ADDRESS=localhost:12355 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0 \\
        gesture-jax train --config static_synthetic:quick --workdir runs/a &
    JAX_COORDINATOR_ADDRESS=localhost:12355 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=1 \\
        gesture-jax train --config static_synthetic:quick --workdir runs/a
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator, Mapping
from typing import NamedTuple

import jax
import numpy as np

from gesture_jax.config import ConfigError

log = logging.getLogger(__name__)

ENV = ('JAX_COORDINATOR_ADDRESS', 'JAX_NUM_PROCESSES', 'JAX_PROCESS_ID')
UNSET = (None, '', -1)  # a config value that leaves the setting to the environment
# The ``distributed`` section of the training configs (unset: the environment decides).
CONFIG = {'coordinator_address': '', 'num_processes': -1, 'process_id': -1, 'auto': False}


class Settings(NamedTuple):
  coordinator_address: str | None
  num_processes: int | None
  process_id: int | None
  auto: bool = False  # JAX's cluster detection fills what is unset


def settings(config=None, environ: Mapping[str, str] = os.environ) -> Settings | None:
  """The distributed settings of a run; None for one process (nothing set).

  Raises:
    ConfigError: a bad or incomplete setting, naming the key or variable.
  """
  section = {} if config is None else dict(config.get('distributed', {}) or {})
  unknown = sorted(set(section) - {'coordinator_address', 'num_processes', 'process_id', 'auto'})
  if unknown:
    raise ConfigError(f'unknown config keys distributed.{unknown[0]} (known: '
                      'coordinator_address, num_processes, process_id, auto)')

  def pick(key, env, kind):  # config, else environment; None when neither sets it
    value, where = section.get(key), f'distributed.{key}'
    if value in UNSET:
      value, where = environ.get(env), env
      if value in UNSET:
        return None
    if kind is str:
      if not isinstance(value, str) or ':' not in value:
        raise ConfigError(f"{where} = {value!r} must be 'host:port'")
      return value
    try:
      value = int(value)
    except (TypeError, ValueError):
      raise ConfigError(f'{where} = {value!r} must be an integer') from None
    low = 1 if key == 'num_processes' else 0
    if value < low:
      raise ConfigError(f'{where} = {value} must be >= {low}')
    return value

  address = pick('coordinator_address', ENV[0], str)
  count = pick('num_processes', ENV[1], int)
  pid = pick('process_id', ENV[2], int)
  auto = bool(section.get('auto', False))
  if address is None and count is None and pid is None and not auto:
    return None
  if not auto and None in (address, count, pid):
    missing = [n for n, v in zip(ENV, (address, count, pid)) if v is None]
    raise ConfigError(f'distributed training needs a coordinator address, a process count and a '
                      f'process id; missing {", ".join(missing)} (or distributed.auto = True on '
                      'SLURM, Open MPI, Cloud TPU or Kubernetes)')
  if count is not None and pid is not None and pid >= count:
    raise ConfigError(f'process id {pid} must be < the process count {count}')
  return Settings(address, count, pid, auto)


def initialize(config=None, environ: Mapping[str, str] = os.environ) -> bool:
  """Connects this process to the others, once; True when running distributed.

  Call it before anything touches a device (the first jax call fixes the
  backend). A second call does nothing.
  """
  found = settings(config, environ)
  if found is None:
    return jax.process_count() > 1
  if jax.distributed.is_initialized():
    return True
  # gloo collectives for CPU devices across processes (JAX has none by default).
  jax.config.update('jax_cpu_collectives_implementation', 'gloo')
  jax.distributed.initialize(coordinator_address=found.coordinator_address,
                             num_processes=found.num_processes, process_id=found.process_id)
  log.info('process %d of %d; %d local of %d devices', jax.process_index(), jax.process_count(),
           jax.local_device_count(), jax.device_count())
  return True


def is_main() -> bool:
  """Whether this process writes the run's files (metrics, plots, summary)."""
  return jax.process_index() == 0


def local_rows(batch_size: int) -> slice:
  """This process's rows of a global batch (its devices' part, in process order).

  Raises:
    ConfigError: the batch does not split evenly over the processes' devices.
  """
  count, index = jax.process_count(), jax.process_index()
  if batch_size % count:
    raise ConfigError(f'the batch size {batch_size} must be a multiple of the process count '
                      f'{count}')
  per = batch_size // count
  return slice(index * per, (index + 1) * per)


def global_array(sharding, local_tree):
  """Joins every process's rows (``local_tree``) into arrays sharded by ``sharding``."""
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)),
                      local_tree)


@contextlib.contextmanager
def main_first(name: str) -> Iterator[None]:
  """Process 0 runs the block first, then the others (e.g. build a data set once, then open it).

  A barrier of every process (``name`` identifies it); one process: just the block.
  """
  if jax.process_count() == 1:
    yield
    return
  from jax.experimental import multihost_utils  # pylint: disable=import-outside-toplevel
  if not is_main():
    multihost_utils.sync_global_devices(name)
  yield
  if is_main():
    multihost_utils.sync_global_devices(name)
