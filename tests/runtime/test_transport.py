"""Tests for gesture_jax.runtime.transport: real sockets over ipc and tcp loopback."""

import socket
import struct
import threading
import time
import tracemalloc

import numpy as np
import pynng
import pytest

from gesture_jax.runtime import messages
from gesture_jax.runtime import transport

rng = np.random.default_rng(0)
RGB = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)
DEPTH = rng.uniform(0.5, 4.0, (12, 16)).astype(np.float32)
BODY = rng.uniform(0, 640, (25, 3)).astype(np.float32)
HAND = rng.uniform(0, 640, (21, 3)).astype(np.float32)
CONFIG = transport.TransportConfig(recv_timeout=0.3, send_timeout=0.5, queue=4, reconnect=0.01)


def _frame(seq):
  return bytes(messages.encode(messages.FrameMessage(seq, seq / 20, RGB, DEPTH)))


def _skeleton(seq):
  return bytes(messages.encode(messages.SkeletonMessage(seq, seq / 20, BODY, HAND, None, None, 1)))


def _gesture(seq, label='L'):
  return bytes(messages.encode(messages.GestureMessage(seq, seq / 20, label, 0.9, True, 'right')))


def _free_port():
  with socket.socket() as s:
    s.bind(('127.0.0.1', 0))
    return s.getsockname()[1]


def _eventually(condition, timeout=2.0):
  deadline = time.monotonic() + timeout
  while not condition():
    if time.monotonic() > deadline:
      return False
    time.sleep(0.002)
  return True


@pytest.fixture(params=['ipc', 'tcp'])
def address(request, tmp_path):
  if request.param == 'ipc':
    return f'ipc://{tmp_path}/stream.ipc'
  return f'tcp://127.0.0.1:{_free_port()}'


@pytest.fixture
def serving():
  """Runs a FrameServer's serve loop in a thread; stops it at teardown."""
  stop, threads = threading.Event(), []

  def start(server):
    thread = threading.Thread(target=server.serve, args=(stop, 0.02), daemon=True)
    thread.start()
    threads.append(thread)

  yield start
  stop.set()
  for thread in threads:
    thread.join(2)
    assert not thread.is_alive()


# ----------------------------------------------------------------------------
# Frames: request-reply
# ----------------------------------------------------------------------------


def test_frame_round_trip(address, serving):
  with transport.FrameServer(address, CONFIG) as server, \
       transport.FrameClient(address, CONFIG) as client:
    serving(server)
    server.offer(_frame(3))
    frame = messages.decode(client.request(timeout=2.0), 'frame')
    assert frame.seq == 3
    np.testing.assert_array_equal(frame.rgb, RGB)
    np.testing.assert_array_equal(frame.depth, DEPTH)
    # The slot is now empty: the next request waits for the next offer.
    assert server.held_bytes == 0
    assert client.request(timeout=0.1) is None
    server.offer(_frame(4))
    assert messages.decode(client.request(timeout=2.0), 'frame').seq == 4
    assert _eventually(lambda: server.stats['sent'] == 2)  # counted after the send
    assert server.stale == 0
    assert server.stats['expired'] == 1  # the request that timed out got no frame
    assert client.stats['delivered'] == 2 and client.stats['timeouts'] == 1


def test_a_client_alone_is_not_rate_limited(tmp_path, serving):
  """The buckets apply only while clients share the server: one asking flat out, far above
  peer_requests_per_s, gets every frame it asks for."""
  address = f'ipc://{tmp_path}/frames.ipc'
  config = CONFIG._replace(peer_requests_per_s=10.0, peer_burst=1, greedy_refusals=5)
  with transport.FrameServer(address, config) as server, \
       transport.FrameClient(address, config) as client:
    serving(server)
    answered = 0
    for seq in range(200):
      server.offer(_frame(seq))
      answered += client.request(timeout=1.0) is not None
  assert answered == 200 and server.stats['refused'] == 0, server.stats


