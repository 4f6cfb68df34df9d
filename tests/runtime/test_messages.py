"""Tests for gesture_jax.runtime.messages: round trips, and rejection of damaged buffers."""

import ast
import pathlib
import re
import shutil
import struct
import subprocess

import flatbuffers
import numpy as np
import pytest

from gesture_jax.runtime import messages
from gesture_jax.runtime.messages_generated import Frame as frame_fb
from gesture_jax.runtime.messages_generated import FrameRef as frame_ref_fb
from gesture_jax.runtime.messages_generated import Gesture as gesture_fb

RUNTIME = pathlib.Path(messages.__file__).parent
rng = np.random.default_rng(0)
RGB = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
DEPTH = rng.uniform(0.5, 4.0, (5, 7)).astype(np.float32)
BODY = rng.uniform(0, 640, (25, 3)).astype(np.float32)
HAND = rng.uniform(0, 640, (21, 3)).astype(np.float32)
JOINT_DEPTH = np.concatenate([rng.uniform(0.5, 3, 24), [np.nan]]).astype(np.float32)

EXAMPLES = {
    'frame':
        messages.FrameMessage(7, 0.35, RGB, DEPTH),
    'frame_ref':
        messages.FrameRefMessage(7, 0.35, 7, 5, True, 'gesture_jax-3f2a9c01b7-1234-0', 2**64 - 3, 6,
                                 41),
    'skeleton':
        messages.SkeletonMessage(8, 0.40, BODY, HAND, None, JOINT_DEPTH, 3),
    'gesture':
        messages.GestureMessage(9, 0.45, 'L', 0.875, True, 'right'),
    'command':
        messages.CommandMessage(10, 0.5, 'shutdown', 'Ctrl-C'),
    'status':
        messages.StatusMessage(11, 0.55, 'controller', False, 'MONITORED_STOP',
                               'no skeleton for 0.5 s', 4, 12, 1.25, 0.09, 0.45, 0.04, 2.5),
}
BUFFERS = {kind: bytes(messages.encode(m)) for kind, m in EXAMPLES.items()}


def _assert_same(decoded, original):
  assert type(decoded) is type(original)
  for name, a, b in zip(original._fields, decoded, original):
    if isinstance(b, np.ndarray):
      assert a.dtype == b.dtype and a.shape == b.shape, name
      np.testing.assert_array_equal(a, b, err_msg=name)
    elif isinstance(b, float):
      assert a == pytest.approx(b, rel=1e-7, nan_ok=True), name
    else:
      assert a == b, name


@pytest.mark.parametrize('kind', messages.KINDS)
def test_round_trip(kind):
  _assert_same(messages.decode(BUFFERS[kind], kind), EXAMPLES[kind])
  assert messages.identify(BUFFERS[kind]) == kind
  messages.verify(bytearray(BUFFERS[kind]), kind)
  messages.verify(memoryview(BUFFERS[kind]), kind)


def test_round_trip_optional_parts_and_sizes():
  rgb = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
  depth = rng.uniform(0.5, 4.0, (480, 640)).astype(np.float32)
  for message in [
      messages.FrameMessage(0, 0.0, rgb, depth),
      messages.FrameMessage(2**64 - 1, -1.5, rgb[:1, :1]),
      messages.SkeletonMessage(1, 2.0, BODY),
      messages.SkeletonMessage(1, 2.0, BODY, HAND, HAND[::-1].copy(), None, -(2**31)),
      messages.StatusMessage(0, 0.0, 'source'),
      messages.GestureMessage(1, 0.0, 'None', 0.0, False, 'unknown'),
  ]:
    kind = messages.identify(messages.encode(message))
    _assert_same(messages.decode(messages.encode(message), kind), message)
  decoded = messages.decode(messages.encode(messages.SkeletonMessage(1, 2.0, BODY)), 'skeleton')
  assert decoded.left_hand is decoded.right_hand is decoded.joint_depth is None
  assert decoded.track_id == -1
  status = messages.decode(messages.encode(messages.StatusMessage(0, 0.0, 'source')), 'status')
  assert np.isnan(status.distance) and status.healthy and status.state == ''


