"""Renders the upper-body videos: RGB and depth frames, hands, and what covers each joint.

The body of `motion.sample_motion` is drawn as capsules, polygons and
ellipses (legs, a torso in three bands, neck, hair, face, eyes, mouth, arms
in sleeve or skin), far to near, onto a `canvas.IndexCanvas`; the hands are
the articulated `hand_model` hands at the wrists. The gesturing hand shows
the class's OpenSign hand shape (`GestureClass.hand_shape`), morphing from
the relaxed hand during the raise; the other hand stays relaxed (two-handed
classes show the shape on both). `come_here` alternates '5' and 'A'.

Depth is the front surface of the body (the joints lie inside it: about 0.1
m behind for the torso, the limb radius for the limbs), encoded for the
K_*.avi with `isogd.encode_depth`, with Kinect-like holes at depth edges.
The part image also tells which keypoints another part covers (occlusion,
used by `detections`).

    >>> from gesture_jax.data.synthetic import render_body, subjects
    >>> subject = subjects.dynamic_subject(0, 3)
    >>> video = render_body.render_video(0, subject, 'wave', 0)
    >>> video['rgb'].shape, video['depth_grey'].shape     # (T, 240, 320, 3) (T, 240, 320)
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import cv2
import numpy as np

from gesture_jax.data import isogd
from gesture_jax.data.synthetic import canvas as canvas_lib
from gesture_jax.data.synthetic import hand_model
from gesture_jax.data.synthetic import motion as motion_lib
from gesture_jax.data.synthetic import seeding
from gesture_jax.kinematics import body
from gesture_jax.pose import skeleton

SIDES = ('left', 'right')
_K = body.Keypoint

# Part labels of the render (occlusion tests for the keypoints); 0 is the
# background (`canvas.IndexCanvas`).
(P_BACKGROUND, P_TORSO, P_LEGS, P_HEAD, P_NECK, P_R_UPPER, P_R_FORE, P_R_HAND, P_L_UPPER, P_L_FORE,
 P_L_HAND) = range(11)
# Model keypoints, then the head points (head centre, REye, LEye, REar, LEar).
NUM_POINTS = body.NUM_KEYPOINTS + isogd.HEAD_POINTS

# Keypoints owned by each part (a keypoint covered by another part is occluded).
_OWN_PARTS = {
    _K.NOSE: (P_HEAD,),
    _K.NECK: (P_TORSO, P_NECK, P_HEAD),
    _K.RSHOULDER: (P_TORSO, P_R_UPPER),
    _K.RELBOW: (P_R_UPPER, P_R_FORE),
    _K.RWRIST: (P_R_FORE, P_R_HAND),
    _K.LSHOULDER: (P_TORSO, P_L_UPPER),
    _K.LELBOW: (P_L_UPPER, P_L_FORE),
    _K.LWRIST: (P_L_FORE, P_L_HAND),
    _K.RHIP: (P_TORSO, P_LEGS),
    _K.RKNEE: (P_LEGS,),
    _K.RANKLE: (P_LEGS,),
    _K.LHIP: (P_TORSO, P_LEGS),
    _K.LKNEE: (P_LEGS,),
    _K.LANKLE: (P_LEGS,),
}
_OWN_MASK = np.zeros((NUM_POINTS, 256), bool)
for _k, _parts in _OWN_PARTS.items():
  _OWN_MASK[_k, list(_parts)] = True
_OWN_MASK[body.NUM_KEYPOINTS:, P_HEAD] = True  # head centre, eyes, ears
_OWN_MASK[:, P_BACKGROUND] = True
_HAND_OWN = {'left': np.zeros(256, bool), 'right': np.zeros(256, bool)}
_HAND_OWN['left'][[P_BACKGROUND, P_L_HAND, P_L_FORE]] = True
_HAND_OWN['right'][[P_BACKGROUND, P_R_HAND, P_R_FORE]] = True

# Per side: shoulder, elbow, wrist keypoints and the upper-arm, forearm, hand parts.
_ARMS = {
    'left': (_K.LSHOULDER, _K.LELBOW, _K.LWRIST, P_L_UPPER, P_L_FORE, P_L_HAND),
    'right': (_K.RSHOULDER, _K.RELBOW, _K.RWRIST, P_R_UPPER, P_R_FORE, P_R_HAND)
}

# ------------------------------------------------------------ the video look --


@functools.lru_cache(maxsize=4)
def _room_cached(room_seed, width, height):
  room = canvas_lib.room_background({'room_seed': room_seed}, height, width)
  room.setflags(write=False)
  return room


def subject_room(subject: dict, width: int, height: int) -> np.ndarray:
  """The subject's room texture, read-only (cached: videos of a subject come in a row)."""
  return _room_cached(int(subject['room_seed']), int(width), int(height))


