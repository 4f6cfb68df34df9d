"""Running nodes against bad input, a flood of frames, Ctrl-C and a killed supervisor (issue 14)."""

import glob
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pynng
import pytest

from gesture_jax import config as config_lib
from gesture_jax.runtime import frame_ring, messages, supervisor, transport

pytestmark = pytest.mark.slow

CLI = [sys.executable, '-c', 'import sys; from gesture_jax.cli import main; sys.exit(main())']


def _config(run_dir, nodes, *overrides):
  cfg = config_lib.load_config('runtime:scenario', list(overrides))
  cfg.run_dir = str(run_dir)
  cfg.supervisor.nodes = list(nodes)
  cfg.supervisor.restart = False
  return cfg.to_dict()


def _stats(run_dir, node):
  try:
    with open(os.path.join(run_dir, 'nodes', f'{node}.json')) as f:
      return json.load(f)
  except (OSError, ValueError):
    return None


def _wait(predicate, timeout, what):
  deadline = time.monotonic() + timeout
  while time.monotonic() < deadline:
    value = predicate()
    if value:
      return value
    time.sleep(0.05)
  raise AssertionError(f'timed out after {timeout} s waiting for {what}')


class _Running:
  """``supervisor.up`` in a thread, stopped on exit."""

  def __init__(self, config):
    self.config, self.stop, self.result = config, threading.Event(), None
    self.thread = threading.Thread(target=self._run, daemon=True)

  def _run(self):
    self.result = supervisor.up(self.config, stop=self.stop)

  def __enter__(self):
    self.thread.start()
    return self

  def __exit__(self, *exc):
    self.stop.set()
    self.thread.join(60)
    assert not self.thread.is_alive()


def _skeleton(seq):
  body = np.zeros((25, 3), np.float32)
  body[[3, 4, 6, 7]] = [[100, 150, 0.9], [110, 100, 0.9], [220, 150, 0.9], [210, 100, 0.9]]
  return messages.encode(messages.SkeletonMessage(seq, time.time(), body))


def _bad_buffers(valid: bytes):
  rng = np.random.default_rng(0)
  return {
      'truncated': valid[:-9],
      'oversized': valid + bytes(messages.MAX_BYTES['skeleton']),  # within nng's 2x limit
      'wrong_schema': bytes(messages.encode(messages.GestureMessage(1, 0.0, 'L', 0.9))),
      'random': rng.integers(0, 256, 200, dtype=np.uint8).tobytes(),
  }


def test_gesture_node_rejects_and_counts_bad_messages_and_keeps_serving(tmp_path):
  run_dir = tmp_path / 'run'
  config = _config(run_dir, ['gesture'], '--config.skeleton.truth_wait_s=0.0')
  addrs = transport.addresses({}, run_dir=run_dir)
  with pynng.Pub0(listen=addrs['skeleton']) as pub, \
       transport.Publisher(addrs['truth']) as truth, \
       transport.Subscriber(addrs['gesture'], ('gesture',)) as sub, _Running(config):
    _wait(lambda: len(pub.pipes) >= 1 and _stats(run_dir, 'gesture'), 60, 'the gesture node')
    assert sub.wait_for_peers(1, 10) and truth.wait_for_peers(1, 10)
    valid = bytes(_skeleton(7))

    def frame(seq):  # the frame's truth (the scene's clock): the right hand shows L
      truth.send(
          'gesture',
          messages.encode(messages.GestureMessage(seq, time.time(), 'L', 1.0, False, 'right')))
      return [
          messages.decode(_wait(lambda: sub.recv(0.5), 10, 'a gesture'), 'gesture')
          for _ in range(2)
      ]

    for buf in _bad_buffers(valid).values():
      pub.send(buf)
    time.sleep(0.2)
    # Frame 6 comes before any valid skeleton (the bad ones are read and rejected): no arms.
    assert [(g.seq, g.label) for g in frame(6)] == [(6, 'missing'), (6, 'missing')]
    pub.send(bytes(_skeleton(7)))  # stamped now: not older than gesture.skeleton_max_age_s
    time.sleep(0.2)
    got = frame(7)
    assert [(g.seq, g.hand) for g in got] == [(7, 'left'), (7, 'right')]
    # Both arms up (the valid skeleton): the left hand relaxed, the right one signing.
    assert [g.label for g in got] == ['None', 'L']

    def counted():
      stats = _stats(run_dir, 'gesture')['subscriber']
      rejected = sum(stats[r] for r in transport.REJECT_REASONS)
      return stats if rejected == 4 and stats['delivered'] == 1 else None

    stats = _wait(counted, 5, 'the rejected messages in nodes/gesture.json')
  assert stats['truncated'] >= 1 and stats['oversized'] == 1 and stats['wrong_schema'] == 1
  assert stats['delivered'] == 1


