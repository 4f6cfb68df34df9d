"""The runtime's ipc sockets: in a folder only their owner can enter, at paths nobody else holds.

Any process that can reach a Unix socket can talk to it, and nothing on
the wire says who it is (``README``: what protects the runtime's sockets).
So the sockets of a run live in a folder of mode 0700 owned by the user
who runs it (``private_dir``: created so, or refused when it exists with
another owner or mode), and a node that listens first checks that no one
else holds its socket path (``check_socket_path``: a live listener there,
or a socket file of another user, is refused, naming the process that
holds it where the system tells).

    >>> from gesture_jax.runtime import ipc
    >>> folder = ipc.private_dir('runs/cell1/sockets')   # 0700, yours
    >>> ipc.check_socket_path(f'{folder}/gesture.ipc')   # before listening there
"""

from __future__ import annotations

import errno
import os
import pathlib
import pwd
import socket
import stat
import struct

# struct ucred of SO_PEERCRED (Linux): pid, uid, gid.
_UCRED = struct.Struct('3i')


def _user(uid: int) -> str:
  try:
    return f'{pwd.getpwuid(uid).pw_name} (uid {uid})'
  except KeyError:
    return f'uid {uid}'


def private_dir(path) -> str:
  """Creates ``path`` with mode 0700, or checks that it is the user's own and private.

  Returns:
    The folder's absolute path.

  Raises:
    PermissionError: the folder belongs to another user, or others may
      enter it (group or other permission bits); the message names the
      owner and mode and how to fix it.
    NotADirectoryError: ``path`` exists and is not a folder.
  """
  path = pathlib.Path(path).absolute()
  path.parent.mkdir(parents=True, exist_ok=True)
  try:
    path.mkdir(mode=0o700)
  except FileExistsError:
    pass
  info = path.lstat()
  if not stat.S_ISDIR(info.st_mode):
    raise NotADirectoryError(f'{path}: the runtime\'s socket folder is not a folder')
  if info.st_uid != os.geteuid():
    raise PermissionError(f'{path}: the socket folder belongs to {_user(info.st_uid)}, not to '
                          f'{_user(os.geteuid())} who runs the robot; use a run folder of your own')
  mode = stat.S_IMODE(info.st_mode)
  if mode & 0o077:
    raise PermissionError(f'{path}: the socket folder has mode {mode:04o}: others could reach the '
                          f'robot\'s sockets; it must be 0700 (chmod 700 {path})')
  return str(path)


def peer_credentials(path) -> tuple[int, int] | None:
  """``(pid, uid)`` of the process listening at the Unix socket ``path``; None if none listens."""
  with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
    s.settimeout(1.0)
    try:
      s.connect(str(path))
    except (ConnectionRefusedError, FileNotFoundError):
      return None
    except OSError as e:
      if e.errno in (errno.ECONNREFUSED, errno.ENOENT, errno.ENOTSOCK):
        return None
      raise
    pid, uid, _ = _UCRED.unpack(s.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _UCRED.size))
    return pid, uid


def check_socket_path(path) -> None:
  """Refuses to listen at ``path`` when someone else holds it.

  Free: no file, or a socket file of this user's that nobody listens at (a
  crashed node's; nng replaces it).

  Raises:
    PermissionError: a process listens there (its pid and user named), or
      the socket file belongs to another user, or the path is not a socket.
  """
  path = pathlib.Path(path)
  try:
    info = path.lstat()
  except FileNotFoundError:
    return
  if not stat.S_ISSOCK(info.st_mode):
    raise PermissionError(f'{path}: not a socket; refusing to listen where a file of '
                          f'{_user(info.st_uid)} is')
  if info.st_uid != os.geteuid():
    raise PermissionError(f'{path}: the socket belongs to {_user(info.st_uid)}; refusing to listen '
                          'at a path someone else holds')
  holder = peer_credentials(path)
  if holder is not None:
    pid, uid = holder
    raise PermissionError(f'{path}: process {pid} of {_user(uid)} already listens here; refusing '
                          'to share the stream (stop it, or give this run its own folder)')