class _VideoLook(NamedTuple):
  background: np.ndarray  # uint8 [H, W, 3] RGB, lit
  wall_grey: np.ndarray  # uint8 [H, W] encoded wall depth
  gain: np.ndarray  # float [3] light on the person
  lut: np.ndarray  # uint8 [256] gamma
  blur: float
  noise_add: np.ndarray  # uint8 [K, H, W, 3] sensor noise pool (positive part)
  noise_sub: np.ndarray  # uint8 [K, H, W, 3] (negative part)
  holes_edge: np.ndarray  # bool [K, H, W]: depth-edge pixels that lose their depth
  holes_any: np.ndarray  # bool [K, H, W]: scattered pixels without depth


def _video_look(rng, subject, motion, room) -> _VideoLook:
  """Per-video camera placement in the room, lighting and sensor noise pools."""
  width, height = motion['width'], motion['height']
  background = canvas_lib.crop_room(rng, room, height, width)
  wall = canvas_lib.tilted_wall(
      motion['params']['distance_m'] + subject['wall_behind_m'] + rng.normal(0, 0.05),
      subject['wall_tilt_m'], height, width)
  wall = np.clip(wall, 0.0, isogd.DEPTH_FAR_M - 0.05)
  gain = rng.uniform(0.8, 1.2) * rng.uniform(0.93, 1.07, 3)
  direction = canvas_lib.random_direction(rng)
  ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
  ramp = ((xs / width - 0.5) * direction[0] + (ys / height - 0.5) * direction[1])
  light = ((1.0 + rng.uniform(0.0, 0.3) * ramp)[..., None] * gain).astype(np.float32)
  lut = canvas_lib.gamma_lut(rng.uniform(0.85, 1.2))
  lit = np.clip(background.astype(np.float32) * light, 0, 255).astype(np.uint8)
  blur = float(rng.uniform(0.4, 0.9)) if rng.random() < 0.5 else 0.0
  k = int(rng.integers(1, 4))
  pool = 3
  holes = rng.random((pool, height, width), dtype=np.float32)
  noise = canvas_lib.sensor_noise(rng, k, (pool, height, width, 3))
  return _VideoLook(cv2.LUT(lit, lut), isogd.encode_depth(wall), gain, lut, blur,
                    np.maximum(noise, 0).astype(np.uint8),
                    np.maximum(-noise, 0).astype(np.uint8), holes < 0.3, holes < 0.003)


def _colour_mapper(look: _VideoLook):
  """`colour -> (r, g, b)`: person colours get the video's light and gamma (cached).

  The room texture has them already.
  """
  cache = {}

  def colour_map(colour):
    key = (float(colour[0]), float(colour[1]), float(colour[2]))
    mapped = cache.get(key)
    if mapped is None:
      mapped = tuple(
          float(look.lut[int(min(max(v * g, 0.0), 255.0))]) for v, g in zip(key, look.gain))
      cache[key] = mapped
    return mapped

  return colour_map


def _lut(values, dtype) -> np.ndarray:
  """A 256-entry lookup table holding `values` first (for `cv2.LUT` on indices)."""
  table = np.zeros(256, dtype)
  table[:len(values)] = np.asarray(values)[:256]
  return table


# ------------------------------------------------------------- the body --
# Every primitive: (sort depth [T], method name, argument arrays [T, ...],
# colour, depth written [T] or None, part or None), painted far to near.
# Sort depths put the torso and legs a little behind limbs at the same joint
# depth; the depth written is the front surface.


