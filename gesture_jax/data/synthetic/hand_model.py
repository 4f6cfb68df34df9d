"""The articulated 2D hand of the synthetic worlds: palm + thumb and 4 fingers x 3 segments.

Both generators draw the same hand: the static one in its still frames
(`render_static`), the upper-body one on the wrists of the moving body
(`render_body`). A hand is

1. a *pose*: joint angles in degrees, per OpenSign sign (`SIGN_POSES`, with
   personal style and jitter: `sample_hand_pose`), relaxed
   (`relaxed_pose`), or blended between two (`blend_poses`);
2. a *geometry*: the 21 joints (OpenPose hand order) and the drawing
   primitives in the hand's local frame (`hand_geometry`);
3. drawn onto a `canvas.Canvas` or `canvas.IndexCanvas` at a wrist position
   and orientation (`draw_hand`), which returns the joints in pixels.

Local frame: origin at the wrist, +y along the fingers, +x towards the
thumb; lengths in units of hand length (wrist crease to middle fingertip)
unless noted, from adult hand anthropometry. Class shapes follow ASL, palm
to the camera; the thesis picked look-alike groups on purpose (F/7/W and
A/L/Y, ch. 3.3).

    >>> pose = hand_model.sample_hand_pose(rng, 'L', subject)
    >>> geometry = hand_model.hand_geometry(pose, subject)
    >>> joints_px = hand_model.draw_hand(canvas, geometry, wrist_xy, finger_dir, thumb_dir,
    ...                                  px_per_m, depth_m, skin, part, rng)   # [21, 2]
"""

from __future__ import annotations

import cv2
import numpy as np

from gesture_jax.data import opensign_io
from gesture_jax.data.synthetic import canvas as canvas_lib
from gesture_jax.pose import skeleton

_PALM_LENGTH = 0.50  # wrist -> middle MCP
_FINGER_MCP_X = np.array([0.36, 0.12, -0.12, -0.35])  # x palm width
_FINGER_MCP_Y = np.array([0.96, 1.0, 0.97, 0.89])  # x palm length
_FINGER_LENGTH = 0.50 * np.array([0.93, 1.0, 0.95, 0.76])  # MCP -> tip
_PHALANX = np.array([0.45, 0.30, 0.25])  # proximal, middle, distal
_FINGER_RADIUS = 0.05 * np.array([1.0, 1.03, 0.97, 0.85])
_TAPER = np.array([1.0, 0.92, 0.84])
_THUMB_BASE = np.array([0.30, 0.12])  # (x palm width, y hand length)
_THUMB_LENGTH = np.array([0.18, 0.14, 0.115])  # metacarpal, proximal, distal
_THUMB_RADIUS = np.array([0.075, 0.058, 0.052])

EXTENDED = (0.0, 5.0, 5.0)  # straight finger, slight natural flexion (deg)
CURLED = (85.0, 100.0, 65.0)  # finger curled into the fist
_CURLED_SUM = sum(CURLED)
# Flexion limits of every finger joint (deg).
FLEX_RANGE = (-10.0, 110.0)


def finger_curl(flex: np.ndarray) -> np.ndarray:
  """Curl of each finger in [0, 1] (0 straight, 1 in a fist) from flexion [..., 4, 3] deg."""
  return np.asarray(flex).sum(axis=-1) / _CURLED_SUM


def _sign(flex, spread, thumb):
  return {
      'flex': np.array(flex, np.float64), 'spread': np.array(spread, np.float64), 'thumb': thumb
  }


