"""What both synthetic generators do around rendering: claim the output folder, run tasks.

A generator writes into a folder that is new or empty; `overwrite=True`
replaces a data set it wrote before (including the debris of a failed run)
but never a file it did not write, so nothing of the user's is lost and no
stale frame of an earlier, larger run survives (`prepare_output_dir`).
Rendering runs task by task in this process or in worker processes
(`map_tasks`); every task has its own random streams, so the files do not
depend on the number of workers.

    >>> out = generation.prepare_output_dir(out_dir, overwrite, OUTPUT_RE)
    >>> for result in generation.map_tasks(render_one, tasks, num_workers=2):
    ...   ...
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import re
from collections.abc import Callable, Iterator, Sequence


def clear_previous(out_dir: str, output_re: re.Pattern) -> None:
  """Checks `out_dir` holds only a generator's files (`output_re`), and removes them.

  Args:
    out_dir: the folder.
    output_re: matches the generator's files by their '/'-separated path
      relative to `out_dir` (temporary names of interrupted writes included).

  Raises:
    ValueError: the folder holds other files (nothing is removed).
  """
  ours, foreign = [], []
  for folder, _, names in os.walk(out_dir):
    for name in names:
      rel = os.path.relpath(os.path.join(folder, name), out_dir).replace(os.sep, '/')
      (ours if output_re.match(rel) else foreign).append(rel)
  if foreign:
    raise ValueError(f'{out_dir}: overwrite=True only replaces a previous synthetic data set, '
                     f'but the folder holds other files, e.g. {sorted(foreign)[:3]}')
  for rel in ours:
    os.unlink(os.path.join(out_dir, rel))
  for folder, _, _ in sorted(os.walk(out_dir), key=lambda w: -len(w[0])):
    if folder != out_dir and not os.listdir(folder):
      os.rmdir(folder)


def check_output_dir(out_dir, overwrite: bool) -> str:
  """Checks, without writing, that a generator may write into `out_dir`.

  Returns:
    `out_dir` as a str.

  Raises:
    NotADirectoryError: `out_dir` is a file.
    ValueError: a non-empty folder without `overwrite`.
  """
  out_dir = os.fspath(out_dir)
  if os.path.exists(out_dir) and not os.path.isdir(out_dir):
    raise NotADirectoryError(f'{out_dir} is a file, not a folder')
  if os.path.isdir(out_dir) and os.listdir(out_dir) and not overwrite:
    raise ValueError(f'{out_dir}: folder is not empty; pass overwrite=True to replace a '
                     f'previous synthetic data set')
  return out_dir


def prepare_output_dir(out_dir, overwrite: bool, output_re: re.Pattern) -> str:
  """Makes `out_dir` an empty folder to generate into.

  Args:
    out_dir: destination folder: new, empty, or (with `overwrite`) holding
      only this generator's files.
    overwrite: remove a previous data set of this generator first.
    output_re: the generator's files (`clear_previous`).

  Returns:
    `out_dir` as a str.

  Raises:
    ValueError: a non-empty folder without `overwrite`, or one with files
      the generator did not write.
  """
  out_dir = check_output_dir(out_dir, overwrite)
  if os.path.isdir(out_dir) and os.listdir(out_dir):
    clear_previous(out_dir, output_re)
  os.makedirs(out_dir, exist_ok=True)
  return out_dir


def map_tasks(fn: Callable, tasks: Sequence, num_workers: int = 1) -> Iterator:
  """`fn(task)` for every task, in task order, in this process or in `num_workers` processes.

  `fn` and the tasks must be picklable for `num_workers > 1`. Workers are
  started with 'spawn': safe even when the parent has started JAX threads.
  """
  if num_workers <= 1:
    for task in tasks:
      yield fn(task)
    return
  context = multiprocessing.get_context('spawn')
  with concurrent.futures.ProcessPoolExecutor(num_workers, mp_context=context) as pool:
    yield from pool.map(fn, tasks, chunksize=1)