def _sleeve(subject, segment: str, t: float) -> bool:
  """Whether the point at fraction t of the 'upper' / 'fore' arm is in the sleeve."""
  kind, end = subject['sleeve'], subject['sleeve_end']
  if kind == 'short':
    return segment == 'upper' and t < end
  return segment == 'upper' or t < end


def _leg_primitives(j2, z, focal, trousers) -> list:
  n = len(j2)
  prims = []
  for hip, knee, ankle in ((_K.RHIP, _K.RKNEE, _K.RANKLE), (_K.LHIP, _K.LKNEE, _K.LANKLE)):
    sort = 0.5 * (z[:, hip] + z[:, ankle]) + 0.06
    for a, b, r0, r1, shade in ((hip, knee, 0.075, 0.06, 0.95), (knee, ankle, 0.06, 0.05, 0.9)):
      zz = 0.5 * (z[:, a] + z[:, b])
      prims.append((sort, 'capsule', (j2[:, a], j2[:, b], r0 * focal / zz, r1 * focal / zz),
                    trousers * shade, zz - r0, P_LEGS))
    shoe = j2[:, ankle] + np.stack([np.zeros(n), 0.03 * focal / z[:, ankle]], 1)
    prims.append(
        (sort, 'ellipse', (shoe,
                           np.stack([0.055 * focal / z[:, ankle], 0.035 * focal / z[:, ankle]],
                                    1)), (40.0, 35.0, 35.0), z[:, ankle] - 0.05, P_LEGS))
  return prims


def _torso_primitives(j2, z, focal, shirt, belt_colour) -> list:
  """Three bands from the shoulders to below the hips (depth graded), and a belt."""
  across = j2[:, _K.RSHOULDER] - j2[:, _K.LSHOULDER]
  u_sh = across / np.maximum(np.linalg.norm(across, axis=-1, keepdims=True), 1e-6)
  up_img = np.stack([u_sh[:, 1], -u_sh[:, 0]], 1)
  up_img = np.where(up_img[:, 1:2] > 0, -up_img, up_img)
  z_top, z_bottom = z[:, _K.NECK], 0.5 * (z[:, _K.RHIP] + z[:, _K.LHIP])
  pad_sh = (0.045 * focal / z_top)[:, None]
  lift = (0.02 * focal / z_top)[:, None]
  hip_axis = j2[:, _K.RHIP] - j2[:, _K.LHIP]
  u_hip = hip_axis / np.maximum(np.linalg.norm(hip_axis, axis=-1, keepdims=True), 1e-6)
  pad_hip = (0.035 * focal / z_bottom)[:, None]
  drop = (0.06 * focal / z_bottom)[:, None]
  top = (j2[:, _K.RSHOULDER] + u_sh * pad_sh + up_img * lift,
         j2[:, _K.LSHOULDER] - u_sh * pad_sh + up_img * lift)
  bottom = (j2[:, _K.RHIP] + u_hip * pad_hip - up_img * drop,
            j2[:, _K.LHIP] - u_hip * pad_hip - up_img * drop)
  torso_sort = 0.5 * (z[:, _K.NECK] + z[:, _K.RHIP]) + 0.05
  prims = []
  for k in range(3):
    a, b = k / 3.0, (k + 1) / 3.0
    quad = np.stack([
        top[0] + a * (bottom[0] - top[0]), top[1] + a * (bottom[1] - top[1]), top[1] + b *
        (bottom[1] - top[1]), top[0] + b * (bottom[0] - top[0])
    ], 1)
    zz = z_top + 0.5 * (a + b) * (z_bottom - z_top) - 0.1  # chest surface
    prims.append((torso_sort, 'polygon', (quad,), shirt * (1.0 - 0.04 * k), zz, P_TORSO))
  belt = np.stack([bottom[0], bottom[1]], 1) + (up_img * 0.07 * focal / z_bottom[:, None])[:, None]
  prims.append((torso_sort, 'line', (belt[:, 0], belt[:, 1],
                                     np.maximum(1, (0.02 * focal / z_bottom).astype(np.int64))),
                belt_colour, None, None))
  return prims


