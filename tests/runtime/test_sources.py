"""Tests for gesture_jax.runtime.sources on files in their real formats (MJPG .avi, OpenSign .bin)."""

import logging
import os
import re

import numpy as np
import pytest

from gesture_jax.data import isogd, opensign_io
from gesture_jax.runtime import sources

H, W = 32, 48
VIDEO_FPS = 10.0
VIDEO_FRAMES = 6


def _video_frames():
  """Frames with a flat top and bottom half, each frame its own colours (RGB)."""
  frames = np.zeros((VIDEO_FRAMES, H, W, 3), np.uint8)
  for i in range(VIDEO_FRAMES):
    frames[i, :H // 2] = (220, 30 + 30 * i, 10)  # red-dominant top
    frames[i, H // 2:] = (20, 70, 230 - 30 * i)  # blue-dominant bottom
  return frames


@pytest.fixture(scope='module')
def video(tmp_path_factory):
  path = tmp_path_factory.mktemp('video') / 'clip.avi'
  isogd.write_video(path, _video_frames(), VIDEO_FPS)
  return str(path)


def _assert_frame(rgb, expected):
  """Decoded frame ~ written frame (MJPG: lossy, chroma subsampled; compare away from the seam)."""
  assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
  for rows in (slice(2, H // 2 - 4), slice(H // 2 + 4, H - 2)):
    got = rgb[rows].reshape(-1, 3).astype(float).mean(axis=0)
    want = expected[rows].reshape(-1, 3).astype(float).mean(axis=0)
    np.testing.assert_allclose(got, want, atol=8)


# ----------------------------------------------------------------------------
# Video files
# ----------------------------------------------------------------------------


def test_video_frames_in_rgb_order_with_positions_then_end(video):
  frames = _video_frames()
  with sources.VideoFileSource(video) as source:
    assert source.fps == pytest.approx(VIDEO_FPS)
    for i in range(VIDEO_FRAMES):
      capture = source.read()
      _assert_frame(capture.rgb, frames[i])
      assert capture.rgb[4, 4, 0] > 180 > capture.rgb[4, 4, 2]  # RGB, not OpenCV's BGR
      assert capture.depth is None
      assert capture.timestamp == pytest.approx(i / VIDEO_FPS, abs=1e-6)
    assert source.read() is None
    assert source.read() is None
    assert source.stats == {'read': VIDEO_FRAMES, 'bad': 0}


def test_video_loop_rewinds(video):
  frames = _video_frames()
  with sources.VideoFileSource(video, loop=True) as source:
    for i in range(2 * VIDEO_FRAMES + 3):
      capture = source.read()
      _assert_frame(capture.rgb, frames[i % VIDEO_FRAMES])
      assert capture.timestamp == pytest.approx((i % VIDEO_FRAMES) / VIDEO_FPS, abs=1e-6)
    assert source.stats['read'] == 2 * VIDEO_FRAMES + 3


def test_video_errors_name_the_file(tmp_path, video):
  missing = tmp_path / 'nope.avi'
  with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
    sources.VideoFileSource(missing)
  junk = tmp_path / 'junk.avi'
  junk.write_bytes(b'not a video at all' * 50)
  with pytest.raises(ValueError, match=re.escape(str(junk)) + '.*cannot open'):
    sources.VideoFileSource(junk)
  # A valid container whose frames hold no JPEG data: it opens, nothing decodes.
  data = bytearray(open(video, 'rb').read())
  start, end = data.index(b'movi'), data.rindex(b'idx1')
  for match in re.finditer(b'00dc', bytes(data[start:end])):
    at = start + match.start() + 8
    size = int.from_bytes(data[at - 4:at], 'little')
    data[at:at + size] = bytes(size)
  blank = tmp_path / 'blank.avi'
  blank.write_bytes(bytes(data))
  with pytest.raises(ValueError, match=re.escape(str(blank)) + '.*no decodable frame'):
    sources.VideoFileSource(blank)


def test_close_is_idempotent_and_read_after_close_raises(video):
  source = sources.VideoFileSource(video)
  source.close()
  source.close()
  with pytest.raises(RuntimeError, match='after close'):
    source.read()


# ----------------------------------------------------------------------------
# Webcams
# ----------------------------------------------------------------------------


def test_webcam_that_does_not_exist_names_the_device():
  if os.path.exists('/dev/video99'):
    pytest.skip('/dev/video99 exists on this machine')
  with pytest.raises(OSError, match="webcam 99: OpenCV cannot open"):
    sources.WebcamSource(99)


# ----------------------------------------------------------------------------
# OpenSign recordings
# ----------------------------------------------------------------------------

RNG = np.random.default_rng(0)


def _bin_frame(k):
  rgb = RNG.integers(0, 256, (6, 8, 3), dtype=np.uint8)
  depth = np.full((6, 8), 1000.0 + 100 * k, np.float32)  # mm
  depth[0, 0] = 0.0  # no return
  depth[0, 1] = np.inf
  depth[0, 2] = np.nan
  depth[0, 3] = 0.5  # below 1 mm: invalid (SPEC 2.2)
  depth[1, 0] = 1.0  # exactly 1 mm: valid
  depth[2, 3] = 2345.0
  return rgb, depth


@pytest.fixture()
def recording(tmp_path):
  """frame1, frame2, frame10 (natural order) and a truncated frame3 between them."""
  written = {}
  for k, name in enumerate(('frame1', 'frame2', 'frame10')):
    written[name] = _bin_frame(k)
    opensign_io.write_bin(tmp_path / f'{name}.bin', *written[name])
  opensign_io.write_bin(tmp_path / 'frame3.bin', *_bin_frame(9))
  with open(tmp_path / 'frame3.bin', 'r+b') as f:
    f.truncate(100)
  (tmp_path / 'notes.txt').write_text('not a frame')
  return tmp_path, written


def test_opensign_depth_in_metres_nan_invalid_and_natural_order(recording, caplog):
  folder, written = recording
  caplog.set_level(logging.WARNING, logger='gesture_jax.runtime.sources')
  with sources.OpenSignSource(folder) as source:
    assert source.fps == sources.OPENSIGN_FPS == 20.0
    got = []
    while (capture := source.read()) is not None:
      got.append(capture)
    assert source.stats == {'read': 3, 'bad': 1}
  # Natural order: frame1, frame2, frame3 (bad, skipped), frame10; timestamps keep the gap.
  assert [c.timestamp for c in got] == pytest.approx([0 / 20, 1 / 20, 3 / 20])
  for capture, name in zip(got, ('frame1', 'frame2', 'frame10')):
    rgb, depth_mm = written[name]
    np.testing.assert_array_equal(capture.rgb, rgb)
    assert capture.depth.dtype == np.float32
    invalid = np.zeros_like(depth_mm, bool)
    invalid[0, :4] = True
    np.testing.assert_array_equal(np.isnan(capture.depth), invalid)
    np.testing.assert_allclose(capture.depth[~invalid], depth_mm[~invalid] / 1000.0, rtol=1e-6)
  assert got[0].depth[2, 3] == pytest.approx(2.345)
  assert got[0].depth[1, 0] == pytest.approx(0.001)
  warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
  assert len(warnings) == 1 and 'frame3.bin' in warnings[0]


def test_opensign_loop_and_single_file(recording):
  folder, written = recording
  with sources.OpenSignSource(folder, loop=True, fps=10.0) as source:
    stamps = [source.read().timestamp for _ in range(7)]
    assert stamps == pytest.approx([0, 0.1, 0.3, 0, 0.1, 0.3, 0])
    assert source.stats == {'read': 7, 'bad': 2}
  with sources.OpenSignSource(folder / 'frame2.bin') as source:
    capture = source.read()
    np.testing.assert_array_equal(capture.rgb, written['frame2'][0])
    assert source.read() is None


def test_opensign_errors(tmp_path, caplog):
  with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path)) + '.*no .bin'):
    sources.OpenSignSource(tmp_path)
  with pytest.raises(FileNotFoundError, match='no such OpenSign recording'):
    sources.OpenSignSource(tmp_path / 'missing')
  (tmp_path / 'a.txt').write_text('x')
  with pytest.raises(ValueError, match=r'a\.txt.*not an OpenSign \.bin'):
    sources.OpenSignSource(tmp_path / 'a.txt')
  for name in ('0.bin', '1.bin'):
    (tmp_path / name).write_bytes(b'\x01\x00')
  caplog.set_level(logging.WARNING, logger='gesture_jax.runtime.sources')
  source = sources.OpenSignSource(tmp_path, loop=True)
  with pytest.raises(ValueError, match=re.escape(str(tmp_path)) + '.*none of its 2'):
    source.read()
  assert source.stats == {'read': 0, 'bad': 2}
  assert sorted(n for r in caplog.records for n in ('0.bin', '1.bin') if n in r.getMessage()) == [
      '0.bin', '1.bin'
  ]


def test_depth_to_metres():
  out = sources.depth_to_metres(np.array([[0.0, 0.99, 1.0, 1500.0, np.inf, -np.inf, np.nan]]))
  np.testing.assert_array_equal(np.isnan(out), [[True, True, False, False, True, True, True]])
  np.testing.assert_allclose(out[0, 2:4], [0.001, 1.5])


# ----------------------------------------------------------------------------
# open_source
# ----------------------------------------------------------------------------


def test_open_source_builds_each_kind(video, recording):
  folder, _ = recording
  with sources.open_source({'kind': 'video', 'path': video, 'loop': True}) as source:
    assert isinstance(source, sources.VideoFileSource) and source.loop
  # One flat config may carry the other kinds' keys (ignored).
  with sources.open_source(
      {'kind': 'opensign', 'path': str(folder), 'fps': 5.0, 'device': 0, 'width': 320}) as source:
    assert isinstance(source, sources.OpenSignSource) and source.fps == 5.0
    assert source.read().timestamp == 0.0


@pytest.mark.parametrize('config, problem', [
    ({'path': 'x'}, r"kind = None is not one of video, webcam, opensign"),
    ({'kind': 'kinect'}, r"kind = 'kinect' is not one of"),
    ({'kind': 'synthetic'}, r'runtime\.scenario'),
    ({'kind': 'video', 'path': 'x', 'colour': 1}, r"unknown key\(s\) 'colour'.*valid: kind.*"
     r"video: path, loop; webcam: device"),
    ({'kind': 'video'}, r"kind 'video' needs 'path'"),
    ({'kind': 'opensign', 'path': 'x', 'fps': -1}, r'fps = -1 must be a positive number'),
    ({'kind': 'video', 'path': 'x', 'loop': 'yes'}, r"loop = 'yes' must be True or False"),
])
def test_open_source_errors(config, problem):
  with pytest.raises(ValueError, match=problem):
    sources.open_source(config)


# ----------------------------------------------------------------------------
# Reading into the frame ring's slots
# ----------------------------------------------------------------------------


@pytest.mark.parametrize('kind', ['video', 'opensign'])
def test_read_into_the_frame_ring_equals_a_plain_read(video, recording, tmp_path, kind):
  """read(alloc=writer.alloc) converts straight into the next slot; the frames are the same."""
  from gesture_jax.runtime import frame_ring
  ring_dir = tmp_path / 'ring'
  ring_dir.mkdir()

  def open_it():
    return (sources.VideoFileSource(video)
            if kind == 'video' else sources.OpenSignSource(recording[0]))

  with open_it() as plain, open_it() as into, \
       frame_ring.FrameWriter('ring', ring_dir=str(ring_dir), slots=2) as writer, \
       frame_ring.FrameReader(ring_dir=str(ring_dir)) as reader:
    seq = 0
    while (want := plain.read()) is not None:
      got = into.read(alloc=writer.alloc)
      slot = writer.claimed
      assert np.shares_memory(got.rgb, slot.rgb)  # written in the slot, not copied there
      assert (got.depth is None) == (want.depth is None) == (kind == 'video')
      frame = reader.decode(writer.publish(seq, 0.5))
      np.testing.assert_array_equal(frame.rgb, want.rgb)
      if want.depth is not None:
        assert np.shares_memory(got.depth, slot.depth)
        np.testing.assert_array_equal(frame.depth, want.depth)  # NaN where invalid, in both
      assert got.timestamp == want.timestamp
      seq += 1
    assert into.read(alloc=writer.alloc) is None
    assert seq == (VIDEO_FRAMES if kind == 'video' else 3) and reader.stats['ring'] == seq


def test_depth_to_metres_into_an_array():
  depth_mm = np.array([[0.0, 1500.0, np.nan, 2.0]], np.float32)
  out = np.full((1, 4), 7.0, np.float32)
  assert sources.depth_to_metres(depth_mm, out) is out
  np.testing.assert_array_equal(out, sources.depth_to_metres(depth_mm))