def test_a_greedy_peer_is_refused_and_the_extractor_keeps_getting_frames(tmp_path, serving):
  """A local process asks the frame server for frames as fast as it answers (as one could to
  starve the skeleton node and force monitored stops). Its requests never push the extractor's
  out, those beyond its rate are refused and counted, and its connection is closed; the
  extractor, asking 10 times a second, gets a frame each time."""
  address = f'ipc://{tmp_path}/frames.ipc'
  config = CONFIG._replace(peer_requests_per_s=30.0, peer_burst=5, greedy_refusals=50)
  stop = threading.Event()
  sent = {'greedy': 0}

  def capture(server):  # 100 fps
    seq = 0
    while not stop.is_set():
      seq += 1
      server.offer(_frame(seq))
      time.sleep(0.01)

  def flood():
    with pynng.Req0(dial=address, send_timeout=20, reconnect_time_min=10) as greedy:
      while not stop.is_set():
        try:
          greedy.send(transport.REQUEST.pack(1.0))  # a valid request, again and again
          sent['greedy'] += 1
        except pynng.Timeout:
          pass

  with transport.FrameServer(address, config) as server, \
       transport.FrameClient(address, config) as client:
    serving(server)
    threads = [threading.Thread(target=capture, args=(server,)), threading.Thread(target=flood)]
    for thread in threads:
      thread.start()
    try:
      time.sleep(0.3)
      answered = 0
      for _ in range(30):
        answered += client.request(timeout=0.2) is not None
        time.sleep(0.1)
    finally:
      stop.set()
      for thread in threads:
        thread.join(5)
  assert sent['greedy'] > 10 * 30 * 4  # ten times its rate over the ~4 s
  assert server.stats['refused'] >= 50 and server.stats['greedy_peers'] >= 1, server.stats
  assert answered >= 27, (answered, server.stats)  # of 30


def test_stale_frames_are_dropped_and_counted(address):
  with transport.FrameServer(address, CONFIG) as server, \
       transport.FrameClient(address, CONFIG) as client:
    for seq in range(1, 11):
      server.offer(_frame(seq))
    assert server.stale == 9 and server.held_bytes == len(_frame(10))
    result = {}
    thread = threading.Thread(target=lambda: result.update(buf=client.request(timeout=2.0)))
    thread.start()
    assert server.serve_once(timeout=2.0)  # the same loop serves, as a single-threaded source
    thread.join()
    assert messages.decode(result['buf'], 'frame').seq == 10
    assert server.stats == {
        'offered': 10, 'sent': 1, 'stale': 9, 'expired': 0, 'bad_requests': 0, 'refused': 0,
        'greedy_peers': 0
    }


def test_frame_flood_holds_one_frame(tmp_path):
  big_rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
  frame = messages.encode(messages.FrameMessage(1, 0.05, big_rgb))
  with transport.FrameServer(f'ipc://{tmp_path}/frames.ipc', CONFIG) as server:
    tracemalloc.start()
    try:
      before = tracemalloc.get_traced_memory()[0]
      for _ in range(10_000):  # no client asks; a fresh buffer each time, as a capture loop
        server.offer(bytearray(frame))
      grown = tracemalloc.get_traced_memory()[0] - before
    finally:
      tracemalloc.stop()
    assert server.held_bytes == len(frame)
    assert server.stale == 9_999 and server.stats['offered'] == 10_000
    assert len(frame) <= grown < 1.5 * len(frame)  # the one copy held; nothing piled up


def test_bad_requests_are_ignored(tmp_path, serving):
  address = f'ipc://{tmp_path}/frames.ipc'
  with transport.FrameServer(address, CONFIG) as server, \
       pynng.Req0(dial=address, recv_timeout=100) as raw:
    serving(server)
    server.offer(_frame(1))
    for request in (b'', b'next', transport.REQUEST.pack(float('nan')), transport.REQUEST.pack(-1)):
      raw.send(request)
      with pytest.raises(pynng.Timeout):  # no answer
        raw.recv()
    assert server.stats['bad_requests'] == 4 and server.held_bytes > 0
    with transport.FrameClient(address, CONFIG) as client:
      assert messages.decode(client.request(timeout=2.0), 'frame').seq == 1


def test_request_without_server_times_out(tmp_path):
  with transport.FrameClient(f'ipc://{tmp_path}/nobody.ipc', CONFIG) as client:
    start = time.monotonic()
    assert client.request(timeout=0.2) is None
    assert 0.15 <= time.monotonic() - start < 1.5  # (slack for a loaded CI machine)
    assert client.stats['timeouts'] == 1


def test_offer_rejects_other_kinds(tmp_path):
  with transport.FrameServer(f'ipc://{tmp_path}/frames.ipc', CONFIG) as server:
    with pytest.raises(ValueError, match='gesture'):
      server.offer(_gesture(1))
    assert server.held_bytes == 0


def test_serve_loop_ends_on_close(tmp_path):
  server = transport.FrameServer(f'ipc://{tmp_path}/frames.ipc', CONFIG)
  thread = threading.Thread(target=server.serve, args=(threading.Event(), 5.0))
  thread.start()
  time.sleep(0.05)
  server.close()
  thread.join(2)
  assert not thread.is_alive()


# ----------------------------------------------------------------------------
# Streams: pub/sub
# ----------------------------------------------------------------------------


