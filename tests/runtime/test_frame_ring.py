"""Tests for gesture_jax.runtime.frame_ring: frames through a shared-memory ring."""

import errno
import logging
import multiprocessing
import os
import threading

import numpy as np
import pytest

from gesture_jax.runtime import frame_ring, messages, transport

rng = np.random.default_rng(0)


def _frame(seq, width=32, height=24, depth=True, value=None):
  if value is None:
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    d = rng.uniform(0.3, 5.0, (height, width)).astype(np.float32) if depth else None
  else:
    rgb = np.full((height, width, 3), value, np.uint8)
    d = np.full((height, width), value, np.float32) if depth else None
  if d is not None:
    d[0, 0] = np.nan  # invalid depth stays NaN
  return messages.FrameMessage(seq, 0.05 * seq + 1.0, rgb, d)


def _same(a, b):
  assert (a.seq, a.timestamp) == (b.seq, b.timestamp)
  np.testing.assert_array_equal(a.rgb, b.rgb)
  if b.depth is None:
    assert a.depth is None
  else:
    assert a.depth.dtype == np.float32
    np.testing.assert_array_equal(a.depth, b.depth)


@pytest.fixture(name='pair')
def _pair(tmp_path):
  writer = frame_ring.FrameWriter('ring', ring_dir=str(tmp_path), run_key='k', slots=4)
  reader = frame_ring.FrameReader(ring_dir=str(tmp_path), run_key='k')
  yield writer, reader
  writer.close()
  reader.close()


@pytest.mark.parametrize('depth', [True, False])
def test_round_trip_through_the_ring(pair, depth):
  writer, reader = pair
  frames = [_frame(seq, depth=depth) for seq in range(6)]  # more than the 4 slots
  for frame in frames:
    buf = writer.encode(frame)
    assert messages.identify(buf) == 'frame_ref' and len(buf) < 200
    ref = messages.decode(buf, 'frame_ref')
    assert ref.slot == frame.seq % 4 and ref.generation == frame.seq + 1
    _same(reader.decode(buf), frame)
  assert reader.stats == {'inline': 0, 'ring': 6, 'overwritten': 0, 'bad_ref': 0}
  # One file, of the run's name, sized as the header says.
  (name,) = os.listdir(writer.ring_dir)
  assert name.startswith('gesture_jax-k-') and name == writer.ring.name
  slot_bytes = writer.ring.slot_bytes
  assert slot_bytes % frame_ring.SLOT_GRANULE == 0
  assert slot_bytes >= frame_ring.frame_bytes(32, 24, depth)
  assert os.path.getsize(writer.ring.path) == 64 + 4 * (64 + slot_bytes)


def test_a_rewritten_slot_is_not_returned(pair):
  writer, reader = pair
  first = writer.encode(_frame(0))
  for seq in range(1, 4):
    writer.encode(_frame(seq))
  assert reader.decode(first) is not None  # 4 slots: still there
  writer.encode(_frame(4))  # slot 0 again
  assert reader.decode(first) is None
  assert reader.stats['overwritten'] == 1


def test_a_slot_rewritten_while_copying_is_not_returned(pair, monkeypatch):
  writer, reader = pair
  buf = writer.encode(_frame(0))
  assert reader.decode(buf) is not None
  monkeypatch.setattr(frame_ring._Mapped, 'generation', lambda self, offset: 0)
  assert reader.decode(buf) is None and reader.stats['overwritten'] == 1


def test_a_larger_frame_makes_a_new_ring(pair):
  writer, reader = pair
  small = writer.encode(_frame(0, 32, 24))
  old = writer.ring.path
  big_frame = _frame(1, 640, 480)
  big = writer.encode(big_frame)
  assert writer.ring.path != old and not os.path.exists(old)  # the old one is removed
  _same(reader.decode(big), big_frame)
  assert reader.decode(small) is None and reader.stats['bad_ref'] == 1
  assert 'does not exist' in reader.last_error
  assert os.listdir(writer.ring_dir) == [writer.ring.name]
  writer.close()
  assert os.listdir(writer.ring_dir) == []


def test_inline_frames_and_modes(tmp_path):
  with frame_ring.FrameWriter('inline', ring_dir=str(tmp_path)) as writer:
    frame = _frame(3)
    buf = writer.encode(frame)
    assert messages.identify(buf) == 'frame' and os.listdir(tmp_path) == []
  reader = frame_ring.FrameReader(ring_dir=str(tmp_path))
  _same(reader.decode(buf), frame)
  assert reader.stats['inline'] == 1
  with pytest.raises(ValueError, match='a gesture message is not a frame'):
    reader.decode(messages.encode(messages.GestureMessage(0, 0.0, 'L', 0.5)))
  with pytest.raises(ValueError, match="frames = 'shm' must be one of"):
    frame_ring.FrameWriter('shm')
  # auto without a ring directory: inline, said once.
  writer = frame_ring.FrameWriter('auto', ring_dir=str(tmp_path / 'none'))
  assert messages.identify(writer.encode(frame)) == 'frame'


