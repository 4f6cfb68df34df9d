"""Tests for gesture_jax.runtime.skeletons: depth at the joints, OpenPose replay, the MediaPipe worker."""

import importlib.util
import io
import json
import logging
import math
import os
import signal
import statistics
import sys
import time

import numpy as np
import pytest

from gesture_jax.pose import mediapipe_worker as mw
from gesture_jax.pose import openpose, skeleton
from gesture_jax.runtime import skeletons
from tests.pose import crowds

# ----------------------------------------------------------------------------
# joint_depth_at
# ----------------------------------------------------------------------------


def _slow_joint_depth(body, depth, window):
  """The definition, one pixel at a time."""
  out = []
  for x, y, c in body:
    if depth is None or not (math.isfinite(x) and math.isfinite(y) and math.isfinite(c)) or \
       c <= 0 or (x == 0 and y == 0):
      out.append(math.nan)
      continue
    col, row = math.floor(x + 0.5), math.floor(y + 0.5)
    height, width = depth.shape
    if not (0 <= col < width and 0 <= row < height):
      out.append(math.nan)
      continue
    values = []
    for r in range(row - window // 2, row - window // 2 + window):
      for k in range(col - window // 2, col - window // 2 + window):
        if 0 <= r < height and 0 <= k < width and math.isfinite(depth[r, k]) and depth[r, k] > 0:
          values.append(float(depth[r, k]))
    out.append(statistics.mean(values) if values else math.nan)
  return np.array(out)


@pytest.mark.parametrize('seed', [0, 1, 2])
@pytest.mark.parametrize('window', [1, 3, 6, 7])
def test_joint_depth_matches_the_slow_reference(seed, window):
  rng = np.random.default_rng(seed)
  height, width = 20, 30
  depth = rng.uniform(0.5, 4.0, (height, width)).astype(np.float32)
  kind = rng.integers(0, 10, depth.shape)
  depth[kind == 0] = np.nan
  depth[kind == 1] = 0.0
  depth[kind == 2] = -1.0
  depth[kind == 3] = np.inf
  depth[5:12, 10:18] = np.nan  # a hole: joints inside it get NaN
  depth[18:, :2] = depth[:2, 28:] = 2.5  # valid at two corners, where patches are cut
  body = np.stack(
      [rng.uniform(-3, width + 3, 25),
       rng.uniform(-3, height + 3, 25),
       rng.uniform(0.1, 1.0, 25)], axis=1)
  body[0] = (0, 0, 0.9)  # OpenPose's undetected, whatever its confidence
  body[1] = (5, 5, 0.0)  # zero confidence
  body[2] = (np.nan, 4, 0.9)
  body[3] = (14, 8, 0.9)  # in the hole
  body[4] = (0.4, 19.4, 0.9)  # bottom-left corner
  body[5] = (29.5, 0.0, 0.9)  # rounds up to column 30: outside
  body[6] = (29.49, 0.2, 0.9)  # the last column
  body[7] = (-0.6, 3, 0.9)  # rounds to column -1: outside
  body[8] = (12.5, 2.5, 0.9)  # halves round up
  got = skeletons.joint_depth_at(body, depth, window)
  want = _slow_joint_depth(body, depth, window)
  assert got.dtype == np.float32 and got.shape == (25,)
  np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
  np.testing.assert_allclose(got[~np.isnan(got)], want[~np.isnan(want)], rtol=1e-6)
  assert np.isnan(got[[0, 1, 2, 3, 5, 7]]).all()
  assert np.isfinite(got[[4, 6]]).all()


def test_joint_depth_hand_computed():
  depth = np.arange(64, dtype=np.float32).reshape(8, 8) / 10  # depth[r, c] = (8 r + c) / 10
  depth[3, 2] = np.nan
  body = np.zeros((25, 3), np.float32)
  body[0] = (2.4, 2.6, 1.0)  # pixel (col 2, row 3); 3x3 rows 2..4, cols 1..3 less the NaN at (3, 2)
  body[1] = (2.5, 0.0, 1.0)  # half rounds up: col 3, row 0; cut at the top: rows 0..1, cols 2..4
  got = skeletons.joint_depth_at(body, depth, window=3)
  # Row 2: 1.7 1.8 1.9; row 3: 2.5 (NaN) 2.7; row 4: 3.3 3.4 3.5 -> 8 values, mean 20.8 / 8.
  assert got[0] == pytest.approx(2.6)
  # 0.2 0.3 0.4 / 1.0 1.1 1.2 -> mean 0.7 (column 2 would give 0.65).
  assert got[1] == pytest.approx(0.7)
  assert np.isnan(got[2:]).all()
  assert np.isnan(skeletons.joint_depth_at(body, None)).all()


def test_joint_depth_is_the_mean_of_the_6x6_patch_of_the_thesis():
  """ch. 3.2.2 / SPEC 3: 36 pixels, columns x-3 .. x+2 and rows y-3 .. y+2; mean, not median."""
  assert skeletons.DEPTH_WINDOW == 6
  depth = np.full((12, 12), 2.0, np.float32)
  depth[2, 3] = 0.0  # invalid (no reading): dropped
  depth[7, 7] = 38.0  # one far outlier in the patch: the mean moves, a median would not
  depth[8, 8] = 100.0  # just outside the patch (row y+3, column x+3)
  body = np.zeros((25, 3), np.float32)
  body[4] = (5.0, 5.0, 0.9)  # patch rows 2..7, columns 2..7
  got = skeletons.joint_depth_at(body, depth)
  # 35 valid values: 34 x 2.0 + 38.0 -> 106 / 35.
  assert got[4] == pytest.approx(106.0 / 35.0, rel=1e-6)
  assert np.isnan(np.delete(got, 4)).all()


def test_joint_depth_rejects_bad_arguments():
  with pytest.raises(ValueError, match='positive integer'):
    skeletons.joint_depth_at(np.zeros((25, 3)), np.ones((4, 4)), window=0)
  with pytest.raises(ValueError, match=r'body must be \[J, 3\]'):
    skeletons.joint_depth_at(np.zeros((25, 2)), np.ones((4, 4)))
  with pytest.raises(ValueError, match=r'depth must be \[H, W\]'):
    skeletons.joint_depth_at(np.zeros((25, 3)), np.ones((4, 4, 1)))


# ----------------------------------------------------------------------------
# OpenPose replay
# ----------------------------------------------------------------------------

T = 8


def _a(t):
  return crowds.person((100 + 3 * t, 80), 60, 0.8)


def _b(t):
  return crowds.person((260 - 3 * t, 90), 40, 0.6)


A_HAND = np.stack([np.linspace(130, 150, 21), np.linspace(120, 140, 21), np.full(21, 0.9)], 1)


@pytest.fixture(scope='module')
def two_people(tmp_path_factory):
  """A (large) and B (small), listed in swapped order every other frame; A has a left hand."""
  folder = tmp_path_factory.mktemp('two_people')
  for t in range(T):
    people = [(_a(t), A_HAND), (_b(t), np.zeros((21, 3)))]
    if t % 2:
      people.reverse()
    openpose.write_people(folder / openpose.frame_filename('clip', t),
                          np.stack([p for p, _ in people]), np.stack([h for _, h in people]),
                          np.zeros((len(people), 21, 3)))
  return folder


def test_replay_follows_the_same_person_when_the_order_swaps(two_people):
  with skeletons.OpenPoseReplay(two_people) as replay:
    detections = [replay.extract(t, None, None) for t in range(T)]
  reference = openpose.read_sequence(two_people)
  ids = {d.track_id for d in detections}
  assert len(ids) == 1 and ids.pop() >= 0
  for t, d in enumerate(detections):
    assert d.body.dtype == np.float32 and d.body.shape == (25, 3)
    np.testing.assert_allclose(d.body, _a(t), rtol=1e-6)
    np.testing.assert_array_equal(d.body, reference.pose[t])
    np.testing.assert_allclose(d.left_hand, A_HAND, rtol=1e-6)
    assert d.right_hand is None
  assert replay.stats == {'frames': T, 'no_person': 0, 'bad': 0}


def test_replay_follows_the_person_asked_for(two_people):
  replay = skeletons.OpenPoseReplay(two_people, person=(260, 90))
  first = replay.extract(0, None, None)
  np.testing.assert_allclose(first.body, _b(0), rtol=1e-6)
  for t in range(1, T):
    d = replay.extract(t, None, None)
    np.testing.assert_allclose(d.body, _b(t), rtol=1e-6)
    assert d.track_id == first.track_id and d.left_hand is None
  default = skeletons.OpenPoseReplay(two_people).extract(0, None, None)
  assert default.track_id != first.track_id


def _text(person):
  return json.dumps({'version': 1.3, 'people': [person]})


@pytest.fixture(scope='module')
def gaps(tmp_path_factory):
  """Frames 0..6 of A: 1 nobody, 2 missing, 3 corrupt, 4 all NaN, 5 old keys with a NaN nose."""
  folder = tmp_path_factory.mktemp('gaps')
  name = lambda n: folder / openpose.frame_filename('clip', n)
  openpose.write_frame(name(0), _a(0))
  openpose.write_people(name(1), np.zeros((0, 25, 3)))
  name(3).write_text('{"version":1.3,"people":[{"pose_keypoints_2d":[1,2')
  name(4).write_text('{"version":1.3,"people":[{"pose_keypoints_2d":[' + ','.join(['nan'] * 75) +
                     ']}]}')
  flat = ','.join(repr(float(v)) for v in _a(5).reshape(-1)[3:])
  name(5).write_text('{"version":1.0,"people":[{"pose_keypoints":[-nan,-nan,-nan,' + flat + ']}]}')
  openpose.write_frame(name(6), _a(6))
  return folder


def test_replay_by_frame_number_with_missing_bad_and_empty_frames(gaps, caplog):
  caplog.set_level(logging.WARNING, logger='gesture_jax.runtime.skeletons')
  replay = skeletons.OpenPoseReplay(gaps, by='frame_number')
  got = {seq: replay.extract(seq, None, None) for seq in range(9)}
  assert [seq for seq, d in got.items() if d is not None] == [0, 5, 6]
  np.testing.assert_allclose(got[0].body, _a(0), rtol=1e-6)
  np.testing.assert_allclose(got[6].body, _a(6), rtol=1e-6)
  want = _a(5).astype(np.float32)
  want[skeleton.NOSE] = 0  # the NaN point is undetected, never NaN
  np.testing.assert_allclose(got[5].body, want, rtol=1e-6)
  assert got[0].track_id == got[5].track_id == got[6].track_id >= 0
  # 1 nobody, 2 missing, 4 all NaN, 7 and 8 past the end; 3 corrupt.
  assert replay.stats == {'frames': 9, 'no_person': 5, 'bad': 1}
  assert replay.extract(3, None, None) is None
  assert replay.stats['bad'] == 2
  warnings = [r.getMessage() for r in caplog.records if r.name == skeletons.log.name]
  assert len(warnings) == 1
  assert openpose.frame_filename('clip', 3) in warnings[0] and 'malformed JSON' in warnings[0]


def test_replay_by_index_and_loop(gaps):
  replay = skeletons.OpenPoseReplay(gaps, loop=True)  # files 0 1 3 4 5 6 at positions 0..5
  assert replay.extract(2, None, None) is None and replay.stats['bad'] == 1
  np.testing.assert_allclose(replay.extract(5, None, None).body, _a(6), rtol=1e-6)
  np.testing.assert_allclose(replay.extract(5 + 6, None, None).body, _a(6), rtol=1e-6)
  np.testing.assert_allclose(replay.extract(6 * 3, None, None).body, _a(0), rtol=1e-6)
  by_number = skeletons.OpenPoseReplay(gaps, by='frame_number', loop=True)  # period 7
  np.testing.assert_allclose(by_number.extract(7 + 6, None, None).body, _a(6), rtol=1e-6)
  assert by_number.extract(7 + 2, None, None) is None
  assert skeletons.OpenPoseReplay(gaps).extract(6, None, None) is None  # no loop: past the end


def test_replay_errors_name_the_folder(tmp_path):
  with pytest.raises(FileNotFoundError, match='nope: no such OpenPose output folder'):
    skeletons.OpenPoseReplay(tmp_path / 'nope')
  with pytest.raises(ValueError, match=f'{tmp_path}: no OpenPose files'):
    skeletons.OpenPoseReplay(tmp_path)
  openpose.write_frame(tmp_path / openpose.frame_filename('clip', 0), _a(0))
  with pytest.raises(ValueError, match=f"{tmp_path}: by = 'time' must be one of"):
    skeletons.OpenPoseReplay(tmp_path, by='time')
  with pytest.raises(ValueError, match=f'{tmp_path}: .*person 3'):
    skeletons.OpenPoseReplay(tmp_path, person=3)
  replay = skeletons.OpenPoseReplay(tmp_path)
  with pytest.raises(ValueError, match='seq = -1'):
    replay.extract(-1, None, None)
  replay.close()
  replay.close()
  with pytest.raises(RuntimeError, match='after close'):
    replay.extract(0, None, None)


# ----------------------------------------------------------------------------
# MediaPipe worker
# ----------------------------------------------------------------------------

FAKE = {'kind': 'mediapipe', 'python': sys.executable, 'fake': True, 'timeout_s': 5.0}


def _image(height, width, bright_xy):
  rgb = np.full((height, width, 3), 40, np.uint8)
  rgb[bright_xy[1], bright_xy[0]] = 250
  return rgb


def test_worker_protocol_round_trip_with_the_fake_detector():
  noise = np.random.default_rng(0).integers(0, 200, (240, 320, 3), dtype=np.uint8)
  noise[200, 17] = 255  # 230 kB: more than a pipe holds, so writes are partial
  frames = [(_image(48, 64, (37, 11)), (37, 11)), (_image(30, 50, (3, 25)), (3, 25)),
            (noise, (17, 200))]
  with skeletons.open_backend(FAKE) as backend:
    assert backend.description == 'fake detector'
    for seq, (rgb, (x, y)) in enumerate(frames):
      height, width = rgb.shape[:2]
      d = backend.extract(seq, rgb, None)
      body, left, _ = mw.fake_detect(rgb)
      np.testing.assert_array_equal(d.body, body)
      np.testing.assert_array_equal(d.left_hand, left)
      assert d.right_hand is None and d.track_id == 0
      np.testing.assert_allclose(d.body[skeleton.NOSE], (x, y, mw.FAKE_CONFIDENCE), rtol=1e-6)
      np.testing.assert_allclose(d.body[skeleton.NECK], (0.5 * width, 0.3 * height, 0.9), rtol=1e-6)
      np.testing.assert_allclose(d.left_hand[0], (0.66 * width, 0.58 * height, 1.0), rtol=1e-6)
      np.testing.assert_array_equal(d.body[skeleton.LSMALLTOE], 0)
    assert backend.extract(10, np.zeros((8, 8, 3), np.uint8), None) is None  # nobody
    assert backend.stats == {'frames': 4, 'no_person': 1, 'bad': 0}
    pid = backend.pid
  assert backend.exit_code == 0  # asked to exit, and did
  with pytest.raises(ProcessLookupError):
    os.kill(pid, 0)


def test_worker_failure_on_a_frame_is_counted_not_raised(caplog):
  caplog.set_level(logging.WARNING, logger='gesture_jax.runtime.skeletons')
  with skeletons.open_backend(FAKE) as backend:
    for seq in range(3):  # the fake detector refuses images under 2x2
      assert backend.extract(seq, np.full((1, 5, 3), 9, np.uint8), None) is None
    assert backend.extract(3, _image(10, 10, (4, 5)), None) is not None  # and goes on
    assert backend.stats == {'frames': 4, 'no_person': 0, 'bad': 3}
  warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
  assert len(warnings) == 1 and 'smaller than 2x2' in warnings[0]


def test_killed_worker_raises_naming_the_backend_and_signal():
  backend = skeletons.open_backend(FAKE)
  assert backend.extract(0, _image(10, 10, (4, 5)), None) is not None
  os.kill(backend.pid, signal.SIGKILL)
  with pytest.raises(RuntimeError, match=r'MediaPipeBackend: .*killed by signal 9 \(SIGKILL\)'):
    backend.extract(1, _image(10, 10, (4, 5)), None)
  assert backend.exit_code == -signal.SIGKILL
  with pytest.raises(RuntimeError, match='not running'):
    backend.extract(2, _image(10, 10, (4, 5)), None)
  backend.close()


def test_a_worker_that_does_not_answer_times_out_and_is_stopped():
  backend = skeletons.open_backend({**FAKE, 'timeout_s': 0.3})
  os.kill(backend.pid, signal.SIGSTOP)
  start = time.monotonic()
  with pytest.raises(TimeoutError, match='no reply from the worker for frame 0 within'):
    backend.extract(0, _image(100, 100, (4, 5)), None)
  assert 0.25 < time.monotonic() - start < 2.0
  assert backend.exit_code == -signal.SIGKILL  # not left behind, stopped
  with pytest.raises(RuntimeError, match='not running'):
    backend.extract(1, _image(10, 10, (4, 5)), None)
  backend.close()


def test_worker_start_errors(tmp_path):
  with pytest.raises(FileNotFoundError, match="no python given"):
    skeletons.open_backend({'kind': 'mediapipe', 'python': ''})
  missing = tmp_path / 'venv' / 'bin' / 'python'
  with pytest.raises(FileNotFoundError, match=f"python '{missing}': no such file"):
    skeletons.open_backend({'kind': 'mediapipe', 'python': str(missing)})
  if importlib.util.find_spec('mediapipe') is not None:
    return
  # The real detector in this venv: `import mediapipe` fails in the worker.
  with pytest.raises(RuntimeError) as info:
    skeletons.open_backend({'kind': 'mediapipe', 'python': sys.executable})
  message = str(info.value)
  assert 'exited with code 1 before it was ready' in message
  assert "No module named 'mediapipe'" in message  # the worker's stderr tail
  assert 'pip install mediapipe' in message


def _request(seq, rgb):
  return mw.REQUEST.pack(mw.REQUEST_MAGIC, seq, *rgb.shape[:2]) + rgb.tobytes()


def _replies(data):
  out = []
  while data:
    magic, seq, flags, size = mw.REPLY.unpack(data[:mw.REPLY.size])
    assert magic == mw.REPLY_MAGIC
    out.append((seq, flags, data[mw.REPLY.size:mw.REPLY.size + size]))
    data = data[mw.REPLY.size + size:]
  return out


def test_serve_speaks_the_documented_protocol():
  rgb = _image(12, 16, (5, 7))
  requests = _request(4, rgb) + _request(5, np.zeros((3, 3, 3), np.uint8)) + mw.REQUEST.pack(
      mw.REQUEST_MAGIC, 0, 0, 0) + _request(6, rgb)  # after the exit request: not answered
  replies = io.BytesIO()
  assert mw.serve(mw.fake_detect, io.BytesIO(requests), replies) == 0
  (seq, flags, payload), (seq2, flags2, payload2) = _replies(replies.getvalue())
  assert (seq, flags, seq2, flags2) == (4, mw.BODY | mw.LEFT_HAND, 5, 0)
  values = np.frombuffer(payload, '<f4')
  assert values.size == mw.KEYPOINTS == 201
  body, left, _ = mw.fake_detect(rgb)
  np.testing.assert_array_equal(values[:75].reshape(25, 3), body)
  np.testing.assert_array_equal(values[75:138].reshape(21, 3), left)
  np.testing.assert_array_equal(values[138:], 0)
  assert not np.frombuffer(payload2, '<f4').any()
  # A header that breaks the protocol stops the worker (status 2); so does the end of input (0).
  assert mw.serve(mw.fake_detect, io.BytesIO(b'XXXX' + bytes(mw.REQUEST.size - 4)),
                  io.BytesIO()) == 2
  assert mw.serve(mw.fake_detect, io.BytesIO(_request(1, rgb)[:-5]), io.BytesIO()) == 0


# ----------------------------------------------------------------------------
# open_backend
# ----------------------------------------------------------------------------


def test_open_backend_builds_openpose_replay(two_people):
  config = {
      'kind': 'openpose', 'path': str(two_people), 'by': 'frame_number', 'person': [260, 90],
      'python': ''
  }  # the other kind's key is ignored
  with skeletons.open_backend(config) as replay:
    assert isinstance(replay, skeletons.OpenPoseReplay) and replay.by == 'frame_number'
    np.testing.assert_allclose(replay.extract(2, None, None).body, _b(2), rtol=1e-6)


@pytest.mark.parametrize('config, problem', [
    ({}, r'kind = None is not one of openpose, mediapipe'),
    ({'kind': 'synthetic'}, r'runtime\.scenario'),
    ({'kind': 'openpose', 'path': 'x', 'gate_px': 3
     }, r"unknown key\(s\) 'gate_px'.*openpose: path, by, loop, video, person; mediapipe: python"),
    ({'kind': 'openpose'}, r"kind 'openpose' needs 'path'"),
    ({'kind': 'mediapipe', 'fake': True}, r"kind 'mediapipe' needs 'python'"),
    ({**FAKE, 'timeout_s': 0}, r'timeout_s = 0 must be a positive number'),
])
def test_open_backend_errors(config, problem):
  with pytest.raises(ValueError, match=problem):
    skeletons.open_backend(config)
