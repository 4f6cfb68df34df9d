"""The camera-loop form: ``(state, frame) -> (state, outputs)``, pure and jittable.

    >>> from gesture_jax.inference import streaming
    >>> state = streaming.init_state()
    >>> state, out = step(state, rgb_t, keypoints_t, depth_t)   # one frame, no batch axis
    >>> out.fired          # bool [2]: left / right gesture activated at this frame
    >>> state, outs = streaming.scan(step, state, rgb, keypoints, depth)   # [T, ...] offline

``step`` is ``functools.partial(streaming.step, pieces, variables)`` (the
frame-level predictor's ``step`` does this, with its checks). Two rules of
thesis ch. 3.2.3 (SPEC 3, 7) carry state from frame to frame:

- **Joint depth** (ch. 3.2.3): the depth of every BODY_25 joint is updated
  only when the joint's confidence is > 0.5 and the new measurement is
  finite (``hands.update_joint_depth``); otherwise the previous value is
  kept, because an occluded joint (behind the robot) reports the occluder's
  depth. The hand boxes use these kept wrist depths. Without a depth map the
  estimators' Neck and wrist depths go through the same gate.
- **Activation** (ch. 3.2.3, SPEC 7): a label is activated when the same
  label came in ``ACTIVATION_FRAMES`` = 5 consecutive frames (20 Hz -> 250
  ms). Per hand, ``count`` is the length of the current run of equal labels
  (1 on a change); ``fired`` is True at the one frame where the run reaches
  5 (an event: a held gesture fires once), ``held`` from that frame on while
  the run lasts. The None label counts like a class (five None frames in a
  row activate None: the hand was lowered), and any change of label, None
  and missing frames included, restarts the run at 1. MISSING and NO_DEPTH
  frames count runs of their own but never fire or hold: a joint that drops
  out breaks a gesture, it is not one.

``scan`` runs the same step under ``lax.scan``, so a recorded sequence gives
exactly the outputs of the live loop.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from gesture_jax.inference import frames
from gesture_jax.pose import hands, skeleton

# ch. 3.2.3 / SPEC 7: the same label in 5 consecutive frames activates it.
ACTIVATION_FRAMES = 5
# Runs saturate here (years at 20 Hz), so int32 never wraps back to 5.
MAX_COUNT = 2**30


class StreamState(NamedTuple):
  """What the camera loop carries from frame to frame.

  Attributes:
    joint_depth: float32 [25] kept depth of every BODY_25 joint (m; NaN unknown).
    label: int32 [2] the previous frame's label per hand.
    count: int32 [2] length of the current run of that label (0 before any frame).
  """
  joint_depth: Any
  label: Any
  count: Any


class StreamOutputs(NamedTuple):
  """One frame's results: ``hands`` (HandOutputs [2, ...]) and the activation.

  Attributes:
    hands: HandOutputs without the batch axis (label [2], score [2], ...).
    count: int32 [2] run length of the current label.
    fired: bool [2] the label was activated at this frame (count reached 5).
    held: bool [2] the label is active (count >= 5).
    joint_depth: float32 [25] the kept joint depths after this frame.
  """
  hands: Any
  count: Any
  fired: Any
  held: Any
  joint_depth: Any


class Pieces(NamedTuple):
  """The static parts of a frame-level predictor that the step needs.

  Attributes:
    classify: ``(static_variables, crops) -> (labels, probs)``.
    estimate: ``(depth_variables, keypoints [N, 25, 3]) -> (neck, left,
      right)`` or None (then every step needs a depth map).
    focal_px, input_size, num_classes, none_label, hand_extent_m,
      arm_min_confidence: as ``frames.hand_outputs``.
  """
  classify: Callable
  estimate: Callable | None
  focal_px: float
  input_size: int
  num_classes: int
  none_label: int
  hand_extent_m: float = hands.HAND_EXTENT_M
  arm_min_confidence: float = 0.0


def init_state() -> StreamState:
  """The state before the first frame: no depth known, no run."""
  return StreamState(joint_depth=jnp.full((skeleton.NUM_BODY_25,), jnp.nan, jnp.float32),
                     label=jnp.full((2,), frames.MISSING, jnp.int32), count=jnp.zeros((2,),
                                                                                      jnp.int32))


def joint_depth(pieces: Pieces, variables, keypoints, depth=None):
  """[N, 25] joint depths of a batch: measured from ``depth`` maps, else estimated."""
  if depth is not None:
    return frames.measured_joint_depth(keypoints, depth)
  if pieces.estimate is None:
    raise ValueError('no depth map and no depth estimators: pass depth, or load a depth run')
  return frames.estimated_joint_depth(pieces.estimate, variables['depth'], keypoints)


def batch_outputs(pieces: Pieces, variables, rgb, keypoints, depth=None) -> frames.HandOutputs:
  """Independent frames: [N, H, W, 3], [N, 25, 3], [N, H, W] | None -> HandOutputs [N, 2].

  Each frame uses its own depth measurement (no previous value to keep).
  """
  wrist = joint_depth(pieces, variables, keypoints, depth)[:, frames.WRISTS]
  return frames.hand_outputs(pieces.classify, variables['static'], rgb, keypoints, wrist,
                             focal_px=pieces.focal_px, input_size=pieces.input_size,
                             num_classes=pieces.num_classes, none_label=pieces.none_label,
                             hand_extent_m=pieces.hand_extent_m,
                             arm_min_confidence=pieces.arm_min_confidence)


def activation(state: StreamState, label):
  """(count [2], fired [2], held [2]) of this frame's ``label`` [2] after ``state``."""
  count = jnp.where(label == state.label, jnp.minimum(state.count + 1, MAX_COUNT), 1)
  activatable = label >= frames.NONE  # Class indices and the None label; not MISSING / NO_DEPTH.
  fired = activatable & (count == ACTIVATION_FRAMES)
  held = activatable & (count >= ACTIVATION_FRAMES)
  return count.astype(jnp.int32), fired, held


