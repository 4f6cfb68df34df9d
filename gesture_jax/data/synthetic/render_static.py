"""Renders one RGB-D still frame of a person signing with one hand (synthetic OpenSign).

A frame shows a person (torso, head, one arm hanging) raising one forearm
with an articulated hand (`hand_model`) that makes an OpenSign sign, in
front of the subject's textured wall. `render_frame` does it in the order a
reader would: place the forearm, build the body around it, paint the wall,
the body, the gesturing arm and the hand (far to near, `canvas.Canvas`),
apply the sensor (Kinect-like depth, lighting and blur), and report
OpenPose-like keypoints and the true geometry.

Geometry (metres, pinhole camera with `focal_px`, principal point at
(width / 2, height / 2)): the hand is at `HAND_DEPTH_M` (SPEC 2.1), the body
0.05-0.35 m behind it, the wall at 2.5-4 m (`WALL_DEPTH_M`). The gesturing
forearm points up within +-40 deg of vertical (wrist above elbow, so the
thesis does not report `None` from the lower quadrants, ch. 3.3) and the
hand's centre lies about 1/3 of the forearm beyond the wrist, where the
thesis looks for it (ch. 3.2.2): forearm length is ~1.37 x hand length, so
the extension lands mid-hand, and a square of side focal_px x 0.25 m /
depth (`hands.HAND_EXTENT_M`) holds the hand. Depth is in millimetres
(`opensign_io.DEPTH_UNIT`), with Kinect-like noise and invalid pixels (0 or
inf).

    >>> from gesture_jax.data.synthetic import render_static, subjects
    >>> subject = subjects.static_subject(seed=0, subject_index=0)
    >>> frame = render_static.render_frame(np.random.default_rng(1), subject, 'L', 'right')
    >>> frame['rgb'].shape, frame['depth'].shape    # (240, 320, 3) (240, 320)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np

from gesture_jax.data import opensign_io
from gesture_jax.data.synthetic import canvas as canvas_lib
from gesture_jax.data.synthetic import hand_model
from gesture_jax.data.synthetic import subjects as subjects_lib
from gesture_jax.pose import hands as hands_lib
from gesture_jax.pose import skeleton

SIDES = ('left', 'right')
# The default camera: 320 x 240, focal length 336 px (about 51 deg across).
WIDTH, HEIGHT, FOCAL_PX = 320, 240, 336.0
HAND_DEPTH_M = (1.0, 2.0)  # SPEC 2.1: the hand 1.0-2.0 m from the camera
WALL_DEPTH_M = (2.5, 4.0)  # SPEC 2.1: the textured background farther away
MAX_FOREARM_ANGLE_DEG = 40.0  # the raised forearm within +-40 deg of vertical
# Where the hand centre may go: its box inside the image by this share of
# its side, and the elbow inside by enough that the keypoint jitter keeps
# it there.
_BOX_MARGIN = 0.55
_ELBOW_MARGIN_PX = 8.0
_MM = canvas_lib.MM_PER_M

# Part labels (render_frame's 'labels').
PART_BACKGROUND, PART_BODY, PART_OTHER_ARM, PART_FOREARM, PART_HAND, PART_OTHER_HAND = range(6)

# ----------------------------------------------------------- the camera --


def _forearm_window(angle, forearm_px, margin, width, height):
  """Where the hand centre may lie for a forearm at `angle` (rad from vertical).

  Returns:
    (low [2], high [2], up [2]): the centre's allowed box and the forearm's
    image direction (wrist - elbow, unit). Empty when any low > high.
  """
  up = np.array([np.sin(angle), -np.cos(angle)])
  # The elbow: 4/3 of the forearm's image length behind the centre (ch. 3.2.2).
  back = -up * forearm_px * 4.0 / 3.0
  low = np.maximum([margin, margin], np.array([_ELBOW_MARGIN_PX, _ELBOW_MARGIN_PX]) - back)
  high = np.minimum([width - margin, height - margin],
                    np.array([width, height]) - _ELBOW_MARGIN_PX - back)
  return low, high, up


def check_camera(width: int, height: int, focal_px: float) -> None:
  """Checks that every frame of this camera can hold the nearest, largest hand.

  The tightest frame has the hand at the near end of `HAND_DEPTH_M`, the
  longest forearm of `subjects.HAND_LENGTH_M` x `subjects.FOREARM_PER_HAND`,
  held upright or at +-`MAX_FOREARM_ANGLE_DEG`. If it fits at every angle,
  every frame finds its place at the first draw.

  Raises:
    ValueError: naming the argument (width, height or focal_px) and the
      smallest size that works.
  """
  for name, value in (('width', width), ('height', height), ('focal_px', focal_px)):
    if not value > 0:
      raise ValueError(f'{name} must be > 0, got {value}')
  depth = HAND_DEPTH_M[0]
  forearm_m = subjects_lib.HAND_LENGTH_M[1] * subjects_lib.FOREARM_PER_HAND[1]
  margin = _BOX_MARGIN * focal_px * hands_lib.HAND_EXTENT_M / depth
  reach = 4.0 / 3.0 * forearm_m * focal_px / depth  # centre -> elbow, upright
  slant = math.sin(math.radians(MAX_FOREARM_ANGLE_DEG))
  need = {
      'width': math.ceil(max(2 * margin, margin + _ELBOW_MARGIN_PX + slant * reach)),
      'height': math.ceil(max(2 * margin, margin + _ELBOW_MARGIN_PX + reach))
  }
  for name, value in (('width', width), ('height', height)):
    if value < need[name]:
      raise ValueError(
          f'{name} {value} is too small for a hand: a hand {depth} m from a camera with '
          f'focal_px={focal_px} needs width >= {need["width"]} and height >= '
          f'{need["height"]} (or a smaller focal_px)')


# ------------------------------------------------------------ the scene --


class _Arm(NamedTuple):
  """The gesturing forearm and hand: camera-frame points (m) and pixels."""
  hand_depth: float
  body_depth: float
  px_per_m: float  # image scale at the hand
  side_px: float  # SPEC 3 hand box side
  wrist: np.ndarray  # [3]
  elbow: np.ndarray  # [3]
  wrist_xy: np.ndarray  # [2]
  elbow_xy: np.ndarray  # [2]
  true_up: np.ndarray  # [2] unit, elbow -> wrist in the image
  hand_centre: np.ndarray  # [2] wrist + (wrist - elbow) / 3


def _place_forearm(rng, subject, width, height, focal_px, hand_depth_m=None) -> _Arm:
  """Draws the hand depth (unless given), the forearm tilt and angle, and the hand centre."""
  cx, cy = width / 2.0, height / 2.0
  length_f = subject['forearm_length_m']
  hand_depth = rng.uniform(*HAND_DEPTH_M)  # drawn either way: the same rng stream
  if hand_depth_m is not None:
    hand_depth = float(hand_depth_m)
  body_depth = hand_depth + rng.uniform(0.05, 0.35)
  px_per_m = focal_px / hand_depth
  side_px = focal_px * hands_lib.HAND_EXTENT_M / hand_depth
  tilt = np.radians(rng.uniform(0.0, 20.0))  # forearm towards camera
  margin = _BOX_MARGIN * side_px
  forearm_px = length_f * np.cos(tilt) * px_per_m
  for _ in range(100):
    angle = np.radians(rng.uniform(-MAX_FOREARM_ANGLE_DEG, MAX_FOREARM_ANGLE_DEG))
    low, high, up = _forearm_window(angle, forearm_px, margin, width, height)
    if np.any(low > high):
      continue
    centre = rng.uniform(low, high)
    wrist_xy = centre - up * forearm_px / 3.0
    wrist = np.array([(wrist_xy[0] - cx) * hand_depth / focal_px,
                      (wrist_xy[1] - cy) * hand_depth / focal_px, hand_depth])
    elbow = wrist - length_f * np.array(
        [np.sin(angle) * np.cos(tilt), -np.cos(angle) * np.cos(tilt), -np.sin(tilt)])
    elbow_xy = canvas_lib.project(elbow, focal_px, cx, cy)
    if (_ELBOW_MARGIN_PX <= elbow_xy[0] <= width - _ELBOW_MARGIN_PX and
        _ELBOW_MARGIN_PX <= elbow_xy[1] <= height - _ELBOW_MARGIN_PX):
      break
  else:
    raise ValueError(f'cannot fit a forearm of {length_f:.3f} m at {hand_depth:.2f} m '
                     f'into a {width}x{height} image with focal_px={focal_px}')
  true_up = (wrist_xy - elbow_xy) / np.hypot(*(wrist_xy - elbow_xy))
  hand_centre = wrist_xy + (wrist_xy - elbow_xy) / 3.0  # ch. 3.2.2
  return _Arm(hand_depth, body_depth, px_per_m, side_px, wrist, elbow, wrist_xy, elbow_xy, true_up,
              hand_centre)


def _body_points(rng, arm: _Arm, subject, outward) -> dict:
  """Camera-frame points of the body around the placed forearm (metres)."""
  length_u = subject['upper_arm_length_m']
  length_f = subject['forearm_length_m']
  elbow = arm.elbow
  # Upper arm from the elbow up (and inwards) to the shoulder at body depth.
  dz = np.clip(arm.body_depth - elbow[2], -0.8 * length_u, 0.8 * length_u)
  in_plane = np.sqrt(length_u**2 - dz**2)
  beta = np.radians(rng.uniform(0.0, 75.0))
  shoulder = elbow + np.array([-outward * np.sin(beta) * in_plane, -np.cos(beta) * in_plane, dz])
  shoulder_half = subject['shoulder_half_width_m']
  neck = shoulder + np.array([-outward * shoulder_half, -0.03, 0.0])
  other_shoulder = neck + np.array([-outward * shoulder_half, 0.03, 0.0])
  gamma = np.radians(rng.uniform(0.0, 20.0))
  other_elbow = other_shoulder + length_u * np.array([-outward * np.sin(gamma), np.cos(gamma), 0.0])
  gamma2 = np.radians(rng.uniform(-5.0, 25.0))
  other_wrist = other_elbow + length_f * np.array([-outward * np.sin(gamma2), np.cos(gamma2), 0.0])
  head = neck + np.array([0.0, -0.15, 0.0])
  mid_hip = neck + np.array([0.0, 0.52, 0.0])
  return {
      'shoulder': shoulder, 'body_z': shoulder[2], 'neck': neck, 'other_shoulder': other_shoulder,
      'other_elbow': other_elbow, 'other_wrist': other_wrist, 'head': head, 'mid_hip': mid_hip,
      'hips': [mid_hip + np.array([-0.11, 0.0, 0.0]), mid_hip + np.array([0.11, 0.0, 0.0])]
  }


def _wall_canvas(rng, subject, room, width, height) -> canvas_lib.Canvas:
  """The canvas with the room's wall painted: a crop of the texture, a tilted depth plane."""
  rgb = canvas_lib.crop_room(rng, room, height, width)
  wall = canvas_lib.tilted_wall(subject['wall_depth_m'] + rng.normal(0, 0.05),
                                subject['wall_tilt_m'], height, width)
  wall = np.clip(wall, *WALL_DEPTH_M)
  depth = (wall * _MM).astype(np.float32)
  return canvas_lib.Canvas(rgb, depth, np.zeros((height, width), np.uint8))


