"""Whole frames to per-hand gesture labels, as pure jnp (the frame-level predictor's core).

    >>> from gesture_jax.inference import frames
    >>> depth = frames.measured_joint_depth(keypoints, depth_m)       # [N, 25] metres
    >>> out = frames.hand_outputs(classify, static_variables, rgb, keypoints,
    ...                           depth[:, frames.WRISTS], focal_px=336.0, input_size=64,
    ...                           num_classes=10, none_label=9)
    >>> out.label                                                      # int32 [N, 2]

The static detector of thesis ch. 3.2-3.3 (SPEC 3), per frame and per hand
(axis 1: 0 = the person's left hand, 1 = the right, as
``pose.depth_features.SIDE_INDEX``), in this order:

1. **missing**: the elbow or the wrist is not detected
   (``skeleton.present_mask``: (0, 0), NaN / inf or a negative confidence)
   or not confident enough: at most ``arm_min_confidence`` (default 0, any
   detected arm, as the thesis's runtime; ``hands.ARM_CONFIDENCE_THRESHOLD``
   = 0.5 classifies only arms as confident as the training crops',
   ``data.opensign``) -> label ``MISSING``, score 0, no box.
2. **None**: the wrist is strictly below the elbow (``hands.hand_is_low``,
   ch. 3.3: the forearm points into the lower two quadrants) -> the label
   None, score 1 (the rule is certain), whatever the classifier would say.
   The label is the class index of a class named 'None' when the classifier
   has one (the synthetic set's classes do), so that "None" is one label
   however it was reached; ``NONE`` (-1) otherwise.
3. **no depth**: no valid wrist depth (no valid pixel in the 6 x 6 wrist
   patch, ch. 3.2.2, or the estimator could not run) -> the box size is unknown
   -> label ``NO_DEPTH``, score 0.
4. Otherwise the hand box (``hands.forearm_box``: centre = wrist + (wrist -
   elbow) / 3, side = focal_px x 0.25 m / wrist depth, tilted by the forearm
   angle) is cropped upright in jnp (``crops.rotated_crops``) at the
   classifier's input size and classified: label = argmax, score = its
   softmax probability.

Static shapes under jit mean every hand's crop goes through the classifier
when any hand of the batch needs it; the outputs of the other hands are
discarded (so their labels never depend on it), and when no hand of the
batch needs the classifier (all arms down or missing) it is skipped
(``lax.cond``).

Wrist depth comes from a depth map (``measured_joint_depth``: mean of the
valid values in the 6 x 6 patch at each joint, ``hands.wrist_depth_jax``) or
from the depth estimators f_l, f_r (``estimated_joint_depth``). The depth of
the other joints is gated by confidence in the streaming form
(``inference.streaming``), which has a previous value to keep.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax.inference import crops
from gesture_jax.pose import hands, skeleton

# Label codes besides the class indices 0 .. C-1.
NONE = -1  # ch. 3.3: forearm points down, reported without classifying.
MISSING = -2  # Elbow or wrist not detected.
NO_DEPTH = -3  # No valid wrist depth: the box size is unknown.
LABEL_NAMES = {NONE: 'None', MISSING: 'missing', NO_DEPTH: 'no_depth'}
HANDS = ('left', 'right')  # Axis 1 of the outputs (= depth_features.SIDE_INDEX).
ELBOWS = (skeleton.LELBOW, skeleton.RELBOW)
WRISTS = (skeleton.LWRIST, skeleton.RWRIST)


class HandOutputs(NamedTuple):
  """Per-hand results of a batch of frames (axis 1: left, right hand).

  Attributes:
    label: int32 [N, 2]: a class index, the None label, MISSING or NO_DEPTH.
    score: float32 [N, 2]: the softmax probability of a classified label; 1
      for the None rule; 0 for MISSING / NO_DEPTH.
    probs: float32 [N, 2, C] softmax of classified hands, zeros otherwise.
    center: float32 [N, 2, 2] hand box centre (x, y) pixels (0 when missing).
    side: float32 [N, 2] box side in pixels (0 when missing or no depth).
    angle: float32 [N, 2] forearm angle, ``hands.forearm_box``'s convention.
    wrist_depth: float32 [N, 2] the wrist depth used (metres; NaN unknown).
    names: host-side [N, 2] label names (None inside jitted code).
  """
  label: Any
  score: Any
  probs: Any
  center: Any
  side: Any
  angle: Any
  wrist_depth: Any
  names: Any = None


def none_label_of(class_names) -> int:
  """The label the None rule reports: the index of a 'None' class, else ``NONE``."""
  names = list(class_names)
  return names.index(LABEL_NAMES[NONE]) if LABEL_NAMES[NONE] in names else NONE


def label_names(class_names, labels) -> np.ndarray:
  """Names [...] of label codes [...] (class names, 'None', 'missing', 'no_depth')."""
  table = np.asarray(list(class_names) + [LABEL_NAMES[c] for c in (NONE, MISSING, NO_DEPTH)])
  labels = np.asarray(labels)
  index = np.where(labels >= 0, labels, len(class_names) - 1 - labels)
  return table[index]


def measured_joint_depth(keypoints, depth):
  """Depth of every joint from depth maps: mean valid value of the 6 x 6 patch at it.

  Args:
    keypoints: [N, J, 3] with missing joints zeroed.
    depth: [N, H, W] metres; values <= 0, NaN, inf are invalid.

  Returns:
    float32 [N, J] metres, NaN for missing joints and patches without a valid value.
  """
  value = jax.vmap(lambda d, xy: hands.wrist_depth_jax(d, xy))(depth, keypoints[..., :2])
  return jnp.where(skeleton.present_mask(keypoints), value, jnp.nan)


def estimated_joint_depth(estimate: Callable, depth_variables, keypoints):
  """[N, 25] joint depths from the estimators: the Neck and wrists, NaN elsewhere.

  ``estimate(depth_variables, keypoints) -> (neck, left, right)`` is
  ``DepthEstimators.jitted``.
  """
  neck, left, right = estimate(depth_variables, keypoints)
  out = jnp.full(keypoints.shape[:2], jnp.nan, jnp.float32)
  out = out.at[:, skeleton.NECK].set(neck)
  out = out.at[:, skeleton.LWRIST].set(left)
  return out.at[:, skeleton.RWRIST].set(right)


def hand_outputs(classify: Callable, static_variables, rgb, keypoints, wrist_depth, *,
                 focal_px: float, input_size: int, num_classes: int, none_label: int,
                 hand_extent_m: float = hands.HAND_EXTENT_M,
                 arm_min_confidence: float = 0.0) -> HandOutputs:
  """The rules of the module docstring for both hands of every frame (pure, jit-able).

  Args:
    classify: ``(static_variables, crops float32 [M, S, S, 3] in [0, 255]) ->
      (labels int32 [M], probs float32 [M, C])`` (``StaticClassifier.jitted``).
    static_variables: its variables.
    rgb: [N, H, W, 3] uint8 frames.
    keypoints: [N, 25, 3] BODY_25 (x, y, confidence), missing joints zeroed.
    wrist_depth: [N, 2] (left, right) wrist depth in metres, NaN unknown.
    focal_px: camera focal length in pixels.
    input_size: the classifier's input side S (static).
    num_classes: C (static).
    none_label: the label of the None rule (``none_label_of``; static).
    hand_extent_m: physical box side (SPEC 3: 0.25 m).
    arm_min_confidence: an elbow or wrist at or below this confidence is
      missing (rule 1).

  Returns:
    HandOutputs with arrays [N, 2, ...] (``names`` None).
  """
  elbow = keypoints[:, ELBOWS, :]
  wrist = keypoints[:, WRISTS, :]
  arm_ok = (skeleton.present_mask(elbow) & skeleton.present_mask(wrist) &
            (elbow[..., 2] > arm_min_confidence) & (wrist[..., 2] > arm_min_confidence))
  elbow_xy = jnp.where(arm_ok[..., None], elbow[..., :2], 0.0)
  wrist_xy = jnp.where(arm_ok[..., None], wrist[..., :2], 0.0)
  low = hands.hand_is_low(elbow_xy, wrist_xy)
  center, side, angle = hands.forearm_box(elbow_xy, wrist_xy, wrist_depth, focal_px, hand_extent_m)
  side = jnp.where(arm_ok, side, 0.0)
  center = jnp.where(arm_ok[..., None], center, 0.0)
  wanted = arm_ok & ~low & (side > 0)
  patches = crops.rotated_crops(rgb, center, jnp.where(wanted, side, 0.0), angle, input_size)
  flat = patches.reshape((-1,) + patches.shape[2:])

  def skip(_):
    return (jnp.zeros(flat.shape[:1],
                      jnp.int32), jnp.zeros(flat.shape[:1] + (num_classes,), jnp.float32))

  labels, probs = jax.lax.cond(jnp.any(wanted), lambda f: classify(static_variables, f), skip, flat)
  labels = labels.reshape(wanted.shape).astype(jnp.int32)
  probs = probs.reshape(wanted.shape + (num_classes,)).astype(jnp.float32)
  label = jnp.where(~arm_ok, MISSING,
                    jnp.where(low, none_label, jnp.where(side > 0, labels, NO_DEPTH)))
  score = jnp.where(wanted, jnp.max(probs, axis=-1), jnp.where(arm_ok & low, 1.0, 0.0))
  return HandOutputs(label=label.astype(jnp.int32), score=score.astype(jnp.float32),
                     probs=jnp.where(wanted[..., None], probs, 0.0), center=center, side=side,
                     angle=jnp.where(arm_ok, angle,
                                     0.0), wrist_depth=wrist_depth.astype(jnp.float32))


def empty_outputs(num_classes: int) -> HandOutputs:
  """HandOutputs of N = 0 frames (numpy, names included)."""
  z = lambda *shape: np.zeros((0, 2) + shape, np.float32)
  return HandOutputs(label=np.zeros((0, 2), np.int32), score=z(), probs=z(num_classes), center=z(2),
                     side=z(), angle=z(), wrist_depth=z(), names=np.zeros((0, 2), '<U8'))
