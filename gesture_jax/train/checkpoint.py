"""Orbax checkpointing: a keep-N 'latest' series and a separate best-by-metric one.

    >>> ckpt = Checkpointer(workdir, keep=3, best_metric='val/accuracy')
    >>> ckpt.save(step, state, meta={'phase': 0}, metrics={'val/accuracy': 0.9})
    >>> restored = ckpt.restore_latest(lambda meta: abstract_state)  # None on a fresh run
    >>> ckpt.discard_after(restored)          # resuming: damaged or later steps out of the way
    >>> restored.step, restored.state, restored.meta
    >>> state, meta = restore_variables('runs/demo/best')            # for inference

Saves are atomic (orbax writes to a temporary directory and renames), so a
run killed at any moment resumes from its last complete checkpoint. Like
jaxline, the best model lives in its own series (`best/`) so keep-N pruning
of `checkpoints/` never deletes it.

Files can still be damaged after the save (a disk that filled up, a copy
that stopped half-way, a deleted file). Restoring tries the newest step
first and falls back to the newest intact one with a warning that names
the skipped steps and why; a run resumed from there renames the damaged
steps ``<step>.damaged`` so that it can save those steps again. When no step
is intact, or when a checkpoint holds another parameter tree than the model
the config builds, the error is one line (`DamagedCheckpointError`,
`ModelMismatchError`; both ValueErrors).
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno as errno_lib
import logging
import math
import os
import re
import shutil
import sys
from collections.abc import Callable, Mapping
from typing import Any

import jax
import orbax.checkpoint as ocp

from gesture_jax.models import common

log = logging.getLogger(__name__)

# How many differing entries a model-mismatch message names (then "and N more").
MISMATCHES_SHOWN = 4


class DamagedCheckpointError(ValueError):
  """No step of a checkpoint series can be read (the message names step and cause)."""


class ModelMismatchError(ValueError):
  """A checkpoint holds another parameter tree than the model the config builds."""


@dataclasses.dataclass(frozen=True)
class Restored:
  """A restored checkpoint step.

  Attributes:
    step: the step that was restored.
    state: the state pytree.
    meta: the JSON metadata saved with it.
    skipped: (step, cause) of the newer steps that were damaged.
  """

  step: int
  state: Any
  meta: dict
  skipped: tuple[tuple[int, str], ...] = ()


class _NotReadOnlyNote(logging.Filter):
  """Drops orbax's 'Given directory is read only' warning: reading is what was asked."""

  def filter(self, record: logging.LogRecord) -> bool:
    return not str(record.msg).startswith('Given directory is read only')


def _manager(directory: str, options: ocp.CheckpointManagerOptions) -> ocp.CheckpointManager:
  # Explicit handlers: item metadata can then be read without a restore call.
  absl_logger, note = logging.getLogger('absl'), _NotReadOnlyNote()
  absl_logger.addFilter(note)
  try:
    return ocp.CheckpointManager(
        os.path.abspath(directory), options=options, item_handlers={
            'state': ocp.StandardCheckpointHandler(), 'meta': ocp.JsonCheckpointHandler()
        })
  finally:
    absl_logger.removeFilter(note)


class _OrbaxWriteFailure(logging.Filter):
  """Drops orbax's own error reports (each with a traceback) of a save that failed.

  Its background threads log them, before or after the save or wait call
  that raises, and asyncio may report a gathered write's failure as never
  retrieved; the failure reaches the caller as one ``OSError``
  (``_writing``). With debug logging (``gesture-jax -v``) they pass.
  Installed on the absl and asyncio loggers by the first Checkpointer.
  """

  def filter(self, record: logging.LogRecord) -> bool:
    if record.levelno < logging.ERROR or logging.getLogger().isEnabledFor(logging.DEBUG):
      return True
    if record.name == 'asyncio':  # a gathered write's failure that no one retrieved
      return 'os_error_code' not in record.getMessage()
    return f'{os.sep}orbax{os.sep}' not in record.pathname


_OS_ERROR_CODE = re.compile(r"os_error_code='?(\d+)")


@contextlib.contextmanager
def _writing(manager: ocp.CheckpointManager):
  """Orbax's save of ``manager``'s folder; a failed write becomes one ``OSError`` naming it.

  TensorStore reports a failed write (a full disk, a file-size limit) as a
  ``ValueError`` whose text carries the system's error code; it becomes
  ``OSError(errno, '<folder>: cannot write the checkpoint: <strerror>')``;
  the step's unfinished folders (``*.orbax-checkpoint-tmp*``) are removed.
  """
  try:
    yield
  except OSError as e:
    _remove_unfinished(manager)
    raise OSError(e.errno, f'{manager.directory}: cannot write the checkpoint: '
                  f'{e.strerror or e}') from None
  except Exception as e:  # pylint: disable=broad-except
    code = _OS_ERROR_CODE.search(str(e))
    if code is None:
      raise
    _remove_unfinished(manager)
    number = int(code.group(1))
    raise OSError(
        number, f'{manager.directory}: cannot write the checkpoint: '
        f'{os.strerror(number)} ({errno_lib.errorcode.get(number, number)})') from None