def _head_primitives(j2, z, h2, hz, focal, skin, hair, eye_colour, mouth_colour) -> list:
  """Neck, hair, face (it turns with the head), eyes, mouth."""
  n = len(j2)
  head_sort = hz[:, 0] + 0.02
  hpx = focal / hz[:, 0]
  prims = [(head_sort, 'capsule', (j2[:, _K.NECK], h2[:, 0], 0.045 * focal / z[:, _K.NECK],
                                   0.04 * hpx), skin * 0.9, z[:, _K.NECK] - 0.04, P_NECK)]
  prims.append((head_sort, 'ellipse', (h2[:, 0] - np.stack([np.zeros(n), 0.012 * hpx], 1),
                                       np.stack([0.085 * hpx, 0.115 * hpx],
                                                1)), hair, hz[:, 0] - 0.02, P_HEAD))
  face = (0.15 * (h2[:, 1] + h2[:, 2]) + 0.3 * j2[:, _K.NOSE] + 0.4 * h2[:, 0] -
          np.stack([np.zeros(n), 0.01 * hpx], 1))
  prims.append((head_sort, 'ellipse', (face, np.stack([0.075 * hpx, 0.102 * hpx],
                                                      1)), skin, hz[:, 0] - 0.08, P_HEAD))
  for e in (1, 2):
    prims.append(
        (head_sort, 'dot', (h2[:, e], np.maximum(0.009 * hpx,
                                                 1.0 / canvas_lib.ONE)), eye_colour, None, None))
  mouth = j2[:, _K.NOSE] + np.stack([np.zeros(n), 0.035 * hpx], 1)
  half = np.stack([0.02 * hpx, np.zeros(n)], 1)
  prims.append((head_sort, 'line', (mouth - half, mouth + half, np.ones(n, np.int64)), mouth_colour,
                None, None))
  return prims


def _arm_primitives(j2, z, focal, subject, skin, sleeve_colour) -> list:
  """Upper arm in 2 pieces, forearm in 3, sleeve or skin per piece."""
  prims = []
  for side, (sh, el, wr, part_u, part_f, _) in _ARMS.items():
    for segment, a, b, r0, r1, part, pieces in (('upper', sh, el, 0.05, 0.043, part_u, 2),
                                                ('fore', el, wr, 0.038, 0.029, part_f, 3)):
      for k in range(pieces):
        t0, t1 = k / pieces, (k + 1) / pieces
        a2 = j2[:, a] + t0 * (j2[:, b] - j2[:, a])
        b2 = j2[:, a] + t1 * (j2[:, b] - j2[:, a])
        za = z[:, a] + t0 * (z[:, b] - z[:, a])
        zb = z[:, a] + t1 * (z[:, b] - z[:, a])
        ra, rb = r0 + t0 * (r1 - r0), r0 + t1 * (r1 - r0)
        covered = _sleeve(subject, segment, 0.5 * (t0 + t1))
        extra = 0.005 if covered else 0.0
        prims.append((0.5 * (za + zb), 'capsule', (a2, b2, (ra + extra) * focal / za,
                                                   (rb + extra) * focal / zb),
                      sleeve_colour if covered else skin * 0.97, 0.5 * (za + zb) - ra, part))
  return prims


# ------------------------------------------------------------------ hands --


class _HandPlan(NamedTuple):
  """How one hand is drawn in every frame."""
  index: int  # 0 left, 1 right
  wrist: int  # model keypoint of the wrist
  part: int
  finger: np.ndarray  # [T, 2] image direction of the fingers
  thumb: np.ndarray  # [T, 2] image direction of the thumb
  keys: list  # per frame: the `_HandShapes` key of its geometry


