"""Frame-level gesture predictor: camera frames + OpenPose keypoints -> per-hand labels.

    >>> from gesture_jax.inference import load_frame_predictor
    >>> predict = load_frame_predictor('checkpoints/demo', focal_px=336.0)
    >>> out = predict(rgb, body25, depth=depth_m)   # uint8 [N, H, W, 3], [N, 25, 3], [N, H, W]
    >>> out.label, out.names, out.score              # [N, 2] (left, right hand)
    >>> predict = load_frame_predictor('checkpoints/demo', 'checkpoints/depth', focal_px=1081.4)
    >>> out = predict(rgb, body25)                   # no depth map: the depth estimators
    >>> state = predict.init_state()                 # camera loop (inference.streaming)
    >>> state, step_out = predict.step(state, rgb[0], body25[0], depth_m[0])
    >>> step_out.fired, step_out.hands.names         # activation after 5 equal frames

The rules (missing arm, the None rule, wrist depth, box, rotated crop,
classifier) are ``inference.frames``'; the camera-loop rules (5-frame
activation, confidence-gated joint depth) are ``inference.streaming``'.
This module checks the inputs on the host (``inference.inputs``: uint8 RGB
frames, BODY_25 / UPPER_8 keypoints with NaN = missing, float depth maps in
metres), pads batches to ``batching.bucket_size`` and adds the label names.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from gesture_jax import batching
from gesture_jax.inference import depth as depth_lib
from gesture_jax.inference import frames, inputs, streaming
from gesture_jax.inference import static as static_lib
from gesture_jax.pose import confidence, hands

# Frames per padded chunk: 32 frames of 640 x 480 are ~30 MB of uint8.
CHUNK = 32


@dataclasses.dataclass(frozen=True)
class FramePredictor:
  """Frames -> per-hand labels, boxes and scores; ``step`` for a camera loop.

  Attributes:
    class_names: the classifier's C label names.
    input_size: the classifier's input side (the crops' size).
    focal_px: the camera focal length in pixels the boxes are sized with.
    has_estimators: depth estimators are loaded (depth maps optional).
    variables: {'static': ..., ['depth': ...]} (on device).
    jitted: the pure jitted form ``(variables, rgb uint8 [N, H, W, 3],
      keypoints float32 [N, 25, 3], depth float32 [N, H, W] | None) ->
      HandOutputs [N, 2, ...]``; keypoints with missing joints zeroed.
    step_jitted: ``(variables, StreamState, rgb [H, W, 3], keypoints [25, 3],
      depth [H, W] | None) -> (StreamState, StreamOutputs)``.
    thresholds: per-joint confidence thresholds applied to every input
      (``pose.confidence``: a point at or below its threshold is missing).
  """
  class_names: tuple[str, ...]
  input_size: int
  focal_px: float
  has_estimators: bool
  variables: Any
  jitted: Callable
  step_jitted: Callable
  thresholds: confidence.Thresholds = confidence.Thresholds()

  def names(self, labels) -> np.ndarray:
    """Label names of label codes [...] (``frames.label_names``)."""
    return frames.label_names(self.class_names, labels)

  def _checked(self, rgb, keypoints, depth):
    rgb = inputs.image_batch(rgb, 'rgb', integer=True)
    keypoints = confidence.drop_weak(inputs.keypoint_batch(keypoints), self.thresholds.body)
    inputs.check_batch_sizes('rgb, keypoints', rgb, keypoints)
    if depth is None:
      if not self.has_estimators:
        raise ValueError('no depth map given and no depth estimators loaded: pass depth '
                         '[N, H, W] metres, or load the predictor with a depth run')
      return rgb, keypoints, None
    return rgb, keypoints, inputs.depth_batch(depth, rgb.shape)

  def __call__(self, rgb, keypoints, depth=None) -> frames.HandOutputs:
    """Labels both hands of every frame (independent frames; see ``step`` for a loop).

    Args:
      rgb: numpy or jax array [N, H, W, 3] RGB, uint8 (or integer / float in
        [0, 255], rounded).
      keypoints: [N, 25 | 8, 2 | 3] BODY_25 / UPPER_8 (x, y[, confidence])
        pixels of the same frames; NaN, (0, 0) or negative confidence = missing.
      depth: [N, H, W] float metres aligned with rgb (invalid: <= 0, NaN,
        inf), or None to use the depth estimators.

    Returns:
      HandOutputs of numpy arrays [N, 2, ...] (axis 1: left, right), with
      ``names`` [N, 2].
    """
    rgb, keypoints, depth = self._checked(rgb, keypoints, depth)
    if len(rgb) == 0:
      return frames.empty_outputs(len(self.class_names))
    if depth is None:
      fn = lambda r, k: self.jitted(self.variables, r, k, None)
      out = batching.map_padded(fn, rgb, keypoints, chunk=CHUNK)
    else:
      fn = functools.partial(self.jitted, self.variables)
      out = batching.map_padded(fn, rgb, keypoints, depth, chunk=CHUNK)
    return out._replace(names=self.names(out.label))

  def init_state(self) -> streaming.StreamState:
    """The camera loop's state before its first frame."""
    return streaming.init_state()

  def step(self, state: streaming.StreamState, rgb, keypoints, depth=None):
    """One camera frame: checks, then ``inference.streaming.step``.

    Args:
      state: from ``init_state`` or the previous ``step``.
      rgb: [H, W, 3] uint8 frame; keypoints: [25 | 8, 2 | 3]; depth: [H, W]
        metres or None (the estimators).

    Returns:
      (state, StreamOutputs) with numpy arrays and ``hands.names`` [2].
    """
    for value, what, ndim in ((rgb, 'rgb', 3), (keypoints, 'keypoints', 2), (depth, 'depth', 2)):
      if isinstance(value, inputs.ARRAY_TYPES) and value.ndim != ndim:
        raise ValueError(f'step takes one frame: {what} must have {ndim} axes (no batch axis), '
                         f'got shape {value.shape}')
    rgb, keypoints, depth = self._checked(_one(rgb), _one(keypoints), _one(depth))
    state, out = self.step_jitted(self.variables, state, rgb[0], keypoints[0],
                                  None if depth is None else depth[0])
    out = jax.tree.map(np.asarray, out)
    return state, out._replace(hands=out.hands._replace(names=self.names(out.hands.label)))