def test_the_verifier_tables_match_the_schemas():
  """messages.TABLES lists each .fbs table's fields in order, with their types."""
  for kind in messages.KINDS:
    text = (RUNTIME / 'schemas' / f'{kind}.fbs').read_text()
    text = re.sub(r'//.*', '', text)
    body = re.search(r'table \w+ \{(.*?)\}', text, re.S).group(1)
    fields = [(name, kind_, 'required' in rest)
              for name, kind_, rest in re.findall(r'(\w+)\s*:\s*([\[\]\w]+)([^;]*);', body)]
    assert fields == [tuple(f) for f in messages.TABLES[kind]], kind
    identifier = re.search(r'file_identifier "(\w{4})"', text).group(1)
    assert identifier.encode() == messages.IDENTIFIERS[kind]
  for enum_name, labels in (('Hand', messages.HANDS), ('CommandKind', messages.COMMAND_KINDS)):
    text = next(p.read_text()
                for p in (RUNTIME / 'schemas').glob('*.fbs')
                if f'enum {enum_name}' in p.read_text())
    body = re.sub(r'//.*', '', re.search(rf'enum {enum_name} : byte \{{(.*?)\}}', text, re.S)[1])
    values = re.findall(r'(\w+) = (\d+)', body)
    snake = [re.sub(r'(?<!^)([A-Z])', r'_\1', n).lower() for n, _ in values]
    assert snake == list(labels) and [int(v) for _, v in values] == list(range(len(labels)))


@pytest.mark.skipif(shutil.which('flatc') is None, reason='needs flatc (flatbuffers-compiler)')
def test_the_checked_in_code_is_what_flatc_generates(tmp_path):
  """Compared as syntax trees: regenerate.sh reformats flatc's output."""
  subprocess.run(['flatc', '--python', '-o', str(tmp_path)] +
                 sorted(map(str, (RUNTIME / 'schemas').glob('*.fbs'))), check=True)
  fresh = tmp_path / 'gesture_jax' / 'runtime' / 'messages_generated'
  names = sorted(p.name for p in fresh.glob('*.py') if p.name != '__init__.py')
  checked_in = RUNTIME / 'messages_generated'
  assert names == sorted(p.name for p in checked_in.glob('*.py') if p.name != '__init__.py')
  for name in names:
    assert ast.dump(ast.parse(
        (fresh / name).read_text())) == ast.dump(ast.parse((checked_in / name).read_text())), name


@pytest.mark.parametrize('kind', messages.KINDS)
def test_every_truncation_is_rejected(kind):
  buf = BUFFERS[kind]
  for n in range(len(buf)):
    with pytest.raises(ValueError, match='truncated'):
      messages.verify(buf[:n], kind)


def test_trailing_bytes_and_oversized_buffers_are_rejected():
  buf = BUFFERS['gesture']
  with pytest.raises(ValueError, match='3 trailing bytes'):
    messages.verify(buf + b'abc', 'gesture')
  with pytest.raises(ValueError, match=f'oversized: {len(buf)} bytes, more than max_bytes = 40'):
    messages.verify(buf, 'gesture', max_bytes=40)
  long_label = messages.encode(messages.GestureMessage(1, 0.0, 'x' * 5000, 0.5))
  with pytest.raises(ValueError, match='oversized'):
    messages.verify(long_label, 'gesture')  # default: 4 KiB for gestures
  messages.verify(long_label, 'gesture', max_bytes=8192)


@pytest.mark.parametrize('kind', messages.KINDS)
def test_wrong_schema_is_named(kind):
  for other in messages.KINDS:
    if other != kind:
      with pytest.raises(ValueError, match=f'wrong schema: .* \\(a {kind} message\\)'):
        messages.verify(BUFFERS[kind], other, max_bytes=1 << 20)
  forged = bytearray(BUFFERS[kind])
  forged[8:12] = b'XXXX'
  with pytest.raises(ValueError, match="wrong schema: file identifier b'XXXX' \\(none of ours\\)"):
    messages.verify(forged, kind)
  with pytest.raises(ValueError, match='none of'):
    messages.identify(forged)


def test_random_bytes_are_rejected_cleanly():
  generator = np.random.default_rng(1)
  for i in range(1000):
    buf = generator.integers(0, 256, generator.integers(0, 300), dtype=np.uint8).tobytes()
    kind = messages.KINDS[i % len(messages.KINDS)]
    with pytest.raises(ValueError):
      messages.verify(buf, kind)
    # The same bytes behind a correct header: rejected by the structure checks.
    forged = bytearray(
        struct.pack('<I',
                    len(buf) + 8) + bytes(4) + messages.IDENTIFIERS[kind] + buf)
    forged[4:8] = struct.pack('<I', int(generator.integers(0, len(forged))))
    with pytest.raises(ValueError, match=f'{kind} message: '):
      messages.verify(forged, kind)