FRAME_S = 0.05  # ch. 3.2.3: the camera and the gesture pipeline at 20 fps
SKELETON_EVERY = 4  # ch. 3.2.3: the skeleton at 5 fps


def _arms():
  body = np.zeros((25, 3), np.float32)
  body[[3, 4, 6, 7]] = [[100, 150, 0.9], [110, 100, 0.9], [220, 150, 0.9], [210, 100, 0.9]]
  return body


def test_gesture_node_runs_at_the_camera_rate_and_activates_after_250_ms(tmp_path):
  """ch. 3.2.3 / 3.5: frames at 20 fps, skeletons at 5 fps; the hands of every frame are labelled
  with the latest skeleton, and five frames of one sign (250 ms at 20 Hz) activate it."""
  run_dir = tmp_path / 'run'
  config = _config(run_dir, ['gesture'])
  addrs = transport.addresses({}, run_dir=run_dir)
  sign = range(12, 40)  # the right hand shows L in these frames
  frames, last_skeleton = 48, 20  # no skeleton after frame 20 (t = 1.0 s)
  got = {}

  def take(timeout):
    while (buf := sub.recv(timeout)) is not None:
      g = messages.decode(buf, 'gesture')
      got[g.seq, g.hand] = g

  def frame(seq, t):  # the frame's truth (the scene's clock, one message per camera frame)
    label = 'L' if seq in sign else 'None'
    truth.send('gesture',
               messages.encode(messages.GestureMessage(seq, t, label, 1.0, False, 'right')))

  with transport.Publisher(addrs['skeleton']) as skeletons, \
       transport.Publisher(addrs['truth']) as truth, \
       transport.Subscriber(addrs['gesture'], ('gesture',)) as sub, _Running(config):
    _wait(lambda: _stats(run_dir, 'gesture'), 60, 'the gesture node')
    assert skeletons.wait_for_peers(1, 10) and truth.wait_for_peers(1, 10)
    assert sub.wait_for_peers(1, 10)
    # A warm-up frame (numbered apart): the node compiles its step before the clock runs.
    warm_up = 10**6
    frame(warm_up, time.time())
    _wait(lambda: take(0.5) or (warm_up, 'right') in got, 60, 'the warm-up frame')
    del got[warm_up, 'left'], got[warm_up, 'right']
    t0 = time.time()
    for seq in range(frames):
      t = t0 + seq * FRAME_S
      frame(seq, t)
      if seq % SKELETON_EVERY == 0 and seq <= last_skeleton:  # its skeleton comes after it
        skeletons.send('skeleton', messages.encode(messages.SkeletonMessage(seq, t, _arms())))
      take(0.0)
      time.sleep(max(0.0, t + FRAME_S - time.time()))
    _wait(lambda: take(0.2) or (frames - 1, 'right') in got, 10, "the last frame's gestures")
    stats = _wait(
        lambda: (_stats(run_dir, 'gesture') or {}).get('frames') == frames + 1 and _stats(
            run_dir, 'gesture'), 5, 'the counters')
  # Every camera frame, both hands: the node runs at 20 fps, not at the skeleton's 5.
  assert sorted(got) == sorted((seq, hand) for seq in range(frames) for hand in ('left', 'right'))
  right = [got[seq, 'right'] for seq in range(frames)]
  fired = [(g.seq, g.label) for g in right if g.activated]
  # L fires once, at the 5th frame showing it: 250 ms (5 frame periods at 20 Hz) after the
  # last frame without it, 200 ms after the first with it.
  assert [s for s, label in fired if label == 'L'] == [16]
  activation = got[16, 'right'].timestamp
  assert (activation - got[11, 'right'].timestamp) * 1000 == pytest.approx(250.0, abs=1e-3)
  assert (activation - got[12, 'right'].timestamp) * 1000 == pytest.approx(200.0, abs=1e-3)
  # Frames between skeletons used the latest one (labelled L, not missing); once the latest is
  # older than gesture.skeleton_max_age_s (0.5 s: frame 20's, from frame 31 on), the hands are
  # missing.
  assert [g.label for g in right[21:31]] == ['L'] * 10
  assert [g.label for g in right[31:]] == ['missing'] * (frames - 31)
  assert stats['unpaired'] >= frames - frames // SKELETON_EVERY - 1
  assert stats['no_skeleton'] == frames - 31 + 1  # and the warm-up frame


