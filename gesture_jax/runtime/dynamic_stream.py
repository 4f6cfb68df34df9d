"""Dynamic gestures from a camera stream: the preparation's features frame by frame (ch. 4.3-4.7).

The dynamic classifier (``inference.load_dynamic_classifier``) was trained
on what ``gesture-jax prepare`` computes from whole videos: filtered
keypoints (``pose.filtering``), scale-normalized 129-d pose vectors with
velocities and accelerations (``pose.features.dynamic_129``), and the static
CNN's embeddings of the two hand crops. ``DynamicStream`` computes the same
rows one camera frame at a time and classifies the last ``length`` (40) of
them every ``every`` frames:

  * the skeleton filter runs in its streaming form (``filtering.filter_step``),
    which emits frame t - (K - 1) / 2 when frame t arrives;
  * the 129-d vector of a frame needs the filtered frames two before and two
    after it (the central differences of ``dynamic_129``), so row u comes
    out when frame u + (K - 1) / 2 + 2 arrives (5 frames, 250 ms at 20 Hz,
    for K = 7). At the stream's start the first filtered frame stands in for
    the ones before it, as ``dynamic_129`` clamps at a video's start;
  * the hand boxes and the embeddings are those of row u's frame (its RGB
    and depths are kept until then).

Row u therefore equals row u of the preparation run on the whole stream as
one video (``dynamic_prepare.filter_padded`` and ``pose_and_boxes``), which
the tests check; a window of 40 rows is then classified as the preparation's
record of those 40 frames would be, unpadded. (Prepared embeddings are
stored as float16 by default; here they stay float32.)

A window's result is the classifier's top label and its probability;
``min_prob`` decides whether it counts as a detection. Pure jitted pieces do
the arithmetic; the class holds the host-side ring buffers.

Example::

    stream = DynamicStream(classifier, embedder, fps=20.0, focal_px=336.0)
    for rgb, joints, depths in camera:              # [H, W, 3], [67, 3], (neck, left, right) m
      result = stream.push(rgb, joints, depths)     # None, or every 5th frame once 40 rows exist
      if result is not None and result.detected:
        print(result.label, result.prob)
"""

from __future__ import annotations

import collections
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax.data import dynamic_prepare
from gesture_jax.pose import filtering, skeleton

JOINTS = 25 + 21 + 21  # BODY_25, left hand, right hand (the preparation's layout)
CONTEXT = 2  # dynamic_129's central differences reach two frames each way


class Result(NamedTuple):
  end: int  # the index (from 0) of the window's last row, i.e. of its last frame
  label: str
  prob: float
  detected: bool
  probs: np.ndarray  # [C]


@jax.jit
def _filter_frame(state, frame):
  """``filtering.filter_step``, then missing joints zeroed (as ``dynamic_prepare.filter_padded``)."""
  state, out = filtering.filter_step(state, frame)
  return state, skeleton.clean_keypoints(out)


@jax.jit
def _row(joints5, neck5, left5, right5, fps, focal_px, reference_depth):
  """Row 2 of ``pose_and_boxes`` over 5 filtered frames: (x [129], center [2, 2], side, angle, valid)."""
  x, (center, side, angle, valid) = dynamic_prepare.pose_and_boxes(joints5, 5, neck5, left5, right5,
                                                                   fps, focal_px, reference_depth)
  return x[CONTEXT], center[CONTEXT], side[CONTEXT], angle[CONTEXT], valid[CONTEXT]