class _Camera(NamedTuple):
  focal_px: float
  cx: float
  cy: float

  def img(self, point):
    return canvas_lib.project(point, self.focal_px, self.cx, self.cy)

  def px(self, metres, z):
    return metres * self.focal_px / z


# -------------------------------------------------------------- painting --


def _draw_body(canvas, rng, cam: _Camera, pts: dict, subject, side, outward, skin) -> dict:
  """Legs, torso, neck, head, eyes and the hanging arm and hand (far to near).

  Returns:
    pixels of the points the keypoints need: eyes, other_elbow_xy,
    other_wrist_xy, other_hand [21, 2].
  """
  img, px = cam.img, cam.px
  body_z = pts['body_z']
  hips = pts['hips']
  shirt = np.asarray(subject['shirt_rgb'])
  trousers = np.asarray(subject['trousers_rgb'])
  shoulder, other_shoulder = pts['shoulder'], pts['other_shoulder']
  right_sh, left_sh = (shoulder, other_shoulder) if side == 'right' else (other_shoulder, shoulder)
  torso = [
      right_sh + (-0.04, 0.02, 0), left_sh + (0.04, 0.02, 0), hips[1] + (0.04, 0, 0),
      hips[0] + (-0.04, 0, 0)
  ]
  legs = [
      hips[0] + (-0.04, 0, 0), hips[1] + (0.04, 0, 0), hips[1] + (0.06, 0.9, 0),
      hips[0] + (-0.06, 0.9, 0)
  ]
  canvas.polygon(img(np.array(legs)), trousers, body_z + 0.02, PART_BODY)
  canvas.polygon(img(np.array(torso)), shirt, body_z, PART_BODY)
  neck, head = pts['neck'], pts['head']
  canvas.capsule(img(neck), img(neck + (0, -0.08, 0)), px(0.05, body_z), px(0.045, body_z),
                 skin * 0.9, body_z + 0.01, PART_BODY)
  hair = np.asarray(subject['hair_rgb'])
  head_xy = img(head)
  canvas.ellipse(head_xy + (0, -px(0.012, body_z)), (px(0.082, body_z), px(0.108, body_z)), 0.0,
                 hair, body_z, PART_BODY)
  canvas.ellipse(head_xy + (0, px(0.012, body_z)), (px(0.07, body_z), px(0.095, body_z)), 0.0, skin,
                 body_z - 0.02, PART_BODY)
  eyes = [img(head + (-0.032, -0.005, -0.07)), img(head + (0.032, -0.005, -0.07))]
  for eye in eyes:
    cv2.circle(canvas.rgb, canvas_lib.fix(eye), max(int(px(0.008, body_z) * canvas_lib.ONE), 1),
               (30.0, 25.0, 25.0), -1, cv2.LINE_AA, canvas_lib.SHIFT)
  sleeve_colour = shirt * 0.92
  # The other arm, hanging.
  oz = other_shoulder[2]
  other_elbow, other_wrist = pts['other_elbow'], pts['other_wrist']
  o_elbow_xy, o_wrist_xy = img(other_elbow), img(other_wrist)
  canvas.capsule(img(other_shoulder), o_elbow_xy, px(0.05, oz), px(0.042, oz),
                 sleeve_colour if subject['sleeve'] != 'short' else skin, oz, PART_OTHER_ARM)
  canvas.capsule(
      img(other_shoulder),
      img(other_shoulder + (other_elbow - other_shoulder) *
          (subject['sleeve_end'] if subject['sleeve'] == 'short' else 1.0)), px(0.052, oz),
      px(0.045, oz), sleeve_colour, oz, PART_OTHER_ARM)
  canvas.capsule(o_elbow_xy, o_wrist_xy, px(0.037, oz), px(0.028, oz),
                 sleeve_colour if subject['sleeve'] == 'long' else skin, oz, PART_OTHER_ARM)
  o_dir = (o_wrist_xy - o_elbow_xy) / max(np.hypot(*(o_wrist_xy - o_elbow_xy)), 1e-6)
  o_thumb = np.array([-o_dir[1], o_dir[0]]) * (-outward)
  other_geometry = hand_model.hand_geometry(hand_model.relaxed_pose(), subject, palm_scale=0.6)
  other_hand = hand_model.draw_hand(canvas, other_geometry, o_wrist_xy, o_dir, o_thumb, px(1.0, oz),
                                    oz, skin, PART_OTHER_HAND, rng)
  return {
      'eyes': eyes, 'other_elbow_xy': o_elbow_xy, 'other_wrist_xy': o_wrist_xy,
      'other_hand': other_hand
  }