@pytest.mark.parametrize('kind', messages.KINDS)
def test_damaged_bytes_raise_only_value_errors(kind):
  """Every byte of a valid buffer, changed: a ValueError or a well-typed message, nothing else."""
  buf = BUFFERS[kind]
  for position in range(len(buf)):
    for value in {0x00, 0xFF, buf[position] ^ 0x01, buf[position] ^ 0x80} - {buf[position]}:
      damaged = bytearray(buf)
      damaged[position] = value
      try:
        out = messages.decode(damaged, kind)
      except ValueError:
        continue
      # Size prefix, root offset (alignment), identifier: any change is caught.
      assert position >= messages.HEADER_BYTES, (position, value)
      assert type(out) is type(EXAMPLES[kind])


def _gesture_buffer(label=b'L', score=0.5, hand=1, timestamp=0.0, with_label=True):
  """A Gesture buffer built with the generated builder, bypassing encode's checks."""
  builder = flatbuffers.Builder(64)
  text = builder.CreateString(label) if with_label else None
  gesture_fb.Start(builder)
  gesture_fb.AddTimestamp(builder, timestamp)
  if with_label:
    gesture_fb.AddLabel(builder, text)
  gesture_fb.AddScore(builder, score)
  gesture_fb.AddHand(builder, hand)
  builder.FinishSizePrefixed(gesture_fb.End(builder), b'GJGE')
  return builder.Output()


def _frame_buffer(width, height, rgb_bytes, depth_values=None):
  builder = flatbuffers.Builder(64)
  depth = None
  if depth_values is not None:
    depth = builder.CreateNumpyVector(np.zeros(depth_values, np.float32))
  rgb = builder.CreateNumpyVector(np.zeros(rgb_bytes, np.uint8))
  frame_fb.Start(builder)
  frame_fb.AddWidth(builder, width)
  frame_fb.AddHeight(builder, height)
  frame_fb.AddRgb(builder, rgb)
  if depth is not None:
    frame_fb.AddDepth(builder, depth)
  builder.FinishSizePrefixed(frame_fb.End(builder), b'GJFR')
  return builder.Output()


def _frame_ref_buffer(ring=b'gesture_jax-abc-1-0', generation=1, width=4):
  builder = flatbuffers.Builder(64)
  name = builder.CreateString(ring)
  frame_ref_fb.Start(builder)
  frame_ref_fb.AddWidth(builder, width)
  frame_ref_fb.AddHeight(builder, 3)
  frame_ref_fb.AddRing(builder, name)
  frame_ref_fb.AddGeneration(builder, generation)
  builder.FinishSizePrefixed(frame_ref_fb.End(builder), b'GJFS')
  return builder.Output()


@pytest.mark.parametrize(
    'buf, kind, match',
    [
        (_gesture_buffer(with_label=False), 'gesture', 'required field label is missing'),
        (_gesture_buffer(label=b'\xff\xfe'), 'gesture', 'label is not valid UTF-8'),
        (_gesture_buffer(label=b''), 'gesture', 'label is empty'),
        (_gesture_buffer(score=1.5), 'gesture', r'score 1.5 is not in \[0, 1\]'),
        (_gesture_buffer(hand=7), 'gesture', 'hand 7 is not a Hand value'),
        (_gesture_buffer(timestamp=float('nan')), 'gesture', 'timestamp nan is not finite'),
        (_frame_buffer(4, 3, 35), 'frame', 'rgb has 35 bytes, expected 4 x 3 x 3'),
        (_frame_buffer(4, 3, 36, 11), 'frame', 'depth has 11 values, expected 12'),
        (_frame_buffer(0, 3, 0), 'frame', 'image size 0 x 3 is empty'),
        (_frame_ref_buffer(), 'frame_ref',
         None),  # (well-formed: the cases below differ in one field)
        (_frame_ref_buffer(ring=b'../../etc/passwd'), 'frame_ref', 'is not a ring file name'),
        (_frame_ref_buffer(ring=b'gesture_jax-a/b'), 'frame_ref', 'is not a ring file name'),
        (_frame_ref_buffer(ring=b'other-ring'), 'frame_ref', 'is not a ring file name'),
        (_frame_ref_buffer(generation=0), 'frame_ref', 'generation 0'),
        (_frame_ref_buffer(width=0), 'frame_ref', 'image size 0 x 3 is empty'),
    ])