def test_a_full_ring_directory(tmp_path, monkeypatch, caplog):

  def full(fd, offset, length):
    raise OSError(errno.ENOSPC, 'No space left on device')

  monkeypatch.setattr(os, 'posix_fallocate', full)
  with pytest.raises(
      OSError, match=r'cannot reserve .* MiB \(4 slots .*No space left on device; '
      r'free space there \(Docker: --shm-size\).*transport.frames = "inline"'):
    frame_ring.FrameWriter('ring', ring_dir=str(tmp_path), slots=4).encode(_frame(0))
  assert os.listdir(tmp_path) == []  # nothing left behind
  with caplog.at_level(logging.WARNING, logger='gesture_jax.runtime.frame_ring'):
    writer = frame_ring.FrameWriter('auto', ring_dir=str(tmp_path), slots=4)
    frame = _frame(1)
    buf = writer.encode(frame)
  assert messages.identify(buf) == 'frame' and writer.inline
  assert 'cannot reserve' in caplog.text and 'frames travel inline' in caplog.text


def test_bad_references_are_counted_not_followed(pair, tmp_path):
  writer, reader = pair
  frame = _frame(0)
  ref = messages.decode(writer.encode(frame), 'frame_ref')
  good = ref

  def bad(reason, **changes):
    fresh = frame_ring.FrameReader(ring_dir=str(tmp_path), run_key='k')
    before = fresh.stats['bad_ref']
    assert fresh.read(good._replace(**changes)) is None
    assert fresh.stats['bad_ref'] == before + 1, changes
    assert reason in fresh.last_error, (fresh.last_error, changes)

  bad("is not this run's", ring='gesture_jax-other-1-0-aa')
  bad('does not exist', ring='gesture_jax-k-999999-0-aa')
  bad('is not the reference', token=good.token ^ 1)
  bad('slot 9 of a 32 x 24 frame does not fit its 4 slots', slot=9)
  bad('does not fit', width=4096)
  # A link in the ring directory is not followed, whatever it points to.
  target = tmp_path / 'elsewhere'
  target.write_bytes(open(writer.ring.path, 'rb').read())
  os.symlink(target, tmp_path / 'gesture_jax-k-1-0-link')
  bad('a symbolic link', ring='gesture_jax-k-1-0-link')
  # Not a ring: wrong magic; a size the header does not explain.
  (tmp_path / 'gesture_jax-k-2-0-junk').write_bytes(b'x' * 4096)
  bad("magic b'xxxxxxxx'", ring='gesture_jax-k-2-0-junk')
  data = bytearray(open(writer.ring.path, 'rb').read())
  (tmp_path / 'gesture_jax-k-3-0-cut').write_bytes(bytes(data[:len(data) // 2]))
  bad('do not fill its', ring='gesture_jax-k-3-0-cut')
  (tmp_path / 'gesture_jax-k-4-0-tiny').write_bytes(b'GJ')
  bad('shorter than the ring header', ring='gesture_jax-k-4-0-tiny')
  # A reference whose slot holds another frame: seq or size differ.
  assert reader.read(good._replace(seq=5)) is None
  assert reader.read(good._replace(has_depth=False)) is None
  assert reader.stats['overwritten'] == 2
  _same(reader.read(good), frame)  # and the reader still serves


def test_remove_rings(tmp_path):
  for name in ('gesture_jax-k-10-0-aa', 'gesture_jax-k-10-1-bb', 'gesture_jax-k-11-0-cc',
               'gesture_jax-j-10-0-dd', 'other'):
    (tmp_path / name).write_bytes(b'')
  removed = frame_ring.remove_rings(str(tmp_path), 'k', pid=10)
  assert [os.path.basename(p) for p in removed
         ] == ['gesture_jax-k-10-0-aa', 'gesture_jax-k-10-1-bb']
  assert frame_ring.remove_rings(str(tmp_path), 'k') == [str(tmp_path / 'gesture_jax-k-11-0-cc')]
  assert sorted(os.listdir(tmp_path)) == ['gesture_jax-j-10-0-dd', 'other']
  assert frame_ring.run_key('/a/run') == frame_ring.run_key('/a/run/') != frame_ring.run_key('/b')


@pytest.mark.parametrize('mapping, match', [
    ({'frames': 'shm'}, r"transport.frames = 'shm' must be one of \('auto', 'ring', 'inline'\)"),
    ({'ring_slots': 1}, r'transport.ring_slots = 1 must be an integer in \[2, 1024\]'),
    ({'ring_slots': True}, 'transport.ring_slots = True'),
    ({'ring_dir': ''}, 'transport.ring_dir'),
    ({'frames': 'ring', 'ring_dir': '/no/such/dir'}, '/no/such/dir is not a directory'),
])
def test_settings_are_checked(mapping, match):
  with pytest.raises(ValueError, match=match):
    transport.TransportConfig.from_mapping(mapping)


def test_references_through_the_frame_transport(tmp_path):
  """Source -> skeleton as in the runtime: FrameServer offers references, FrameClient verifies."""
  config = transport.TransportConfig(frames='ring', ring_dir=str(tmp_path))
  addrs = transport.addresses({}, run_dir=tmp_path)
  stop = threading.Event()
  with transport.FrameServer(addrs['frames'], config) as server, \
       transport.FrameClient(addrs['frames'], config) as client, \
       frame_ring.FrameWriter.for_run(config, str(tmp_path)) as writer, \
       frame_ring.FrameReader.for_run(config, str(tmp_path)) as reader:
    serving = threading.Thread(target=server.serve, args=(stop,), daemon=True)
    serving.start()
    try:
      frame = _frame(7, 640, 480)
      server.offer(writer.encode(frame))
      buf = client.request(5.0)
      assert buf is not None and messages.identify(buf) == 'frame_ref'
      _same(reader.decode(buf), frame)
      assert client.stats['delivered'] == 1
    finally:
      stop.set()
      serving.join(5)
  # allow_remote: frames travel inline under 'auto' (the nodes may be on other hosts).
  remote = config._replace(frames='auto', allow_remote=True)
  with frame_ring.FrameWriter.for_run(remote, str(tmp_path)) as writer:
    assert messages.identify(writer.encode(_frame(0))) == 'frame'


def _writer_main(ring_dir, refs, done, count):
  """Writes frames whose every pixel is seq % 251 into a 2-slot ring, as fast as it can."""
  with frame_ring.FrameWriter('ring', ring_dir=ring_dir, run_key='race', slots=2) as writer:
    for seq in range(count):
      refs.put(bytes(writer.encode(_frame(seq, 320, 240, value=seq % 251))))
    refs.put(None)
    done.wait(60)  # hold the ring until the reader is done


def test_no_torn_frame_under_a_racing_writer(tmp_path):
  """A reader lagging behind a writer that rewrites slots gets whole frames or None."""
  ctx = multiprocessing.get_context('spawn')
  refs, done = ctx.Queue(), ctx.Event()
  proc = ctx.Process(target=_writer_main, args=(str(tmp_path), refs, done, 400))
  proc.start()
  reader = frame_ring.FrameReader(ring_dir=str(tmp_path), run_key='race')
  got = 0
  try:
    while (buf := refs.get(timeout=60)) is not None:
      frame = reader.decode(buf)
      if frame is not None:
        value = frame.seq % 251
        assert np.all(frame.rgb == value) and np.all(frame.depth[1:, 1:] == value), frame.seq
        got += 1
  finally:
    done.set()
    proc.join(30)
    reader.close()
  stats = reader.stats
  assert got == stats['ring'] > 0
  assert stats['ring'] + stats['overwritten'] + stats['bad_ref'] == 400
  assert stats['bad_ref'] == 0


def test_claim_publish_view_and_intact(pair):
  writer, reader = pair
  rgb, depth = writer.alloc(24, 32, True)  # the next slot's pixels, writable
  rgb[:] = 9
  depth[:] = 1.25
  ref_buf = writer.publish(0, 1.0)
  with pytest.raises(ValueError, match='no frame was claimed'):
    writer.publish(1, 1.0)
  frame, ref = reader.view(ref_buf)
  assert not frame.rgb.flags.writeable and np.all(frame.rgb == 9) and np.all(frame.depth == 1.25)
  assert reader.intact(ref)
  for seq in range(1, 5):  # 4 slots: slot 0 is rewritten by the 5th frame
    writer.encode(_frame(seq))
  assert not reader.intact(ref)  # the views now show another frame
  assert reader.stats['overwritten'] == 1 and reader.stats['ring'] == 0
  # An inline frame: views of the message, always intact.
  inline = frame_ring.FrameWriter('inline')
  frame, ref = reader.view(inline.encode(_frame(9)))
  assert ref is None and reader.intact(ref) and frame.seq == 9
  writer.claim(24, 32, False)
  with pytest.raises(ValueError, match='seq = -1'):
    writer.publish(-1, 0.0)
  with pytest.raises(ValueError, match='timestamp = nan'):
    writer.publish(1, float('nan'))
  with pytest.raises(ValueError, match='size 0 x 24'):
    writer.claim(24, 0, False)


def test_view_takes_the_message_the_client_decoded(pair):
  writer, reader = pair
  frame = _frame(3)
  buf = writer.encode(frame)
  ref = messages.decode(buf, 'frame_ref')
  got, same_ref = reader.view(buf, ref)
  assert same_ref is ref
  _same(got, frame)
  inline = messages.encode(frame)
  got, none = reader.view(inline, messages.decode(inline, 'frame'))
  assert none is None and reader.stats['inline'] == 1
  _same(got, frame)