def _draw_gesturing_arm(canvas, cam: _Camera, arm: _Arm, shoulder, subject, skin) -> None:
  """Upper arm and forearm of the gesturing side: sleeve over skin."""
  img, px = cam.img, cam.px
  body_z = shoulder[2]
  elbow, wrist = arm.elbow, arm.wrist
  sleeve_colour = np.asarray(subject['shirt_rgb']) * 0.92
  sh_xy, el_xy = img(shoulder), img(elbow)
  canvas.capsule(sh_xy, el_xy, px(0.05, body_z), px(0.042, elbow[2]),
                 sleeve_colour if subject['sleeve'] != 'short' else skin, 0.5 * (body_z + elbow[2]),
                 PART_FOREARM)
  if subject['sleeve'] == 'short':
    cut = sh_xy + (el_xy - sh_xy) * subject['sleeve_end']
    canvas.capsule(sh_xy, cut, px(0.053, body_z), px(0.047, body_z), sleeve_colour,
                   0.5 * (body_z + elbow[2]) - 0.005, PART_FOREARM)
  pieces = 4
  sleeve_end = subject['sleeve_end'] if subject['sleeve'] != 'short' else 0.0
  for k in range(pieces):
    t0, t1 = k / pieces, (k + 1) / pieces
    a3 = elbow + (wrist - elbow) * t0
    b3 = elbow + (wrist - elbow) * t1
    r0 = 0.037 + (0.027 - 0.037) * t0
    r1 = 0.037 + (0.027 - 0.037) * t1
    canvas.capsule(img(a3), img(b3), px(r0, a3[2]), px(r1, b3[2]), skin * 0.97,
                   0.5 * (a3[2] + b3[2]), PART_FOREARM)
    if t0 < sleeve_end:
      b3s = elbow + (wrist - elbow) * min(t1, sleeve_end)
      canvas.capsule(img(a3), img(b3s), px(r0 + 0.004, a3[2]), px(r1 + 0.004, b3s[2]),
                     sleeve_colour, 0.5 * (a3[2] + b3s[2]) - 0.004, PART_FOREARM)


