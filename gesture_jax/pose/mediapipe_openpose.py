"""MediaPipe -> OpenPose BODY_25 JSON, for users without OpenPose (run in its own venv).

    python -m gesture_jax.pose.mediapipe_openpose --videos data/IsoGD_phase_1 --out data/pose \\
        --pattern 'M_*'

    >>> from gesture_jax.pose import mediapipe_openpose as mo
    >>> body25 = mo.landmarks_to_body25(landmarks, width=320, height=240)   # [33, 4] -> [25, 3]
    >>> hand = mo.hand_to_openpose(hand_landmarks, 320, 240)               # [21, 3] -> [21, 3]
    >>> mo.write_openpose_frame(path, body25, hand_left, hand_right)

``mediapipe==0.10.14`` ships its pose and hand models in the wheel and runs
offline with ``model_complexity=1`` (0 and 2 download a model). It pins
protobuf < 5 (which breaks orbax) and brings its own OpenCV, so it lives in
a separate venv (README) and this module imports nothing heavy at module
level: no jax, flax or tensorflow anywhere, and cv2 / mediapipe only inside
``run_videos``. The JSON it writes is read by ``pose.openpose.read_sequence``
like OpenPose's own: one file per frame,
``<out>/<video stem>/<video name>_<12 digits>_keypoints.json``.

Conversion (``landmarks_to_body25``): BlazePose's 33 landmarks (x, y
normalized to the image, z, visibility) -> BODY_25 pixels with the
visibility as confidence. Neck = midpoint of the shoulders, MidHip =
midpoint of the hips (confidence: the smaller of the two; missing when
either is); BODY_25's small toes have no BlazePose landmark and stay
missing. A landmark outside the image or with visibility below
``min_visibility`` is OpenPose's undetected (0, 0, 0). MediaPipe's 21 hand
landmarks are in OpenPose's hand order already (wrist, then thumb, index,
middle, ring, pinky from base to tip); Holistic gives no per-point
confidence, so detected hand points get ``hand_confidence``. Holistic's
``left_hand_landmarks`` is the person's left hand (the pose decides), as
OpenPose's ``hand_left_keypoints_2d``.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import sys
import time

import numpy as np

NUM_BODY_25 = 25
NUM_HAND_21 = 21
VIDEO_EXTENSIONS = ('.avi', '.mp4', '.mov', '.mkv')
FRAME_DIGITS = 12  # pose.openpose.FRAME_DIGITS (not imported: that module pulls in jax).

# BODY_25 index -> BlazePose index (None: no such landmark; pairs: midpoint).
BLAZEPOSE_TO_BODY25 = (
    0,  # Nose
    (11, 12),  # Neck = shoulder midpoint
    12,
    14,
    16,  # RShoulder, RElbow, RWrist
    11,
    13,
    15,  # LShoulder, LElbow, LWrist
    (23, 24),  # MidHip = hip midpoint
    24,
    26,
    28,  # RHip, RKnee, RAnkle
    23,
    25,
    27,  # LHip, LKnee, LAnkle
    5,
    2,
    8,
    7,  # REye, LEye, REar, LEar
    31,
    None,
    29,  # LBigToe, LSmallToe, LHeel
    32,
    None,
    30,  # RBigToe, RSmallToe, RHeel
)


def _to_pixels(landmarks: np.ndarray, width: int, height: int, min_visibility: float):
  """(xy pixels [N, 2], confidence [N]) with off-image / weak points zeroed."""
  xy = landmarks[:, :2] * np.array([width, height], np.float64)
  conf = landmarks[:, 3].astype(np.float64) if landmarks.shape[1] > 3 else np.ones(len(landmarks))
  ok = (np.all(np.isfinite(landmarks[:, :2]), axis=1) & np.isfinite(conf) &
        (conf >= min_visibility) & (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) &
        (xy[:, 1] < height))
  return np.where(ok[:, None], xy, 0.0), np.where(ok, conf, 0.0), ok


def landmarks_to_body25(landmarks, width: int, height: int,
                        min_visibility: float = 0.5) -> np.ndarray:
  """BlazePose landmarks -> OpenPose BODY_25 keypoints (module docstring's rules).

  Args:
    landmarks: [33, 4] (x, y normalized to [0, 1], z, visibility).
    width, height: image size in pixels.
    min_visibility: landmarks below this visibility are undetected.

  Returns:
    float32 [25, 3] (x, y pixels, confidence), undetected = (0, 0, 0).
  """
  landmarks = np.asarray(landmarks, np.float64)
  if landmarks.shape != (33, 4):
    raise ValueError(f'landmarks must be [33, 4] (x, y, z, visibility), got {landmarks.shape}')
  xy, conf, ok = _to_pixels(landmarks, width, height, min_visibility)
  out = np.zeros((NUM_BODY_25, 3), np.float64)
  for j, src in enumerate(BLAZEPOSE_TO_BODY25):
    if src is None:
      continue
    if isinstance(src, tuple):
      a, b = src
      if ok[a] and ok[b]:
        out[j] = (*((xy[a] + xy[b]) / 2), min(conf[a], conf[b]))
    elif ok[src]:
      out[j] = (*xy[src], conf[src])
  return out.astype(np.float32)


def hand_to_openpose(landmarks, width: int, height: int,
                     hand_confidence: float = 1.0) -> np.ndarray:
  """MediaPipe hand landmarks [21, 3 | 4] (normalized x, y) -> OpenPose hand [21, 3] pixels.

  None (no hand found) gives all zeros; points outside the image are zeroed.
  """
  if landmarks is None:
    return np.zeros((NUM_HAND_21, 3), np.float32)
  landmarks = np.asarray(landmarks, np.float64)
  if landmarks.ndim != 2 or landmarks.shape[0] != NUM_HAND_21 or landmarks.shape[1] < 2:
    raise ValueError(f'hand landmarks must be [21, >=2], got {landmarks.shape}')
  full = np.concatenate(
      [landmarks[:, :2],
       np.zeros((NUM_HAND_21, 1)),
       np.full((NUM_HAND_21, 1), hand_confidence)], axis=1)
  xy, conf, _ = _to_pixels(full, width, height, 0.0)
  return np.concatenate([xy, conf[:, None]], axis=1).astype(np.float32)


def frame_filename(video: str, index: int) -> str:
  """OpenPose's name: `<video>_<12 digits>_keypoints.json`."""
  return f'{video}_{index:0{FRAME_DIGITS}d}_keypoints.json'


def _flat(a: np.ndarray) -> list[float]:
  return [
      float(np.format_float_positional(v, unique=True, trim='-'))
      for v in np.asarray(a, np.float32).reshape(-1)
  ]


def write_openpose_frame(path: str, pose: np.ndarray, hand_left: np.ndarray,
                         hand_right: np.ndarray) -> None:
  """One OpenPose JSON file with one person (``people: []`` when nothing was found), atomically."""
  pose, hand_left, hand_right = (np.asarray(a, np.float32) for a in (pose, hand_left, hand_right))
  if pose.shape != (NUM_BODY_25, 3) or hand_left.shape != (NUM_HAND_21, 3) or \
     hand_right.shape != (NUM_HAND_21, 3):
    raise ValueError(f'{path}: need pose [25, 3] and hands [21, 3], got {pose.shape}, '
                     f'{hand_left.shape}, {hand_right.shape}')
  people = []
  if np.any(pose != 0) or np.any(hand_left != 0) or np.any(hand_right != 0):
    people.append({
        'person_id': [-1], 'pose_keypoints_2d': _flat(pose), 'face_keypoints_2d': [],
        'hand_left_keypoints_2d': _flat(hand_left), 'hand_right_keypoints_2d': _flat(hand_right),
        'pose_keypoints_3d': [], 'face_keypoints_3d': [], 'hand_left_keypoints_3d': [],
        'hand_right_keypoints_3d': []
    })
  tmp = f'{path}.tmp{os.getpid()}'
  with open(tmp, 'w') as f:
    json.dump({'version': 1.3, 'people': people}, f, separators=(',', ':'))
  os.replace(tmp, path)


def _landmark_array(landmark_list, count: int, with_visibility: bool):
  if landmark_list is None:
    return None
  rows = [(p.x, p.y, p.z, p.visibility) if with_visibility else (p.x, p.y, p.z)
          for p in landmark_list.landmark]
  return np.asarray(rows[:count], np.float64)


def parse_size(text: str) -> tuple[int, int]:
  """'1440x1080' -> (width, height), both positive.

  Raises:
    ValueError: not WIDTHxHEIGHT with positive integers.
  """
  parts = text.lower().split('x')
  try:
    width, height = (int(p) for p in parts)
  except ValueError:
    raise ValueError(f'--resize {text!r}: expected WIDTHxHEIGHT, e.g. 1440x1080') from None
  if width < 1 or height < 1:
    raise ValueError(f'--resize {text!r}: width and height must be positive')
  return width, height


def model_frame(frame: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
  """The BGR frame MediaPipe sees: resized to size (width, height) with cubic interpolation.

  The landmarks come back normalized to the image, so the keypoints are
  written in the original frame's pixels either way.
  """
  if size is None or (frame.shape[1], frame.shape[0]) == tuple(size):
    return frame
  import cv2
  return cv2.resize(frame, tuple(size), interpolation=cv2.INTER_CUBIC)


def run_videos(videos_dir: str, out_dir: str, min_visibility: float = 0.5, overwrite: bool = False,
               pattern: str = '*', resize: tuple[int, int] | None = None) -> dict:
  """Runs MediaPipe Holistic (model_complexity=1, offline) on every video under ``videos_dir``.

  Videos are the files under ``videos_dir`` whose name matches ``pattern``
  (fnmatch, e.g. 'M_*' for IsoGD's RGB videos: its K_ depth videos hold no
  people) with a video extension; each gets ``<out_dir>/<path relative to
  videos_dir without extension>/`` and its own Holistic instance (the
  tracker must not carry a person over from the previous video). A video
  whose output folder already has one file per frame is skipped
  (resumable) unless ``overwrite``. Unreadable videos are counted and listed.
  Progress goes to stderr, one line per video with the ETA. ``resize``
  (width, height) resizes each frame before the model (`model_frame`); the
  thesis ran OpenPose on "1080 x 1440 sized videos" (ch. 4.3.2), read here as
  1440 wide by 1080 high, the 4:3 of IsoGD's 320 x 240 (ours).

  Returns:
    {'videos': done, 'skipped': already done, 'bad': [paths], 'frames': n}.
  """
  import cv2
  import mediapipe as mp
  holistic = mp.solutions.holistic
  summary = {'videos': 0, 'skipped': 0, 'bad': [], 'frames': 0}
  if not os.path.isdir(videos_dir):
    raise FileNotFoundError(f'--videos {videos_dir}: no such folder')
  paths = sorted(
      os.path.join(d, n)
      for d, _, names in os.walk(videos_dir)
      for n in names
      if n.lower().endswith(VIDEO_EXTENSIONS) and fnmatch.fnmatch(n, pattern))
  start = time.monotonic()
  for number, path in enumerate(paths, 1):
    if number > 1:
      eta = (time.monotonic() - start) / (number - 1) * (len(paths) - number + 1)
      print(f'[{number}/{len(paths)}] {path} (ETA {eta / 60:.1f} min)', file=sys.stderr)
    rel = os.path.splitext(os.path.relpath(path, videos_dir))[0]
    target = os.path.join(out_dir, rel)
    name = os.path.basename(rel)
    capture = cv2.VideoCapture(path)
    total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    if not overwrite and os.path.isdir(target) and total > 0 and len(
        [n for n in os.listdir(target) if n.endswith('_keypoints.json')]) == total:
      summary['skipped'] += 1
      capture.release()
      continue
    os.makedirs(target, exist_ok=True)
    index = 0
    with holistic.Holistic(static_image_mode=False, model_complexity=1) as model:
      while True:
        ok, frame = capture.read()
        if not ok:
          break
        height, width = frame.shape[:2]
        result = model.process(cv2.cvtColor(model_frame(frame, resize), cv2.COLOR_BGR2RGB))
        body = _landmark_array(result.pose_landmarks, 33, True)
        pose = (np.zeros((NUM_BODY_25, 3), np.float32) if body is None else landmarks_to_body25(
            body, width, height, min_visibility))
        left = hand_to_openpose(_landmark_array(result.left_hand_landmarks, 21, False), width,
                                height)
        right = hand_to_openpose(_landmark_array(result.right_hand_landmarks, 21, False), width,
                                 height)
        write_openpose_frame(os.path.join(target, frame_filename(name, index)), pose, left, right)
        index += 1
    capture.release()
    if index == 0:
      summary['bad'].append(path)
    else:
      summary['videos'] += 1
      summary['frames'] += index
  return summary


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(
      prog='python -m gesture_jax.pose.mediapipe_openpose',
      description='MediaPipe Holistic -> OpenPose BODY_25 JSON per frame (own venv).')
  parser.add_argument('--videos', required=True, help='folder searched for videos')
  parser.add_argument('--out', required=True, help='output root: <out>/<video stem>/*.json')
  parser.add_argument('--min-visibility', type=float, default=0.5)
  parser.add_argument('--overwrite', action='store_true')
  parser.add_argument('--pattern', default='*',
                      help="video file names to read (fnmatch), e.g. 'M_*' for IsoGD's RGB videos")
  parser.add_argument(
      '--resize', default=None, metavar='WxH',
      help='resize frames before the model, e.g. 1440x1080 as the thesis did for '
      'OpenPose; keypoints stay in the video\'s pixels')
  args = parser.parse_args(argv)
  try:
    resize = None if args.resize is None else parse_size(args.resize)
  except ValueError as e:
    parser.error(str(e))
  summary = run_videos(args.videos, args.out, args.min_visibility, args.overwrite, args.pattern,
                       resize)
  print(f"{summary['videos']} videos ({summary['frames']} frames) written, "
        f"{summary['skipped']} already done, {len(summary['bad'])} unreadable")
  for path in summary['bad']:
    print(f'unreadable: {path}', file=sys.stderr)
  return 0


if __name__ == '__main__':
  sys.exit(main())
