"""Reading a run folder's checkpoint for inference, with one-line errors.

    >>> variables, meta = read_run('checkpoints/static')        # best/, else checkpoints/
    >>> meta['class_names'], meta['input_size']

A run folder (``gesture-jax train`` / ``demo`` / each estimator of
``train-depth``) holds the ``best/`` series (best validation checkpoint) and
the keep-N ``checkpoints/`` series; both are orbax, with the metadata saved
beside the state. The checkpoint library is imported when a run is read,
not when ``gesture_jax.inference`` is imported.
"""

from __future__ import annotations

import os

WHICH = ('best', 'latest')
# Longest cause quoted from a failed restore: orbax / TensorStore messages
# run to kilobytes, the user needs the first line.
MAX_CAUSE_CHARS = 200


def _first_line(error: BaseException) -> str:
  text = str(error).strip().splitlines()
  line = text[0] if text else type(error).__name__
  return line if len(line) <= MAX_CAUSE_CHARS else line[:MAX_CAUSE_CHARS] + '...'


def series_dir(run_dir: str, which: str = 'best') -> str:
  """The checkpoint series to read: ``best/`` (else ``checkpoints/``) or ``checkpoints/``."""
  if which not in WHICH:
    raise ValueError(f'which must be one of {WHICH}, got {which!r}')
  run_dir = os.fspath(run_dir)
  if not os.path.isdir(run_dir):
    raise FileNotFoundError(f'{run_dir}: no such run folder')
  best = os.path.join(run_dir, 'best')
  if which == 'best' and os.path.isdir(best) and os.listdir(best):
    return best
  latest = os.path.join(run_dir, 'checkpoints')
  if not os.path.isdir(latest):
    raise FileNotFoundError(f'{run_dir} holds no checkpoints (looked for best/ and checkpoints/)')
  return latest


def read_run(run_dir: str, which: str = 'best') -> tuple[dict, dict]:
  """The variables and metadata of a run's newest checkpoint in the chosen series.

  Args:
    run_dir: a run folder.
    which: 'best' (best validation checkpoint; falls back to the latest
      series when there is none) or 'latest'.

  Returns:
    (variables {'params', ['batch_stats']} as host arrays, metadata dict).

  Raises:
    FileNotFoundError: no such folder, or no checkpoint in it.
    ValueError: the checkpoint cannot be restored (damaged), in one line.
  """
  from gesture_jax.train import checkpoint as ckpt_lib
  series = series_dir(run_dir, which)
  try:
    state, meta = ckpt_lib.restore_variables(series)
  except FileNotFoundError as e:
    line = _first_line(e)
    raise FileNotFoundError(line if series in line else f'{series}: {line}') from None
  except ckpt_lib.DamagedCheckpointError as e:  # one line already, naming the step
    raise ValueError(str(e)) from None
  except Exception as e:  # orbax / TensorStore raise many types for damaged files.
    raise ValueError(f'{series}: cannot restore the checkpoint (damaged?): '
                     f'{type(e).__name__}: {_first_line(e)}') from None
  if not isinstance(state, dict) or 'params' not in state:
    raise ValueError(f'{series}: the checkpoint holds no params (not a model checkpoint)')
  variables = {'params': state['params']}
  if state.get('batch_stats'):
    variables['batch_stats'] = state['batch_stats']
  return variables, dict(meta or {})


def fit_to_model(where: str, loaded, expected):
  """``loaded`` variables in the tree of ``expected`` (``jax.eval_shape`` of the model's init).

  Raises:
    ValueError: one line naming the first missing, unexpected or mis-shaped
      parameters (the checkpoint holds another model than its metadata says).
  """
  from gesture_jax.models import common
  try:
    return common.merge_params(loaded, dict(expected))
  except common.ParamsMismatchError as e:
    names = ([f'missing {p}' for p in e.missing] + [f'unexpected {p}' for p in e.unexpected] +
             [f'{p} is {got}, the model wants {want}' for p, got, want in e.mismatched])
    more = f' (+{len(names) - 3} more)' if len(names) > 3 else ''
    raise ValueError(f'{where}: the checkpoint does not fit the model in its metadata: '
                     f'{"; ".join(names[:3])}{more}') from None
