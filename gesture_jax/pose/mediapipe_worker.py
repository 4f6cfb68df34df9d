"""A MediaPipe skeleton worker speaking length-prefixed binary frames on stdin / stdout.

MediaPipe pins protobuf < 5, which breaks orbax, so it lives in a venv of
its own (README; ``pose.mediapipe_openpose``). The runtime's
``skeletons.MediaPipeBackend`` starts this module with that venv's python
and exchanges one request and one reply per frame:

    PYTHONPATH=. .venv-mediapipe/bin/python -m gesture_jax.pose.mediapipe_worker
    PYTHONPATH=. .venv/bin/python -m gesture_jax.pose.mediapipe_worker --fake   # no mediapipe

Protocol (little-endian; ``REQUEST`` and ``REPLY`` are the headers):

  * Ready: once the detector is built, the worker sends a reply with seq 0,
    flag ``READY`` and a UTF-8 description of the detector as payload.
  * Request: ``REQUEST`` = (``REQUEST_MAGIC``, seq uint64, height uint32,
    width uint32), then height * width * 3 bytes of RGB, row-major. Height
    and width 0 asks the worker to exit; so does the end of its stdin (the
    runtime closing the pipe, or dying).
  * Reply: ``REPLY`` = (``REPLY_MAGIC``, seq uint64, flags uint32, payload
    bytes uint32), then the payload. Normally the payload is ``KEYPOINTS``
    float32 values: the BODY_25 body [25, 3], then the left and right hand
    [21, 3] each, (x px, y px, confidence) with undetected points (0, 0, 0);
    flags ``BODY``, ``LEFT_HAND`` and ``RIGHT_HAND`` say which were found.
    With flag ``ERROR`` the payload is a UTF-8 message instead (the
    detector failed on that frame; the worker goes on).

The worker's stdout carries only the protocol: it is moved to a private
descriptor at start, and file descriptor 1 is pointed at stderr, so that
whatever a library prints goes to stderr. Progress and errors go to stderr.

Detectors. The real one is MediaPipe Holistic (``model_complexity=1``, which
runs offline; ``static_image_mode=False``, so it tracks the person from frame
to frame), converted with ``mediapipe_openpose.landmarks_to_body25`` and
``hand_to_openpose``. ``--fake`` is ``fake_detect``, a deterministic
stand-in for tests: no mediapipe import at all.

Like ``mediapipe_openpose``, this module imports nothing heavy at module
level (no jax, flax, tensorflow; mediapipe only in ``mediapipe_detector``).

    >>> from gesture_jax.pose import mediapipe_worker as mw
    >>> body, left, right = mw.fake_detect(rgb)   # [25, 3], [21, 3] | None, None
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
from typing import BinaryIO, Callable

import numpy as np

from gesture_jax.pose import mediapipe_openpose, skeleton

REQUEST = struct.Struct('<4sQII')
REQUEST_MAGIC = b'MPRQ'
REPLY = struct.Struct('<4sQII')
REPLY_MAGIC = b'MPRP'
# Reply flags.
BODY = 1
LEFT_HAND = 2
RIGHT_HAND = 4
ERROR = 8
READY = 16
# Payload of a normal reply: body [25, 3], left hand [21, 3], right hand [21, 3].
KEYPOINTS = (skeleton.NUM_BODY_25 + 2 * skeleton.NUM_HAND_21) * 3
KEYPOINT_DTYPE = np.dtype('<f4')
# No camera frame is bigger; a larger header means the stream is out of sync.
MAX_SIDE = 1 << 15
# The longest error message a reply carries (bytes).
MAX_MESSAGE_BYTES = 4096

# The fake detector's person: BODY_25 (x, y) as fractions of the image width
# and height, a person standing in the middle of the image; the toes below
# the image bottom are undetected, as for a person seen from the waist up.
FAKE_BODY = np.array([(0.50, 0.20), (0.50, 0.30), (0.40, 0.30), (0.36, 0.45), (0.34, 0.58),
                      (0.60, 0.30), (0.64, 0.45), (0.66, 0.58), (0.50, 0.60), (0.44, 0.60),
                      (0.43, 0.80), (0.43, 0.97), (0.56, 0.60), (0.57, 0.80), (0.57, 0.97),
                      (0.48, 0.18), (0.52, 0.18), (0.46, 0.19), (0.54, 0.19), (-1, -1), (-1, -1),
                      (-1, -1), (-1, -1), (-1, -1), (-1, -1)])
FAKE_CONFIDENCE = 0.9
# The fake's left hand: 21 points on a line up from the left wrist (fractions).
FAKE_LEFT_HAND = np.stack([np.full(21, 0.66), np.linspace(0.58, 0.48, 21)], axis=1)
FAKE_HAND_CONFIDENCE = 1.0
FAKE_MIN_SIDE = 2

Detector = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]


def fake_detect(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
  """A deterministic stand-in detector, for tests of the protocol without mediapipe.

  ``FAKE_BODY`` scaled to the image, except the nose, which sits at the
  brightest pixel (the first one in row-major order with the largest R + G +
  B), so a test can see that the pixels arrived in the right order; the left
  hand is ``FAKE_LEFT_HAND`` scaled, the right hand is not found. An image
  that is all black holds nobody.

  Args:
    rgb: uint8 [H, W, 3].

  Returns:
    (body float32 [25, 3], left hand float32 [21, 3], None), or (zeros
    [25, 3], None, None) for an all-black image; undetected points (0, 0, 0).

  Raises:
    ValueError: an image smaller than ``FAKE_MIN_SIDE`` pixels on a side
      (the error path of the protocol, for tests).
  """
  height, width = rgb.shape[:2]
  if height < FAKE_MIN_SIDE or width < FAKE_MIN_SIDE:
    raise ValueError(f'fake detector: image {height}x{width} is smaller than '
                     f'{FAKE_MIN_SIDE}x{FAKE_MIN_SIDE}')
  brightness = rgb.astype(np.int32).sum(axis=-1)
  if not brightness.any():
    return np.zeros((skeleton.NUM_BODY_25, 3), np.float32), None, None
  scale = np.array([width, height], np.float64)
  body = np.zeros((skeleton.NUM_BODY_25, 3), np.float64)
  seen = FAKE_BODY[:, 0] >= 0
  body[seen, :2] = FAKE_BODY[seen] * scale
  body[seen, 2] = FAKE_CONFIDENCE
  y, x = np.unravel_index(int(np.argmax(brightness)), brightness.shape)
  body[skeleton.NOSE, :2] = (x, y)
  left = np.concatenate([FAKE_LEFT_HAND * scale, np.full((21, 1), FAKE_HAND_CONFIDENCE)], axis=1)
  return body.astype(np.float32), left.astype(np.float32), None


def _landmarks(landmark_list, with_visibility: bool) -> np.ndarray | None:
  """A MediaPipe NormalizedLandmarkList as [N, 4] (x, y, z, visibility) or [N, 3]; None if absent."""
  if landmark_list is None:
    return None
  if with_visibility:
    return np.array([(p.x, p.y, p.z, p.visibility) for p in landmark_list.landmark], np.float64)
  return np.array([(p.x, p.y, p.z) for p in landmark_list.landmark], np.float64)


def mediapipe_detector(min_visibility: float = 0.5) -> tuple[Detector, Callable[[], None]]:
  """MediaPipe Holistic as a detector, and the function that closes it.

  Raises:
    ImportError: mediapipe is not installed in this python (its own venv).
  """
  import mediapipe as mp  # pylint: disable=import-outside-toplevel
  model = mp.solutions.holistic.Holistic(static_image_mode=False, model_complexity=1)

  def detect(rgb):
    height, width = rgb.shape[:2]
    result = model.process(rgb)
    pose = _landmarks(result.pose_landmarks, True)
    if pose is None:
      return np.zeros((skeleton.NUM_BODY_25, 3), np.float32), None, None
    body = mediapipe_openpose.landmarks_to_body25(pose[:33], width, height, min_visibility)
    hands = []
    for landmarks in (result.left_hand_landmarks, result.right_hand_landmarks):
      points = _landmarks(landmarks, False)
      hands.append(None if points is None else mediapipe_openpose.
                   hand_to_openpose(points[:skeleton.NUM_HAND_21], width, height))
    return body, hands[0], hands[1]

  return detect, model.close


def _read_exact(stream: BinaryIO, size: int) -> bytes | None:
  """Exactly ``size`` bytes, or None at the end of the stream (a partial read counts as the end)."""
  chunks, left = [], size
  while left:
    chunk = stream.read(left)
    if not chunk:
      return None
    chunks.append(chunk)
    left -= len(chunk)
  return b''.join(chunks)


def encode_reply(seq: int, body: np.ndarray, left: np.ndarray | None,
                 right: np.ndarray | None) -> bytes:
  """A normal reply: header and ``KEYPOINTS`` float32 (absent parts as zeros)."""
  parts, flags = [], 0
  for part, flag, joints in ((body, BODY, skeleton.NUM_BODY_25),
                             (left, LEFT_HAND, skeleton.NUM_HAND_21), (right, RIGHT_HAND,
                                                                       skeleton.NUM_HAND_21)):
    if part is None:
      part = np.zeros((joints, 3))
    part = np.asarray(part, KEYPOINT_DTYPE)
    if part.shape != (joints, 3):
      raise ValueError(f'detector returned keypoints {part.shape}, expected ({joints}, 3)')
    if np.any(part != 0):
      flags |= flag
    parts.append(part.reshape(-1))
  payload = np.concatenate(parts).tobytes()
  return REPLY.pack(REPLY_MAGIC, seq, flags, len(payload)) + payload


def encode_message(seq: int, flag: int, message: str) -> bytes:
  """A reply whose payload is a UTF-8 message (``READY`` or ``ERROR``)."""
  payload = message.encode('utf-8', 'replace')[:MAX_MESSAGE_BYTES]
  return REPLY.pack(REPLY_MAGIC, seq, flag, len(payload)) + payload


def serve(detect: Detector, requests: BinaryIO, replies: BinaryIO) -> int:
  """Answers requests until the end of ``requests`` or an exit request; returns the exit status.

  A detector that raises on a frame gets an ``ERROR`` reply and the loop
  goes on; a request that breaks the protocol (wrong magic, sizes beyond
  ``MAX_SIDE``) ends it with status 2, since the stream can no longer be
  followed.
  """
  while True:
    header = _read_exact(requests, REQUEST.size)
    if header is None:
      return 0
    magic, seq, height, width = REQUEST.unpack(header)
    if magic != REQUEST_MAGIC or height > MAX_SIDE or width > MAX_SIDE:
      print(
          f'mediapipe_worker: bad request header {header!r} (expected {REQUEST_MAGIC!r} and '
          f'sides <= {MAX_SIDE}); stopping', file=sys.stderr)
      return 2
    if height == 0 and width == 0:
      return 0
    data = _read_exact(requests, height * width * 3)
    if data is None:
      return 0
    rgb = np.frombuffer(data, np.uint8).reshape(height, width, 3)
    try:
      reply = encode_reply(seq, *detect(rgb))
    except Exception as e:  # pylint: disable=broad-except
      reply = encode_message(seq, ERROR, f'{type(e).__name__}: {e}')
    replies.write(reply)
    replies.flush()


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
      prog='python -m gesture_jax.pose.mediapipe_worker',
      description='MediaPipe Holistic -> BODY_25 and hands, one frame per request on stdin/stdout '
      '(the protocol is in the module docstring).')
  parser.add_argument('--fake', action='store_true',
                      help='a deterministic fake detector (fake_detect); no mediapipe import')
  parser.add_argument('--min-visibility', type=float, default=0.5,
                      help='BlazePose landmarks below this visibility are undetected')
  args = parser.parse_args(argv)
  # The protocol gets stdout's descriptor; fd 1 then points at stderr, so a
  # library's prints cannot corrupt the stream.
  sys.stdout.flush()
  replies = os.fdopen(os.dup(1), 'wb', buffering=0)
  os.dup2(2, 1)
  requests = sys.stdin.buffer
  close = lambda: None
  try:
    if args.fake:
      detect, description = fake_detect, 'fake detector'
    else:
      detect, close = mediapipe_detector(args.min_visibility)
      description = 'mediapipe holistic (model_complexity=1)'
    replies.write(encode_message(0, READY, description))
    return serve(detect, requests, replies)
  except (BrokenPipeError, KeyboardInterrupt):
    return 0
  finally:
    close()


if __name__ == '__main__':
  sys.exit(main())