def test_skeleton_node_rejects_bad_frames_and_keeps_serving(tmp_path):
  run_dir = tmp_path / 'run'
  config = _config(run_dir, ['skeleton'], '--config.skeleton.truth_wait_s=0.0')
  addrs = transport.addresses({}, run_dir=run_dir)
  rgb, depth = np.zeros((24, 32, 3), np.uint8), np.full((24, 32), 1.5, np.float32)
  frame = messages.encode(messages.FrameMessage(3, time.time(), rgb, depth))
  ref = messages.FrameRefMessage(4, time.time(), 32, 24, True, 'gesture_jax-x', 1, 0, 1)
  replies = [
      bytes(frame)[:-5],
      bytes(messages.encode(messages.GestureMessage(1, 0.0, 'L', 0.5))),
      b'\x00' * 3,
      # References the reader must refuse: another run's ring, a ring that is not there.
      bytes(messages.encode(ref._replace(ring='gesture_jax-0123456789-1-0-aa'))),
      bytes(
          messages.encode(
              ref._replace(ring=f'gesture_jax-{frame_ring.run_key(str(run_dir))}-1-0-aa'))),
      None,  # a frame in this run's ring (made once the node runs: up() clears old rings)
      bytes(frame),
  ]
  tc = transport.TransportConfig.from_mapping(config['transport'])
  with pynng.Rep0(listen=addrs['frames'], recv_timeout=30_000) as rep, \
       transport.Subscriber(addrs['skeleton'], ('skeleton',)) as sub, _Running(config), \
       frame_ring.FrameWriter.for_run(tc, str(run_dir)) as writer:
    seqs = []
    for reply in replies:  # the node asks again after each rejected reply
      rep.recv_msg()
      assert sub.wait_for_peers(1, 10)  # its publisher is up: nothing published is lost
      rep.send(reply or bytes(writer.encode(messages.FrameMessage(4, time.time(), rgb, depth))))
      if reply is None or reply == bytes(frame):
        skeleton = messages.decode(_wait(lambda: sub.recv(0.5), 10, 'a skeleton'), 'skeleton')
        seqs.append(skeleton.seq)
        assert not skeleton.body.any()  # nobody in a black frame
        np.testing.assert_array_equal(skeleton.joint_depth, np.full(25, np.nan, np.float32))
    assert seqs == [4, 3]  # the ring's frame, then the inline one

    def counted():
      stats = _stats(run_dir, 'skeleton') or {}
      client, reader = stats.get('client', {}), stats.get('reader', {})
      rejected = sum(client.get(r, 0) for r in transport.REJECT_REASONS)
      return stats if rejected == 3 and reader.get('bad_ref') == 2 else None

    stats = _wait(counted, 5, 'the rejected frames in nodes/skeleton.json')
  client, reader = stats['client'], stats['reader']
  assert client['truncated'] == 2 and client['wrong_schema'] == 1 and client['delivered'] >= 4
  assert reader['ring'] >= 1 and reader['inline'] >= 1


def _reader(config, run_dir):
  return frame_ring.FrameReader.for_run(transport.TransportConfig.from_mapping(config['transport']),
                                        str(run_dir))