def test_bad_contents_are_named(buf, kind, match):
  if match is None:
    messages.verify(buf, kind)
    return
  with pytest.raises(ValueError, match=match):
    messages.verify(buf, kind)


def test_structure_errors_are_named():
  buf = bytearray(BUFFERS['gesture'])
  label_field = messages.decode(buf, 'gesture')  # find the label's length word
  start = bytes(buf).index(b'L\x00') - 4
  assert struct.unpack_from('<I', buf, start)[0] == len(label_field.label)
  struct.pack_into('<I', buf, start, 10_000)
  with pytest.raises(ValueError, match='label: a 10000-byte string runs past the buffer'):
    messages.verify(buf, 'gesture')
  buf = bytearray(BUFFERS['frame'])
  struct.pack_into('<I', buf, 4, 10**6)
  with pytest.raises(ValueError, match='root table offset'):
    messages.verify(buf, 'frame')


@pytest.mark.parametrize('message, match', [
    (messages.FrameMessage(0, 0.0, RGB.astype(np.float32)), 'rgb must be uint8'),
    (messages.FrameMessage(0, 0.0, RGB[..., :2]), r'rgb must have shape \[H, W, 3\]'),
    (messages.FrameMessage(0, 0.0, RGB, DEPTH[:4]), r'depth must have shape \(5, 7\)'),
    (messages.FrameMessage(-1, 0.0, RGB), r'seq = -1'),
    (messages.FrameMessage(0, float('inf'), RGB), 'timestamp'),
    (messages.SkeletonMessage(0, 0.0, BODY[:24]), 'body must have shape'),
    (messages.SkeletonMessage(0, 0.0, BODY, track_id=2**31), 'track_id'),
    (messages.GestureMessage(0, 0.0, '', 0.5), 'label'),
    (messages.GestureMessage(0, 0.0, 'L', 0.5, hand='both'), 'hand'),
    (messages.GestureMessage(0, 0.0, 'L', float('nan')), 'score'),
    (messages.CommandMessage(0, 0.0, 'reboot'), 'kind'),
    (messages.FrameRefMessage(0, 0.0, 4, 3, False, '/dev/shm/x', 1, 0, 1), 'ring = '),
    (messages.FrameRefMessage(0, 0.0, 4, 3, False, 'gesture_jax-a', 1, 0, 0), 'generation = 0'),
    (messages.FrameRefMessage(0, 0.0, 0, 3, False, 'gesture_jax-a', 1, 0, 1), 'width = 0'),
    (messages.StatusMessage(0, 0.0, 'x', rejected=-1), 'rejected'),
    ((1, 2), 'cannot encode a tuple'),
])
def test_encode_names_the_bad_field(message, match):
  with pytest.raises(ValueError, match=match):
    messages.encode(message)


def test_bad_arguments():
  with pytest.raises(ValueError, match="unknown message kind 'frames'"):
    messages.verify(BUFFERS['frame'], 'frames')
  with pytest.raises(TypeError, match='bytes-like'):
    messages.verify('text', 'frame')


def test_the_frame_ref_template_encodes_as_encode_does():
  template = messages.FrameRefTemplate('gesture_jax-k-1-0-aa', 2**64 - 5)
  for values in [(0, 0.0, 1, 1, False, 0, 1), (2**64 - 1, -3.5, 640, 480, True, 7, 2**64 - 1),
                 (12, 1.7e9, 1920, 1080, True, 0, 3)]:
    seq, timestamp, width, height, has_depth, slot, generation = values
    want = messages.FrameRefMessage(seq, timestamp, width, height, has_depth,
                                    'gesture_jax-k-1-0-aa', 2**64 - 5, slot, generation)
    buf = template.encode(*values)
    assert messages.identify(buf) == 'frame_ref'
    _assert_same(messages.decode(buf, 'frame_ref'), want)
    _assert_same(messages.decode(messages.encode(want), 'frame_ref'), want)
  for bad, match in [((-1, 0.0, 1, 1, False, 0, 1), 'seq = -1'),
                     ((0, float('inf'), 1, 1, False, 0, 1), 'timestamp'),
                     ((0, 0.0, 0, 1, False, 0, 1), 'width = 0'),
                     ((0, 0.0, 1, 1, False, 2**32, 1), 'slot = 4294967296'),
                     ((0, 0.0, 1, 1, False, 0, 0), 'generation = 0')]:
    with pytest.raises(ValueError, match=match):
      template.encode(*bad)