def _remove_unfinished(manager: ocp.CheckpointManager) -> None:
  folder = os.fspath(manager.directory)
  for name in os.listdir(folder) if os.path.isdir(folder) else ():
    if '.orbax-checkpoint-tmp' in name:
      shutil.rmtree(os.path.join(folder, name), ignore_errors=True)


class Checkpointer:
  """Latest (keep-N) and best (keep-1 by `best_metric`, max or min) checkpoints."""

  def __init__(self, workdir: str, keep: int = 3, best_metric: str | None = 'val/accuracy',
               best_mode: str = 'max'):
    self.best_metric, self.best_mode = best_metric, best_mode
    self._best_value = None  # The kept best step's metric (None: not known yet).
    self._closed = False
    _drop_closed_loop_reports()
    for name in ('absl', 'asyncio'):
      logger = logging.getLogger(name)
      if not any(isinstance(f, _OrbaxWriteFailure) for f in logger.filters):
        logger.addFilter(_OrbaxWriteFailure())
    # Both series can save the same step; on several hosts each needs barriers
    # of its own (orbax names them by step).
    self.latest = _manager(
        os.path.join(workdir, 'checkpoints'),
        ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True,
            multiprocessing_options=ocp.options.MultiprocessingOptions(
                barrier_sync_key_prefix='latest')))
    self.best = None
    if best_metric:
      self.best = _manager(
          os.path.join(workdir, 'best'),
          ocp.CheckpointManagerOptions(
              max_to_keep=1, create=True, best_fn=lambda m: m[best_metric], best_mode=best_mode,
              keep_checkpoints_without_metrics=False,
              multiprocessing_options=ocp.options.MultiprocessingOptions(
                  barrier_sync_key_prefix='best')))

  @staticmethod
  def _args(state, meta):
    return ocp.args.Composite(state=ocp.args.StandardSave(state),
                              meta=ocp.args.JsonSave(dict(meta)))

  def save(self, step: int, state, meta: Mapping, metrics: Mapping | None = None, *,
           latest: bool = True) -> None:
    """Saves the latest series (``latest``) and the best series when `metrics` holds the metric.

    A step whose metric is worse than the best kept one is not written to the
    best series (it keeps one step, the newest among equals, as orbax would
    after writing and pruning it).
    """
    if latest:
      with _writing(self.latest):
        self.latest.save(step, args=self._args(state, meta), force=True)
    if self.best is not None and metrics and self.best_metric in metrics:
      value = float(metrics[self.best_metric])
      if not self._worse_than_kept(value):
        with _writing(self.best):
          self.best.save(step, args=self._args(state, meta),
                         metrics={k: float(v) for k, v in metrics.items()}, force=True)
        self._best_value = value

  def _worse_than_kept(self, value: float) -> bool:
    if self._best_value is None:  # (A resumed run: read the kept step's metric once.)
      step = self.best.best_step()
      try:
        kept = None if step is None else (self.best.metrics(step) or {}).get(self.best_metric)
      except Exception:  # (Damaged metrics: write, and let orbax rank the steps.)
        kept = None
      self._best_value = None if kept is None else float(kept)
    best = self._best_value
    if best is None or not math.isfinite(value) or not math.isfinite(best):
      return False
    return value < best if self.best_mode == 'max' else value > best

  def wait(self) -> None:
    for manager in (self.latest, self.best):
      if manager is not None:
        with _writing(manager):
          manager.wait_until_finished()

  def restore_latest(self, abstract_for: Callable[[dict], Any]) -> Restored | None:
    """The newest intact step of the latest series (read-only; see `discard_after`).

    Args:
      abstract_for: ``meta -> abstract state`` (e.g. ``jax.eval_shape`` of a
        fresh state for the phase in ``meta``): the tree to restore into.

    Returns:
      The restored step, or None when the series has no step at all.

    Raises:
      DamagedCheckpointError: every step is damaged.
      ModelMismatchError: the newest readable step holds another tree.
    """
    return restore_newest_intact(self.latest, abstract_for)

  def discard_after(self, restored: Restored | None) -> None:
    """Makes room for a run resumed from `restored` (None: started afresh) to save its steps again.

    The damaged steps it skipped are renamed ``<step>.damaged`` (kept for a
    look, ignored by orbax), and best-series steps after it (afresh: all of
    them, e.g. a validation saved before a kill, with no latest step yet)
    are deleted: the run saves them again, as an uninterrupted run would have.
    """
    after = -1 if restored is None else restored.step
    for step, _ in () if restored is None else restored.skipped:
      _set_aside(self.latest, step)
    if self.best is not None:
      for step in self.best.all_steps():
        if step > after:
          self.best.delete(step)
      self.best.reload()
      self._best_value = None  # The kept best may have been deleted.
    self.latest.reload()

  def best_step(self) -> int | None:
    return None if self.best is None else self.best.best_step()

  def restore_best(self, abstract_for: Callable[[dict], Any]) -> Restored | None:
    """The best step (None without a best series or step); errors as `restore_latest`."""
    if self.best is None or self.best.best_step() is None:
      return None
    return restore_newest_intact(self.best, abstract_for, steps=[self.best.best_step()])

  def close(self) -> None:
    """Waits for pending saves and closes the managers (again: a no-op)."""
    if self._closed:
      return
    self._closed = True
    self.wait()
    self.latest.close()
    if self.best is not None:
      self.best.close()