def _draw_gesturing_hand(canvas, rng, arm: _Arm, subject, label, outward, skin) -> np.ndarray:
  """The signing hand at the wrist, turned a little about the forearm; its joints [21, 2]."""
  wrist_rotation = np.radians(rng.normal(0.0, 6.0))
  c, s = np.cos(wrist_rotation), np.sin(wrist_rotation)
  up = arm.true_up
  finger_dir = np.array([c * up[0] - s * up[1], s * up[0] + c * up[1]])
  # Palm to the camera: a right hand's thumb points to the body's midline
  # (image right of the hand), a left hand's to the image left.
  thumb_dir = np.array([-finger_dir[1], finger_dir[0]]) * (-outward)
  pose = hand_model.sample_hand_pose(rng, label, subject)
  geometry = hand_model.hand_geometry(pose, subject)
  return hand_model.draw_hand(canvas, geometry, arm.wrist_xy, finger_dir, thumb_dir, arm.px_per_m,
                              arm.hand_depth, skin, PART_HAND, rng)


# ------------------------------------------------------------- keypoints --


def _body_keypoints(rng, named: dict, gesturing: tuple, width, height, jitter) -> np.ndarray:
  """BODY_25 [25, 3]: jittered, some joints missed, the gesturing elbow and wrist kept."""
  body = np.zeros((skeleton.NUM_BODY_25, 3), np.float32)
  for joint, xy in named.items():
    xy = xy + rng.normal(0.0, jitter, 2)
    critical = joint in gesturing[1:]
    inside = 0 <= xy[0] <= width - 1 and 0 <= xy[1] <= height - 1
    # OpenPose misses some joints; the gesturing elbow and wrist are kept so
    # every frame is usable by the hand localizer.
    if inside and (critical or rng.random() > 0.03):
      body[joint] = (xy[0], xy[1], rng.uniform(0.6, 0.95))
  return body