# Per sign: flexion (MCP, PIP, DIP) of index, middle, ring, pinky; in-plane
# spread (deg, + towards the thumb); thumb either joint angles
# ('abduct' from the finger axis, 'flex' MCP/IP) or touching a fingertip.
SIGN_POSES = {
    # Fist, thumb straight up along the side of the index (ASL A).
    'A':
        _sign([CURLED] * 4, [4, 0, -4, -8], {'mode': 'angles', 'abduct': 16.0, 'flex': (0.0, 5.0)}),
    # Index and thumb touch in a circle, the other three fingers up and spread.
    'F':
        _sign([(40, 75, 45), EXTENDED, EXTENDED, EXTENDED], [6, 4, -6, -16],
              {'mode': 'touch', 'finger': 0, 'abduct': 40.0}),
    # Index up, the other fingers curl onto the thumb.
    'D':
        _sign([EXTENDED, (60, 95, 45), (60, 95, 45), (60, 95, 45)], [3, 0, -4, -8],
              {'mode': 'touch', 'finger': 1, 'abduct': 30.0}),
    # Index up, thumb out sideways, the rest in a fist.
    'L':
        _sign([EXTENDED, CURLED, CURLED, CURLED], [2, 0, -4, -8],
              {'mode': 'angles', 'abduct': 85.0, 'flex': (0.0, 0.0)}),
    # Index, middle, pinky up; ring finger touches the thumb.
    '7':
        _sign([EXTENDED, EXTENDED, (55, 80, 35), EXTENDED], [10, 2, -6, -18],
              {'mode': 'touch', 'finger': 2, 'abduct': 35.0}),
    # Open palm, fingers spread (stop).
    '5':
        _sign([EXTENDED] * 4, [14, 3, -9, -22],
              {'mode': 'angles', 'abduct': 62.0, 'flex': (0.0, 5.0)}),
    # Victory: index and middle in a V, thumb holds ring and pinky.
    '2':
        _sign([EXTENDED, EXTENDED, CURLED, CURLED], [13, -7, -4, -8],
              {'mode': 'touch', 'finger': 2, 'abduct': 25.0}),
    # Index, middle, ring up and spread; pinky touches the thumb.
    'W':
        _sign([EXTENDED, EXTENDED, EXTENDED, (55, 85, 35)], [12, 1, -10, -16],
              {'mode': 'touch', 'finger': 3, 'abduct': 30.0}),
    # Thumb and pinky out, the rest in a fist.
    'Y':
        _sign([CURLED, CURLED, CURLED, EXTENDED], [4, 0, -4, -30],
              {'mode': 'angles', 'abduct': 85.0, 'flex': (0.0, 0.0)}),
}
# Per-finger curl of each sign [9, 4], used to keep `None` poses away from the signs.
SIGN_CURL = np.stack([finger_curl(t['flex']) for t in SIGN_POSES.values()])
# A `None` pose differs from every sign by at least this much curl in at
# least one finger (1 = fully straight vs fully curled).
NONE_MIN_CURL_DISTANCE = 0.5

# ------------------------------------------------------------------- poses --


def _jittered(sign: dict, rng: np.random.Generator, subject: dict) -> dict:
  scale = subject['jitter_scale']
  flex = (sign['flex'] + np.asarray(subject['style_flex_deg']) +
          rng.normal(0.0, 6.0 * scale, (4, 3)))
  spread = (sign['spread'] + np.asarray(subject['style_spread_deg']) +
            rng.normal(0.0, 3.0 * scale, 4))
  thumb = dict(sign['thumb'])
  thumb['abduct'] = thumb['abduct'] + subject['style_thumb_deg'] + rng.normal(0, 5 * scale)
  if thumb['mode'] == 'angles':
    thumb['flex'] = tuple(np.asarray(thumb['flex']) + np.abs(rng.normal(0, 5 * scale, 2)))
  else:
    thumb['offset'] = rng.normal(0.0, 0.012, 2)  # touch point, x hand length
  return {'flex': np.clip(flex, *FLEX_RANGE), 'spread': spread, 'thumb': thumb}


def _none_pose(rng: np.random.Generator) -> dict:
  """A random or transitional pose that is clearly none of the signs."""
  signs = list(SIGN_POSES.values())
  for _ in range(100):
    if rng.random() < 0.5:
      # Random: each finger somewhere between straight and curled.
      curl = rng.uniform(0.0, 1.0, 4)
      flex = curl[:, None] * np.array(CURLED) + rng.normal(0, 8, (4, 3))
      spread = rng.uniform(-8, 8, 4) + np.array([8, 1, -6, -15])
    else:
      # Transitional: half-way between two signs.
      a, b = rng.choice(len(signs), 2, replace=False)
      ta, tb = signs[a], signs[b]
      t = rng.uniform(0.3, 0.7)
      flex = (1 - t) * ta['flex'] + t * tb['flex'] + rng.normal(0, 6, (4, 3))
      spread = (1 - t) * ta['spread'] + t * tb['spread']
    flex = np.clip(flex, *FLEX_RANGE)
    distance = np.abs(finger_curl(flex)[None, :] - SIGN_CURL).max(axis=1)
    if distance.min() >= NONE_MIN_CURL_DISTANCE:
      break
  thumb = {
      'mode': 'angles', 'abduct': float(rng.uniform(0, 90)), 'flex': tuple(rng.uniform(0, 60, 2))
  }
  return {'flex': flex, 'spread': spread, 'thumb': thumb}


