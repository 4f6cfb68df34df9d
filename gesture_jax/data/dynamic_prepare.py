"""Dynamic-gesture preparation: videos + keypoints -> 40-step pose and hand-embedding records.

    >>> from gesture_jax.data import dynamic_prepare as dp
    >>> jobs, bad_lines = dp.read_jobs('data/dynamic', with_ground_truth=True)
    >>> config = dp.PrepareConfig(focal_px=336.0, depth_source='ground_truth')
    >>> summary = dp.prepare(jobs, 'prepared/dynamic', config, static_run='checkpoints/static',
    ...                      bad_lines=bad_lines, workers=2, num_shards=8)
    >>> summary['splits']['train']['num_records'], summary['report']['num_bad_videos']

Stage 1 of the multi-stage training (thesis ch. 4.4-4.6.1, SPEC 4-5), per
video, in this order:

1. keypoints of the one tracked person (``pose.openpose.read_sequence``,
   per-joint confidence thresholds: weak hand points are missing, so the
   hand box uses only confident hand keypoints);
2. frame rate and frame count from the video container
   (``cv2.CAP_PROP_FPS``; when it holds none, the job's fps, else
   ``PrepareConfig.fps_fallback`` = IsoGD's 10 fps, noted in the report).
   The keypoint frames must match the video's frames: keypoint frames past
   the video's last frame and video frames without keypoints are allowed up
   to ``PrepareConfig.max_frame_mismatch`` (default 2: container frame
   counts and decoders are off by a frame or two; the extra keypoint frames
   are dropped and noted in the report), else the video is skipped as
   'frame_count_mismatch'. The frames are decoded only when the CNN runs;
   otherwise the container is only opened. A job without a video
   (``rgb_path`` '': keypoints only) takes each keypoint file as a frame at
   the job's fps (else ``fps_fallback``); it gives a pose-only record, or
   with a static CNN is skipped as 'no_video';
3. skeleton filtering (``pose.filtering.filter_sequence``, body and hands);
4. neck and wrist depth (``depth_source``): 'estimators' (f_n, f_l, f_r of a
   ``train-depth`` run), 'ground_truth' (the synthetic world's .npz: exact
   depths, for data without a depth run) or 'reference' (no depth at all:
   every depth is ``reference_depth_m``, so the scale normalization is the
   identity and hand boxes have the size of a hand at that depth);
5. scale normalization (``pose.focus.normalize_scale``) and the 129-d
   dynamic pose vector (``pose.features.dynamic_129`` at the video's fps);
6. with a static CNN: hand boxes (``pose.focus.hand_boxes``: mean of the
   confident hand keypoints, else the forearm extension; side from the
   wrist depth), rotated crops in jnp (``inference.crops.rotated_crops``,
   the static pipeline's crops) and the frozen CNN's 1024-d ``embedding``
   (``HandEmbedder``), frames batched per video and padded to
   ``batching.bucket_size`` (one compiled program per bucket). A hand
   without a valid box gets a zero embedding and hand label -1;
7. symmetric pad / trim to 40 steps with a mask (``data.sequences``).

Records and side files are ``data.dynamic_records``' format. Videos are
split into shards per split (contiguous, in list order); shards run in
parallel worker processes (spawned; each loads the runs once), and a
finished shard (its done marker names the same settings fingerprint) is
skipped on a re-run. A video that cannot be prepared (no keypoints, an
unreadable video, mismatching frame counts, NaN features) is skipped,
counted and listed in ``report.json``; the job goes on. After the last
shard the training split's statistics (valid steps only) go to
``stats.json`` and the counts to ``manifest.json``. Output is deterministic
for the same input and settings, whatever the number of workers.

Why one module: like the thesis's stage 1, a video goes through the steps
above in order, and the module reads in that order: the per-video steps
(`prepare_video`), then the shards and workers that run them resumably
(`run_shard`, `prepare`). The shard plan, the fingerprint and the resume
check exist only for this job; split apart, each half would need the
other's PrepareConfig and record layout to be read.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import json
import logging
import multiprocessing
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import files
from gesture_jax.data import dynamic_records as records_lib
from gesture_jax.data import isogd, isogd_layout, sequences

log = logging.getLogger(__name__)

SPLITS = ('train', 'validation', 'test')
DEPTH_SOURCES = ('estimators', 'ground_truth', 'reference')
# A Kinect v1 RGB camera at IsoGD's 320 x 240 (525 px at 640 x 480, halved).
ISOGD_FOCAL_PX = 262.5
ISOGD_FPS = 10.0  # ch. 4.2.1: IsoGD's videos are 10 fps.
# Frames per padded CNN chunk: 32 frames -> 64 crops.
CHUNK = 32
FPS_POLICY = ('fps from the video container (cv2.CAP_PROP_FPS); when it holds none, the '
              "job's fps, else fps_fallback; velocities and accelerations are multiplied by it")


class VideoJob(NamedTuple):
  """One video to prepare (the pipeline's input record).

  Attributes:
    video_id: unique id, e.g. 'train/001/M_00001'.
    rgb_path: the RGB video file; '' for keypoints without a video
      (pose-only records: step 2 takes every keypoint file as a frame).
    pose_dir: folder of its per-frame OpenPose JSON.
    label: 0-based class.
    subject: subject id, -1 if unknown.
    split: 'train', 'validation' or 'test'.
    fps: frame rate to use when the container holds none (None: the config's).
    ground_truth: the synthetic world's ground-truth .npz (depth_source
      'ground_truth'), or None.
    mirror: flip the frames left-right before the hand crops (a mirrored
      copy, e.g. Praxis's; its keypoints are mirrored already).
  """
  video_id: str
  rgb_path: str
  pose_dir: str
  label: int
  subject: int
  split: str
  fps: float | None = None
  ground_truth: str | None = None
  mirror: bool = False


class SkippedVideo(Exception):
  """A video the pipeline cannot prepare: ``reason`` (a short key) and a message naming it."""

  def __init__(self, reason: str, message: str):
    super().__init__(message)
    self.reason = reason


@dataclasses.dataclass(frozen=True)
class PrepareConfig:
  """Settings of a preparation run (all of them go into the fingerprint and the manifest).

  Attributes:
    length: fixed sequence length (ch. 4.4.2: 40).
    filter_window: skeleton filter window K (odd; 1 = none).
    fps_fallback: frame rate when neither the container nor the job gives one.
    focal_px: camera focal length in pixels (hand box sides).
    depth_source: 'estimators', 'ground_truth' or 'reference' (module docstring).
    reference_depth_m: the scale normalization's reference depth.
    body_threshold, hand_threshold: confidence thresholds (``pose.confidence``).
    emb_dtype: stored embedding dtype ('float16' or 'float32').
    mirror_left: flip the left crop horizontally before the CNN.
    max_frame_mismatch: how many frames keypoints and video may disagree by
      (module docstring, step 2).
    scale_normalization: step 5's scale normalization (False: the pose
      vectors of the image coordinates as they are; an ablation).
    min_detected_frames: a video with fewer frames in which the person's
      upper body is detected is skipped ('no_person' when none, else
      'few_detections'; ours: the thesis kept every video).
  """
  length: int = sequences.SEQUENCE_LENGTH
  filter_window: int = 7
  fps_fallback: float = ISOGD_FPS
  focal_px: float = ISOGD_FOCAL_PX
  depth_source: str = 'estimators'
  reference_depth_m: float = 3.0
  body_threshold: float = 0.05
  hand_threshold: float = 0.2
  emb_dtype: str = records_lib.EMB_DTYPE
  mirror_left: bool = False
  max_frame_mismatch: int = 2
  scale_normalization: bool = True
  min_detected_frames: int = 1

  def __post_init__(self):
    if self.depth_source not in DEPTH_SOURCES:
      raise ValueError(f'depth_source must be one of {DEPTH_SOURCES}, got {self.depth_source!r}')
    if self.emb_dtype not in ('float16', 'float32'):
      raise ValueError(f"emb_dtype must be 'float16' or 'float32', got {self.emb_dtype!r}")
    if self.length < 1 or self.filter_window < 1 or self.filter_window % 2 == 0:
      raise ValueError(f'need length >= 1 and an odd filter_window >= 1, got {self.length}, '
                       f'{self.filter_window}')
    if self.min_detected_frames < 1:
      raise ValueError(f'min_detected_frames must be >= 1, got {self.min_detected_frames}')
    if self.max_frame_mismatch < 0:
      raise ValueError(f'max_frame_mismatch must be >= 0, got {self.max_frame_mismatch}')
    if not (self.fps_fallback > 0 and self.focal_px > 0 and self.reference_depth_m > 0):
      raise ValueError('fps_fallback, focal_px and reference_depth_m must be > 0')


# ------------------------------------------------------------------ models --


@dataclasses.dataclass(frozen=True)
class HandEmbedder:
  """Frames + hand boxes -> rotated crops -> the frozen static CNN's embeddings.

  Attributes:
    input_size: crop side S (the classifier's input size).
    embedding_dim: E (1024 for the shared head).
    variables: the CNN's variables.
    jitted: ``(variables, rgb uint8 [N, H, W, 3], center [N, 2, 2], side
      [N, 2], angle [N, 2]) -> (embedding float32 [N, 2, E], label int32
      [N, 2])``; axis 1 is (left, right).
    source: where the weights came from (the run folder), for the manifest.
  """
  input_size: int
  embedding_dim: int
  variables: Any
  jitted: Callable
  source: str

  def __call__(self, rgb, center, side, angle) -> tuple[np.ndarray, np.ndarray]:
    """Embeddings of N frames through bucket-padded chunks (numpy in and out)."""
    from gesture_jax import batching
    fn = functools.partial(self.jitted, self.variables)
    return batching.map_padded(fn, rgb, center, side, angle, chunk=CHUNK)


def crop_and_embed(model, input_size: int, mirror_left: bool, variables, rgb, center, side, angle):
  """Pure form of ``HandEmbedder.jitted`` (rotated crops, [0, 255] -> [-1, 1], CNN)."""
  from gesture_jax.inference import crops
  from gesture_jax.models import preprocessing
  patches = crops.rotated_crops(rgb, center, side, angle, input_size)  # [N, 2, S, S, 3]
  if mirror_left:
    patches = patches.at[:, 0].set(patches[:, 0, :, ::-1])
  flat = patches.reshape((-1,) + patches.shape[2:])
  logits, aux = model.apply(variables, preprocessing.classifier_inputs(flat, input_size),
                            train=False)
  n = rgb.shape[0]
  embedding = aux['embedding'].astype(jnp.float32).reshape(n, 2, -1)
  return embedding, jnp.argmax(logits, axis=-1).astype(jnp.int32).reshape(n, 2)


def embedder_from_model(model, variables, input_size: int, *, mirror_left: bool = False,
                        source: str = 'in-memory model') -> HandEmbedder:
  """A ``HandEmbedder`` of a flax classifier with the shared head (``SmallCNN``, ``InceptionV3``)."""
  probe = jnp.zeros((1, input_size, input_size, 3), jnp.float32)
  _, aux = jax.eval_shape(functools.partial(model.apply, train=False), variables, probe)
  if 'embedding' not in aux:
    raise ValueError(f'{source}: the model returns no "embedding" (not the shared head)')
  fn = functools.partial(crop_and_embed, model, int(input_size), bool(mirror_left))
  return HandEmbedder(input_size=int(input_size), embedding_dim=int(aux['embedding'].shape[-1]),
                      variables=jax.device_put(variables), jitted=jax.jit(fn), source=source)


def load_embedder(static_run: str, which: str = 'best', *,
                  mirror_left: bool = False) -> HandEmbedder:
  """The ``HandEmbedder`` of a static-gesture run folder (as ``inference.load_static_classifier``).

  Raises:
    FileNotFoundError: no such run / checkpoint.
    ValueError: not a static run, or its checkpoint does not fit its model record.
  """
  from gesture_jax.inference import runs
  from gesture_jax.models import classifier
  variables, meta = runs.read_run(static_run, which)
  lacking = [k for k in ('class_names', 'input_size', 'model') if k not in meta]
  if lacking:
    raise ValueError(f'{static_run}: checkpoint metadata lacks {", ".join(lacking)}; '
                     'not a static-gesture run')
  size = int(meta['input_size'])
  try:
    model = classifier.build_classifier(meta['model'], len(meta['class_names']))
  except (KeyError, TypeError, ValueError) as e:
    raise ValueError(f'{static_run}: bad model record in the checkpoint metadata ({e})') from None
  expected = jax.eval_shape(model.init, jax.random.PRNGKey(0),
                            jnp.zeros((1, size, size, 3), jnp.float32))
  variables = runs.fit_to_model(static_run, variables, expected)
  return embedder_from_model(model, variables, size, mirror_left=mirror_left,
                             source=os.path.abspath(static_run))


class Models(NamedTuple):
  """What a worker loads once: the embedder (None: pose only) and the depth estimators."""
  embedder: HandEmbedder | None = None
  estimators: Any = None  # inference.depth.DepthEstimators


def load_models(config: PrepareConfig, static_run: str | None, depth_run: str | None) -> Models:
  """Loads the runs a preparation needs (checked against ``config.depth_source``)."""
  if config.depth_source == 'estimators' and depth_run is None:
    raise ValueError("depth_source 'estimators' needs a depth run (--depth-run); without one "
                     "use 'ground_truth' (synthetic data) or 'reference'")
  estimators = None
  if config.depth_source == 'estimators':
    from gesture_jax.inference import depth as depth_lib
    estimators = depth_lib.load_depth_estimators(depth_run)
  embedder = None
  if static_run is not None:
    embedder = load_embedder(static_run, mirror_left=config.mirror_left)
  return Models(embedder, estimators)


# -------------------------------------------------------------------- jobs --


def read_jobs(manual_dir: str, pose_root: str | None = None, *, protocol: str = 'official',
              seed: int = isogd_layout.THESIS_SEED, exclude: Sequence[str] = (),
              num_classes: int | None = None, with_ground_truth: bool = False,
              fps: float | None = None) -> tuple[dict[str, list[VideoJob]], list[dict]]:
  """Jobs from an IsoGD-style data set (``isogd_layout.read_samples``: either layout and protocol).

  Args:
    manual_dir: the data set root (``isogd_layout.find_layout``).
    pose_root: root of the OpenPose JSON, ``<pose_root>/<video id>/`` (the
      video id is the list file's M_ path without extension,
      'train/001/M_00001'); None: ``<manual_dir>/openpose`` (the synthetic
      world's ``isogd.openpose_dir``).
    protocol: 'official' or 'thesis' (``isogd_layout.read_samples``; the thesis
      re-shuffle logs that it leaks subjects).
    seed: the thesis protocol's shuffle (the author's: 7).
    exclude: thesis protocol: videos left out before the shuffle.
    num_classes: labels must lie in 1..num_classes (``isogd_layout.read_samples``).
    with_ground_truth: point the jobs at the synthetic ground truth (depth).
    fps: the jobs' fps for containers without one.

  Returns:
    ({split: [VideoJob]}, skipped lines and missing / unreadable videos as
    [{'list_file', 'line', 'text', 'reason'}]).
  """
  samples = isogd_layout.read_samples(manual_dir, protocol, seed=seed, exclude=exclude,
                                      num_classes=num_classes, read_subjects=with_ground_truth)
  report = samples.report
  bad = [{'list_file': p.path, 'line': p.line_number or None, 'text': p.text, 'reason': p.reason}
         for p in report.skipped_lines + report.missing_videos + report.unreadable_videos]
  jobs = {}
  for split, split_samples in samples.splits.items():
    out = []
    for sample in split_samples:
      rgb, _ = sample.paths(manual_dir)
      gt = isogd.ground_truth_path(manual_dir, sample.video_id) if with_ground_truth else None
      pose_dir = (isogd.openpose_dir(manual_dir, sample.video_id)
                  if pose_root is None else os.path.join(pose_root, *sample.video_id.split('/')))
      out.append(
          VideoJob(video_id=sample.video_id, rgb_path=rgb, pose_dir=pose_dir, label=sample.label,
                   subject=sample.subject, split=split, fps=fps, ground_truth=gt))
    jobs[split] = out
  return jobs, bad


# --------------------------------------------------------------- per video --


def open_video(path: str, decode: bool) -> tuple[np.ndarray | None, int, float]:
  """(RGB frames uint8 [T, H, W, 3] or None, frame count, container fps (0: none)).

  Raises:
    SkippedVideo: missing, empty or undecodable file.
  """
  import cv2
  if not os.path.isfile(path):
    raise SkippedVideo('missing_video', f'{path}: no such video file')
  if os.path.getsize(path) == 0:
    raise SkippedVideo('bad_video', f'{path}: empty video file (0 bytes)')
  capture = cv2.VideoCapture(path)
  try:
    if not capture.isOpened():
      raise SkippedVideo('bad_video', f'{path}: OpenCV cannot open it (not a video, or damaged)')
    fps = float(capture.get(cv2.CAP_PROP_FPS))
    fps = fps if np.isfinite(fps) and 0 < fps < 1000 else 0.0
    frames = []
    ok, frame = capture.read()
    if not ok or frame is None:
      raise SkippedVideo('bad_video', f'{path}: no decodable frame (damaged or truncated)')
    if not decode:
      count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
      if count > 0:
        return None, count, fps
    while ok:
      frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB) if decode else None)
      ok, frame = capture.read()
    if not decode:
      return None, len(frames), fps
    return np.stack(frames), len(frames), fps
  finally:
    capture.release()


def video_depths(job: VideoJob, config: PrepareConfig, models: Models, pose: np.ndarray,
                 frame_index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(neck [T], left wrist [T], right wrist [T]) depths in metres by ``config.depth_source``."""
  t = len(pose)
  if config.depth_source == 'estimators':
    return tuple(np.asarray(d, np.float32) for d in models.estimators(pose))
  if config.depth_source == 'reference':
    d = np.full(t, config.reference_depth_m, np.float32)
    return d, d, d
  if job.ground_truth is None:
    raise SkippedVideo(
        'no_ground_truth', f"{job.video_id}: depth_source 'ground_truth' but "
        'the job names no ground-truth file')
  try:
    gt = isogd.read_ground_truth(job.ground_truth, keys=('neck_depth', 'wrist_depth'))
  except (OSError, ValueError) as e:
    raise SkippedVideo('bad_ground_truth', str(e)) from None
  if len(frame_index) and frame_index.max() >= len(gt['neck_depth']):
    raise SkippedVideo(
        'frame_count_mismatch', f'{job.ground_truth}: {len(gt["neck_depth"])} '
        f'frames, keypoints go to frame {frame_index.max()}')
  wrist = gt['wrist_depth'][frame_index].astype(np.float32)
  return gt['neck_depth'][frame_index].astype(np.float32), wrist[:, 0], wrist[:, 1]


@functools.partial(jax.jit, static_argnums=2)
def filter_padded(x, length, window: int):
  """``filtering.filter_padded`` of one video [T_pad, J, C]; missing joints come out all-zero.

  Rows < length equal ``filter_sequence(x[:length])`` while one program
  serves every length of a bucket.
  """
  from gesture_jax.pose import filtering, skeleton
  if window == 1:
    return skeleton.clean_keypoints(x)
  return skeleton.clean_keypoints(filtering.filter_padded(x, length, window))


@jax.jit
def pose_and_boxes(joints, length, neck, depth_left, depth_right, fps, focal_px, reference_depth):
  """Scale normalization, ``dynamic_129`` and both hand boxes of a padded video.

  Args:
    joints: [T_pad, 25 + 21 + 21, 3] filtered body, left and right hand.
    length: the true T (rows >= T are padding).
    neck, depth_left, depth_right: [T_pad] metres (NaN: unknown).
    fps, focal_px, reference_depth: scalars.

  Returns:
    (x [T_pad, 129], (center [T_pad, 2, 2], side [T_pad, 2], angle
    [T_pad, 2], valid [T_pad, 2])); rows < T equal the unpadded results (the
    last frame is repeated past T, as ``dynamic_129`` clamps its indices).
  """
  from gesture_jax.pose import features, focus
  pose, left, right = joints[:, :25], joints[:, 25:46], joints[:, 46:]
  last = jnp.minimum(jnp.arange(joints.shape[0]), length - 1)
  pose_n = focus.normalize_scale(pose, neck, reference_depth)[last]
  x = features.dynamic_129(pose_n, fps)
  box_l, box_r = focus.hand_boxes(pose, left, right, depth_left, depth_right, focal_px)
  stack = lambda a, b: jnp.stack([a, b], axis=1)
  return x, (stack(box_l.center, box_r.center), stack(box_l.side, box_r.side),
             stack(box_l.angle, box_r.angle), stack(box_l.valid, box_r.valid))


class PosePart(NamedTuple):
  """A video after steps 1-6 but the CNN: what the embedding step needs besides the pixels.

  Attributes:
    record: the record's pose fields (``pose``, ``mask``, ``label``,
      ``subject``, ``video_id``, ``length``).
    notes: notes for the report.
    count: the video's frame count (checked again when it is decoded).
    frames: int64 [n] video frame numbers of the frames the record keeps.
    window: (first, n): the kept frames among the video's T keypoint frames.
    boxes: (center [n, 2, 2], side [n, 2], angle [n, 2], valid [n, 2]) of
      the kept frames.
  """
  record: dict
  notes: list
  count: int
  frames: np.ndarray
  window: tuple
  boxes: tuple


def match_video_frames(job: VideoJob, config: PrepareConfig, seq, index: np.ndarray, count: int,
                       notes: list) -> tuple[Any, np.ndarray]:
  """Step 2's frame check: (the sequence and frame numbers inside the video's ``count`` frames).

  Raises:
    SkippedVideo: more than ``config.max_frame_mismatch`` frames disagree.
  """
  inside = (index >= 0) & (index < count)
  extra, unmatched = int(np.sum(~inside)), count - int(np.sum(inside))
  if max(extra, unmatched) > config.max_frame_mismatch or not np.any(inside):
    raise SkippedVideo(
        'frame_count_mismatch', f'{job.pose_dir}: {len(index)} keypoint frames '
        f'(numbers {index.min()}..{index.max()}) but {job.rgb_path} has {count} '
        f'(allowed difference: {config.max_frame_mismatch})')
  if extra or unmatched:
    notes.append(f'{job.pose_dir}: {len(index)} keypoint frames for {count} video frames; '
                 f'{extra} past the video dropped')
    if extra:
      seq = seq._replace(pose=seq.pose[inside], hand_left=seq.hand_left[inside],
                         hand_right=seq.hand_right[inside])
      index = index[inside]
  return seq, index


def check_detected(job: VideoJob, pose: np.ndarray, minimum: int) -> None:
  """Raises SkippedVideo when fewer than `minimum` frames of `pose` [T, 25, 3] show the person.

  A frame shows the person when any of the upper body's 8 joints (nose to
  left wrist) has a confidence above 0: OpenPose's ``{"people": []}`` and an
  all-zero person are not detections.
  """
  detected = int(np.sum(np.any(pose[:, :8, 2] > 0, axis=-1)))
  if detected == 0:
    raise SkippedVideo('no_person', f'{job.pose_dir}: no person detected in any of its '
                       f'{len(pose)} frames')
  if detected < minimum:
    raise SkippedVideo(
        'few_detections', f'{job.pose_dir}: the person is detected in '
        f'{detected} of {len(pose)} frames, fewer than min_detected_frames '
        f'{minimum}')


def pose_part(job: VideoJob, config: PrepareConfig, models: Models,
              decode: bool = False) -> tuple[PosePart, np.ndarray | None]:
  """Steps 1-6 of one video but the CNN: (its `PosePart`, RGB frames if `decode`, else None).

  Raises:
    SkippedVideo: the video cannot be prepared (the reason and the file are in it).
  """
  from gesture_jax.pose import confidence, openpose
  notes = []
  thresholds = confidence.Thresholds(config.body_threshold, config.hand_threshold)
  try:
    seq = openpose.read_sequence(job.pose_dir, strict=False, thresholds=thresholds)
  except (OSError, ValueError) as e:
    raise SkippedVideo('keypoints', str(e)) from None
  if seq.bad_files:
    notes.append(f'{len(seq.bad_files)} unreadable keypoint files read as undetected, e.g. '
                 f'{seq.bad_files[0]}')
  index = np.asarray(seq.frame_index, np.int64)
  if len(index) == 0:
    raise SkippedVideo('keypoints', f'{job.pose_dir}: no keypoint frames')
  if job.rgb_path:
    rgb, count, fps = open_video(job.rgb_path, decode=decode)
    seq, index = match_video_frames(job, config, seq, index, count, notes)
  else:  # Keypoints only (pose-only records): each keypoint file is a frame.
    rgb, count, fps = None, len(index), float(job.fps or config.fps_fallback)
  if fps <= 0:
    fps = float(job.fps or config.fps_fallback)
    notes.append(f'{job.rgb_path}: no frame rate in the container, used {fps} fps')
  check_detected(job, seq.pose, config.min_detected_frames)
  from gesture_jax import batching
  t = len(index)
  padded = batching.bucket_size(t, minimum=16)  # a few compiled programs for all lengths
  joints = np.concatenate([seq.pose, seq.hand_left, seq.hand_right], axis=1)
  joints = np.asarray(filter_padded(batching.pad_to(joints, padded), t, config.filter_window))
  pose = joints[:t, :25]
  neck, depth_left, depth_right = video_depths(job, config, models, pose, index)
  depths = [batching.pad_to(d, padded, np.nan) for d in (neck, depth_left, depth_right)]
  scale_depth = depths[0] if config.scale_normalization else np.full_like(
      depths[0], config.reference_depth_m)  # neck depth = reference: the identity
  x, boxes = pose_and_boxes(joints, t, scale_depth, *depths[1:], fps, config.focal_px,
                            config.reference_depth_m)
  x = np.asarray(x)[:t]
  if not np.all(np.isfinite(x)):
    raise SkippedVideo('nonfinite_features', f'{job.video_id}: NaN/inf in the pose features')
  # Only the frames that the fixed-length record keeps go through the CNN
  # (a 60-frame video trimmed to 40: a third less of the costliest step).
  src, _, n = sequences.symmetric_window(t, config.length)
  kept = slice(src, src + n)
  pose40, mask = sequences.pad_or_trim(x, config.length)
  record = {
      'pose': pose40, 'mask': mask, 'label': int(job.label), 'subject': int(job.subject),
      'video_id': job.video_id, 'length': int(t)
  }
  part = PosePart(record, notes, int(count), index[kept], (int(src), int(n)),
                  tuple(np.asarray(b)[:t][kept] for b in boxes))
  return part, rgb


def embed_part(part: PosePart, job: VideoJob, config: PrepareConfig, models: Models,
               rgb: np.ndarray | None = None) -> dict:
  """Step 6's CNN and step 7 for a `PosePart`: the full record (``rgb``: decoded frames, or None).

  Raises:
    SkippedVideo: the video cannot be decoded, or has another frame count than
      when its keypoints were matched.
  """
  t = part.record['length']
  emb_dim = 0 if models.embedder is None else models.embedder.embedding_dim
  emb = np.zeros((t, 2, emb_dim), np.float32)
  hand_label = np.full((t, 2), -1, np.int16)
  if models.embedder is not None:
    if not job.rgb_path:
      raise SkippedVideo(
          'no_video', f'{job.video_id}: keypoints only (no video), but the hand embeddings '
          'need its frames; prepare without a static run for pose-only records')
    if rgb is None:
      rgb, count, _ = open_video(job.rgb_path, decode=True)
      if count != part.count:
        raise SkippedVideo(
            'frame_count_mismatch', f'{job.rgb_path}: {count} frames decoded, {part.count} '
            'when its keypoints were matched (the file changed?)')
    src, n = part.window
    kept = slice(src, src + n)
    center, side, angle, valid = part.boxes
    frames = rgb[part.frames]
    if job.mirror:
      frames = frames[:, :, ::-1]
    out, labels = models.embedder(frames, center, np.where(valid, side, 0.0), angle)
    emb[kept] = np.where(valid[..., None], out, 0.0)
    hand_label[kept] = np.where(valid, labels, -1)
  emb40, _ = sequences.pad_or_trim(emb, config.length)
  label40, _ = sequences.pad_or_trim(hand_label + 1, config.length)  # padding -> -1 below
  r = part.record
  return {
      'pose': r['pose'], 'emb_left': emb40[:, 0], 'emb_right': emb40[:, 1],
      'hand_label': (label40 - 1).astype(np.int16), 'mask': r['mask'], 'label': r['label'],
      'subject': r['subject'], 'video_id': r['video_id'], 'length': r['length']
  }


def prepare_video(job: VideoJob, config: PrepareConfig, models: Models) -> tuple[dict, list[str]]:
  """One video -> one record (``dynamic_records``' fields) and notes for the report.

  Raises:
    SkippedVideo: the video cannot be prepared (the reason and the file are in it).
  """
  part, rgb = pose_part(job, config, models, decode=models.embedder is not None)
  return embed_part(part, job, config, models, rgb), part.notes


# ------------------------------------------------------------------ shards --


class ShardTask(NamedTuple):
  """One shard to write: its split, index, count, jobs and the settings fingerprints.

  ``pose_fingerprint`` leaves the CNN out: a pose cache written before the
  static run existed (`prepare_poses`) serves the full preparation.
  """
  split: str
  index: int
  num_shards: int
  jobs: tuple[VideoJob, ...]
  fingerprint: str
  pose_fingerprint: str = ''


def plan_shards(jobs: Mapping[str, Sequence[VideoJob]], num_shards: int, fingerprint: str,
                pose_fingerprint: str = '') -> list[ShardTask]:
  """Contiguous shards per split: min(num_shards, videos) of them, in list order."""
  if num_shards < 1:
    raise ValueError(f'num_shards must be >= 1, got {num_shards}')
  tasks = []
  for split in SPLITS:
    items = list(jobs.get(split, ()))
    if not items:
      continue
    n = min(num_shards, len(items))
    bounds = np.linspace(0, len(items), n + 1).round().astype(int)
    for k in range(n):
      part = tuple(items[bounds[k]:bounds[k + 1]])
      listed = json.dumps([list(j) for j in part])
      digest = lambda f: hashlib.sha256((f + listed).encode()).hexdigest()[:16]  # noqa: E731
      tasks.append(ShardTask(split, k, n, part, digest(fingerprint), digest(pose_fingerprint)))
  return tasks


POSE_CACHE = 'pose_cache'  # `prepare_poses`' folder inside the prepared folder.
_BOX_KEYS = ('center', 'side', 'angle', 'valid')


def _pose_cache_path(out_dir: str, task: ShardTask) -> str:
  return os.path.join(out_dir, POSE_CACHE,
                      records_lib.shard_name(task.split, task.index, task.num_shards) + '.msgpack')


def write_pose_cache(task: ShardTask, out_dir: str, config: PrepareConfig, models: Models,
                     on_video: Callable[[], None] | None = None) -> None:
  """Steps 1-6 but the CNN for one shard's videos, saved (atomically) for `run_shard`."""
  from flax import serialization
  parts = {}
  for job in task.jobs:
    try:
      part, _ = pose_part(job, config, models)
      parts[job.video_id] = {
          'record': part.record, 'notes': list(part.notes), 'count': part.count,
          'frames': part.frames, 'window': list(part.window),
          'boxes': dict(zip(_BOX_KEYS, part.boxes))
      }
    except SkippedVideo as e:
      parts[job.video_id] = {'skipped': [e.reason, str(e)]}
    if on_video is not None:
      on_video()
  path = _pose_cache_path(out_dir, task)
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with files.atomic_write(path, 'wb') as f:
    f.write(serialization.msgpack_serialize({'fingerprint': task.pose_fingerprint, 'parts': parts}))


def read_pose_cache(out_dir: str, task: ShardTask) -> dict | None:
  """{video_id: PosePart or SkippedVideo} of a shard's pose cache; None: none that fits."""
  from flax import serialization
  path = _pose_cache_path(out_dir, task)
  if not task.pose_fingerprint or not os.path.isfile(path):
    return None
  try:
    with open(path, 'rb') as f:
      doc = serialization.msgpack_restore(f.read())
    if doc.get('fingerprint') != task.pose_fingerprint:
      return None
    out = {}
    for video_id, d in doc['parts'].items():
      if 'skipped' in d:
        out[video_id] = SkippedVideo(*d['skipped'])
      else:
        boxes = tuple(np.asarray(d['boxes'][k]) for k in _BOX_KEYS)
        out[video_id] = PosePart(dict(d['record']), list(d['notes']), int(d['count']),
                                 np.asarray(d['frames'], np.int64), tuple(d['window']), boxes)
    return out
  except Exception as e:  # A damaged cache only costs its recomputation.
    log.warning('%s: unreadable pose cache (%s); preparing the shard from the videos', path, e)
    return None


def run_shard(task: ShardTask, out_dir: str, config: PrepareConfig, models: Models,
              on_video: Callable[[], None] | None = None) -> dict:
  """Prepares and writes one shard (atomically), then its done marker; returns the marker.

  Videos in the shard's pose cache (`prepare_poses`, same settings) only go
  through the CNN.
  """
  recs, bad, notes = [], [], []
  cached = read_pose_cache(out_dir, task) or {}
  for job in task.jobs:
    try:
      part = cached.get(job.video_id)
      if isinstance(part, SkippedVideo):
        raise part
      if part is None:
        record, video_notes = prepare_video(job, config, models)
      else:
        record, video_notes = embed_part(part, job, config, models), part.notes
      recs.append(record)
      notes += [f'{job.video_id}: {n}' for n in video_notes]
    except SkippedVideo as e:
      bad.append({
          'video_id': job.video_id, 'path': job.rgb_path, 'split': job.split, 'reason': e.reason,
          'message': str(e)
      })
    if on_video is not None:
      on_video()
  path = records_lib.shard_path(out_dir, task.split, task.index, task.num_shards)
  records_lib.write_shard(path, recs, config.emb_dtype)
  info = {
      **records_lib.shard_checksum(path, len(recs)), 'fingerprint': task.fingerprint,
      'pose_fingerprint': task.pose_fingerprint, 'split': task.split, 'index': task.index,
      'num_shards': task.num_shards, 'num_records': len(recs), 'label_counts': {
          str(k): v for k, v in sequences.label_counts(r['label'] for r in recs).items()
      }, 'bad_videos': bad, 'notes': notes
  }
  records_lib.write_done(path, info)
  return info


# Per-process models of a worker (spawned processes load the runs once).
_WORKER_STATE: dict = {}


def _worker_init(config: PrepareConfig, static_run, depth_run, out_dir) -> None:
  _WORKER_STATE.update(config=config, out_dir=out_dir,
                       models=load_models(config, static_run, depth_run))


def _worker_run(work: Callable, task: ShardTask) -> ShardTask:
  s = _WORKER_STATE
  work(task, s['out_dir'], s['config'], s['models'])
  return task


def _start(config: PrepareConfig, out_dir: str, workers: int, models: Models | None,
           static_run: str | None, depth_run: str | None) -> tuple[str, Models | None]:
  """Checks the worker settings; (the checked out_dir, the models: loaded here if workers = 1)."""
  if workers < 1:
    raise ValueError(f'workers must be >= 1, got {workers}')
  if models is not None and workers > 1:
    raise ValueError('in-memory models need workers=1; pass static_run / depth_run instead')
  out_dir = files.check_writable_dir(out_dir, '--out')
  if models is None and workers == 1:
    models = load_models(config, static_run, depth_run)
  return out_dir, models


def _run_tasks(work: Callable, todo: Sequence[ShardTask], out_dir: str, config: PrepareConfig,
               models: Models | None, workers: int, runs: tuple, desc: str, progress: bool) -> None:
  """``work(task, out_dir, config, models, on_video)`` for each task: here, or in spawned
  worker processes that load ``runs`` = (static_run, depth_run) once; a tqdm bar."""
  import tqdm
  with tqdm.tqdm(total=sum(len(t.jobs) for t in todo), disable=not progress, unit='video',
                 desc=desc, smoothing=0.1) as bar:
    if workers == 1:
      for task in todo:
        work(task, out_dir, config, models, on_video=lambda: bar.update(1))
    elif todo:
      context = multiprocessing.get_context('spawn')
      with context.Pool(min(workers, len(todo)), initializer=_worker_init,
                        initargs=(config, *runs, out_dir)) as pool:
        for task in pool.imap_unordered(functools.partial(_worker_run, work), todo):
          bar.update(len(task.jobs))


# ------------------------------------------------------------- the driver --


def _existing_outputs(out_dir: str) -> list[str]:
  names = []
  for name in os.listdir(out_dir):
    base = name.split('.tmp')[0]
    if (records_lib.SHARD_RE.match(base.removesuffix(records_lib.DONE_SUFFIX)) or
        base in (records_lib.MANIFEST, records_lib.STATS, records_lib.REPORT)):
      names.append(name)
  return names


def _check_resumable(out_dir: str, tasks: Sequence[ShardTask], overwrite: bool) -> None:
  """Refuses (unless overwrite) a folder made with other settings; removes it with overwrite."""
  existing = _existing_outputs(out_dir)
  if overwrite:
    for name in existing:
      os.unlink(os.path.join(out_dir, name))
    return
  planned = {records_lib.shard_name(t.split, t.index, t.num_shards): t for t in tasks}
  for name in existing:
    if name.endswith(records_lib.DONE_SUFFIX):
      shard = name.removesuffix(records_lib.DONE_SUFFIX)
      info = records_lib.read_done(os.path.join(out_dir, shard)) or {}
      task = planned.get(shard)
      if task is None or info.get('fingerprint', task.fingerprint) != task.fingerprint:
        raise FileExistsError(f'{out_dir}: holds {shard} prepared with other settings, inputs '
                              'or shard counts; pass --overwrite to replace it')


def _finished(out_dir: str, task: ShardTask) -> bool:
  """Whether the task's shard is done with these settings and intact (else it is redone)."""
  path = records_lib.shard_path(out_dir, task.split, task.index, task.num_shards)
  info = records_lib.read_done(path) or {}
  if info.get('fingerprint') != task.fingerprint:
    return False
  problem = records_lib.shard_problem(path, info)
  if problem:
    log.warning('%s: damaged (%s) although marked done; preparing it again', path, problem)
  return not problem


def _checksum(out_dir: str, name: str, info: Mapping) -> dict:
  """The manifest's record of a shard: from its done marker (or computed, for older markers)."""
  if 'sha256' in info:
    return {k: info[k] for k in ('num_records', 'bytes', 'sha256')}
  return records_lib.shard_checksum(os.path.join(out_dir, name), info['num_records'])


def _fingerprint(config: PrepareConfig, embedder: str | None, depth: str | None) -> str:
  doc = json.dumps(
      {
          'config': dataclasses.asdict(config), 'static': embedder, 'depth': depth,
          'format': records_lib.FORMAT_VERSION
      }, sort_keys=True)
  return hashlib.sha256(doc.encode()).hexdigest()[:16]


def compute_stats(out_dir: str, emb_dim: int, split: str = 'train') -> dict:
  """Training-split statistics over valid steps, streamed from the shards."""
  accs = {'pose': sequences.StatsAccumulator(records_lib.POSE_DIM)}
  if emb_dim:
    accs.update(emb_left=sequences.StatsAccumulator(emb_dim),
                emb_right=sequences.StatsAccumulator(emb_dim))
  for record in records_lib.iterate_records(out_dir, split):
    for key, acc in accs.items():
      acc.add(record[key], record['mask'])
  return {k: a.result() for k, a in accs.items()}


def prepare(jobs: Mapping[str, Sequence[VideoJob]], out_dir: str, config: PrepareConfig, *,
            static_run: str | None = None, depth_run: str | None = None,
            models: Models | None = None, bad_lines: Sequence[Mapping] = (), workers: int = 1,
            num_shards: int = 16, overwrite: bool = False, progress: bool = True,
            dataset: str = 'isogd', class_names: Sequence[str] | None = None,
            protocol: str = '') -> dict:
  """Prepares every job into ``out_dir`` (resumable; module docstring).

  Args:
    jobs: {split: [VideoJob]}.
    out_dir: the prepared folder (created).
    config: the settings.
    static_run: static-gesture run folder; None (and no ``models``): pose only.
    depth_run: ``train-depth`` run folder (depth_source 'estimators').
    models: already loaded models instead of the run folders (workers = 1
      only: tests, notebooks); ``static_run`` / ``depth_run`` then only name
      them in the manifest.
    bad_lines: malformed list lines found while building the jobs (reported).
    workers: processes; 1 runs in this process.
    num_shards: shards per split (at most one per video).
    overwrite: replace a folder prepared with other settings.
    progress: tqdm progress bar with ETA.
    dataset: the data set name for the manifest.
    class_names: the label names in label order, for the manifest's
      ``class_names`` (the training task's label names); None: unnamed.
    protocol: how the splits were made ('official', 'thesis', 'subject'),
      for the manifest (a config's ``data.protocol`` is checked against it).

  Returns:
    Summary dict: out_dir, splits ({split: num_records, num_shards}),
    shards_written, shards_skipped, report (counts), seconds.

  Raises:
    FileExistsError: ``out_dir`` holds shards made with other settings and
      ``overwrite`` is False.
    ValueError: bad settings (missing runs, in-memory models with workers > 1).
  """
  out_dir, models = _start(config, out_dir, workers, models, static_run, depth_run)
  if models is not None:
    if config.depth_source == 'estimators' and models.estimators is None:
      raise ValueError("depth_source 'estimators' needs depth estimators")
    emb_source = None if models.embedder is None else (static_run or models.embedder.source)
    emb_dim = 0 if models.embedder is None else models.embedder.embedding_dim
  else:
    emb_source = None if static_run is None else os.path.abspath(static_run)
    emb_dim = -1  # known from the first record
  depth_source = os.path.abspath(depth_run) if depth_run else config.depth_source
  fingerprint = _fingerprint(config, emb_source, depth_source)
  tasks = plan_shards(jobs, num_shards, fingerprint, _fingerprint(config, None, depth_source))
  _check_resumable(out_dir, tasks, overwrite)
  todo = [t for t in tasks if not _finished(out_dir, t)]
  start = time.perf_counter()
  _run_tasks(run_shard, todo, out_dir, config, models, workers, (static_run, depth_run), 'prepare',
             progress)
  infos = {
      (t.split, t.index):
          records_lib.read_done(records_lib.shard_path(out_dir, t.split, t.index, t.num_shards))
      for t in tasks
  }
  if any(v is None for v in infos.values()):
    raise RuntimeError(f'{out_dir}: some shards did not finish')
  if emb_dim < 0:
    first = next((r for t in tasks for r in records_lib.read_shard(
        records_lib.shard_path(out_dir, t.split, t.index, t.num_shards))), None)
    emb_dim = 0 if first is None else int(np.shape(first['emb_left'])[-1])
  split_info, label_counts, bad_videos, notes = {}, {}, [], []
  for split in SPLITS:
    mine = [infos[(t.split, t.index)] for t in tasks if t.split == split]
    if not mine:
      continue
    counts = collections.Counter()
    for info in mine:
      counts.update({int(k): v for k, v in info['label_counts'].items()})
      bad_videos += info['bad_videos']
      notes += info['notes']
    names = [records_lib.shard_name(split, i['index'], i['num_shards']) for i in mine]
    split_info[split] = {
        'num_records': sum(i['num_records'] for i in mine), 'num_shards': len(mine),
        'shards': names,
        'checksums': {name: _checksum(out_dir, name, info) for name, info in zip(names, mine)}
    }
    label_counts[split] = {str(k): counts[k] for k in sorted(counts)}
  stats_path = os.path.join(out_dir, records_lib.STATS)
  if todo or not os.path.isfile(stats_path):
    if split_info.get('train', {}).get('num_records'):
      sequences.save_stats(stats_path, compute_stats(out_dir, emb_dim), split='train',
                           steps='valid (mask) steps only')
    else:
      log.warning('%s: no training records; stats.json not written', out_dir)
  reasons = collections.Counter(b['reason'] for b in bad_videos)
  report = {
      'num_bad_lines': len(bad_lines), 'num_bad_videos': len(bad_videos),
      'bad_video_reasons': dict(sorted(reasons.items())), 'bad_lines': list(bad_lines),
      'bad_videos': bad_videos, 'notes': notes
  }
  files.write_json(os.path.join(out_dir, records_lib.REPORT), report)
  manifest = {
      'format_version': records_lib.FORMAT_VERSION, 'dataset': dataset, 'length': config.length,
      'embedding_dim': emb_dim, 'features': {
          'pose': {'shape': [config.length, records_lib.POSE_DIM], 'dtype': 'float32'},
          'emb_left': {'shape': [config.length, emb_dim], 'dtype': config.emb_dtype},
          'emb_right': {'shape': [config.length, emb_dim], 'dtype': config.emb_dtype},
          'hand_label': {'shape': [config.length, 2], 'dtype': 'int16'},
          'mask': {'shape': [config.length], 'dtype': 'bool'},
      }, 'serialization': 'flax.serialization.msgpack_serialize of one mapping per record',
      'splits': split_info, 'label_counts': label_counts, 'static_run': emb_source,
      'depth': depth_source, 'config': dataclasses.asdict(config), 'fps_policy': FPS_POLICY,
      'fingerprint': fingerprint, 'stats': records_lib.STATS, 'report': records_lib.REPORT
  }
  if class_names is not None:
    manifest['class_names'] = [str(c) for c in class_names]
  if protocol:
    manifest['protocol'] = protocol
  records_lib.write_manifest(out_dir, manifest)
  shutil.rmtree(os.path.join(out_dir, POSE_CACHE), ignore_errors=True)  # (Served its shards.)
  for b in bad_videos[:20]:
    log.warning('skipped %s (%s): %s', b['video_id'], b['reason'], b['message'])
  return {
      'out_dir': out_dir, 'splits': {
          k: {kk: v[kk] for kk in ('num_records', 'num_shards')} for k, v in split_info.items()
      }, 'shards_written': len(todo), 'shards_skipped': len(tasks) - len(todo),
      'report': {k: report[k] for k in ('num_bad_lines', 'num_bad_videos', 'bad_video_reasons')},
      'seconds': time.perf_counter() - start
  }


def prepare_poses(jobs: Mapping[str, Sequence[VideoJob]], out_dir: str, config: PrepareConfig, *,
                  depth_run: str | None = None, models: Models | None = None, workers: int = 1,
                  num_shards: int = 16, progress: bool = True) -> dict:
  """Steps 1-6 but the CNN, ahead of `prepare` (resumable): ``<out_dir>/pose_cache``.

  A later `prepare` with the same jobs, settings, depth run and
  ``num_shards`` then only decodes the videos and runs the CNN on the
  cached hand boxes (its records are those of a preparation without the
  cache), e.g. while the static CNN is still training (``gesture-jax
  demo``). `prepare` deletes the cache when it is done.

  Args:
    jobs, out_dir, config, depth_run, workers, num_shards, progress: as `prepare`.
    models: already loaded depth estimators (workers = 1 only).

  Returns:
    {'shards_written', 'shards_skipped', 'seconds'}.
  """
  out_dir, models = _start(config, out_dir, workers, models, None, depth_run)
  depth_source = os.path.abspath(depth_run) if depth_run else config.depth_source
  pose_fingerprint = _fingerprint(config, None, depth_source)
  tasks = plan_shards(jobs, num_shards, pose_fingerprint, pose_fingerprint)

  def finished(t):  # Cached, or its shard already prepared with these settings.
    done = records_lib.read_done(records_lib.shard_path(out_dir, t.split, t.index, t.num_shards))
    return (done or {}).get('pose_fingerprint') == t.pose_fingerprint or read_pose_cache(
        out_dir, t) is not None

  todo = [t for t in tasks if not finished(t)]
  start = time.perf_counter()
  _run_tasks(write_pose_cache, todo, out_dir, config, models, workers, (None, depth_run), 'poses',
             progress)
  return {
      'shards_written': len(todo), 'shards_skipped': len(tasks) - len(todo),
      'seconds': time.perf_counter() - start
  }
