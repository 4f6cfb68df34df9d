"""Host-side file helpers: atomic writes and early checks of output folders.

    >>> with atomic_write('out/summary.json', 'w') as f:   # all or nothing
    ...   json.dump(summary, f)
    >>> write_json('out/summary.json', summary)
    >>> check_writable_dir('checkpoints/run', '--workdir')  # before long work

A writer writes to a temporary name in the same folder and renames it over
the target only when the write finished, so a reader never sees half a file
and a killed job never leaves one. The temporary name is per process, so
parallel writers of different files in one folder never collide.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from typing import IO, Any


def temporary_path(path: str, keep_extension: bool = False) -> str:
  """A per-process temporary name beside `path` (same folder: the rename is atomic).

  With `keep_extension` the marker goes before the extension
  (`clip.tmp123.avi`), for writers that pick the format from the name.
  """
  if keep_extension:
    stem, ext = os.path.splitext(path)
    return f'{stem}.tmp{os.getpid()}{ext}'
  return f'{path}.tmp{os.getpid()}'


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, keep_extension: bool = False) -> Iterator[str]:
  """Yields a temporary path to write; renames it to `path` if the block succeeds.

  For writers that want a file name (cv2.VideoWriter, np.savez, zipfile):
  on any exception the temporary file is removed and `path` is untouched.
  `keep_extension` as in `temporary_path` (cv2.VideoWriter with FFmpeg
  needs it).
  """
  path = os.fspath(path)
  tmp = temporary_path(path, keep_extension)
  try:
    yield tmp
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = 'w', **open_kwargs) -> Iterator[IO]:
  """``open(path, mode)`` that appears at `path` only once the block completes."""
  if mode not in ('w', 'wb'):
    raise ValueError(f"atomic_write supports modes 'w' and 'wb', got {mode!r}")
  with atomic_path(path) as tmp:
    # open() honours the umask, unlike tempfile.mkstemp.
    with open(tmp, mode, **open_kwargs) as f:
      yield f


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
  """Writes `obj` as JSON, atomically."""
  with atomic_write(path, 'w') as f:
    json.dump(obj, f, indent=indent)


def check_writable_dir(path: str | os.PathLike, what: str) -> str:
  """Creates `path` if needed and checks that files can be written in it.

  Called before long work starts, so that a bad output folder fails in
  seconds with a message naming it, not after an hour of training.

  Args:
    path: the folder.
    what: how the user named it, for the message (e.g. '--workdir').

  Returns:
    The absolute path.

  Raises:
    NotADirectoryError: `path` (or a parent) is a file.
    PermissionError: the folder cannot be created or written.
  """
  path = os.path.abspath(os.fspath(path))
  if os.path.exists(path) and not os.path.isdir(path):
    raise NotADirectoryError(f'{what} {path} is a file, not a folder')
  try:
    os.makedirs(path, exist_ok=True)
  except (FileExistsError, NotADirectoryError) as e:
    raise NotADirectoryError(f'{what} {path}: a parent is not a folder ({e.strerror})') from None
  except PermissionError:
    raise PermissionError(f'{what} {path}: cannot create the folder (permission denied)') from None
  probe = os.path.join(path, f'.write_check{os.getpid()}')
  try:
    with open(probe, 'w'):
      pass
    os.unlink(probe)
  except OSError as e:
    raise PermissionError(f'{what} {path} is not writable ({e.strerror})') from None
  return path