def test_pub_sub_round_trip(address):
  with transport.Publisher(address, CONFIG) as pub, \
       transport.Subscriber(address, ('skeleton', 'gesture'), CONFIG) as sub:
    assert pub.wait_for_peers(timeout=2.0)
    pub.send('skeleton', _skeleton(5))
    pub.send('gesture', _gesture(6, 'A'))
    skeleton = messages.decode(sub.recv(timeout=2.0), 'skeleton')
    gesture = messages.decode(sub.recv(timeout=2.0), 'gesture')
    assert skeleton.seq == 5 and skeleton.right_hand is None and skeleton.track_id == 1
    np.testing.assert_array_equal(skeleton.body, BODY)
    np.testing.assert_array_equal(skeleton.left_hand, HAND)
    assert (gesture.seq, gesture.label, gesture.activated, gesture.hand) == (6, 'A', True, 'right')
    assert sub.stats['delivered'] == 2 and sub.rejected == 0
    assert pub.stats['skeleton'] == 1 and pub.stats['gesture'] == 1


def test_publisher_refuses_mislabelled_buffers(tmp_path):
  with transport.Publisher(f'ipc://{tmp_path}/s.ipc', CONFIG) as pub:
    with pytest.raises(ValueError, match='skeleton'):
      pub.send('gesture', _skeleton(1))


def test_bad_buffers_are_rejected_and_counted(address):
  good = _gesture(1)
  limit = messages.MAX_BYTES['gesture']
  oversized = good + bytes(limit)  # over the kind's limit, under nng's (twice it)
  wrong_identifier = bytearray(good)
  wrong_identifier[8:12] = b'XXXX'
  forged = bytearray(good)
  struct.pack_into('<I', forged, 4, len(good))  # the root offset points past the buffer
  bad = {
      'truncated': [good[:-4], good[:6], b''],
      'oversized': [oversized],
      'wrong_schema': [bytes(wrong_identifier), _skeleton(2)],
      'malformed': [bytes(forged)],
  }
  random_bytes = [rng.bytes(int(n)) for n in rng.integers(0, 300, 100)]
  config = CONFIG._replace(queue=256)  # room for all of them: none dropped, all counted
  # A peer that publishes anything, unlike Publisher.send.
  with pynng.Pub0(listen=address, send_buffer_size=256) as raw, \
       transport.Subscriber(address, ('gesture',), config) as sub:
    assert _eventually(lambda: raw.pipes)
    for buf in [buf for bufs in bad.values() for buf in bufs] + random_bytes + [good]:
      raw.send(buf)
    assert sub.recv(timeout=2.0) == good  # the node kept serving
    for reason, bufs in bad.items():
      random_ones = sub.stats[reason] - len(bufs)
      assert 0 <= random_ones <= 100, reason
    assert sub.rejected == sum(map(len, bad.values())) + 100
    assert sub.stats['delivered'] == 1


def test_pub_sub_flood_is_bounded(tmp_path):
  address = f'ipc://{tmp_path}/flood.ipc'
  with transport.Publisher(address, CONFIG) as pub, \
       transport.Subscriber(address, ('skeleton',), CONFIG) as sub:
    assert pub.wait_for_peers(timeout=2.0)
    buf = _skeleton(0)
    for _ in range(10_000):  # never blocks: pub0 drops what a full queue cannot take
      pub.send('skeleton', buf)
    time.sleep(0.2)
    drained = 0
    while sub.recv(timeout=0.05) is not None:
      drained += 1
    # The queues (4 + 4) and the kernel's socket buffers, not 10,000 messages.
    assert 1 <= drained <= 2_000
    assert pub.stats['skeleton'] == 10_000


def test_recv_timeout_returns_none_in_time(address):
  with transport.Publisher(address, CONFIG) as pub, \
       transport.Subscriber(address, ('status',), CONFIG) as sub:
    assert pub.wait_for_peers(timeout=2.0)
    for timeout in (0.0, 0.2, None):  # None: the config's, 0.3 s
      start = time.monotonic()
      assert sub.recv(timeout=timeout) is None
      elapsed = time.monotonic() - start
      expected = CONFIG.recv_timeout if timeout is None else timeout
      assert expected - 0.005 <= elapsed < expected + 1.0  # (slack for a loaded CI machine)


# ----------------------------------------------------------------------------
# Addresses and config
# ----------------------------------------------------------------------------


@pytest.mark.parametrize('address', [
    'ipc:///tmp/run/frames.ipc',
    'inproc://frames',
    'tcp://127.0.0.1:5555',
    'tcp://127.3.0.1:0',
    'tcp://localhost:5555',
    'tcp://[::1]:5555',
])
def test_check_address_accepts_loopback(address):
  assert transport.check_address(address) == address