def step(pieces: Pieces, variables, state: StreamState, rgb, keypoints, depth=None):
  """One camera frame through the rules of the module docstring.

  Args:
    pieces: the predictor's static parts (bind with functools.partial).
    variables: {'static': ..., ['depth': ...]}.
    state: the previous StreamState.
    rgb: [H, W, 3] uint8 frame.
    keypoints: [25, 3] BODY_25 (x, y, confidence), missing joints zeroed.
    depth: [H, W] metres or None (then the estimators).

  Returns:
    (StreamState, StreamOutputs).
  """
  measured = joint_depth(pieces, variables, keypoints[None],
                         None if depth is None else depth[None])[0]
  kept = hands.update_joint_depth(state.joint_depth, measured, keypoints[:, 2])
  out = frames.hand_outputs(pieces.classify, variables['static'], rgb[None], keypoints[None],
                            kept[None, frames.WRISTS], focal_px=pieces.focal_px,
                            input_size=pieces.input_size, num_classes=pieces.num_classes,
                            none_label=pieces.none_label, hand_extent_m=pieces.hand_extent_m,
                            arm_min_confidence=pieces.arm_min_confidence)
  out = jax.tree.map(lambda a: a[0], out)
  count, fired, held = activation(state, out.label)
  new_state = StreamState(joint_depth=kept.astype(jnp.float32), label=out.label, count=count)
  return new_state, StreamOutputs(hands=out, count=count, fired=fired, held=held,
                                  joint_depth=new_state.joint_depth)


def scan(step_fn: Callable, state: StreamState, rgb, keypoints, depth=None):
  """``step_fn`` over a sequence: [T, H, W, 3], [T, 25, 3], [T, H, W] | None.

  ``step_fn(state, rgb_t, keypoints_t, depth_t)`` is ``step`` with pieces and
  variables bound. Returns (final state, StreamOutputs with a leading T axis).
  """

  def body(s, frame):
    return step_fn(s, *frame)

  xs = (rgb, keypoints) if depth is None else (rgb, keypoints, depth)
  return jax.lax.scan(body, state, xs)