def sample_hand_pose(rng: np.random.Generator, label: str, subject: dict) -> dict:
  """Joint angles (degrees) of one hand making `label`, with the subject's style and jitter.

  Args:
    rng: numpy Generator.
    label: an OpenSign label (`opensign_io.CLASSES`); 'None' draws a random
      or transitional pose unlike every sign.
    subject: a subject dict (`subjects.static_subject`): style and jitter.

  Returns:
    {'flex': [4, 3] MCP/PIP/DIP of index..pinky, 'spread': [4],
     'thumb': {'mode': 'angles' | 'touch', ...}}.
  """
  if label == 'None':
    return _none_pose(rng)
  if label not in SIGN_POSES:
    raise ValueError(f'unknown label {label!r}; expected one of {opensign_io.CLASSES}')
  return _jittered(SIGN_POSES[label], rng, subject)


def relaxed_pose() -> dict:
  """The hanging, non-gesturing hand (same keys as `sample_hand_pose`)."""
  return {
      'flex': np.array([(20.0, 30.0, 20.0)] * 4), 'spread': np.array([4.0, 0, -4, -8]),
      'thumb': {'mode': 'angles', 'abduct': 15.0, 'flex': (10.0, 10.0)}
  }


def blend_poses(a: dict, b: dict, w: float) -> dict:
  """Hand pose between `a` (w = 0) and `b` (w = 1).

  Angles blend linearly; a touching thumb cannot be blended with free thumb
  angles, so it switches at w = 0.5.
  """
  thumb_a, thumb_b = a['thumb'], b['thumb']
  if thumb_a['mode'] == thumb_b['mode'] == 'angles':
    thumb = {
        'mode': 'angles', 'abduct': (1 - w) * thumb_a['abduct'] + w * thumb_b['abduct'],
        'flex': tuple((1 - w) * np.asarray(thumb_a['flex']) + w * np.asarray(thumb_b['flex']))
    }
  else:
    thumb = thumb_b if w >= 0.5 else thumb_a
  return {
      'flex': (1 - w) * a['flex'] + w * b['flex'],
      'spread': (1 - w) * a['spread'] + w * b['spread'], 'thumb': thumb
  }


# ---------------------------------------------------------------- geometry --


def _finger_chain(base, spread_deg, lengths, flex_deg):
  """Joints of one finger in 2D (projected) and their offsets to the camera.

  Flexion rotates each segment out of the hand plane towards the camera
  (the palm faces it), so its image is foreshortened by cos(cumulative
  angle) and points back to the wrist beyond 90 degrees, as in a fist.
  """
  direction = np.array([np.sin(np.radians(spread_deg)), np.cos(np.radians(spread_deg))])
  cumulative = np.radians(np.cumsum(flex_deg))
  steps = lengths * np.cos(cumulative)
  rises = lengths * np.sin(cumulative)
  joints = base + np.concatenate([[0.0], np.cumsum(steps)])[:, None] * direction
  z = np.concatenate([[0.0], np.cumsum(rises)])
  return joints, z, cumulative


def _thumb_touch(base, abduct_deg, lengths, target):
  """Thumb joints whose tip reaches `target` (two-bone IK beyond the metacarpal)."""
  a = np.radians(abduct_deg)
  mcp = base + lengths[0] * np.array([np.sin(a), np.cos(a)])
  delta = target - mcp
  dist = float(np.hypot(*delta))
  l1, l2 = lengths[1], lengths[2]
  unit = delta / max(dist, 1e-9)
  if dist >= l1 + l2 or dist < 1e-9:
    ip = mcp + l1 * unit
    tip = mcp + (l1 + l2) * unit
  else:
    dist = max(dist, abs(l1 - l2) + 1e-6)
    along = (l1 * l1 - l2 * l2 + dist * dist) / (2 * dist)
    across = np.sqrt(max(l1 * l1 - along * along, 0.0))
    normal = np.array([-unit[1], unit[0]])
    # Bend outwards/distally, the way a thumb bulges when it meets a finger.
    if normal @ np.array([0.5, 1.0]) < 0:
      normal = -normal
    ip = mcp + along * unit + across * normal
    tip = target
  return np.stack([base, mcp, ip, tip])