def _plan_hands(motion, subject, gesture, class_name, wrist_roll, palm_scale,
                hand_shape) -> list[_HandPlan]:
  """Orientation of each hand in the image, and which geometry each frame shows.

  Fills `hand_shape` [T, 2] with the OpenSign label each hand shows.
  """
  j2, j3 = motion['joints2d'].astype(np.float64), motion['joints3d'].astype(np.float64)
  z = j3[..., 2]
  n = len(j2)
  env = motion['envelope'].astype(np.float64)
  active_hands = SIDES if gesture.two_handed else (motion['handedness'],)
  plans = []
  for s_i, side in enumerate(SIDES):
    _, el, wr, _, _, part_h = _ARMS[side]
    forearm = j2[:, wr] - j2[:, el]
    length = np.linalg.norm(forearm, axis=-1)
    direction = forearm / np.maximum(length, 1e-6)[:, None]
    expected = subject['bones']['forearm'] * motion['focal_px'] / z[:, wr]
    # A forearm pointing at the camera has no image direction: fingers up.
    visible = motion_lib.smoothstep((length / np.maximum(expected, 1e-6) - 0.2) / 0.3)
    active = side in active_hands
    if active:
      mode_weight = 1.0 if gesture.finger_mode == 'forearm' else 0.0
      forearm_weight = 1.0 - env * (1.0 - mode_weight)
    else:
      forearm_weight = np.ones(n)
    w_f = (forearm_weight * visible)[:, None]
    up = np.stack([0.3 * direction[:, 0], -np.ones(n)], 1)
    up = up / np.linalg.norm(up, axis=-1, keepdims=True)
    finger = w_f * direction + (1.0 - w_f) * up
    finger = finger / np.maximum(np.linalg.norm(finger, axis=-1, keepdims=True), 1e-6)
    c, s_ = math.cos(wrist_roll[side]), math.sin(wrist_roll[side])
    finger = np.stack([c * finger[:, 0] - s_ * finger[:, 1], s_ * finger[:, 0] + c * finger[:, 1]],
                      1)
    # Palm to the camera: a right hand's thumb points to the body midline.
    outward = -1.0 if side == 'right' else 1.0
    thumb = np.stack([-finger[:, 1], finger[:, 0]], 1) * (-outward)
    keys = []
    for i in range(n):
      if active:
        # Blend weights quantized to 1/16: smooth enough, and cacheable.
        mix = round(16 * float(motion['hand_mix'][i])) / 16
        form = round(16 * min(1.0, env[i] / 0.6)) / 16
        if class_name == 'come_here':
          label = '5' if mix < 0.3 else ('A' if mix > 0.7 else 'None')
        else:
          label = gesture.hand_shape
        hand_shape[i, s_i] = label if env[i] >= 0.6 else 'None'
        keys.append((side, mix, form, round(16 * (1.0 + env[i] * (palm_scale - 1.0))) / 16))
      else:
        keys.append((side, 'relaxed'))
    plans.append(_HandPlan(s_i, wr, part_h, finger, thumb, keys))
  return plans


class _HandShapes:
  """The hand geometries of one video, cached by (side, mix, form, palm scale)."""

  def __init__(self, rng, gesture, class_name, subject):
    # Drawn in this order from the render stream: both gesture hands, then
    # the open and the closed hand of come_here.
    self.gesture_pose = {
        s: hand_model.sample_hand_pose(rng, gesture.hand_shape, subject) for s in SIDES
    }
    self.open_pose = hand_model.sample_hand_pose(rng, '5', subject)
    self.fist_pose = hand_model.sample_hand_pose(rng, 'A', subject)
    self.relaxed = hand_model.relaxed_pose()
    self.come_here = class_name == 'come_here'
    self.subject = subject
    self._cache = {}

  def geometry(self, key) -> dict:
    geometry = self._cache.get(key)
    if geometry is None:
      if key[1] == 'relaxed':
        pose, scale = self.relaxed, 0.6
      else:
        side, mix, form, scale = key
        shape = (hand_model.blend_poses(self.open_pose, self.fist_pose, mix)
                 if self.come_here else self.gesture_pose[side])
        pose = hand_model.blend_poses(self.relaxed, shape, form)
      geometry = hand_model.hand_geometry(pose, self.subject, palm_scale=scale)
      self._cache[key] = geometry
    return geometry


