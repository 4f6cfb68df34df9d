"""Who may reach the runtime's ipc sockets (runtime.ipc; issue 27 item 7): a private folder, and
no listening where someone else holds the path."""

import json
import os
import socket
import subprocess
import sys

import pytest

from gesture_jax.runtime import ipc, transport

CLI = [sys.executable, '-c', 'import sys; from gesture_jax.cli import main; sys.exit(main())']
ROOT = os.geteuid() == 0
NOBODY = 65534


def _listen_elsewhere(path):
  """Another process listening at the Unix socket ``path``; returns it (kill it when done)."""
  code = ('import socket, sys, time\n'
          's = socket.socket(socket.AF_UNIX); s.bind(sys.argv[1]); s.listen()\n'
          'print("ready", flush=True); time.sleep(600)\n')
  proc = subprocess.Popen([sys.executable, '-c', code, str(path)], stdout=subprocess.PIPE,
                          text=True)
  assert proc.stdout.readline().strip() == 'ready'
  return proc


def test_the_socket_folder_is_made_private_and_a_shared_one_is_refused(tmp_path):
  folder = tmp_path / 'run' / 'sockets'
  assert ipc.private_dir(folder) == str(folder)
  assert folder.stat().st_mode & 0o777 == 0o700
  folder.chmod(0o755)
  with pytest.raises(PermissionError, match=r'mode 0755.*chmod 700'):
    ipc.private_dir(folder)
  # Through the addresses every node computes: the stream is named too.
  with pytest.raises(PermissionError, match=r'addresses.frames: .*mode 0755'):
    transport.addresses({}, run_dir=tmp_path / 'run')
  shared = tmp_path / 'shared'
  shared.mkdir(mode=0o777)
  shared.chmod(0o777)
  with pytest.raises(PermissionError, match=r'addresses.gesture: .*mode 0777'):
    transport.addresses({'gesture': f'ipc://{shared}/g.ipc'}, run_dir=tmp_path / 'run2')


@pytest.mark.skipif(not ROOT, reason='giving a folder to another user needs root')
def test_a_socket_folder_of_another_user_is_refused(tmp_path):
  folder = tmp_path / 'sockets'
  folder.mkdir(mode=0o700)
  os.chown(folder, NOBODY, NOBODY)
  with pytest.raises(PermissionError, match=r'belongs to .*65534'):
    ipc.private_dir(folder)


def test_a_path_held_by_another_process_is_refused_and_a_stale_one_reused(tmp_path):
  folder = ipc.private_dir(tmp_path / 'sockets')
  held = os.path.join(folder, 'gesture.ipc')
  impostor = _listen_elsewhere(held)
  try:
    with pytest.raises(PermissionError, match=rf'process {impostor.pid} of .* already listens'):
      ipc.check_socket_path(held)
    # The real socket: a publisher refuses to listen there (nng alone would say "address in use"
    # and not who holds it).
    with pytest.raises(PermissionError, match=rf'process {impostor.pid}'):
      transport.Publisher(f'ipc://{held}')
  finally:
    impostor.kill()
    impostor.wait()
  # The impostor is gone, its socket file stays: a stale path of ours, free to listen at.
  assert os.path.exists(held) and ipc.peer_credentials(held) is None
  ipc.check_socket_path(held)
  with transport.Publisher(f'ipc://{held}') as pub:
    assert ipc.peer_credentials(held) == (os.getpid(), os.geteuid())
    del pub
  not_a_socket = os.path.join(folder, 'file.ipc')
  open(not_a_socket, 'w').close()
  with pytest.raises(PermissionError, match='not a socket'):
    ipc.check_socket_path(not_a_socket)


@pytest.mark.skipif(not ROOT, reason='a socket file of another user needs root')
def test_a_socket_file_of_another_user_is_refused(tmp_path):
  path = str(tmp_path / 's.ipc')
  with socket.socket(socket.AF_UNIX) as s:
    s.bind(path)
  os.chown(path, NOBODY, NOBODY)
  with pytest.raises(PermissionError, match=r'belongs to .*65534'):
    ipc.check_socket_path(path)


@pytest.mark.slow
def test_runtime_up_refuses_a_stream_someone_else_listens_at(tmp_path):
  """A process took the gesture node's socket path (as one could after the node crashed): the
  node refuses it at each start, and the run stops loudly naming that process."""
  run_dir = tmp_path / 'run'
  folder = ipc.private_dir(run_dir / 'sockets')
  impostor = _listen_elsewhere(os.path.join(folder, 'gesture.ipc'))
  try:
    proc = subprocess.run(
        CLI + [
            'runtime', 'up', '--out',
            str(run_dir), '--config.supervisor.max_restarts=1', '--config.controller.duration_s=60'
        ], capture_output=True, text=True, timeout=180, check=False)
  finally:
    impostor.kill()
    impostor.wait()
  assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
  errors = [line for line in proc.stderr.splitlines() if line.startswith('gesture-jax runtime:')]
  assert len(errors) == 1 and 'the gesture node died 2 times' in errors[0], proc.stderr[-2000:]
  assert f'process {impostor.pid}' in errors[0] and 'already listens' in errors[0]
  record = json.load(open(run_dir / 'supervisor.json'))
  assert record['failed']['node'] == 'gesture'