def _thumb(pose: dict, palm_w: float, length: float, finger_tips: list):
  """Thumb joints [4, 2] and their offsets to the camera [4] (metres)."""
  thumb = pose['thumb']
  base = np.array([_THUMB_BASE[0] * palm_w, _THUMB_BASE[1] * length])
  lengths = _THUMB_LENGTH * length
  if thumb['mode'] == 'touch':
    target, target_z = finger_tips[thumb['finger']]
    target = target + np.asarray(thumb.get('offset', (0.0, 0.0))) * length
    pts = _thumb_touch(base, thumb['abduct'], lengths, target)
    # In front of the finger it holds.
    zs = np.array([0.0, 0.3, 0.7, 1.0]) * target_z + np.array([0, 0.004, 0.008, 0.01])
  else:
    a = np.radians(thumb['abduct'])
    f1, f2 = np.radians(thumb['flex'])
    angles = np.array([a, a - f1, a - f1 - f2])
    # Thumb flexion swings it across the palm, mostly in the image plane.
    shorten = np.cos(0.3 * np.array([0.0, f1, f1 + f2]))
    steps = (lengths * shorten)[:, None] * np.stack([np.sin(angles), np.cos(angles)], axis=1)
    pts = base + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    # A free thumb is in front of curled fingers (the thumb of A lies on the
    # side of the fist, not under it).
    zs = np.array([0.0, 0.02, 0.04, 0.05])
  return pts, zs


def hand_geometry(pose: dict, subject: dict, palm_scale: float = 1.0) -> dict:
  """2D joints and drawing primitives of a hand in its local frame.

  Args:
    pose: from `sample_hand_pose` (or `relaxed_pose`, `blend_poses`).
    subject: a subject dict: hand_length_m, palm_width, finger_thickness.
    palm_scale: palm width factor (< 1 for a hand seen from the side).

  Returns:
    dict with 'joints' [21, 2] (metres, OpenPose hand order; x towards the
    thumb, y along the fingers, wrist at 0), 'z' [21] (metres towards the
    camera), 'palm' [P, 2] polygon, 'capsules' list of (joint_a, joint_b,
    radius_a, radius_b, z, facing) in metres, 'curl' [4].
  """
  length = subject['hand_length_m']
  palm_w = subject['palm_width'] * length * palm_scale
  palm_l = _PALM_LENGTH * length
  thick = subject['finger_thickness']
  joints = np.zeros((21, 2))
  z = np.zeros(21)
  capsules = []
  finger_tips = []
  for f in range(4):
    base = np.array([_FINGER_MCP_X[f] * palm_w, _FINGER_MCP_Y[f] * palm_l])
    seg = _FINGER_LENGTH[f] * length * _PHALANX
    pts, zs, cum = _finger_chain(base, pose['spread'][f], seg, pose['flex'][f])
    idx = skeleton.HAND_FINGERS[f + 1]
    joints[list(idx)] = pts
    z[list(idx)] = zs
    finger_tips.append((pts[3], zs[3]))
    radius = _FINGER_RADIUS[f] * length * thick * _TAPER
    for s in range(3):
      capsules.append((idx[s], idx[s + 1], radius[s], radius[s] * 0.95, 0.5 * (zs[s] + zs[s + 1]),
                       float(cum[s])))
  pts, zs = _thumb(pose, palm_w, length, finger_tips)
  joints[list(skeleton.HAND_THUMB)] = pts
  z[list(skeleton.HAND_THUMB)] = zs
  radius = _THUMB_RADIUS * length * thick
  idx = skeleton.HAND_THUMB
  # The metacarpal (thenar) lies under the palm: drawn before it (z = -inf).
  capsules.append((idx[0], idx[1], radius[0], radius[0] * 0.8, -np.inf, 0.0))
  for s in (1, 2):
    capsules.append(
        (idx[s], idx[s + 1], radius[s], radius[s] * 0.9, 0.5 * (zs[s] + zs[s + 1]) + 0.005, 0.0))
  mcp = joints[[5, 9, 13, 17]]
  top = mcp + np.array([0.0, 0.03 * length])
  palm = np.array([(-0.40 * palm_w, 0.0), (0.38 * palm_w, 0.0), (0.52 * palm_w, 0.15 * length),
                   (0.50 * palm_w, 0.30 * length), (0.47 * palm_w, mcp[0, 1] * 0.97), *top,
                   (-0.50 * palm_w, mcp[3, 1] * 0.97), (-0.50 * palm_w, 0.25 * length),
                   (-0.45 * palm_w, 0.08 * length)])
  return {
      'joints': joints, 'z': z, 'palm': palm, 'capsules': capsules,
      'curl': finger_curl(pose['flex'])
  }