# ------------------------------------------------------------------ frames --


def _draw_frame(canvas, i, prims, plans, shapes, j2, z, focal, skin, crease_seed,
                hand_joints) -> None:
  """Paints frame i far to near; writes the hands' joints into `hand_joints[i]`."""
  items = [(float(sort[i]), p) for p in prims for sort in (p[0],)]
  for plan in plans:
    items.append((float(z[i, plan.wrist]) - 0.01, plan))
  items.sort(key=lambda item: -item[0])
  for _, p in items:
    if isinstance(p, _HandPlan):
      wr = p.wrist
      hand_joints[i, p.index] = hand_model.draw_hand(canvas, shapes.geometry(p.keys[i]), j2[i, wr],
                                                     p.finger[i], p.thumb[i], focal / z[i, wr],
                                                     z[i, wr], skin, p.part,
                                                     np.random.default_rng([crease_seed, p.index]))
      continue
    _, kind, args, colour, depth_m, part = p
    args = [arg[i] for arg in args]
    if kind == 'capsule':
      canvas.capsule(*args, colour, depth_m[i], part)
    elif kind == 'polygon':
      canvas.polygon(args[0], colour, depth_m[i], part)
    elif kind == 'ellipse':
      canvas.ellipse(args[0], args[1], 0.0, colour, depth_m[i], part)
    elif kind == 'line':
      cv2.line(canvas.rgb, canvas_lib.fix(args[0]), canvas_lib.fix(args[1]), colour, int(args[2]),
               lineType=cv2.LINE_AA, shift=canvas_lib.SHIFT)
    else:  # 'dot': colour only (eyes)
      cv2.circle(canvas.rgb, canvas_lib.fix(args[0]), max(int(args[1] * canvas_lib.ONE), 1), colour,
                 -1, cv2.LINE_AA, canvas_lib.SHIFT)


def _visibility(parts, points, hand_joints, width, height):
  """Which keypoints [P] and hand joints [2, 21] another part covers in a frame."""
  xy = np.round(points).astype(np.int64)
  inside = (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height)
  seen = np.zeros(len(points), np.int64)
  seen[inside] = parts[xy[inside, 1], xy[inside, 0]]
  occluded = ~_OWN_MASK[np.arange(len(points)), seen]
  hand_occluded = np.zeros((2, skeleton.NUM_HAND_21), bool)
  for s_i, side in enumerate(SIDES):
    hxy = np.round(hand_joints[s_i]).astype(np.int64)
    ok = (hxy[:, 0] >= 0) & (hxy[:, 0] < width) & (hxy[:, 1] >= 0) & (hxy[:, 1] < height)
    covered = np.zeros(len(hxy), np.int64)
    covered[ok] = parts[hxy[ok, 1], hxy[ok, 0]]
    hand_occluded[s_i] = ~_HAND_OWN[side][covered]
  return occluded, hand_occluded


_HOLE_KERNEL = np.ones((3, 3), np.uint8)


def _depth_frame(canvas, parts, look: _VideoLook, i: int) -> np.ndarray:
  """The encoded depth of frame i: the wall where nothing was drawn; Kinect holes at edges."""
  grey = cv2.LUT(canvas.index, _lut(isogd.encode_depth(np.asarray(canvas.depth_m)), np.uint8))
  np.copyto(grey, look.wall_grey, where=canvas.index == 0)
  edges = cv2.morphologyEx(parts, cv2.MORPH_GRADIENT, _HOLE_KERNEL) > 0
  h = i % len(look.holes_edge)
  grey[(edges & look.holes_edge[h]) | look.holes_any[h]] = 0
  return grey