class DynamicStream:
  """The rows of the preparation, one frame at a time, and a classification every ``every`` frames.

  Args:
    classifier: ``inference.DynamicClassifier`` (its ``length`` is the window).
    embedder: ``dynamic_prepare.HandEmbedder`` of the static run the
      classifier's data was prepared with (None for a pose-only model).
    fps: the camera's frame rate (velocities are per second).
    focal_px: its focal length in pixels (hand box sides).
    filter_window: the skeleton filter's K (the preparation's, default 7).
    reference_depth_m: the scale normalization's reference depth.
    scale_normalization: as the preparation.
    every: classify every this many frames.
    min_prob: a window's top probability must reach this to be a detection.
  """

  def __init__(self, classifier, embedder=None, *, fps: float, focal_px: float,
               filter_window: int = 7, reference_depth_m: float = 3.0,
               scale_normalization: bool = True, every: int = 5, min_prob: float = 0.5):
    if every < 1:
      raise ValueError(f'every = {every} must be >= 1')
    if not 0.0 <= min_prob <= 1.0:
      raise ValueError(f'min_prob = {min_prob} must be in [0, 1]')
    if embedder is None and ('left' in classifier.streams or 'right' in classifier.streams):
      raise ValueError('the dynamic model has hand streams: it needs the static run the data was '
                       'prepared with (an embedder)')
    self.classifier, self.embedder = classifier, embedder
    self.fps, self.focal_px = float(fps), float(focal_px)
    self.reference_depth_m = float(reference_depth_m)
    self.scale_normalization = bool(scale_normalization)
    self.every, self.min_prob = int(every), float(min_prob)
    self._filter = filtering.init_filter(JOINTS, filter_window)  # checks K: odd, >= 1
    self.lag = (int(filter_window) - 1) // 2
    self._raw = collections.deque()  # (rgb, depths) of frames not yet out of the filter
    self._filtered = collections.deque(maxlen=2 * CONTEXT + 1)  # (joints, depths, rgb)
    length = classifier.length
    self._pose = collections.deque(maxlen=length)
    self._emb = collections.deque(maxlen=length)
    self.frames = 0  # frames pushed
    self.rows = 0  # rows produced

  def push(self, rgb, joints, depths) -> Result | None:
    """One camera frame.

    Args:
      rgb: uint8 [H, W, 3].
      joints: [67, 3] body, left hand, right hand (x, y, confidence);
        missing joints (0, 0, 0) or NaN.
      depths: (neck, left wrist, right wrist) metres (NaN: unknown).

    Returns:
      A ``Result`` when a window was classified at this frame, else None.
    """
    joints = np.asarray(joints, np.float32)
    if joints.shape != (JOINTS, 3):
      raise ValueError(f'joints must be [{JOINTS}, 3] (body, left hand, right hand), got '
                       f'{joints.shape}')
    self._filter, filtered = _filter_frame(self._filter, joints)
    self._raw.append((rgb, tuple(float(d) for d in depths)))
    self.frames += 1
    if self.frames <= self.lag:  # the filter's output is not a frame yet
      return None
    rgb_f, depths_f = self._raw.popleft()
    depths_f = depths_f if self.scale_normalization else (self.reference_depth_m,) + depths_f[1:]
    entry = (np.asarray(filtered), depths_f, rgb_f)
    if not self._filtered:  # the stream's start: clamped, as dynamic_129 at a video's start
      self._filtered.extend([entry] * CONTEXT)
    self._filtered.append(entry)
    if len(self._filtered) < 2 * CONTEXT + 1:
      return None
    return self._emit_row()

  def _emit_row(self) -> Result | None:
    joints5 = np.stack([e[0] for e in self._filtered])
    neck5, left5, right5 = (
        np.asarray([e[1][k] for e in self._filtered], np.float32) for k in range(3))
    x, center, side, angle, valid = _row(joints5, neck5, left5, right5, self.fps, self.focal_px,
                                         self.reference_depth_m)
    rgb = self._filtered[CONTEXT][2]
    if self.embedder is not None:
      emb, _ = self.embedder.jitted(self.embedder.variables,
                                    np.asarray(rgb)[None], center[None],
                                    jnp.where(valid, side, 0.0)[None], angle[None])
      emb = np.where(np.asarray(valid)[:, None], np.asarray(emb[0]), 0.0).astype(np.float32)
    else:
      emb = np.zeros((2, 0), np.float32)
    self._pose.append(np.asarray(x, np.float32))
    self._emb.append(emb)
    self.rows += 1
    if len(
        self._pose) < self.classifier.length or (self.rows - self.classifier.length) % self.every:
      return None
    return self.classify_window()

  def window(self) -> tuple[np.ndarray, np.ndarray]:
    """The current window: pose [L, 129] and embeddings [L, 2, E] of the last L rows."""
    return np.stack(self._pose), np.stack(self._emb)

  def classify_window(self) -> Result:
    pose, emb = self.window()
    streams = self.classifier.streams
    labels, probs = self.classifier(pose[None] if 'pose' in streams else None,
                                    emb[None, :, 0] if 'left' in streams else None,
                                    emb[None, :, 1] if 'right' in streams else None)
    label, probs = int(labels[0]), np.asarray(probs[0])
    prob = float(probs[label])
    return Result(end=self.rows - 1, label=self.classifier.class_names[label], prob=prob,
                  detected=prob >= self.min_prob, probs=probs)