# ----------------------------------------------------------------- drawing --


def draw_hand(canvas, geometry: dict, wrist_xy, finger_dir, thumb_dir, px_per_m: float,
              depth_m: float, skin, part: int, rng: np.random.Generator) -> np.ndarray:
  """Draws a hand, far parts first; returns its 21 joints in image pixels.

  Args:
    canvas: a `canvas.Canvas` or `canvas.IndexCanvas`.
    geometry: from `hand_geometry`.
    wrist_xy: [2] wrist in pixels.
    finger_dir, thumb_dir: [2] image directions of the local +y and +x axes
      (a left hand is the mirror image: thumb_dir flipped).
    px_per_m: image scale at the hand (focal_px / depth).
    depth_m: depth of the palm; fingers bent towards the camera are nearer.
    skin: [3] RGB skin colour.
    part: the part label of the hand's pixels.
    rng: numpy Generator (the palm creases; 4 draws).

  Returns:
    float64 [21, 2] joints, pixels (OpenPose hand order).
  """
  to_image = np.stack([thumb_dir, finger_dir]) * px_per_m  # local (x, y) -> image

  def image(points):
    return wrist_xy + np.asarray(points) @ to_image

  joints = image(geometry['joints'])
  skin = np.asarray(skin)
  edge = skin * 0.62
  # The metacarpal of the thumb first, then the palm, then the fingers and
  # thumb segments from the farthest to the nearest.
  order = sorted(range(len(geometry['capsules'])), key=lambda i: geometry['capsules'][i][4])
  first = [i for i in order if geometry['capsules'][i][4] == -np.inf]
  rest = [i for i in order if geometry['capsules'][i][4] != -np.inf]
  for i in first:
    a, b, r0, r1, _, _ = geometry['capsules'][i]
    canvas.capsule(joints[a], joints[b], r0 * px_per_m, r1 * px_per_m, skin * 0.97, depth_m, part)
  palm = image(geometry['palm'])
  canvas.polygon(palm, skin * 1.03, depth_m, part)
  # Palm creases: darker lines, a cue for the palm facing the camera.
  for k in range(2):
    a = image(np.array([0.45 - 0.9 * rng.random(), 0.15 + 0.15 * k]) * geometry['joints'][9, 1])
    b = image(np.array([-0.45 + 0.3 * rng.random(), 0.2 + 0.12 * k]) * geometry['joints'][9, 1])
    cv2.line(canvas.rgb, canvas_lib.fix(a), canvas_lib.fix(b), tuple(float(v) for v in skin * 0.8),
             1, cv2.LINE_AA, canvas_lib.SHIFT)
  for i in rest:
    a, b, r0, r1, z, facing = geometry['capsules'][i]
    r0, r1 = r0 * px_per_m, r1 * px_per_m
    z_m = depth_m - z
    # Outline first, then a slightly narrower fill: overlapping fingers stay
    # separable, as their shadows make them in a real image.
    canvas.capsule(joints[a], joints[b], r0, r1, edge, z_m, part)
    shade = 1.0 - 0.12 * abs(np.sin(facing))
    inner = max(0.45, 1.0 - 0.9 / max(r0, 1e-3))
    canvas.capsule(joints[a], joints[b], r0 * inner, r1 * inner, skin * shade, z_m, part)
    if facing > np.radians(150) and b in (8, 12, 16, 20):
      # Curled fingertips show their nails.
      nail = skin * 0.55 + np.array([250.0, 225.0, 220.0]) * 0.45
      canvas.disc(joints[b], 0.6 * r1, nail, z_m, part)
  return joints