@pytest.mark.parametrize('frames', ['ring', 'inline'])
def test_source_node_ignores_bad_requests_and_drops_stale_frames_in_bounded_memory(
    tmp_path, frames):
  run_dir = tmp_path / 'run'
  config = _config(run_dir, ['source'], '--config.source.fps=500.0',
                   f'--config.transport.frames={frames}')
  addrs = transport.addresses({}, run_dir=run_dir)
  with _Running(config), _reader(config, run_dir) as reader:
    stats = _wait(lambda: _stats(run_dir, 'source'), 60, 'the source node')
    pid = stats['pid']
    with pynng.Req0(dial=addrs['frames']) as req:
      req.send(b'not a request')  # counted, never answered
    with transport.FrameClient(addrs['frames']) as client:
      buf = _wait(lambda: client.request(1.0), 10, 'a frame')
      assert messages.identify(buf) == {'ring': 'frame_ref', 'inline': 'frame'}[frames]
      frame = reader.decode(buf)
      assert frame.rgb.shape == (240, 320, 3) and frame.depth.shape == (240, 320)

      def rss_kb():
        with open(f'/proc/{pid}/status') as f:
          return next(int(line.split()[1]) for line in f if line.startswith('VmRSS'))

      # The flood: the scene renders as fast as it can; one request a second.
      time.sleep(2.0)
      before, stale_before = rss_kb(), _stats(run_dir, 'source')['server']['stale']
      for _ in range(6):
        assert client.request(1.0) is not None
        time.sleep(1.0)
      after, server = rss_kb(), _stats(run_dir, 'source')['server']
  frame_mb = 240 * 320 * 7 / 1e6  # RGB + float32 depth
  dropped = server['stale'] - stale_before
  print(f'flood: {dropped} stale frames ({dropped * frame_mb:.0f} MB) in 6 s; source RSS '
        f'{before / 1e3:.1f} -> {after / 1e3:.1f} MB')
  assert dropped * frame_mb > 50  # more than 50 MB of frames went stale...
  assert after - before < 15_000  # ...and the source grew by less than 15 MB
  assert server['bad_requests'] == 1


def test_nothing_listens_beyond_loopback_unless_configured(tmp_path):
  base = _config(tmp_path / 'run', ['source'])
  assert all(
      a.startswith('ipc://' + str(tmp_path / 'run'))
      for a in transport.addresses({}, run_dir=tmp_path / 'run').values())
  for address in ('tcp://0.0.0.0:5555', 'tcp://10.1.2.3:5555', 'tcp://*:5555'):
    with pytest.raises(ValueError, match='beyond loopback'):
      supervisor.check_config(dict(base, addresses={'frames': address}))
  supervisor.check_config(
      dict(base, addresses={'frames': 'tcp://0.0.0.0:5555'},
           transport=dict(base['transport'], allow_remote=True)))
  supervisor.check_config(dict(base, addresses={'frames': 'tcp://127.0.0.1:5555'}))


@pytest.mark.parametrize('key,value,match', [
    ('source.kind', 'kinect', 'source.kind'),
    ('gesture.kind', 'static', 'gesture.static_run'),
    ('controller.skeleton_timeout_s', -1.0, 'skeleton_timeout_s'),
    ('gesture.dynamic_run', '/no/such/run', 'gesture.dynamic_run'),
])
def test_check_config_names_the_bad_key(tmp_path, key, value, match):
  config = _config(tmp_path / 'run', ['source'])
  section, name = key.split('.')
  config[section] = dict(config[section], **{name: value})
  with pytest.raises((ValueError, FileNotFoundError), match=match):
    supervisor.check_config(config)


def _alive(pid):
  try:
    with open(f'/proc/{pid}/stat') as f:
      return f.read().split(') ')[1][0] != 'Z'
  except OSError:
    return False


def _node_pids(run_dir):
  return [
      (_stats(run_dir, n) or {}).get('pid') for n in ('source', 'skeleton', 'gesture', 'controller')
  ]


def test_ctrl_c_stops_every_node(tmp_path):
  run_dir = tmp_path / 'run'
  proc = subprocess.Popen(CLI + ['runtime', 'up', '--out', str(run_dir)], stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT)
  pids = _wait(lambda: all(_node_pids(run_dir)) and _node_pids(run_dir), 90, 'four nodes')
  proc.send_signal(signal.SIGINT)
  out, _ = proc.communicate(timeout=60)
  logs = {p.name: p.read_text()[-800:] for p in (run_dir / 'logs').glob('*.log')}
  assert proc.returncode == 130, (out.decode()[-2000:], logs)
  # A robot session does not resume: the message says so (not "re-run ... to resume").
  assert 'a new run starts a new session' in out.decode() and 'to resume' not in out.decode()
  assert not [pid for pid in pids if _alive(pid)]
  record = json.load(open(run_dir / 'supervisor.json'))
  assert record['stopped_by'] == 'interrupted'
  assert os.path.exists(run_dir / 'session.json')  # the controller wrote its log on the way out