def restore_newest_intact(manager: ocp.CheckpointManager,
                          abstract_for: Callable[[dict], Any] | None = None,
                          steps=None) -> Restored | None:
  """Restores the newest step of `manager` that reads back whole.

  Args:
    manager: an orbax manager with the items 'state' and 'meta'.
    abstract_for: ``meta -> abstract state``; None restores the arrays as
      saved (numpy, on the host) without a model check.
    steps: the steps to try, newest first (default: all of the series).

  Returns:
    The first intact step, or None when there are no steps.

  Raises:
    DamagedCheckpointError, ModelMismatchError: see `Checkpointer.restore_latest`.
  """
  directory = os.fspath(manager.directory)
  steps = sorted(manager.all_steps() if steps is None else steps, reverse=True)
  if not steps:
    return None
  _drop_closed_loop_reports()
  skipped = []
  for step in steps:
    step_dir = os.path.join(directory, str(step))
    try:
      meta = dict(
          manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))['meta'])
    except Exception as e:  # orbax / JSON / OS errors all mean: this step is unreadable.
      skipped.append((step, f'meta: {short_cause(e, step_dir)}'))
      continue
    if abstract_for is None:
      restore = ocp.args.StandardRestore()
    else:
      abstract = abstract_for(meta)
      try:
        saved = manager.item_metadata(step)['state']
      except Exception as e:
        skipped.append((step, f'state: {short_cause(e, step_dir)}'))
        continue
      check_same_tree(step_dir, _metadata_tree(saved), abstract)
      restore = ocp.args.StandardRestore(jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract))
    try:
      state = manager.restore(step, args=ocp.args.Composite(state=restore))['state']
    except Exception as e:
      skipped.append((step, f'state: {short_cause(e, step_dir)}'))
      continue
    for bad, cause in skipped:
      log.warning('%s: step %d is damaged (%s); using step %d instead', directory, bad, cause, step)
    return Restored(step, state, meta, tuple(skipped))
  newest, cause = skipped[0]
  older = [str(step) for step, _ in skipped[1:]]
  so_are = (f'; so {"are the older steps" if len(older) > 1 else "is the older step"} '
            f'{", ".join(older)}' if older else '')
  raise DamagedCheckpointError(f'{directory}/{newest}: checkpoint is damaged ({cause}){so_are}')


def restore_variables(directory: str, abstract_state=None):
  """Restores a state pytree from the newest intact step under `directory` (for inference).

  Without `abstract_state` the arrays come back as saved (numpy on host).

  Returns:
    (state, meta).

  Raises:
    FileNotFoundError: no checkpoint in `directory`.
    DamagedCheckpointError: no step reads back whole (one line naming the
      newest step and the first line of the cause).
    ModelMismatchError: `abstract_state` is given and the tree differs.
  """
  manager = _manager(
      directory, ocp.CheckpointManagerOptions(read_only=True, create=False, save_interval_steps=0))
  try:
    abstract_for = None if abstract_state is None else (lambda meta: abstract_state)
    restored = restore_newest_intact(manager, abstract_for)
  finally:
    manager.close()
  if restored is None:
    raise FileNotFoundError(f'no checkpoint in {directory}')
  return restored.state, restored.meta