@pytest.mark.parametrize('address, match', [
    ('tcp://0.0.0.0:5555', 'beyond loopback'),
    ('tcp://*:5555', 'beyond loopback'),
    ('tcp://:5555', 'beyond loopback'),
    ('tcp://192.168.1.10:5555', 'beyond loopback'),
    ('tcp://[::]:5555', 'beyond loopback'),
    ('tcp://robot-cell.local:5555', 'beyond loopback'),
    ('ws://127.0.0.1:5555', 'unknown scheme'),
    ('tls+tcp://127.0.0.1:5555', 'unknown scheme'),
    ('127.0.0.1:5555', 'scheme'),
    ('tcp://127.0.0.1', 'port'),
    ('tcp://127.0.0.1:70000', 'port'),
    ('ipc://', 'empty'),
    ('ipc:///' + 'x' * 120, 'Unix socket path'),
])
def test_check_address_refuses(address, match):
  with pytest.raises(ValueError, match=match):
    transport.check_address(address)


def test_check_address_allow_remote():
  assert transport.check_address('tcp://0.0.0.0:5555', allow_remote=True)
  assert transport.check_address('tcp://192.168.1.10:5555', allow_remote=True)
  with pytest.raises(ValueError, match='unknown scheme'):
    transport.check_address('udp://192.168.1.10:5555', allow_remote=True)


def test_sockets_refuse_remote_addresses():
  with pytest.raises(ValueError, match='beyond loopback'):
    transport.Publisher('tcp://0.0.0.0:5555', CONFIG)
  with pytest.raises(ValueError, match='beyond loopback'):
    transport.FrameServer('tcp://10.0.0.1:5555', CONFIG)


def test_addresses(tmp_path):
  run_dir = tmp_path / 'run'
  addrs = transport.addresses({'gesture': 'tcp://127.0.0.1:7001'}, run_dir=run_dir)
  assert set(addrs) == set(transport.STREAMS)
  assert addrs['gesture'] == 'tcp://127.0.0.1:7001'
  assert addrs['frames'] == f'ipc://{run_dir}/sockets/frames.ipc'
  assert (run_dir / 'sockets').stat().st_mode & 0o777 == 0o700  # only its owner may enter
  with pytest.raises(ValueError, match='unknown streams'):
    transport.addresses({'gestures': 'ipc:///tmp/g.ipc'}, run_dir=run_dir)
  with pytest.raises(ValueError, match='beyond loopback'):
    transport.addresses({'status': 'tcp://0.0.0.0:7002'}, run_dir=run_dir)
  assert transport.addresses({'status': 'tcp://0.0.0.0:7002'}, run_dir=run_dir,
                             allow_remote=True)['status'] == 'tcp://0.0.0.0:7002'
  # '' is the default; the streams join processes: inproc and port 0 cannot.
  assert transport.addresses({'gesture': ''},
                             run_dir=run_dir) == transport.addresses({}, run_dir=run_dir)
  with pytest.raises(ValueError, match=r"addresses.gesture: .*only joins threads of one process"):
    transport.addresses({'gesture': 'inproc://g'}, run_dir=run_dir)
  with pytest.raises(ValueError, match=r'addresses.status: .*port 0 lets the system pick'):
    transport.addresses({'status': 'tcp://127.0.0.1:0'}, run_dir=run_dir)


def test_every_stream_address_is_overridable_from_the_command_line(tmp_path, capsys):
  from gesture_jax import config as config_lib
  from gesture_jax.cli import main as cli_main
  from gesture_jax.runtime import supervisor
  config = config_lib.load_config('runtime:scenario',
                                  ['--config.addresses.gesture=tcp://127.0.0.1:5599'])
  assert set(config.addresses) == set(transport.STREAMS)
  config.run_dir = str(tmp_path / 'run')
  checked = supervisor.check_config(config.to_dict())
  assert transport.addresses(checked['addresses'],
                             run_dir=checked['run_dir'])['gesture'] == 'tcp://127.0.0.1:5599'
  # Refused before any node starts: exit status 2 and one line naming the stream.
  code = cli_main([
      'runtime', 'scenario', '--out',
      str(tmp_path / 'bad'), '--config.addresses.gesture=inproc://gesture'
  ])
  assert code == 2
  assert 'addresses.gesture: ' in capsys.readouterr().err


def test_config_from_mapping():
  config = transport.TransportConfig.from_mapping({'recv_timeout': 0.25, 'queue': 2})
  assert config == transport.TransportConfig(recv_timeout=0.25, queue=2)
  for bad, match in [({'recv_timout': 1}, 'unknown'), ({'send_timeout': -1}, 'send_timeout'),
                     ({'recv_timeout': float('inf')}, 'recv_timeout'), ({'queue': 0}, 'queue')]:
    with pytest.raises(ValueError, match=match):
      transport.TransportConfig.from_mapping(bad)