def test_nodes_die_with_a_killed_supervisor(tmp_path):
  run_dir = tmp_path / 'run'
  proc = subprocess.Popen(CLI + ['runtime', 'up', '--out', str(run_dir)], stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
  pids = _wait(lambda: all(_node_pids(run_dir)) and _node_pids(run_dir), 90, 'four nodes')
  proc.kill()
  proc.wait()
  _wait(lambda: not [pid for pid in pids if _alive(pid)], 30, 'the orphaned nodes to exit')


def test_runtime_command_names_the_missing_extra(monkeypatch):
  import importlib.util

  from gesture_jax.cli import runtime as runtime_cli
  real = importlib.util.find_spec
  monkeypatch.setattr(importlib.util, 'find_spec', lambda name, *a: None
                      if name == 'pynng' else real(name, *a))
  with pytest.raises(ValueError, match=r"needs pynng: install the runtime extra"):
    runtime_cli.check_extra()
  monkeypatch.setattr(importlib.util, 'find_spec', real)
  runtime_cli.check_extra()  # installed here: no error


def test_source_node_plays_an_opensign_recording_and_ends_the_run(tmp_path):
  from gesture_jax.data import opensign_io
  rng = np.random.default_rng(1)
  recording = tmp_path / 'rec'
  recording.mkdir()
  written = []
  for i in range(3):
    rgb = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    depth = rng.uniform(800, 3000, (24, 32)).astype(np.float32)
    depth[0, :4] = 0.0  # invalid
    opensign_io.write_bin(recording / f'frame{i}.bin', rgb, depth)
    written.append((rgb, depth))
  run_dir = tmp_path / 'run'
  config = _config(run_dir, ['source'], '--config.source.kind=opensign',
                   f'--config.source.path={recording}', '--config.source.fps=2.0')
  config['skeleton'] = dict(config['skeleton'], kind='openpose', path=str(tmp_path))
  config['gesture'] = dict(config['gesture'], kind='static', static_run=str(tmp_path))
  config['controller'] = dict(config['controller'], robot='simulated')
  addrs = transport.addresses({}, run_dir=run_dir)
  got = {}
  with transport.FrameClient(addrs['frames']) as client, _reader(config, run_dir) as reader:
    running = _Running(config)
    with running:
      deadline = time.monotonic() + 60
      while len(got) < 3 and time.monotonic() < deadline:
        buf = client.request(0.5)
        if buf is not None:
          frame = reader.decode(buf)
          got[frame.seq] = (np.array(frame.rgb), np.array(frame.depth))
      running.thread.join(30)  # the source ends its stream: the run ends by itself
    assert running.result['stopped_by'] == 'end of stream'
  assert sorted(got) == [0, 1, 2]
  assert reader.stats['ring'] == 3  # through the ring ('auto'), which is gone with the run
  assert not glob.glob(f'/dev/shm/gesture_jax-{frame_ring.run_key(str(run_dir))}-*')
  for seq, (rgb, depth) in got.items():
    want_rgb, want_mm = opensign_io.read_bin(recording / f'frame{seq}.bin')
    np.testing.assert_array_equal(rgb, want_rgb)
    np.testing.assert_array_equal(rgb, written[seq][0])  # what was recorded, unmirrored
    want = want_mm / 1000.0
    np.testing.assert_allclose(depth[want_mm > 0], want[want_mm > 0], rtol=1e-6)
    assert np.isnan(depth[want_mm <= 0]).all() and (want_mm <= 0).any()


def test_a_node_that_keeps_dying_stops_the_run_loudly(tmp_path):
  """A tcp address already in use: the gesture node dies at each start; after max_restarts the
  supervisor stops the robot, names the node and its last error, and the command exits 1."""
  import socket
  with socket.socket() as held:
    held.bind(('127.0.0.1', 0))
    held.listen()
    port = held.getsockname()[1]
    proc = subprocess.run(
        CLI + [
            'runtime', 'up', '--out',
            str(tmp_path / 'run'), f'--config.addresses.gesture=tcp://127.0.0.1:{port}',
            '--config.supervisor.max_restarts=1', '--config.controller.duration_s=60'
        ], capture_output=True, text=True, timeout=180, check=False)
  assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
  errors = [line for line in proc.stderr.splitlines() if line.startswith('gesture-jax runtime:')]
  assert len(errors) == 1 and 'the gesture node died 2 times' in errors[0], proc.stderr[-2000:]
  assert 'the robot was stopped' in errors[0] and 'ddress' in errors[0]  # "Address in use"
  record = json.load(open(tmp_path / 'run' / 'supervisor.json'))
  assert record['failed']['node'] == 'gesture' and record['stopped_by'] == 'gesture died 2 times'