def _hand_keypoints(rng, joints, strength, width, height, jitter) -> np.ndarray:
  """HAND_21 [21, 3] of a drawn hand; all zero when its wrist is outside the image."""
  kp = np.zeros((skeleton.NUM_HAND_21, 3), np.float32)
  if 0 <= joints[0, 0] <= width - 1 and 0 <= joints[0, 1] <= height - 1:
    xy = joints + rng.normal(0.0, 0.5 * jitter, joints.shape)
    conf = rng.uniform(0.5, 0.9, 21) * strength
    inside = ((xy[:, 0] >= 0) & (xy[:, 0] <= width - 1) & (xy[:, 1] >= 0) &
              (xy[:, 1] <= height - 1))
    kp[inside, :2] = xy[inside]
    kp[inside, 2] = conf[inside]
  return kp


def _named_joints(cam: _Camera, pts: dict, drawn: dict, arm: _Arm, side: str):
  """Pixels of the BODY_25 joints the frame shows, and the gesturing arm's joints."""
  img = cam.img
  head = pts['head']
  named = {
      skeleton.NOSE: img(head + (0, 0.015, -0.09)),
      skeleton.NECK: img(pts['neck']),
      skeleton.MIDHIP: img(pts['mid_hip']),
      skeleton.RHIP: img(pts['hips'][0]),
      skeleton.LHIP: img(pts['hips'][1]),
      skeleton.REYE: drawn['eyes'][0],
      skeleton.LEYE: drawn['eyes'][1],
      skeleton.REAR: img(head + (-0.075, 0.0, 0.0)),
      skeleton.LEAR: img(head + (0.075, 0.0, 0.0)),
  }
  right = (skeleton.RSHOULDER, skeleton.RELBOW, skeleton.RWRIST)
  left = (skeleton.LSHOULDER, skeleton.LELBOW, skeleton.LWRIST)
  gest, other = (right, left) if side == 'right' else (left, right)
  named.update({
      gest[0]: img(pts['shoulder']), gest[1]: arm.elbow_xy, gest[2]: arm.wrist_xy,
      other[0]: img(pts['other_shoulder']), other[1]: drawn['other_elbow_xy'],
      other[2]: drawn['other_wrist_xy']
  })
  return named, gest