def render_video(seed: int, subject: dict, class_name: str, video_index: int,
                 motion: dict | None = None, room: np.ndarray | None = None, **motion_kw) -> dict:
  """Renders one video: RGB frames, depth frames, hands and visibility.

  Args:
    seed, subject, class_name, video_index, **motion_kw: as
      `motion.sample_motion`.
    motion: a precomputed `sample_motion(...)` result for the same arguments.
    room: the subject's room texture (`subject_room`).

  Returns:
    dict: motion (the `sample_motion` dict), rgb uint8 [T, H, W, 3],
    depth_grey uint8 [T, H, W] (`isogd.encode_depth`), hand_joints2d float32
    [T, 2, 21, 2] (left, right; clean), hand_shape [T, 2] str (OpenSign
    label shown, 'None' for relaxed / transitional), occluded bool [T, 19]
    (model keypoints + head points covered by another part), hand_occluded
    bool [T, 2, 21].
  """
  if motion is None:
    motion = motion_lib.sample_motion(seed, subject, class_name, video_index, **motion_kw)
  index = motion_lib.class_index(class_name)
  gesture = motion_lib.GESTURES[index]
  rng = seeding.rng(seed, seeding.DYNAMIC_RENDER, subject['index'], index, video_index)
  width, height, focal = motion['width'], motion['height'], motion['focal_px']
  if room is None:
    room = subject_room(subject, width, height)
  look = _video_look(rng, subject, motion, room)
  colour_map = _colour_mapper(look)

  n = len(motion['angles'])
  j2, j3 = motion['joints2d'].astype(np.float64), motion['joints3d'].astype(np.float64)
  h2, h3 = motion['head2d'].astype(np.float64), motion['head3d'].astype(np.float64)
  z, hz = j3[..., 2], h3[..., 2]  # [T, 14], [T, 5]
  skin = np.asarray(subject['skin_rgb']) * rng.uniform(0.95, 1.05)
  shirt = np.asarray(subject['shirt_rgb'])
  trousers = np.asarray(subject['trousers_rgb'])
  shapes = _HandShapes(rng, gesture, class_name, subject)
  wrist_roll = {s: np.radians(rng.normal(0.0, 6.0)) for s in SIDES}
  crease_seed = int(rng.integers(0, 2**31))
  palm_scale = 0.55 if class_name == 'clap' else 1.0

  prims = (_leg_primitives(j2, z, focal, trousers) +
           _torso_primitives(j2, z, focal, shirt, colour_map(trousers * 0.6)) +
           _head_primitives(j2, z, h2, hz, focal, skin, np.asarray(subject['hair_rgb']),
                            colour_map((30.0, 25.0, 25.0)), colour_map(skin * 0.6)) +
           _arm_primitives(j2, z, focal, subject, skin, shirt * 0.92))
  hand_shape = np.full((n, 2), 'None', dtype='<U4')
  plans = _plan_hands(motion, subject, gesture, class_name, wrist_roll, palm_scale, hand_shape)

  rgb_frames = np.empty((n, height, width, 3), np.uint8)
  depth_frames = np.empty((n, height, width), np.uint8)
  hand_joints = np.zeros((n, 2, skeleton.NUM_HAND_21, 2), np.float32)
  occluded = np.zeros((n, NUM_POINTS), bool)
  hand_occluded = np.zeros((n, 2, skeleton.NUM_HAND_21), bool)
  canvas = canvas_lib.IndexCanvas(look.background.copy(), colour_map)
  for i in range(n):
    canvas.reset(look.background)
    _draw_frame(canvas, i, prims, plans, shapes, j2, z, focal, skin, crease_seed, hand_joints)
    parts = cv2.LUT(canvas.index, _lut(canvas.parts, np.uint8))
    occluded[i], hand_occluded[i] = _visibility(parts, np.concatenate([j2[i], h2[i]], axis=0),
                                                hand_joints[i], width, height)
    depth_frames[i] = _depth_frame(canvas, parts, look, i)
    image = canvas.rgb
    if look.blur > 0:
      image = cv2.GaussianBlur(image, (3, 3), look.blur)
    k = int(rng.integers(0, len(look.noise_add)))
    rgb_frames[i] = cv2.subtract(cv2.add(image, look.noise_add[k]), look.noise_sub[k])

  return {
      'motion': motion, 'rgb': rgb_frames, 'depth_grey': depth_frames, 'hand_joints2d': hand_joints,
      'hand_shape': hand_shape, 'occluded': occluded, 'hand_occluded': hand_occluded
  }