def check_same_tree(where: str, saved: Mapping[str, tuple[int, ...]], abstract) -> None:
  """Raises ModelMismatchError when a checkpoint's tree differs from `abstract`'s.

  Args:
    where: the checkpoint step's folder, for the message.
    saved: {'/'-joined path: shape} of the checkpoint.
    abstract: the expected state pytree (leaves with a ``shape``).
  """
  expected = {k: tuple(v.shape) for k, v in common.flatten_with_paths(abstract).items()}
  missing = sorted(k for k in expected if k not in saved)
  unexpected = sorted(k for k in saved if k not in expected)
  reshaped = sorted(k for k in expected if k in saved and tuple(saved[k]) != expected[k])
  if not (missing or unexpected or reshaped):
    return
  differences = ([(k, f'{k} (not in the checkpoint)') for k in missing] +
                 [(k, f'{k} (only in the checkpoint)') for k in unexpected] +
                 [(k, f'{k} {tuple(saved[k])} in the checkpoint, {expected[k]} from the config')
                  for k in reshaped])

  def in_model(k):
    return k.startswith(('params/', 'batch_stats/'))

  # The model's own entries first: the optimizer state's differences follow from them.
  names = [text for k, text in sorted(differences, key=lambda d: (not in_model(d[0]), d[0]))]
  what = ('another model than the config builds' if any(in_model(k) for k, _ in differences) else
          'another optimizer state than config.optim and config.phases build')
  more = f' and {len(names) - MISMATCHES_SHOWN} more' if len(names) > MISMATCHES_SHOWN else ''
  raise ModelMismatchError(
      f'{where}: the run folder holds {what}; {len(names)} entries differ: '
      f'{"; ".join(names[:MISMATCHES_SHOWN])}{more}. Use a new --workdir for this config.')


def short_cause(error: BaseException, root: str | None = None, limit: int = 240) -> str:
  """The first line of the innermost cause of `error` (TensorStore errors run to KBs).

  Args:
    error: the exception.
    root: a folder whose absolute path is cut from the file names in the text.
    limit: the most characters kept (the start and the end of a longer text).
  """
  while error.__cause__ is not None:
    error = error.__cause__
  text = str(error).strip().split('\n')[0]
  for noise in (' See full TensorStore details', ' [tensorstore_spec='):
    text = text.split(noise)[0]
  text = re.sub(r' in OCDBT database at local file "[^"]*"', '', text)
  if root:
    text = text.replace(os.path.join(os.path.abspath(root), ''), '')
  if len(text) > limit:  # keep the end too: the innermost detail closes the text
    head = limit // 4
    text = f'{text[:head]} ... {text[head + 5 - limit:]}'
  return f'{type(error).__name__}: {text}' if text else type(error).__name__


def _metadata_tree(saved) -> dict[str, tuple[int, ...]]:
  tree = saved.tree if hasattr(saved, 'tree') else saved
  return {k: tuple(v.shape) for k, v in common.flatten_with_paths(tree).items()}


def _set_aside(manager: ocp.CheckpointManager, step: int) -> None:
  """Renames a damaged step folder to ``<step>.damaged`` (orbax ignores such names)."""
  folder = os.path.join(os.fspath(manager.directory), str(step))
  target, n = f'{folder}.damaged', 1
  while os.path.exists(target):
    target, n = f'{folder}.damaged{n}', n + 1
  os.rename(folder, target)
  log.warning('%s: damaged step renamed to %s', folder, os.path.basename(target))


def _drop_closed_loop_reports() -> None:
  """Silences the stray 'Event loop is closed' reports of a failed orbax read or write.

  When one file of a checkpoint fails to read or write, orbax closes its
  event loop while TensorStore still completes the other operations in
  flight; each completion then reports ``RuntimeError('Event loop is
  closed')`` through `sys.unraisablehook` or `sys.excepthook`, dozens of
  tracebacks around the one-line error. Only those reports are dropped;
  every other one reaches the hook that was installed before. Installed
  once, by the first Checkpointer or restore.
  """

  def closed_loop(value) -> bool:
    return isinstance(value, RuntimeError) and str(value) == 'Event loop is closed'

  previous = sys.unraisablehook
  if not getattr(previous, 'drops_closed_loop_reports', False):

    def unraisable(report):
      if not closed_loop(report.exc_value):
        previous(report)

    unraisable.drops_closed_loop_reports = True
    sys.unraisablehook = unraisable
  previous_except = sys.excepthook
  if not getattr(previous_except, 'drops_closed_loop_reports', False):

    def excepthook(kind, value, traceback):
      if not closed_loop(value):
        previous_except(kind, value, traceback)

    excepthook.drops_closed_loop_reports = True
    sys.excepthook = excepthook