# ---------------------------------------------------------------- a frame --


def render_frame(rng: np.random.Generator, subject: dict, label: str, side: str, *,
                 width: int = WIDTH, height: int = HEIGHT, focal_px: float = FOCAL_PX,
                 room: np.ndarray | None = None, hand_depth_m: float | None = None) -> dict:
  """Renders one RGB-D frame of `subject` signing `label` with hand `side`.

  The scene layout is drawn from `rng` before the hand pose, so one rng
  state gives the same person, pose and placement for every label (only
  the hand shape and the sensor noise differ).

  Args:
    rng: numpy Generator (e.g. `static_hands.frame_rng(...)`).
    subject: from `subjects.static_subject`.
    label: one of `opensign_io.CLASSES`.
    side: 'left' or 'right', the person's gesturing hand (a left hand is the
      mirror image of a right one).
    width, height, focal_px: pinhole camera, principal point (width / 2,
      height / 2).
    room: the subject's `canvas.room_background` (computed here if None).
    hand_depth_m: the hand's distance from the camera, metres (None: drawn
      from `HAND_DEPTH_M`); the rest of the layout is drawn from `rng` as
      without it, so one rng state at several depths is one person walking.

  Returns:
    dict with
      rgb: uint8 [height, width, 3];
      depth: float32 [height, width] in millimetres, 0 or inf where invalid;
      pose: float32 [25, 3] BODY_25 OpenPose keypoints (x, y, confidence),
        pixel jitter ~1-2 px, confidence 0.6-0.95, 0 outside the image;
      hand_left, hand_right: float32 [21, 3] (zeros if not visible);
      hand_mask: bool [height, width], visible pixels of the gesturing hand;
      labels: uint8 [height, width] part labels (`PART_*`);
      meta: JSON-ready dict: label, side, hand_center_xy (true wrist +
        (wrist - elbow) / 3), hand_side_px (SPEC 3 box side), hand_depth_m,
        hand_depth (mm), wrist_xy, elbow_xy (true), forearm_angle_deg (from
        vertical, + = image right), body_depth_m.
  """
  if label not in opensign_io.CLASSES:
    raise ValueError(f'unknown label {label!r}; expected one of {opensign_io.CLASSES}')
  if side not in SIDES:
    raise ValueError(f'side must be "left" or "right", got {side!r}')
  cam = _Camera(focal_px, width / 2.0, height / 2.0)
  # The person's right side is the image's left (the person faces us).
  outward = -1.0 if side == 'right' else 1.0

  if hand_depth_m is not None and not 0.3 <= hand_depth_m <= WALL_DEPTH_M[0] - 0.4:
    raise ValueError(f'hand_depth_m = {hand_depth_m} must be in [0.3, {WALL_DEPTH_M[0] - 0.4}] m '
                     '(in front of the body and the wall)')
  arm = _place_forearm(rng, subject, width, height, focal_px, hand_depth_m)
  pts = _body_points(rng, arm, subject, outward)
  if room is None:
    room = canvas_lib.room_background(subject, height, width)
  canvas = _wall_canvas(rng, subject, room, width, height)
  skin = np.asarray(subject['skin_rgb']) * rng.uniform(0.95, 1.05)
  drawn = _draw_body(canvas, rng, cam, pts, subject, side, outward, skin)
  _draw_gesturing_arm(canvas, cam, arm, pts['shoulder'], subject, skin)
  hand_joints = _draw_gesturing_hand(canvas, rng, arm, subject, label, outward, skin)
  hand_mask = canvas.labels == PART_HAND

  depth = canvas_lib.kinect_depth(rng, canvas.depth, canvas.labels)
  rgb = canvas_lib.camera_effects(rng, canvas.rgb)

  jitter = rng.uniform(1.0, 2.0)
  named, gesturing = _named_joints(cam, pts, drawn, arm, side)
  pose = _body_keypoints(rng, named, gesturing, width, height, jitter)
  hands = {side: _hand_keypoints(rng, hand_joints, 1.0, width, height, jitter)}
  other_side = SIDES[1 - SIDES.index(side)]
  hands[other_side] = _hand_keypoints(rng, drawn['other_hand'], 0.5, width, height, jitter)

  meta = {
      'label': label,
      'side': side,
      'hand_center_xy': [float(v) for v in arm.hand_centre],
      'hand_side_px': float(arm.side_px),
      'hand_depth_m': float(arm.hand_depth),
      'hand_depth': float(arm.hand_depth * _MM),
      'wrist_xy': [float(v) for v in arm.wrist_xy],
      'elbow_xy': [float(v) for v in arm.elbow_xy],
      'forearm_angle_deg': float(np.degrees(np.arctan2(arm.true_up[0], -arm.true_up[1]))),
      'body_depth_m': float(pts['body_z']),
  }
  return {
      'rgb': rgb, 'depth': depth, 'pose': pose, 'hand_left': hands['left'],
      'hand_right': hands['right'], 'hand_mask': hand_mask, 'labels': canvas.labels, 'meta': meta
  }