def _one(x):
  """A batch of one for arrays; anything else as it is (the checks name its type)."""
  return np.asarray(x)[None] if isinstance(x, inputs.ARRAY_TYPES) else x


def make_frame_predictor(classifier: static_lib.StaticClassifier,
                         estimators: depth_lib.DepthEstimators | None, focal_px: float,
                         hand_extent_m: float = hands.HAND_EXTENT_M, *,
                         thresholds: confidence.Thresholds = confidence.Thresholds(),
                         arm_min_confidence: float = 0.0) -> FramePredictor:
  """The frame-level predictor of a static classifier (and optional depth estimators).

  Args:
    classifier: a ``StaticClassifier`` (or one with the same ``jitted`` contract).
    estimators: ``DepthEstimators`` or None (then every call needs depth maps).
    focal_px: the camera's focal length in pixels (box side = focal_px x
      hand_extent_m / depth).
    hand_extent_m: physical box side (SPEC 3: 0.25 m).
    thresholds: per-joint confidence thresholds for the input keypoints
      (``pose.confidence``; default OpenPose's display thresholds).
    arm_min_confidence: elbows and wrists at or below this are missing for
      the hand crops (``frames.hand_outputs``; default 0: any detected arm,
      its depth gated as in ch. 3.2.3; ``hands.ARM_CONFIDENCE_THRESHOLD``:
      only arms as confident as the training crops').
  """
  focal_px = float(focal_px)
  if not focal_px > 0:
    raise ValueError(f'focal_px must be > 0, got {focal_px!r}')
  pieces = streaming.Pieces(classify=classifier.jitted,
                            estimate=None if estimators is None else estimators.jitted,
                            focal_px=focal_px, input_size=int(classifier.input_size),
                            num_classes=len(classifier.class_names),
                            none_label=frames.none_label_of(classifier.class_names),
                            hand_extent_m=float(hand_extent_m),
                            arm_min_confidence=float(arm_min_confidence))
  variables = {'static': classifier.variables}
  if estimators is not None:
    variables['depth'] = estimators.variables
  return FramePredictor(class_names=tuple(classifier.class_names),
                        input_size=int(classifier.input_size), focal_px=focal_px,
                        has_estimators=estimators is not None, variables=variables,
                        jitted=jax.jit(functools.partial(streaming.batch_outputs, pieces)),
                        step_jitted=jax.jit(functools.partial(streaming.step,
                                                              pieces)), thresholds=thresholds)


def load_frame_predictor(static_run: str, depth_run: str | None = None, *, focal_px: float,
                         which: str = 'best',
                         hand_extent_m: float = hands.HAND_EXTENT_M) -> FramePredictor:
  """The frame-level predictor of a static run (and optionally a depth run).

  Args:
    static_run: a ``gesture-jax train`` / ``demo`` run folder.
    depth_run: a ``gesture-jax train-depth`` run folder, or None (then every
      call needs depth maps).
    focal_px: the camera focal length in pixels.
    which: 'best' or 'latest' checkpoints, for both runs.
    hand_extent_m: physical box side (SPEC 3: 0.25 m).
  """
  classifier = static_lib.load_static_classifier(static_run, which)
  estimators = None if depth_run is None else depth_lib.load_depth_estimators(depth_run, which)
  return make_frame_predictor(classifier, estimators, focal_px, hand_extent_m)
