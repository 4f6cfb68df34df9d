"""Speed and separation monitoring from the pseudo-3D skeleton (thesis ch. 3.4, 3.5; SPEC 7).

The robot's velocity limit follows the distance between the camera and the
closest body part of the person (ch. 3.5, Fig. 3.15): 0.02 m/s at the near
distance, 0.3 m/s at the far distance, linear in between and clamped outside.
The commanded velocity is then scaled by a factor in [0, 1], as OpenPHRI's
velocity scaling does: 1 when the command respects the limit, limit / speed
when it does not (0 is a full stop).

Which body parts count (ch. 3.2.3, 3.5):
  * only confidently detected ones: confidence > ``confidence_threshold``
    (0.5, the thesis's rule for trusting a joint's depth), with a finite,
    positive depth;
  * not those occluded by the robot. The depth at a joint's pixel is the
    depth image's value there; when the arm is in front of the joint, that
    value "will then correspond to the depth value of the robot itself" and
    is discarded, "while the next closest body part visible in the scene is
    considered" (ch. 3.5). Here a reading is occluded when its pixel lies
    inside the robot's projection and its depth is not clearly in front of
    the robot there: ``depth >= robot_depth - occlusion_margin_m``. That
    catches both the robot's own surface (equal depth, up to sensor noise)
    and, with depth from a 3D fit, a part hidden behind the arm. A part in
    front of the arm (a hand between camera and robot) is kept.
  * With no valid reading the distance is unknown (NaN), and the limit is
    the near (slowest) one: not seeing anyone is no evidence that no one is
    there.

The robot's projection is a depth image ``robot_depth`` [H, W] in metres:
the depth of the robot's surface where it projects, +inf elsewhere (the
renderer of the robot model, or ``robot_depth_from_box`` for a box).

The distances are in metres. The thesis's values were Kinect V2 raw depth
readings (unitless) of 300 and 600 (ch. 3.5); their metric equivalent is not
given, so the defaults here (1.0 m, 2.0 m) keep their 1:2 ratio, above Kinect
V2's 0.5 m minimum range. Set them for the real cell.

All functions are pure jnp and work under ``jax.jit`` and ``jax.vmap``;
``SafetyConfig`` is a pytree of floats.

Example::

    from gesture_jax.runtime import safety

    config = safety.SafetyConfig()
    out = jax.jit(safety.separation_monitor)(keypoints, joint_depth, robot_depth,
                                             velocity, config)
    out.distance, out.limit, out.scaling   # m (NaN: unknown), m/s, [0, 1]
    safe_velocity = out.scaling * velocity
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

# ch. 3.5: "The velocity limit is at a minimum of 0.02m/s at a distance of 300
# and at a maximum of 0.3m/s at a distance of 600" (raw Kinect V2 units).
NEAR_VELOCITY = 0.02
FAR_VELOCITY = 0.3
# Metric stand-ins for the raw 300 and 600 (see the module docstring).
NEAR_DISTANCE_M = 1.0
FAR_DISTANCE_M = 2.0
# ch. 3.2.3: a joint's depth is trusted only if c_i > 0.5.
CONFIDENCE_THRESHOLD = 0.5
# A reading within this of the robot's depth is the robot's (Kinect V2 depth
# noise is a few mm to ~1 cm at 1-2 m).
OCCLUSION_MARGIN_M = 0.05


class SafetyConfig(NamedTuple):
  """Speed and separation settings (a pytree: fields may be traced).

  ``check_config`` validates one; the functions here assume a valid one.
  """
  near_distance_m: float = NEAR_DISTANCE_M
  far_distance_m: float = FAR_DISTANCE_M
  near_velocity: float = NEAR_VELOCITY
  far_velocity: float = FAR_VELOCITY
  confidence_threshold: float = CONFIDENCE_THRESHOLD
  occlusion_margin_m: float = OCCLUSION_MARGIN_M


def check_config(config: SafetyConfig) -> SafetyConfig:
  """Returns ``config`` if it is usable; raises ValueError naming the bad field."""
  for name, value in config._asdict().items():
    try:
      ok = math.isfinite(float(value))
    except (TypeError, ValueError):
      ok = False
    if not ok:
      raise ValueError(f'safety config: {name} = {value!r} must be a finite number')
  if not 0 <= config.near_distance_m < config.far_distance_m:
    raise ValueError(f'safety config: near_distance_m = {config.near_distance_m} must be >= 0 '
                     f'and below far_distance_m = {config.far_distance_m}')
  if not 0 <= config.near_velocity <= config.far_velocity:
    raise ValueError(f'safety config: near_velocity = {config.near_velocity} must be >= 0 and '
                     f'at most far_velocity = {config.far_velocity}')
  if not 0 <= config.confidence_threshold < 1:
    raise ValueError(f'safety config: confidence_threshold = {config.confidence_threshold} '
                     'must be in [0, 1)')
  if config.occlusion_margin_m < 0:
    raise ValueError(f'safety config: occlusion_margin_m = {config.occlusion_margin_m} must be '
                     '>= 0')
  return config


class SeparationOutput(NamedTuple):
  distance: jax.Array  # m; NaN when no body part is validly seen
  limit: jax.Array  # m/s
  scaling: jax.Array  # in [0, 1]


def velocity_limit(distance, config: SafetyConfig) -> jax.Array:
  """The speed limit for a distance to the closest body part.

  Args:
    distance: [...] metres; NaN means unknown.
    config: the near / far distances and velocities.

  Returns:
    [...] m/s: ``near_velocity`` up to ``near_distance_m``, ``far_velocity``
    from ``far_distance_m`` on, linear in between; ``near_velocity`` where
    the distance is unknown.
  """
  distance = jnp.asarray(distance, jnp.float32)
  t = (distance - config.near_distance_m) / (config.far_distance_m - config.near_distance_m)
  t = jnp.clip(t, 0.0, 1.0)
  limit = config.near_velocity + t * (config.far_velocity - config.near_velocity)
  return jnp.where(jnp.isnan(distance), jnp.float32(config.near_velocity), limit)


def scaling_factor(velocity, limit) -> jax.Array:
  """OpenPHRI-style velocity scaling: the factor that brings a command within the limit.

  Args:
    velocity: [..., D] commanded velocity (m/s; D = 3 for a translation).
    limit: [...] speed limit, m/s (>= 0).

  Returns:
    [...] in [0, 1]: ``min(1, limit / |velocity|)``, 1 for a zero command.
  """
  velocity = jnp.asarray(velocity, jnp.float32)
  limit = jnp.asarray(limit, jnp.float32)
  speed = jnp.linalg.norm(velocity, axis=-1)
  safe_speed = jnp.where(speed > 0, speed, 1.0)
  return jnp.clip(jnp.where(speed > limit, limit / safe_speed, 1.0), 0.0, 1.0)


def robot_depth_from_box(box, depth, height: int, width: int) -> jax.Array:
  """A robot projection image from a pixel box at one depth.

  Args:
    box: (x0, y0, x1, y1) pixels; the box covers x0 <= x < x1, y0 <= y < y1.
    depth: the robot's depth in it, metres.
    height, width: the image size (static).

  Returns:
    [height, width] float32: ``depth`` inside the box, +inf outside.
  """
  x0, y0, x1, y1 = (jnp.asarray(b, jnp.float32) for b in box)
  xs = jnp.arange(width, dtype=jnp.float32)[None, :]
  ys = jnp.arange(height, dtype=jnp.float32)[:, None]
  inside = (xs >= x0) & (xs < x1) & (ys >= y0) & (ys < y1)
  return jnp.where(inside, jnp.float32(depth), jnp.float32(jnp.inf))


def occluded_by_robot(keypoints, joint_depth, robot_depth, margin) -> jax.Array:
  """Which depth readings are the robot's rather than the person's.

  Args:
    keypoints: [J, >= 2] pixel (x, y, ...), x along the width.
    joint_depth: [J] metres, the depth reading at each joint.
    robot_depth: [H, W] metres, the robot's depth where it projects, +inf
      elsewhere.
    margin: metres; readings deeper than ``robot_depth - margin`` at their
      pixel are occluded.

  Returns:
    [J] bool. Joints outside the image, or with non-finite pixel
    coordinates, are not occluded (nothing of the robot is there).
  """
  height, width = robot_depth.shape
  x = jnp.asarray(keypoints[:, 0], jnp.float32)
  y = jnp.asarray(keypoints[:, 1], jnp.float32)
  col = jnp.round(jnp.where(jnp.isfinite(x), x, -1.0))
  row = jnp.round(jnp.where(jnp.isfinite(y), y, -1.0))
  in_image = (col >= 0) & (col < width) & (row >= 0) & (row < height)
  col = jnp.clip(col, 0, width - 1).astype(jnp.int32)
  row = jnp.clip(row, 0, height - 1).astype(jnp.int32)
  robot_at = jnp.where(in_image, robot_depth[row, col], jnp.inf)
  return jnp.isfinite(robot_at) & (jnp.asarray(joint_depth, jnp.float32) >= robot_at - margin)


def valid_readings(keypoints, joint_depth, robot_depth, config: SafetyConfig) -> jax.Array:
  """[J] bool: confident (c > threshold), finite positive depth, not occluded by the robot.

  Args:
    keypoints: [J, 3] (x px, y px, confidence).
    joint_depth: [J] metres.
    robot_depth: [H, W] metres, +inf where the robot is not.
    config: the confidence threshold and occlusion margin.
  """
  depth = jnp.asarray(joint_depth, jnp.float32)
  confident = jnp.asarray(keypoints[:, 2], jnp.float32) > config.confidence_threshold
  measured = jnp.isfinite(depth) & (depth > 0)
  return confident & measured & ~occluded_by_robot(keypoints, depth, robot_depth,
                                                   config.occlusion_margin_m)


def closest_distance(keypoints, joint_depth, robot_depth, config: SafetyConfig) -> jax.Array:
  """Distance from the camera to the closest validly seen body part (ch. 3.5).

  Args:
    keypoints: [J, 3] (x px, y px, confidence), e.g. BODY_25 (and hands).
    joint_depth: [J] metres, from the depth image or a 3D fit.
    robot_depth: [H, W] metres, +inf where the robot is not.
    config: see ``valid_readings``.

  Returns:
    [] metres; NaN when no reading is valid.
  """
  valid = valid_readings(keypoints, joint_depth, robot_depth, config)
  depth = jnp.where(valid, jnp.asarray(joint_depth, jnp.float32), jnp.inf)
  return jnp.where(valid.any(), depth.min(), jnp.nan)


def separation_monitor(keypoints, joint_depth, robot_depth, velocity,
                       config: SafetyConfig) -> SeparationOutput:
  """Closest distance -> velocity limit -> scaling of the commanded velocity.

  Args:
    keypoints: [J, 3] (x px, y px, confidence).
    joint_depth: [J] metres.
    robot_depth: [H, W] metres, +inf where the robot is not.
    velocity: [3] commanded end-effector velocity, m/s.
    config: the safety settings.

  Returns:
    ``SeparationOutput(distance, limit, scaling)``, scalars.
  """
  distance = closest_distance(keypoints, joint_depth, robot_depth, config)
  limit = velocity_limit(distance, config)
  return SeparationOutput(distance, limit, scaling_factor(velocity, limit))


# Batched: keypoints [B, J, 3], joint_depth [B, J], robot_depth [B, H, W],
# velocity [B, 3] -> SeparationOutput of [B] arrays.
separation_monitor_batch = jax.vmap(separation_monitor, in_axes=(0, 0, 0, 0, None))
