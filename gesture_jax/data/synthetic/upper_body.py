"""Synthetic upper-body gesture videos in the ChaLearn IsoGD layout (SPEC 2.1).

A stand-in for IsoGD (ch. 4.2.1) and the depth / 3D-pose ground truth the
thesis takes from RGB-D sensors (ch. 4.3, 5): the 19-angle body model of
`gesture_jax.kinematics` performs parametric gestures (`CLASSES`), seen by a
Kinect-like pinhole camera at 320 x 240 and 10 fps. Each video is written as
an RGB and a depth AVI, per-frame OpenPose JSON with OpenPose-like
corruption, and a ground-truth .npz, so the real IsoGD / OpenPose readers and
the thesis pipeline run on it unchanged:

  out/classes.txt                        class names, one per line, label order
  out/subjects.json                      per-subject parameters and split
  out/info.json                          camera, fps, depth encoding, seed, ...
  out/{train,valid,test}_list.txt        `train/001/M_00001.avi train/001/K_00001.avi 3`
                                         (1-based labels, as IsoGD)
  out/train/001/M_00001.avi              RGB video (MJPG), <= 200 videos a folder
  out/train/001/K_00001.avi              depth video, 8-bit grey (`encode_depth`)
  out/openpose/train/001/M_00001/M_00001_<12 digits>_keypoints.json
  out/ground_truth/train/001/M_00001.npz (see `generate_dynamic_dataset`)

Splits are by subject, 3:1:1 (train:valid:test), so valid/test subjects are
never seen in training (IsoGD's official protocol is subject-independent
too). Every subject performs every class `videos_per_class` times.

Motion. Each class is a path of the gesturing wrist (in units of arm length,
relative to the shoulder, in the chest frame) plus an elbow "pole"
direction; an analytic two-bone IK turns it into the 8 arm angles, which
are clipped to Table 5.1 (`body.JOINT_LIMITS`; note the 90 deg elbow limit:
hands never come close to the shoulder or face). A video is rest -> raise
-> stroke (repeated or held) -> return -> rest, with per-subject and
per-video speed, amplitude, phase, offsets, body sway, camera distance
(1.5-5 m), camera height and offset, and handedness: left-handed videos are
the exact mirror image (`mirror_angles`) of a right-handed performance.
Directional classes keep their world meaning: `swipe_left` moves the hand
towards the subject's left (the image right) whichever hand does it.

Hands. The gesturing hand shows the class's OpenSign hand shape
(`GestureClass.hand_shape`, drawn by `static_hands`), morphing from the
relaxed hand during the raise; the other hand stays relaxed (two-handed
classes show the shape on both). `come_here` alternates '5' and 'A'.

Depth video. K_*.avi frames are grey (3 equal channels, like IsoGD);
`v = 255 - round((d - DEPTH_NEAR_M) / DEPTH_STEP_M)` for depth d in metres,
clipped to 1..255, i.e. 25 mm per level from 0.5 m (255) to 6.85 m (1);
0 = no reading (Kinect holes at depth edges). `decode_depth` inverts it.
MJPG compression moves values by a few levels (+-~0.1 m at edges). The
depth is the front surface of the body (the joints lie inside it: about
0.1 m behind for the torso, the limb radius for the limbs).

OpenPose JSON. BODY_25 keypoints: the 14 model keypoints, MidHip, eyes and
ears, with per-video pixel jitter (sigma 1-3 px, more for fast joints),
dropped joints (0, 0, 0) starting at random and lasting short bursts (more
often for fast or occluded joints, always outside the image) and
confidences in [0.3, 0.95] (lower for fast or occluded joints). Hands: the
21 joints of the drawn hands, jittered, with dropped points and bursts where
the whole hand is missed (more often for small, distant hands).

    >>> from gesture_jax.data.synthetic import upper_body
    >>> summary = upper_body.generate_dynamic_dataset('/tmp/isogd_synth', subjects=10,
    ...                                               classes=12, videos_per_class=2, seed=0)
    >>> subject = upper_body.subject_params(seed=0, subject_index=3)
    >>> motion = upper_body.sample_motion(0, subject, 'wave', 0)   # no rendering
    >>> motion['joints2d'].shape, motion['angles'].shape            # (T, 14, 2) (T, 19)
"""

from __future__ import annotations

import argparse
import concurrent.futures
import functools
import io
import json
import math
import multiprocessing
import os
import re
import time
import zipfile
from collections.abc import Callable, Sequence
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from gesture_jax.data.synthetic import static_hands
from gesture_jax.kinematics import body
from gesture_jax.kinematics import camera as camera_lib
from gesture_jax.kinematics import fk
from gesture_jax.pose import hands as hands_lib
from gesture_jax.pose import openpose
from gesture_jax.pose import skeleton

# ---------------------------------------------------------------- constants --

FPS = 10.0                       # IsoGD-like frame rate (SPEC 2.1 brief)
WIDTH, HEIGHT = 320, 240         # IsoGD resolution (ch. 4.2.1)
# Kinect V1 depth/colour camera: ~57 deg horizontal field of view over 320
# px gives f = 160 / tan(28.5 deg) ~ 295 px; a round value close to it.
FOCAL_PX = 290.0
FRAMES = (40, 80)                # frames per video
DISTANCE_M = (1.5, 5.0)          # camera distance (SPEC 2.1)
HEIGHT_M = (1.5, 1.95)           # subject body height, hard limits
# Adult stature by sex, (mean, SD) in metres: typical of high-income Western
# populations (NCD Risk Factor Collaboration 2016, eLife 5:e13410; within-sex
# SD ~7 cm). Heights are drawn from these and redrawn outside HEIGHT_M, so the
# mixed population has SD ~9 cm instead of the 13 cm of a uniform draw over
# HEIGHT_M, which put as many 1.5 m as 1.72 m subjects in every split.
STATURE_M = {'female': (1.64, 0.065), 'male': (1.77, 0.07)}
SPLITS = ('train', 'valid', 'test')
SPLIT_RATIO = (3, 1, 1)          # subjects per split (SPEC 2.2, 3:1:1)
MIN_SUBJECTS = sum(SPLIT_RATIO)
VIDEOS_PER_FOLDER = 200          # IsoGD: train/001 holds M_00001..M_00200
HAND_EXTENT_M = hands_lib.HAND_EXTENT_M   # SPEC 3: box side = f x 0.25 m / depth

# 8-bit depth encoding of K_*.avi (see the module docstring).
DEPTH_NEAR_M = 0.5
DEPTH_STEP_M = 0.025
DEPTH_FAR_M = DEPTH_NEAR_M + 254 * DEPTH_STEP_M   # 6.85 m, grey level 1

_TWO_PI = 2.0 * np.pi
# RNG streams of one video (independent, so e.g. the motion does not change
# when the renderer draws more random numbers).
_STREAM_SUBJECT, _STREAM_MOTION, _STREAM_RENDER, _STREAM_KEYPOINTS, _STREAM_SPLIT = range(5)

# Part labels of the render (occlusion tests for the keypoints).
(_P_BG, _P_TORSO, _P_LEGS, _P_HEAD, _P_NECK, _P_R_UPPER, _P_R_FORE, _P_R_HAND,
 _P_L_UPPER, _P_L_FORE, _P_L_HAND) = range(11)

# ------------------------------------------------------------------ classes --


class GestureClass(NamedTuple):
  """One parametric gesture.

  Attributes:
    name: class name (classes.txt).
    hand_shape: OpenSign label (`static_hands.CLASSES`) of the gesturing hand
      during the stroke.
    finger_mode: 'forearm' (fingers continue the forearm in the image) or
      'up' (palm to the camera, fingers up: stop, push, ...).
    two_handed: both arms follow the path (mirrored), both hands show the shape.
    freq_hz: base repetition frequency of the stroke (0: a held pose).
    path: `path(tau, p) -> (wrist [T, 3], pole [3])`: canonical right-arm
      wrist target relative to the shoulder in arm lengths, coordinates
      (forward, outward, up) in the chest frame, at stroke time tau [T]
      (seconds); `p` holds the video's parameters (`sample_motion`).
    toward: for directional classes, +1 = towards the subject's left, -1 =
      right (kept in the world when the video is mirrored); else 0.
  """
  name: str
  hand_shape: str
  finger_mode: str
  two_handed: bool
  freq_hz: float
  path: Callable
  toward: int = 0


def _smoothstep(x):
  x = np.clip(x, 0.0, 1.0)
  return x * x * (3.0 - 2.0 * x)


def _stroke(q, go):
  """0 -> 1 in the first `go` of a cycle (fast), back to 0 in the rest (slow)."""
  return np.where(q < go, _smoothstep(q / go), 1.0 - _smoothstep((q - go) / (1.0 - go)))


def _theta(tau, p):
  return _TWO_PI * p['freq'] * tau + p['phase']


def _cycle(tau, p):
  """Phase in [0, 1) of a repeated discrete stroke (starts at its beginning)."""
  return np.mod(p['freq'] * tau, 1.0)


def _point(f, o, u, p):
  f, o, u = np.broadcast_arrays(f + p['df'], o + p['do'], u + p['du'])
  return np.stack([f, o, u], axis=-1)


def _tremor(tau, p, scale=0.012):
  return scale * np.sin(_TWO_PI * 0.7 * tau + p['phase'])


def _wave(tau, p):
  th = _theta(tau, p)
  return _point(0.22, 0.58 + 0.22 * p['amp'] * np.sin(th), 0.52, p), (0.0, 1.0, -1.0)


def _circle(tau, p):
  th = _theta(tau, p)
  r = 0.17 * p['amp']
  return _point(0.78, 0.12 + r * np.cos(th), 0.12 + r * np.sin(th), p), (0.0, 0.5, -1.0)


def _swipe(tau, p):
  # Fast sweep across (35 % of a cycle), slow return. Canonical right arm:
  # towards the subject's left (+1) is inwards, i.e. decreasing `outward`.
  x = _stroke(_cycle(tau, p), 0.35)
  o = 0.1 - p['toward'] * 0.7 * p['amp'] * (x - 0.5)
  return _point(0.72, o, 0.06 * np.sin(np.pi * x), p), (-0.1, 0.4, -1.0)


def _push(tau, p):
  x = _stroke(_cycle(tau, p), 0.35)
  return _point(0.45 + 0.5 * x, 0.15, -0.12 + 0.22 * p['amp'] * x, p), (0.0, 0.6, -1.0)


def _pull(tau, p):
  x = _stroke(_cycle(tau, p), 0.35)
  return _point(0.95 - 0.5 * x, 0.18, 0.08 - 0.25 * p['amp'] * x, p), (0.0, 0.6, -1.0)


def _raise_hand(tau, p):
  return _point(0.25, 0.38, 0.76 + _tremor(tau, p), p), (0.0, 1.0, -1.0)


def _clap(tau, p):
  th = _theta(tau, p)
  # Wrist at the body midline (outward = -shoulder half width) plus half the
  # gap between the hands; 3 cm at contact (the hands' thickness).
  gap = 0.03 / p['arm_m'] + 0.5 * (1.0 + np.cos(th)) * 0.45 * p['amp']
  return _point(0.68, -p['shoulder_ratio'] + 0.5 * gap, -0.2, p), (-1.0, 0.3, -0.3)


def _point_at(tau, p):
  a, b = p['aim']
  w = 0.97 * np.array([np.cos(b) * np.cos(a), np.cos(b) * np.sin(a), np.sin(b)])
  return _point(w[0], w[1], w[2] + _tremor(tau, p), p), (0.0, 0.0, -1.0)


def _come_here(tau, p):
  th = _theta(tau, p)
  return _point(0.8, 0.2, -0.3 + 0.05 * p['amp'] * np.sin(th), p), (0.0, 0.6, -1.0)


def _stop_palm(tau, p):
  return _point(0.93, 0.12, 0.1 + _tremor(tau, p), p), (0.0, 0.6, -1.0)


def _thumbs_up(tau, p):
  th = _theta(tau, p)
  return _point(0.6, 0.15, 0.4 + 0.04 * p['amp'] * np.sin(th), p), (0.0, 0.3, -1.0)


def _ok_sign(tau, p):
  return _point(0.75, 0.3, -0.05 + _tremor(tau, p), p), (0.0, 0.6, -1.0)


def _hands_up(tau, p):
  return _point(0.2, 0.5, 0.72 + _tremor(tau, p), p), (0.0, 1.0, -1.0)


def _shaka(tau, p):
  th = _theta(tau, p)
  return _point(0.6, 0.45 + 0.07 * p['amp'] * np.sin(th), 0.25, p), (0.0, 1.0, -1.0)


CLASSES = (
    GestureClass('wave', '5', 'forearm', False, 1.5, _wave),
    GestureClass('circle', 'D', 'up', False, 0.8, _circle),
    GestureClass('swipe_left', 'W', 'up', False, 0.7, _swipe, toward=1),
    GestureClass('swipe_right', 'W', 'up', False, 0.7, _swipe, toward=-1),
    GestureClass('push', '5', 'up', False, 0.7, _push),
    GestureClass('pull', 'A', 'forearm', False, 0.7, _pull),
    GestureClass('raise_hand', 'L', 'forearm', False, 0.0, _raise_hand),
    GestureClass('clap', '5', 'up', True, 1.8, _clap),
    GestureClass('point', 'D', 'forearm', False, 0.0, _point_at),
    GestureClass('come_here', '5', 'up', False, 1.4, _come_here),
    GestureClass('stop_palm', '5', 'up', False, 0.0, _stop_palm),
    GestureClass('thumbs_up', 'A', 'up', False, 1.0, _thumbs_up),
    GestureClass('ok_sign', 'F', 'up', False, 0.0, _ok_sign),
    GestureClass('hands_up', '5', 'forearm', True, 0.0, _hands_up),
    GestureClass('shaka', 'Y', 'up', False, 1.9, _shaka),
)
CLASS_NAMES = tuple(c.name for c in CLASSES)
_CLASS_BY_NAME = {c.name: c for c in CLASSES}

# Rest pose of an arm: hanging, elbow slightly bent, forearm a little forward.
_REST_WRIST = np.array([0.12, 0.1, -0.95])
_REST_POLE = np.array([-1.0, 0.3, 0.0])

# ----------------------------------------------------------------- mirroring --

# Left/right angle pairs (body.ANGLE_NAMES): mirroring swaps them.
_MIRROR_SWAP = ((body.LSHOULDER_X, body.RSHOULDER_X), (body.LSHOULDER_Y, body.RSHOULDER_Y),
                (body.LSHOULDER_Z, body.RSHOULDER_Z), (body.LELBOW_X, body.RELBOW_X),
                (body.LHIP_X, body.RHIP_X), (body.LHIP_Y, body.RHIP_Y),
                (body.LKNEE_Y, body.RKNEE_Y))
# Rotations about the forward (X) or vertical (Z) axis change sign in a
# mirror (y -> -y); the shoulder X angles already carry the side in fk.
_MIRROR_NEGATE = (body.TRUNK_X, body.TRUNK_Z, body.NECK_X, body.LSHOULDER_Z, body.RSHOULDER_Z)


def mirror_angles(angles):
  """The pose mirrored left-right (body frame y -> -y).

  `fk(mirror_angles(m))` equals `fk(m)` with y negated and left/right
  keypoints swapped. Left-handed videos are mirrors of right-handed ones.

  Args:
    angles: [..., 19] joint angles (numpy).

  Returns:
    [..., 19] mirrored angles.
  """
  angles = np.asarray(angles)
  out = angles.copy()
  for left, right in _MIRROR_SWAP:
    out[..., left], out[..., right] = angles[..., right], angles[..., left]
  out[..., list(_MIRROR_NEGATE)] *= -1
  return out


# Keypoint permutation of a mirror image (model keypoint order).
MIRROR_KEYPOINTS = tuple(body.KEYPOINT_NAMES.index(
    n.replace('L', '#').replace('R', 'L').replace('#', 'R') if n[0] in 'LR' else n)
    for n in body.KEYPOINT_NAMES)

# -------------------------------------------------------------------- arm IK --

_ARM_SLOTS = {1.0: (body.LSHOULDER_X, body.LSHOULDER_Y, body.LSHOULDER_Z, body.LELBOW_X),
              -1.0: (body.RSHOULDER_X, body.RSHOULDER_Y, body.RSHOULDER_Z, body.RELBOW_X)}


def two_bone_ik(wrist, pole, upper_arm, forearm):
  """Elbow of an arm reaching `wrist`, bent towards `pole` (elbow limit 90 deg).

  The target distance is clamped to [1.01 sqrt(ua^2 + fa^2), 0.995 (ua + fa)],
  the range the Table 5.1 elbow limit (0-90 deg) can reach.

  Args:
    wrist: [T, 3] wrist targets relative to the shoulder, metres.
    pole: [T, 3] or [3] direction the elbow should bend towards.
    upper_arm, forearm: bone lengths (metres).

  Returns:
    (upper_dir [T, 3], forearm_dir [T, 3]) unit vectors shoulder->elbow and
    elbow->wrist.
  """
  wrist = np.asarray(wrist, np.float64)
  pole = np.broadcast_to(np.asarray(pole, np.float64), wrist.shape)
  d = np.linalg.norm(wrist, axis=-1, keepdims=True)
  n = wrist / np.maximum(d, 1e-9)
  d = np.clip(d, 1.01 * math.hypot(upper_arm, forearm), 0.995 * (upper_arm + forearm))
  m = pole - np.sum(pole * n, -1, keepdims=True) * n
  # A pole along the target line says nothing: bend the elbow backwards/down.
  fallback = np.array([-0.3, 0.0, -1.0])
  fallback = fallback - np.sum(fallback * n, -1, keepdims=True) * n
  m = np.where(np.linalg.norm(m, axis=-1, keepdims=True) < 1e-6, fallback, m)
  m = m / np.linalg.norm(m, axis=-1, keepdims=True)
  a = (upper_arm ** 2 - forearm ** 2 + d ** 2) / (2.0 * d)
  h = np.sqrt(np.maximum(upper_arm ** 2 - a ** 2, 0.0))
  elbow = a * n + h * m
  upper_dir = elbow / upper_arm
  fore = d * n - elbow
  return upper_dir, fore / np.linalg.norm(fore, axis=-1, keepdims=True)


def _rx(a):
  c, s = math.cos(a), math.sin(a)
  return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
  c, s = math.cos(a), math.sin(a)
  return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def arm_angles(upper_dir, forearm_dir, side: float, previous=None) -> np.ndarray:
  """Shoulder X, Y, Z and elbow X angles that point an arm along two directions.

  Inverts `fk`'s arm chain Rx(side X) Ry(-Y) Rz(Z), elbow Rx(side E), in
  the chest (spine) frame: the upper arm points along
  (sin Y, side cos Y sin X, -cos Y cos X). Of the two (X, Y) solutions and
  the 2 pi copies of Z, each frame takes the one within Table 5.1 limits
  closest to the previous frame, so smooth directions give smooth angles.

  Args:
    upper_dir: [T, 3] unit shoulder->elbow directions (chest frame).
    forearm_dir: [T, 3] unit elbow->wrist directions.
    side: +1 left arm, -1 right arm (as in `fk`).
    previous: [4] angles before the first frame (default: the rest pose).

  Returns:
    [T, 4] (shoulder X, shoulder Y, shoulder Z, elbow X), clipped to limits.
  """
  slots = _ARM_SLOTS[float(side)]
  limits = body.JOINT_LIMITS[list(slots)].astype(np.float64)
  prev = np.zeros(4) if previous is None else np.asarray(previous, np.float64).copy()

  def excess(value, k):
    return max(limits[k, 0] - value, 0.0, value - limits[k, 1])

  out = np.empty((len(upper_dir), 4))
  for i, (u, w) in enumerate(zip(np.asarray(upper_dir, np.float64),
                                 np.asarray(forearm_dir, np.float64))):
    fwd, outward, up = u[0], side * u[1], u[2]
    y1 = math.asin(min(max(fwd, -1.0), 1.0))
    if math.hypot(outward, up) < 1e-6:
      # Straight forward: X is free (gimbal); keep the previous one.
      shoulder = [(prev[0], y1), (prev[0], math.pi - y1)]
    else:
      shoulder = [(math.atan2(outward, -up), y1), (math.atan2(-outward, up), math.pi - y1)]
    best = None
    for x, y in shoulder:
      violation = excess(x, 0) + excess(y, 1)
      x, y = float(np.clip(x, *limits[0])), float(np.clip(y, *limits[1]))
      local = (_rx(side * x) @ _ry(-y)).T @ w
      e = math.acos(min(max(-local[2], -1.0), 1.0))
      violation += excess(e, 3)
      if math.sin(e) > 0.05:
        z0 = math.atan2(-side * local[0], side * local[1])
        z = min((z0 + k * _TWO_PI for k in (-1, 0, 1)),
                key=lambda c: 100.0 * excess(c, 2) + abs(c - prev[2]))
        # Near a straight elbow, Z hardly moves the wrist: its limit matters less.
        violation += excess(z, 2) * math.sin(e)
      else:
        z = prev[2]   # straight elbow: the rotation about the arm moves nothing
      cost = 100.0 * violation + abs(x - prev[0]) + abs(y - prev[1]) + 0.5 * abs(z - prev[2])
      if best is None or cost < best[0]:
        best = (cost, x, y, z, e)
    _, x, y, z, e = best
    prev = np.array([x, y, float(np.clip(z, *limits[2])), float(np.clip(e, *limits[3]))])
    out[i] = prev
  return out


# ------------------------------------------------------------------ subjects --


def _rng(*keys: int) -> np.random.Generator:
  return np.random.default_rng(np.random.SeedSequence([int(k) for k in keys]))


def _stature(rng: np.random.Generator, mean: float, sd: float) -> float:
  """A normal height redrawn until it lies in HEIGHT_M (a truncated normal)."""
  while True:
    h = float(rng.normal(mean, sd))
    if HEIGHT_M[0] <= h <= HEIGHT_M[1]:
      return h


def subject_params(seed: int, subject_index: int) -> dict:
  """Per-subject anatomy, appearance, style and room; a pure function of (seed, index).

  Returns a JSON-ready dict: name, index, sex, height_m (``STATURE_M`` for
  the sex, truncated to 1.5-1.95), bones
  (`body.bone_lengths` with +-5-8 % per-bone variation), dominant_hand,
  speed / amplitude style factors, wrist-position offsets, wall distance
  behind the subject, plus the appearance fields of
  `static_hands.subject_params` (skin, shirt, trousers, hair, sleeve, hand
  proportions, room texture seed) with hand_length_m = 0.108 x height
  (Winter's hand length fraction).
  """
  if seed < 0 or subject_index < 0:
    raise ValueError(f'seed and subject_index must be non-negative, got {seed}, {subject_index}')
  rng = _rng(seed, _STREAM_SUBJECT, subject_index)
  sex = 'female' if rng.random() < 0.5 else 'male'
  height = _stature(rng, *STATURE_M[sex])
  scale = {'upper_arm': float(rng.uniform(0.95, 1.05)), 'forearm': float(rng.uniform(0.95, 1.05)),
           'shoulder_half_width': float(rng.uniform(0.92, 1.08)),
           'hip_half_width': float(rng.uniform(0.92, 1.08))}
  bones = body.bone_lengths(height, scale)
  appearance_seed = int(rng.integers(0, 2**31))
  subject = static_hands.subject_params(appearance_seed, subject_index)
  # The static generator's own arm lengths and wall depth do not apply here
  # (bones come from the body model; the wall is placed behind the subject).
  for key in ('forearm_length_m', 'upper_arm_length_m', 'shoulder_half_width_m', 'wall_depth_m'):
    subject.pop(key)
  subject.update({
      'name': f'subject_{subject_index:03d}',
      'index': int(subject_index),
      'sex': sex,
      'height_m': height,
      'bones': {k: float(v) for k, v in bones._asdict().items()},
      'hand_length_m': float(0.108 * height * rng.uniform(0.95, 1.05)),
      'dominant_hand': 'right' if rng.random() < 0.8 else 'left',
      'speed': float(rng.uniform(0.85, 1.15)),
      'amplitude': float(rng.uniform(0.85, 1.15)),
      'offset': rng.uniform(-0.05, 0.05, 3).tolist(),     # (forward, outward, up), arm lengths
      'wall_behind_m': float(rng.uniform(0.8, 2.0)),
  })
  return subject


def subject_bones(subject: dict) -> body.Bones:
  """The subject's `body.Bones` (from `subject_params(...)['bones']`)."""
  return body.Bones(**subject['bones'])


# -------------------------------------------------------------------- motion --


def _class_index(name: str) -> int:
  if name not in _CLASS_BY_NAME:
    raise ValueError(f'unknown gesture class {name!r}; expected one of {CLASS_NAMES}')
  return CLASS_NAMES.index(name)


def _timeline(rng, t, duration, speed):
  """Envelope (0 rest .. 1 gesture) and stroke time of each frame."""
  before = rng.uniform(0.2, 0.9)
  raise_s = rng.uniform(0.5, 0.8) / speed
  return_s = rng.uniform(0.5, 0.8) / speed
  after = rng.uniform(0.1, 0.6)
  fixed = before + raise_s + return_s + after
  # Short videos: squeeze the non-stroke parts to 60 % of the video.
  squeeze = min(1.0, 0.6 * duration / fixed)
  before, raise_s, return_s, after = (v * squeeze for v in (before, raise_s, return_s, after))
  stroke = duration - (before + raise_s + return_s + after)
  start = before + raise_s
  end = start + stroke
  env = np.where(t < start, _smoothstep((t - before) / raise_s),
                 1.0 - _smoothstep((t - end) / return_s))
  tau = np.clip(t - start, 0.0, stroke)
  return env, tau, {'before_s': before, 'raise_s': raise_s, 'stroke_s': stroke,
                    'return_s': return_s}


def _arm_track(gesture: GestureClass, tau, env, p, bones: body.Bones, side: float, active: bool,
               sway):
  """[T, 4] angles of one arm (chest frame), gesturing if `active`."""
  arm = bones.upper_arm + bones.forearm
  rest = _REST_WRIST + sway
  if active:
    target, pole = gesture.path(tau, p)
    target = rest + env[:, None] * (target - rest)
    pole = (_REST_POLE + env[:, None] * (np.asarray(pole) - _REST_POLE))
  else:
    target, pole = np.broadcast_to(rest, (len(tau), 3)), _REST_POLE
  # (forward, outward, up) -> chest frame (x forward, y left, z up).
  to_chest = np.array([1.0, side, 1.0])
  upper, fore = two_bone_ik(target * arm * to_chest, np.asarray(pole) * to_chest,
                            bones.upper_arm, bones.forearm)
  return arm_angles(upper, fore, side)


@jax.jit
def _geometry(angles, bones_vec, height_m, K, R, t):
  """Body joints, head points and their camera-frame positions and pixels."""
  bones = body.Bones(*bones_vec)
  joints = fk.forward_kinematics(angles, bones)                       # [T, 14, 3]
  neck = joints[..., body.NECK, :]
  up = fk.forward_kinematics(angles, bones._replace(head_depth=0.0, head_height=1.0))
  fwd = fk.forward_kinematics(angles, bones._replace(head_depth=1.0, head_height=0.0))
  up = up[..., body.NOSE, :] - neck
  fwd = fwd[..., body.NOSE, :] - neck
  left = jnp.cross(up, fwd)
  h = height_m
  # Head landmarks above the OpenPose neck (shoulder level, 0.818 H): eyes at
  # 0.936 H (Winter), head centre a bit lower and behind them.
  head = jnp.stack([
      neck + 0.11 * h * up - 0.005 * h * fwd,                            # head centre
      neck + 0.118 * h * up + 0.045 * h * fwd - 0.018 * h * left,         # REye
      neck + 0.118 * h * up + 0.045 * h * fwd + 0.018 * h * left,         # LEye
      neck + 0.108 * h * up - 0.005 * h * fwd - 0.043 * h * left,         # REar
      neck + 0.108 * h * up - 0.005 * h * fwd + 0.043 * h * left,         # LEar
  ], axis=-2)
  points = jnp.concatenate([joints, head], axis=-2)                   # [T, 19, 3]
  cam = jnp.einsum('ij,tnj->tni', R, points) + t
  uv = camera_lib.project(points, K, R, t)
  return points, cam, uv


_PAD = 96   # FK runs on sequences padded to a multiple of this: few compiles


def _fk_project(angles, bones, height_m, cam: camera_lib.Camera):
  n = len(angles)
  padded = max(_PAD, -(-n // _PAD) * _PAD)
  a = np.zeros((padded, body.NUM_ANGLES), np.float32)
  a[:n] = angles
  points, cam_pts, uv = _geometry(jnp.asarray(a), jnp.asarray(np.array(bones, np.float32)),
                                  jnp.float32(height_m), cam.K, cam.R, cam.t)
  return (np.asarray(points)[:n], np.asarray(cam_pts)[:n], np.asarray(uv)[:n])


def sample_motion(seed: int, subject: dict, class_name: str, video_index: int, *,
                  frames: tuple[int, int] = FRAMES, fps: float = FPS,
                  distance_m: tuple[float, float] = DISTANCE_M, width: int = WIDTH,
                  height: int = HEIGHT, focal_px: float = FOCAL_PX,
                  handedness: str | None = None) -> dict:
  """The clean motion of one video (no rendering, no keypoint noise).

  A pure function of (seed, subject, class, video_index): cheap enough to
  make thousands of 3D-pose / depth training sequences without video.

  Args:
    seed: data set seed.
    subject: `subject_params(seed, i)`.
    class_name: one of `CLASS_NAMES`.
    video_index: repetition index of this (subject, class).
    frames: (min, max) number of frames; fps: frame rate.
    distance_m: (min, max) camera distance in front of the hip centre.
    width, height, focal_px: the pinhole camera (principal point at the
      image centre).
    handedness: 'left' / 'right' to force the gesturing hand (default: the
      subject's dominant hand in 85 % of the videos).

  Returns:
    dict with angles [T, 19] float32 (within Table 5.1 limits),
    joints_body [T, 14, 3] (body frame, metres), joints3d [T, 14, 3]
    (camera frame), joints2d [T, 14, 2] (pixels), head3d / head2d [T, 5, ...]
    (head centre, REye, LEye, REar, LEar, camera frame / pixels), envelope
    [T] (0 rest .. 1 gesturing), hand_mix [T] (come_here: 0 open .. 1
    fist), handedness, camera (`camera.Camera`), focal_px, fps, params (the
    JSON-ready video parameters).
  """
  class_index = _class_index(class_name)
  gesture = CLASSES[class_index]
  lo, hi = frames
  if not (1 <= lo <= hi):
    raise ValueError(f'frames must be (min, max) with 1 <= min <= max, got {frames}')
  rng = _rng(seed, _STREAM_MOTION, subject['index'], class_index, video_index)
  n = int(rng.integers(lo, hi + 1))
  t = np.arange(n) / fps
  duration = n / fps
  dominant = subject['dominant_hand']
  other = 'left' if dominant == 'right' else 'right'
  drawn = dominant if rng.random() < 0.85 else other
  handedness = drawn if handedness is None else handedness
  if handedness not in ('left', 'right'):
    raise ValueError(f'handedness must be "left" or "right", got {handedness!r}')
  speed = subject['speed'] * rng.uniform(0.85, 1.15)
  amp = subject['amplitude'] * rng.uniform(0.85, 1.15)
  offset = np.asarray(subject['offset']) + rng.uniform(-0.04, 0.04, 3)
  bones = subject_bones(subject)
  arm = bones.upper_arm + bones.forearm
  # A left-handed video is the mirror of a right-handed one; a directional
  # gesture then mirrors its canonical direction so it keeps its meaning.
  toward = gesture.toward * (-1 if handedness == 'left' else 1)
  p = {'freq': gesture.freq_hz * speed, 'phase': float(rng.uniform(0, _TWO_PI)), 'amp': amp,
       'df': offset[0], 'do': offset[1], 'du': offset[2], 'toward': toward,
       'shoulder_ratio': bones.shoulder_half_width / arm, 'arm_m': arm,
       'aim': (float(rng.uniform(0.3, 1.0)), float(rng.uniform(-0.05, 0.4)))}
  env, tau, timing = _timeline(rng, t, duration, speed)

  # Body sway: slow sinusoids on the trunk and neck, a fixed stance.
  angles = np.zeros((n, body.NUM_ANGLES))

  def sway(amplitude):
    f = rng.uniform(0.15, 0.5)
    return amplitude * np.sin(_TWO_PI * f * t + rng.uniform(0, _TWO_PI))
  angles[:, body.TRUNK_Z] = np.clip(rng.normal(0.0, 0.12), -0.3, 0.3) + sway(0.03)
  angles[:, body.TRUNK_X] = rng.normal(0.0, 0.03) + sway(0.015)
  angles[:, body.TRUNK_Y] = rng.uniform(0.0, 0.1) + sway(0.015)
  angles[:, body.NECK_X] = rng.normal(0.0, 0.06) + sway(0.03)
  angles[:, body.NECK_Y] = rng.uniform(0.0, 0.25) + sway(0.03)
  stance = rng.uniform(0.0, 0.06)
  angles[:, body.LHIP_X] = stance
  angles[:, body.RHIP_X] = stance
  angles[:, body.LKNEE_Y] = angles[:, body.RKNEE_Y] = rng.uniform(0.0, 0.06)
  for side in (-1.0, 1.0):
    active = side < 0 or gesture.two_handed     # canonical: the right arm gestures
    arm_sway = np.stack([np.zeros(n), 0.02 * np.sin(_TWO_PI * 0.3 * t + side), np.zeros(n)], 1)
    track = _arm_track(gesture, tau, env, p, bones, side, active,
                       arm_sway + rng.uniform(-0.03, 0.03, 3))
    angles[:, list(_ARM_SLOTS[side])] = track
  if handedness == 'left':
    angles = mirror_angles(angles)
  angles = np.clip(angles, body.JOINT_LIMITS[:, 0], body.JOINT_LIMITS[:, 1]).astype(np.float32)

  # Camera: Kinect-like, facing the subject, roughly at chest height.
  distance = float(rng.uniform(*distance_m))
  cam_height = float(rng.uniform(0.18, 0.3) * subject["height_m"])
  lateral = float(rng.uniform(-0.2, 0.2))
  K = camera_lib.intrinsics(focal_px, ((width - 1) / 2.0, (height - 1) / 2.0))
  R, tr = camera_lib.extrinsics_facing_subject((distance, lateral, cam_height))
  cam = camera_lib.Camera(jnp.asarray(K), jnp.asarray(R), jnp.asarray(tr))
  points, cam_pts, uv = _fk_project(angles, bones, subject['height_m'], cam)
  mix = 0.5 * (1.0 - np.cos(_theta(tau, p))) * env if class_name == 'come_here' else np.zeros(n)
  params = {'class': class_name, 'frames': n, 'handedness': handedness, 'speed': float(speed),
            'amplitude': float(amp), 'phase': p['phase'], 'freq_hz': float(p['freq']),
            'offset': [float(v) for v in offset], 'distance_m': distance,
            'camera_height_m': cam_height, 'camera_lateral_m': lateral,
            **{k: float(v) for k, v in timing.items()}}
  return {'angles': angles, 'joints_body': points[:, :body.NUM_KEYPOINTS].astype(np.float32),
          'joints3d': cam_pts[:, :body.NUM_KEYPOINTS].astype(np.float32),
          'joints2d': uv[:, :body.NUM_KEYPOINTS].astype(np.float32),
          'head3d': cam_pts[:, body.NUM_KEYPOINTS:].astype(np.float32),
          'head2d': uv[:, body.NUM_KEYPOINTS:].astype(np.float32),
          'envelope': env.astype(np.float32), 'hand_mix': mix.astype(np.float32),
          'handedness': handedness, 'camera': cam, 'focal_px': float(focal_px),
          'fps': float(fps), 'width': int(width), 'height': int(height), 'params': params}


# ----------------------------------------------------------------- rendering --


def encode_depth(depth_m):
  """Depth in metres -> 8-bit grey of K_*.avi (0 = no reading; see module doc)."""
  depth_m = np.asarray(depth_m, np.float32)
  valid = np.isfinite(depth_m) & (depth_m > 0)
  level = 255.0 - np.round((np.where(valid, depth_m, DEPTH_FAR_M) - DEPTH_NEAR_M) / DEPTH_STEP_M)
  return np.where(valid, np.clip(level, 1, 255), 0).astype(np.uint8)


def decode_depth(grey):
  """8-bit grey of K_*.avi -> depth in metres (NaN where 0 = no reading)."""
  grey = np.asarray(grey).astype(np.float32)
  return np.where(grey > 0, DEPTH_NEAR_M + (255.0 - grey) * DEPTH_STEP_M, np.nan)


def _blend_hand(a: dict, b: dict, w: float) -> dict:
  """Hand pose between `a` (w = 0) and `b` (w = 1)."""
  thumb_a, thumb_b = a['thumb'], b['thumb']
  if thumb_a['mode'] == thumb_b['mode'] == 'angles':
    thumb = {'mode': 'angles', 'abduct': (1 - w) * thumb_a['abduct'] + w * thumb_b['abduct'],
             'flex': tuple((1 - w) * np.asarray(thumb_a['flex']) + w * np.asarray(thumb_b['flex']))}
  else:
    thumb = thumb_b if w >= 0.5 else thumb_a
  return {'flex': (1 - w) * a['flex'] + w * b['flex'],
          'spread': (1 - w) * a['spread'] + w * b['spread'], 'thumb': thumb}


def _lut(values, dtype) -> np.ndarray:
  """A 256-entry lookup table holding `values` first (for `cv2.LUT` on indices)."""
  table = np.zeros(256, dtype)
  table[:len(values)] = np.asarray(values)[:256]
  return table


def _room(subject, width, height):
  """The subject's room texture (cached: videos of a subject come in a row)."""
  return _room_cached(int(subject['room_seed']), int(width), int(height))


@functools.lru_cache(maxsize=4)
def _room_cached(room_seed, width, height):
  room = static_hands.room_background({'room_seed': room_seed}, height, width)
  room.setflags(write=False)
  return room


class _VideoLook(NamedTuple):
  background: np.ndarray     # uint8 [H, W, 3] RGB, lit
  wall_grey: np.ndarray      # uint8 [H, W] encoded wall depth
  gain: np.ndarray           # float [3] light on the person
  lut: np.ndarray            # uint8 [256] gamma
  blur: float
  noise_add: np.ndarray      # uint8 [K, H, W, 3] sensor noise pool (positive part)
  noise_sub: np.ndarray      # uint8 [K, H, W, 3] (negative part)
  holes_edge: np.ndarray     # bool [K, H, W]: depth-edge pixels that lose their depth
  holes_any: np.ndarray      # bool [K, H, W]: scattered pixels without depth


def _video_look(rng, subject, motion, room) -> _VideoLook:
  """Per-video camera placement in the room, lighting and sensor noise pools."""
  width, height = motion['width'], motion['height']
  oy = int(rng.integers(0, room.shape[0] - height + 1))
  ox = int(rng.integers(0, room.shape[1] - width + 1))
  background = np.ascontiguousarray(room[oy:oy + height, ox:ox + width])
  ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
  tilt_x, tilt_y = subject['wall_tilt_m']
  wall = (motion['params']['distance_m'] + subject['wall_behind_m'] + rng.normal(0, 0.05)
          + tilt_x * (xs - width / 2) / width + tilt_y * (ys - height / 2) / height)
  wall = np.clip(wall, 0.0, DEPTH_FAR_M - 0.05)
  gain = rng.uniform(0.8, 1.2) * rng.uniform(0.93, 1.07, 3)
  direction = rng.normal(0, 1, 2)
  direction /= max(np.hypot(*direction), 1e-9)
  ramp = ((xs / width - 0.5) * direction[0] + (ys / height - 0.5) * direction[1])
  light = ((1.0 + rng.uniform(0.0, 0.3) * ramp)[..., None] * gain).astype(np.float32)
  gamma = rng.uniform(0.85, 1.2)
  lut = np.clip(255.0 * (np.arange(256) / 255.0) ** gamma + 0.5, 0, 255).astype(np.uint8)
  lit = np.clip(background.astype(np.float32) * light, 0, 255).astype(np.uint8)
  blur = float(rng.uniform(0.4, 0.9)) if rng.random() < 0.5 else 0.0
  k = int(rng.integers(1, 4))
  pool = 3
  holes = rng.random((pool, height, width), dtype=np.float32)
  noise = (rng.integers(0, 2 * k + 1, (pool, height, width, 3), dtype=np.int16)
           + rng.integers(0, 2 * k + 1, (pool, height, width, 3), dtype=np.int16) - 2 * k)
  return _VideoLook(cv2.LUT(lit, lut), encode_depth(wall), gain, lut, blur,
                    np.maximum(noise, 0).astype(np.uint8), np.maximum(-noise, 0).astype(np.uint8),
                    holes < 0.3, holes < 0.003)


class _IndexCanvas:
  """Draws the colour image (anti-aliased) and an image of primitive indices.

  Each primitive gets the next index (1..255) with its depth and part, so
  one extra cheap draw gives the depth image and the part labels (lookup
  tables on the index image) instead of two more. Same drawing interface as
  `static_hands._Canvas`, so `static_hands._draw_hand` draws into it.
  Capsules are thick round-capped lines (mean of the two radii).
  """

  def __init__(self, rgb, colour_map):
    self.rgb = rgb
    self.index = np.zeros(rgb.shape[:2], np.uint8)
    self.depth_m = [0.0]
    self.parts = [_P_BG]
    self._colour_map = colour_map

  def reset(self, background):
    np.copyto(self.rgb, background)
    self.index[:] = 0
    self.depth_m = [0.0]
    self.parts = [_P_BG]

  def _add(self, colour, depth_m, part):
    k = len(self.parts)
    if k > 255:        # out of indices: reuse the last (never happens in practice)
      k = 255
      self.depth_m[k], self.parts[k] = float(depth_m), int(part)
    else:
      self.depth_m.append(float(depth_m))
      self.parts.append(int(part))
    return self._colour_map(colour), k

  def polygon(self, points, colour, depth_m, part):
    c, k = self._add(colour, depth_m, part)
    pts = np.round(np.asarray(points, np.float64) * static_hands._ONE).astype(np.int32)
    cv2.fillPoly(self.rgb, [pts], c, cv2.LINE_AA, static_hands._SHIFT)
    cv2.fillPoly(self.index, [pts], k, cv2.LINE_8, static_hands._SHIFT)

  def disc(self, centre, radius, colour, depth_m, part):
    c, k = self._add(colour, depth_m, part)
    centre = static_hands._fix(centre)
    r = max(int(round(radius * static_hands._ONE)), 1)
    cv2.circle(self.rgb, centre, r, c, -1, cv2.LINE_AA, static_hands._SHIFT)
    cv2.circle(self.index, centre, r, k, -1, cv2.LINE_8, static_hands._SHIFT)

  def ellipse(self, centre, axes, angle_deg, colour, depth_m, part):
    c, k = self._add(colour, depth_m, part)
    centre = static_hands._fix(centre)
    axes = tuple(max(v, 1) for v in static_hands._fix(axes))
    cv2.ellipse(self.rgb, centre, axes, float(angle_deg), 0.0, 360.0, c, -1, cv2.LINE_AA,
                static_hands._SHIFT)
    cv2.ellipse(self.index, centre, axes, float(angle_deg), 0.0, 360.0, k, -1, cv2.LINE_8,
                static_hands._SHIFT)

  def capsule(self, p0, p1, r0, r1, colour, depth_m, part):
    # The hot path (a hand is ~40 capsules): no numpy calls here.
    c, k = self._add(colour, depth_m, part)
    one = static_hands._ONE
    a = (round(float(p0[0]) * one), round(float(p0[1]) * one))
    b = (round(float(p1[0]) * one), round(float(p1[1]) * one))
    thickness = max(round(r0 + r1), 1)
    cv2.line(self.rgb, a, b, c, thickness, cv2.LINE_AA, static_hands._SHIFT)
    cv2.line(self.index, a, b, k, thickness, cv2.LINE_8, static_hands._SHIFT)


# Keypoints owned by each part (a keypoint covered by another part is occluded).
_OWN_PARTS = {
    body.NOSE: (_P_HEAD,), body.NECK: (_P_TORSO, _P_NECK, _P_HEAD),
    body.RSHOULDER: (_P_TORSO, _P_R_UPPER), body.RELBOW: (_P_R_UPPER, _P_R_FORE),
    body.RWRIST: (_P_R_FORE, _P_R_HAND),
    body.LSHOULDER: (_P_TORSO, _P_L_UPPER), body.LELBOW: (_P_L_UPPER, _P_L_FORE),
    body.LWRIST: (_P_L_FORE, _P_L_HAND),
    body.RHIP: (_P_TORSO, _P_LEGS), body.RKNEE: (_P_LEGS,), body.RANKLE: (_P_LEGS,),
    body.LHIP: (_P_TORSO, _P_LEGS), body.LKNEE: (_P_LEGS,), body.LANKLE: (_P_LEGS,),
}
_OWN_MASK = np.zeros((body.NUM_KEYPOINTS + 5, 256), bool)
for _k, _parts in _OWN_PARTS.items():
  _OWN_MASK[_k, list(_parts)] = True
_OWN_MASK[body.NUM_KEYPOINTS:, _P_HEAD] = True      # head centre, eyes, ears
_OWN_MASK[:, _P_BG] = True
_HAND_OWN = {'left': np.zeros(256, bool), 'right': np.zeros(256, bool)}
_HAND_OWN['left'][[_P_BG, _P_L_HAND, _P_L_FORE]] = True
_HAND_OWN['right'][[_P_BG, _P_R_HAND, _P_R_FORE]] = True


def _sleeve(subject, segment: str, t: float) -> bool:
  """Whether the point at fraction t of the 'upper' / 'fore' arm is in the sleeve."""
  kind, end = subject['sleeve'], subject['sleeve_end']
  if kind == 'short':
    return segment == 'upper' and t < end
  return segment == 'upper' or t < end


def render_video(seed: int, subject: dict, class_name: str, video_index: int,
                 motion: dict | None = None, room: np.ndarray | None = None, **motion_kw) -> dict:
  """Renders one video: RGB frames, depth frames, hands and visibility.

  Args:
    seed, subject, class_name, video_index, **motion_kw: as `sample_motion`.
    motion: a precomputed `sample_motion(...)` result for the same arguments.
    room: the subject's room texture (`static_hands.room_background`).

  Returns:
    dict: motion (the `sample_motion` dict), rgb uint8 [T, H, W, 3],
    depth_grey uint8 [T, H, W] (`encode_depth`), hand_joints2d float32
    [T, 2, 21, 2] (left, right; clean), hand_shape [T, 2] str (OpenSign
    label shown, 'None' for relaxed / transitional), occluded bool [T, 19]
    (model keypoints + head points covered by another part), hand_occluded
    bool [T, 2, 21].
  """
  if motion is None:
    motion = sample_motion(seed, subject, class_name, video_index, **motion_kw)
  gesture = _CLASS_BY_NAME[class_name]
  rng = _rng(seed, _STREAM_RENDER, subject['index'], _class_index(class_name), video_index)
  width, height, focal = motion['width'], motion['height'], motion['focal_px']
  if room is None:
    room = _room(subject, width, height)
  look = _video_look(rng, subject, motion, room)
  gain, lut = look.gain, look.lut

  colour_cache = {}

  def colour_map(colour):
    # Person colours get the video's light and gamma (the room has them already).
    key = (float(colour[0]), float(colour[1]), float(colour[2]))
    mapped = colour_cache.get(key)
    if mapped is None:
      mapped = tuple(float(lut[int(min(max(v * g, 0.0), 255.0))]) for v, g in zip(key, gain))
      colour_cache[key] = mapped
    return mapped

  geometry_cache = {}

  n = len(motion['angles'])
  j2, j3 = motion['joints2d'].astype(np.float64), motion['joints3d'].astype(np.float64)
  h2, h3 = motion['head2d'].astype(np.float64), motion['head3d'].astype(np.float64)
  skin = np.asarray(subject['skin_rgb']) * rng.uniform(0.95, 1.05)
  shirt = np.asarray(subject['shirt_rgb'])
  sleeve_colour = shirt * 0.92
  trousers = np.asarray(subject['trousers_rgb'])
  hair = np.asarray(subject['hair_rgb'])
  handed = motion['handedness']
  active_hands = ('left', 'right') if gesture.two_handed else (handed,)
  gesture_pose = {s: static_hands.sample_hand_pose(rng, gesture.hand_shape, subject)
                  for s in ('left', 'right')}
  open_pose = static_hands.sample_hand_pose(rng, '5', subject)
  fist_pose = static_hands.sample_hand_pose(rng, 'A', subject)
  relaxed = static_hands._relaxed_pose()
  wrist_roll = {s: np.radians(rng.normal(0.0, 6.0)) for s in ('left', 'right')}
  crease_seed = int(rng.integers(0, 2**31))
  palm_scale = 0.55 if class_name == 'clap' else 1.0
  eye_colour = colour_map((30.0, 25.0, 25.0))
  mouth_colour = colour_map(skin * 0.6)
  belt_colour = colour_map(trousers * 0.6)
  shift, one = static_hands._SHIFT, static_hands._ONE
  fix = static_hands._fix

  rgb_frames = np.empty((n, height, width, 3), np.uint8)
  depth_frames = np.empty((n, height, width), np.uint8)
  hand_joints = np.zeros((n, 2, skeleton.NUM_HAND_21, 2), np.float32)
  hand_shape = np.full((n, 2), 'None', dtype='<U4')
  occluded = np.zeros((n, body.NUM_KEYPOINTS + 5), bool)
  hand_occluded = np.zeros((n, 2, skeleton.NUM_HAND_21), bool)
  K = body
  arms = {'left': (K.LSHOULDER, K.LELBOW, K.LWRIST, _P_L_UPPER, _P_L_FORE, _P_L_HAND),
          'right': (K.RSHOULDER, K.RELBOW, K.RWRIST, _P_R_UPPER, _P_R_FORE, _P_R_HAND)}
  hole_kernel = np.ones((3, 3), np.uint8)

  # --- Per-video geometry, vectorized over frames -------------------------
  # Every primitive: (sort depth [T], method name, argument arrays), painted
  # far to near. Sort depths put the torso and legs a little behind limbs at
  # the same joint depth; the depth written is the front surface.
  z = j3[..., 2]                                        # [T, 14]
  hz = h3[..., 2]                                       # [T, 5]
  f_over = focal                                        # px = metres * f / depth
  prims = []
  for hip, knee, ankle in ((K.RHIP, K.RKNEE, K.RANKLE), (K.LHIP, K.LKNEE, K.LANKLE)):
    sort = 0.5 * (z[:, hip] + z[:, ankle]) + 0.06
    for a, b, r0, r1, shade in ((hip, knee, 0.075, 0.06, 0.95), (knee, ankle, 0.06, 0.05, 0.9)):
      zz = 0.5 * (z[:, a] + z[:, b])
      prims.append((sort, 'capsule', (j2[:, a], j2[:, b], r0 * f_over / zz, r1 * f_over / zz),
                    trousers * shade, zz - r0, _P_LEGS))
    shoe = j2[:, ankle] + np.stack([np.zeros(n), 0.03 * f_over / z[:, ankle]], 1)
    prims.append((sort, 'ellipse', (shoe, np.stack([0.055 * f_over / z[:, ankle],
                                                    0.035 * f_over / z[:, ankle]], 1)),
                  (40.0, 35.0, 35.0), z[:, ankle] - 0.05, _P_LEGS))
  # Torso: three bands from the shoulders to below the hips (depth graded).
  across = j2[:, K.RSHOULDER] - j2[:, K.LSHOULDER]
  u_sh = across / np.maximum(np.linalg.norm(across, axis=-1, keepdims=True), 1e-6)
  up_img = np.stack([u_sh[:, 1], -u_sh[:, 0]], 1)
  up_img = np.where(up_img[:, 1:2] > 0, -up_img, up_img)
  z_top, z_bottom = z[:, K.NECK], 0.5 * (z[:, K.RHIP] + z[:, K.LHIP])
  pad_sh = (0.045 * f_over / z_top)[:, None]
  lift = (0.02 * f_over / z_top)[:, None]
  hip_axis = j2[:, K.RHIP] - j2[:, K.LHIP]
  u_hip = hip_axis / np.maximum(np.linalg.norm(hip_axis, axis=-1, keepdims=True), 1e-6)
  pad_hip = (0.035 * f_over / z_bottom)[:, None]
  drop = (0.06 * f_over / z_bottom)[:, None]
  top = (j2[:, K.RSHOULDER] + u_sh * pad_sh + up_img * lift,
         j2[:, K.LSHOULDER] - u_sh * pad_sh + up_img * lift)
  bottom = (j2[:, K.RHIP] + u_hip * pad_hip - up_img * drop,
            j2[:, K.LHIP] - u_hip * pad_hip - up_img * drop)
  torso_sort = 0.5 * (z[:, K.NECK] + z[:, K.RHIP]) + 0.05
  for k in range(3):
    a, b = k / 3.0, (k + 1) / 3.0
    quad = np.stack([top[0] + a * (bottom[0] - top[0]), top[1] + a * (bottom[1] - top[1]),
                     top[1] + b * (bottom[1] - top[1]), top[0] + b * (bottom[0] - top[0])], 1)
    zz = z_top + 0.5 * (a + b) * (z_bottom - z_top) - 0.1      # chest surface
    prims.append((torso_sort, 'polygon', (quad,), shirt * (1.0 - 0.04 * k), zz, _P_TORSO))
  belt = np.stack([bottom[0], bottom[1]], 1) + (up_img * 0.07 * f_over / z_bottom[:, None])[:, None]
  prims.append((torso_sort, 'line', (belt[:, 0], belt[:, 1], np.maximum(
      1, (0.02 * f_over / z_bottom).astype(np.int64))), belt_colour, None, None))
  # Head: neck, hair, face (it turns with the head), eyes, mouth.
  head_sort = hz[:, 0] + 0.02
  hpx = f_over / hz[:, 0]
  prims.append((head_sort, 'capsule', (j2[:, K.NECK], h2[:, 0], 0.045 * f_over / z[:, K.NECK],
                                       0.04 * hpx), skin * 0.9, z[:, K.NECK] - 0.04, _P_NECK))
  prims.append((head_sort, 'ellipse', (h2[:, 0] - np.stack([np.zeros(n), 0.012 * hpx], 1),
                                       np.stack([0.085 * hpx, 0.115 * hpx], 1)),
                hair, hz[:, 0] - 0.02, _P_HEAD))
  face = (0.15 * (h2[:, 1] + h2[:, 2]) + 0.3 * j2[:, K.NOSE] + 0.4 * h2[:, 0]
          - np.stack([np.zeros(n), 0.01 * hpx], 1))
  prims.append((head_sort, 'ellipse', (face, np.stack([0.075 * hpx, 0.102 * hpx], 1)), skin,
                hz[:, 0] - 0.08, _P_HEAD))
  for e in (1, 2):
    prims.append((head_sort, 'dot', (h2[:, e], np.maximum(0.009 * hpx, 1.0 / one)), eye_colour,
                  None, None))
  mouth = j2[:, K.NOSE] + np.stack([np.zeros(n), 0.035 * hpx], 1)
  half = np.stack([0.02 * hpx, np.zeros(n)], 1)
  prims.append((head_sort, 'line', (mouth - half, mouth + half, np.ones(n, np.int64)),
                mouth_colour, None, None))
  # Arms: upper arm in 2 pieces, forearm in 3, sleeve or skin per piece.
  for side, (sh, el, wr, part_u, part_f, _) in arms.items():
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
        prims.append((0.5 * (za + zb), 'capsule',
                      (a2, b2, (ra + extra) * f_over / za, (rb + extra) * f_over / zb),
                      sleeve_colour if covered else skin * 0.97, 0.5 * (za + zb) - ra, part))

  # Hands: orientation in the image, and which geometry each frame shows.
  env = motion['envelope'].astype(np.float64)
  hand_plan = []
  for s_i, side in enumerate(('left', 'right')):
    sh, el, wr, _, part_f, part_h = arms[side]
    forearm = j2[:, wr] - j2[:, el]
    length = np.linalg.norm(forearm, axis=-1)
    direction = forearm / np.maximum(length, 1e-6)[:, None]
    expected = subject['bones']['forearm'] * f_over / z[:, wr]
    # A forearm pointing at the camera has no image direction: fingers up.
    visible = _smoothstep((length / np.maximum(expected, 1e-6) - 0.2) / 0.3)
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
    finger = np.stack([c * finger[:, 0] - s_ * finger[:, 1],
                       s_ * finger[:, 0] + c * finger[:, 1]], 1)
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
    hand_plan.append((s_i, side, wr, part_h, finger, thumb, keys))

  def geometry_for(key):
    geometry = geometry_cache.get(key)
    if geometry is None:
      if key[1] == 'relaxed':
        pose, scale = relaxed, 0.6
      else:
        side, mix, form, scale = key
        shape = (_blend_hand(open_pose, fist_pose, mix) if class_name == 'come_here'
                 else gesture_pose[side])
        pose = _blend_hand(relaxed, shape, form)
      geometry = static_hands.hand_geometry(pose, subject, palm_scale=scale)
      geometry_cache[key] = geometry
    return geometry

  canvas = _IndexCanvas(look.background.copy(), colour_map)
  draw_rgb_line = functools.partial(cv2.line, lineType=cv2.LINE_AA, shift=static_hands._SHIFT)

  for i in range(n):
    canvas.reset(look.background)
    items = [(float(sort[i]), p) for p in prims for sort in (p[0],)]
    for s_i, side, wr, part_h, finger, thumb, keys in hand_plan:
      items.append((float(z[i, wr]) - 0.01, (None, 'hand', s_i, wr, part_h, finger[i],
                                             thumb[i], keys[i])))
    items.sort(key=lambda item: -item[0])
    for _, p in items:
      kind = p[1]
      if kind == 'hand':
        _, _, s_i, wr, part_h, finger, thumb, key = p
        hand_joints[i, s_i] = static_hands._draw_hand(
            canvas, geometry_for(key), j2[i, wr], finger, thumb, focal / z[i, wr], z[i, wr],
            skin, part_h, np.random.default_rng([crease_seed, s_i]))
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
        draw_rgb_line(canvas.rgb, fix(args[0]), fix(args[1]), colour, int(args[2]))
      else:   # 'dot': colour only (eyes)
        cv2.circle(canvas.rgb, fix(args[0]), max(int(args[1] * one), 1), colour, -1,
                   cv2.LINE_AA, static_hands._SHIFT)

    parts = cv2.LUT(canvas.index, _lut(canvas.parts, np.uint8))
    # Visibility of the keypoints: which part covers each one.
    pts = np.concatenate([j2[i], h2[i]], axis=0)
    xy = np.round(pts).astype(np.int64)
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height)
    seen = np.zeros(len(pts), np.int64)
    seen[inside] = parts[xy[inside, 1], xy[inside, 0]]
    occluded[i] = ~_OWN_MASK[np.arange(len(pts)), seen]
    for s_i, side in enumerate(('left', 'right')):
      hxy = np.round(hand_joints[i, s_i]).astype(np.int64)
      ok = (hxy[:, 0] >= 0) & (hxy[:, 0] < width) & (hxy[:, 1] >= 0) & (hxy[:, 1] < height)
      covered = np.zeros(len(hxy), np.int64)
      covered[ok] = parts[hxy[ok, 1], hxy[ok, 0]]
      hand_occluded[i, s_i] = ~_HAND_OWN[side][covered]

    # Depth: the wall where nothing was drawn; Kinect holes at depth edges.
    grey = cv2.LUT(canvas.index, _lut(encode_depth(np.asarray(canvas.depth_m)), np.uint8))
    np.copyto(grey, look.wall_grey, where=canvas.index == 0)
    edges = cv2.morphologyEx(parts, cv2.MORPH_GRADIENT, hole_kernel) > 0
    h = i % len(look.holes_edge)
    grey[(edges & look.holes_edge[h]) | look.holes_any[h]] = 0
    depth_frames[i] = grey
    image = canvas.rgb
    if look.blur > 0:
      image = cv2.GaussianBlur(image, (3, 3), look.blur)
    k = int(rng.integers(0, len(look.noise_add)))
    rgb_frames[i] = cv2.subtract(cv2.add(image, look.noise_add[k]), look.noise_sub[k])

  return {'motion': motion, 'rgb': rgb_frames, 'depth_grey': depth_frames,
          'hand_joints2d': hand_joints, 'hand_shape': hand_shape, 'occluded': occluded,
          'hand_occluded': hand_occluded}


# ---------------------------------------------------------------- keypoints --

# BODY_25 slots of the head points (head2d rows 1..4).
_HEAD_BODY25 = (skeleton.REYE, skeleton.LEYE, skeleton.REAR, skeleton.LEAR)
CONFIDENCE_RANGE = (0.3, 0.95)


def _bursts(rng, start_prob, keep_prob=0.55, max_len=6):
  """Dropped-detection mask [T, J]: bursts start with `start_prob` [T, J]."""
  n, j = start_prob.shape
  dropped = np.zeros((n, j), bool)
  run = np.zeros(j, np.int64)
  start = rng.random((n, j)) < start_prob
  keep = rng.random((n, j)) < keep_prob
  for i in range(n):
    cont = (run > 0) & keep[i] & (run < max_len)
    new = (run == 0) & start[i]
    dropped[i] = cont | new
    run = np.where(dropped[i], run + 1, 0)
  return dropped


def openpose_keypoints(seed: int, subject: dict, class_name: str, video_index: int,
                       render: dict) -> dict:
  """OpenPose-like detections of a rendered video (see the module docstring).

  Returns:
    dict: pose float32 [T, 25, 3] (x, y, confidence) BODY_25, hand_left /
    hand_right float32 [T, 21, 3], jitter_px (the video's body jitter sigma).
  """
  motion = render['motion']
  rng = _rng(seed, _STREAM_KEYPOINTS, subject['index'], _class_index(class_name), video_index)
  width, height = motion['width'], motion['height']
  n = len(motion['angles'])
  clean = np.concatenate([motion['joints2d'], motion['head2d'][:, 1:]], axis=1).astype(np.float64)
  slots = np.array(list(body.BODY25_INDEX) + list(_HEAD_BODY25))
  occluded = np.concatenate([render['occluded'][:, :body.NUM_KEYPOINTS],
                             render['occluded'][:, body.NUM_KEYPOINTS + 1:]], axis=1)
  # Speed in shoulder widths per frame: fast joints blur and get lost.
  shoulder_px = np.linalg.norm(motion['joints2d'][:, body.RSHOULDER]
                               - motion['joints2d'][:, body.LSHOULDER], axis=-1)
  speed = np.zeros(clean.shape[:2])
  speed[1:] = np.linalg.norm(np.diff(clean, axis=0), axis=-1)
  speed[0] = speed[1] if n > 1 else 0.0
  fast = np.clip(speed / np.maximum(shoulder_px, 1.0)[:, None] / 0.3, 0.0, 1.0)
  sigma = rng.uniform(1.0, 3.0)
  base = rng.uniform(0.75, 0.92)
  drop_rate = rng.uniform(0.01, 0.04)
  ears = np.zeros(clean.shape[1], bool)
  ears[-2:] = True
  xy = clean + rng.normal(0.0, 1.0, clean.shape) * (sigma * (1.0 + 0.5 * fast))[..., None]
  conf = (base - 0.2 * fast - 0.25 * occluded - 0.15 * ears
          + rng.normal(0.0, 0.03, fast.shape))
  dropped = _bursts(rng, drop_rate * (1.0 + 4.0 * fast + 6.0 * occluded + 2.0 * ears))
  inside = ((xy[..., 0] >= 0) & (xy[..., 0] <= width - 1) & (xy[..., 1] >= 0)
            & (xy[..., 1] <= height - 1))
  present = inside & ~dropped
  pose = np.zeros((n, skeleton.NUM_BODY_25, 3), np.float32)
  values = np.concatenate([xy, np.clip(conf, *CONFIDENCE_RANGE)[..., None]], axis=-1)
  pose[:, slots] = np.where(present[..., None], values, 0.0)
  # MidHip from the two hips (as OpenPose's BODY_25 places it).
  mid = 0.5 * (clean[:, body.RHIP] + clean[:, body.LHIP])
  mid = mid + rng.normal(0.0, sigma, mid.shape)
  hips_ok = present[:, body.RHIP] & present[:, body.LHIP]
  mid_conf = np.minimum(values[:, body.RHIP, 2], values[:, body.LHIP, 2])
  pose[:, skeleton.MIDHIP] = np.where(hips_ok[:, None],
                                      np.concatenate([mid, mid_conf[:, None]], 1), 0.0)

  hands_out = {}
  wrist_depth = motion['joints3d'][:, [body.LWRIST, body.RWRIST], 2]
  for s_i, side in enumerate(('left', 'right')):
    joints = render['hand_joints2d'][:, s_i].astype(np.float64)
    side_px = motion['focal_px'] * HAND_EXTENT_M / wrist_depth[:, s_i]
    # Small, distant hands are missed more often (OpenPose hand detector).
    miss_rate = 0.02 + 0.1 * np.clip((25.0 - side_px) / 15.0, 0.0, 1.0)
    missed = _bursts(rng, np.broadcast_to(miss_rate[:, None], (n, 1)).copy())[:, 0]
    hand_occ = render['hand_occluded'][:, s_i]
    hand_speed = np.zeros(n)
    hand_speed[1:] = np.linalg.norm(np.diff(joints[:, 0], axis=0), axis=-1)
    hand_fast = np.clip(hand_speed / np.maximum(side_px, 1.0) / 0.5, 0.0, 1.0)
    h_xy = joints + rng.normal(0.0, 0.6 * sigma, joints.shape)
    h_conf = (rng.uniform(0.45, 0.9) - 0.25 * hand_fast[:, None] - 0.2 * hand_occ
              + rng.normal(0.0, 0.05, hand_occ.shape))
    h_drop = rng.random(hand_occ.shape) < 0.03 + 0.25 * hand_occ
    h_inside = ((h_xy[..., 0] >= 0) & (h_xy[..., 0] <= width - 1) & (h_xy[..., 1] >= 0)
                & (h_xy[..., 1] <= height - 1))
    ok = h_inside & ~h_drop & ~missed[:, None]
    kp = np.zeros((n, skeleton.NUM_HAND_21, 3), np.float32)
    kp[..., :2] = np.where(ok[..., None], h_xy, 0.0)
    kp[..., 2] = np.where(ok, np.clip(h_conf, *CONFIDENCE_RANGE), 0.0)
    hands_out[side] = kp
  return {'pose': _quantize_keypoints(pose), 'hand_left': _quantize_keypoints(hands_out['left']),
          'hand_right': _quantize_keypoints(hands_out['right']), 'jitter_px': float(sigma)}


# ------------------------------------------------------------------- writers --


def _atomic_path(path: str) -> str:
  stem, ext = os.path.splitext(path)
  return f'{stem}.tmp{os.getpid()}{ext}'


def write_npz(path, arrays: dict) -> None:
  """np.savez with fixed zip timestamps: the same arrays give the same bytes."""
  path = os.fspath(path)
  tmp = _atomic_path(path)
  try:
    with zipfile.ZipFile(tmp, 'w', zipfile.ZIP_STORED) as zf:
      for key in sorted(arrays):
        buf = io.BytesIO()
        np.lib.format.write_array(buf, np.asanyarray(arrays[key]), allow_pickle=False)
        info = zipfile.ZipInfo(f'{key}.npy', date_time=(1980, 1, 1, 0, 0, 0))
        info.external_attr = 0o644 << 16
        zf.writestr(info, buf.getvalue())
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise


def write_video(path, frames: np.ndarray, fps: float) -> None:
  """Writes uint8 frames [T, H, W, 3] (RGB) or [T, H, W] (grey) as an MJPG .avi."""
  path = os.fspath(path)
  frames = np.asarray(frames)
  if frames.dtype != np.uint8 or frames.ndim not in (3, 4) or len(frames) == 0:
    raise ValueError(f'{path}: frames must be uint8 [T, H, W(, 3)] with T >= 1, '
                     f'got {frames.dtype} {frames.shape}')
  height, width = frames.shape[1:3]
  tmp = _atomic_path(path)
  fourcc = cv2.VideoWriter_fourcc(*'MJPG')
  # FFmpeg takes grey frames as one channel (cheaper and less lossy); readers
  # get three equal channels back, as from IsoGD's K videos. OpenCV's own
  # MJPEG writer (always built in) is the fallback, with BGR frames.
  grey_input = frames.ndim == 3
  writer = cv2.VideoWriter(tmp, cv2.CAP_FFMPEG, fourcc, float(fps), (width, height),
                           not grey_input)
  if not writer.isOpened():
    grey_input = False
    writer = cv2.VideoWriter(tmp, cv2.CAP_OPENCV_MJPEG, fourcc, float(fps), (width, height), True)
  try:
    if not writer.isOpened():
      raise RuntimeError(f'{path}: OpenCV cannot open an MJPG video writer')
    for frame in frames:
      if frame.ndim == 3:
        frame = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
      elif not grey_input:
        frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
      writer.write(frame)
    writer.release()
    os.replace(tmp, path)
  except BaseException:
    writer.release()
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise


def _quantize_keypoints(keypoints: np.ndarray) -> np.ndarray:
  """(x, y) to 0.01 px and confidence to 0.001, as float32 (OpenPose-like precision)."""
  out = np.asarray(keypoints, np.float64).copy()
  out[..., :2] = np.round(out[..., :2], 2)
  out[..., 2] = np.round(out[..., 2], 3)
  return out.astype(np.float32)


def ground_truth(motion: dict, render: dict, subject: dict, label: int, class_name: str,
                 jitter_px: float) -> dict:
  """The arrays of a video's ground_truth .npz (see `generate_dynamic_dataset`)."""
  j3, j2 = motion['joints3d'], motion['joints2d']
  wrist_depth = j3[:, [body.LWRIST, body.RWRIST], 2]
  hand_centre = render['hand_joints2d'].mean(axis=2)                 # eq. 4.4, true joints
  forearm = j2[:, [body.LWRIST, body.RWRIST]] - j2[:, [body.LELBOW, body.RELBOW]]
  angle = np.arctan2(forearm[..., 1], forearm[..., 0])
  side = motion['focal_px'] * HAND_EXTENT_M / wrist_depth
  boxes = np.concatenate([hand_centre, side[..., None], angle[..., None]], axis=-1)
  cam = motion['camera']
  f32 = np.float32
  return {
      'joints3d': j3.astype(f32), 'joints2d': j2.astype(f32),
      'neck_depth': j3[:, body.NECK, 2].astype(f32), 'wrist_depth': wrist_depth.astype(f32),
      'hand_boxes': boxes.astype(f32), 'angles': motion['angles'].astype(f32),
      'subject': np.int64(subject['index']), 'label': np.int64(label),
      'label_name': np.str_(class_name), 'fps': np.float64(motion['fps']),
      'focal_px': np.float64(motion['focal_px']), 'handedness': np.str_(motion['handedness']),
      # Extras.
      'hand_joints2d': render['hand_joints2d'].astype(f32),
      'hand_shape': render['hand_shape'], 'head3d': motion['head3d'].astype(f32),
      'head2d': motion['head2d'].astype(f32),
      'camera_K': np.asarray(cam.K, f32), 'camera_R': np.asarray(cam.R, f32),
      'camera_t': np.asarray(cam.t, f32), 'height_m': np.float64(subject['height_m']),
      'keypoint_jitter_px': np.float64(jitter_px),
      'envelope': motion['envelope'].astype(f32),
  }


# ------------------------------------------------------------------- dataset --


def split_subjects(seed: int, subjects: int) -> dict[str, list[int]]:
  """Subject indices of each split, 3:1:1 (valid and test get round(N / 5) each, >= 1)."""
  if subjects < MIN_SUBJECTS:
    raise ValueError(f'subjects must be >= {MIN_SUBJECTS} for a subject-independent '
                     f'{":".join(map(str, SPLIT_RATIO))} train/valid/test split, got {subjects}')
  order = _rng(seed, _STREAM_SPLIT).permutation(subjects)
  held = max(1, int(round(subjects * SPLIT_RATIO[1] / sum(SPLIT_RATIO))))
  return {'train': sorted(int(s) for s in order[2 * held:]),
          'valid': sorted(int(s) for s in order[:held]),
          'test': sorted(int(s) for s in order[held:2 * held])}


def video_name(index: int) -> tuple[str, str, str]:
  """(folder, M name, K name) of the 1-based video number: ('001', 'M_00001', 'K_00001')."""
  return f'{(index - 1) // VIDEOS_PER_FOLDER + 1:03d}', f'M_{index:05d}', f'K_{index:05d}'


def _resolve_classes(classes) -> tuple[str, ...]:
  if isinstance(classes, (int, np.integer)):
    if not 1 <= classes <= len(CLASSES):
      raise ValueError(f'classes must be between 1 and {len(CLASSES)} (the available gesture '
                       f'classes: {", ".join(CLASS_NAMES)}), got {classes}')
    return CLASS_NAMES[:int(classes)]
  names = tuple(classes)
  if not names:
    raise ValueError('classes must not be empty')
  unknown = [c for c in names if c not in _CLASS_BY_NAME]
  if unknown:
    raise ValueError(f'unknown gesture classes {unknown}; available: {", ".join(CLASS_NAMES)}')
  if len(set(names)) != len(names):
    raise ValueError(f'classes has duplicates: {list(names)}')
  return names


def _render_task(task):
  """Renders and writes one video; returns nothing (files are the result)."""
  (out_dir, seed, subject, class_name, label, rep, rel, motion_kw) = task
  split, folder, m_name, k_name = rel
  room = _room(subject, motion_kw['width'], motion_kw['height'])
  render = render_video(seed, subject, class_name, rep, room=room, **motion_kw)
  motion = render['motion']
  keypoints = openpose_keypoints(seed, subject, class_name, rep, render)
  video_dir = os.path.join(out_dir, split, folder)
  os.makedirs(video_dir, exist_ok=True)
  write_video(os.path.join(video_dir, f'{m_name}.avi'), render['rgb'], motion['fps'])
  write_video(os.path.join(video_dir, f'{k_name}.avi'), render['depth_grey'], motion['fps'])
  json_dir = os.path.join(out_dir, 'openpose', split, folder, m_name)
  os.makedirs(json_dir, exist_ok=True)
  for i in range(len(motion['angles'])):
    openpose.write_frame(os.path.join(json_dir, openpose.frame_filename(m_name, i)),
                         keypoints['pose'][i], keypoints['hand_left'][i],
                         keypoints['hand_right'][i])
  gt_dir = os.path.join(out_dir, 'ground_truth', split, folder)
  os.makedirs(gt_dir, exist_ok=True)
  write_npz(os.path.join(gt_dir, f'{m_name}.npz'),
            ground_truth(motion, render, subject, label, class_name, keypoints['jitter_px']))
  return len(motion['angles'])


# Files this generator writes (and temporary names of interrupted writes).
_OUTPUT_RE = re.compile(
    r'^((classes|info|subjects|(train|valid|test)_list)(\.tmp\d+)?\.(txt|json)'
    r'|(train|valid|test)/\d{3}/[MK]_\d{5}(\.tmp\d+)?\.avi'
    r'|openpose/(train|valid|test)/\d{3}/M_\d{5}/M_\d{5}_\d{12}_keypoints\.json'
    r'|ground_truth/(train|valid|test)/\d{3}/M_\d{5}(\.tmp\d+)?\.npz)(\.tmp\d+)?$')


def _write_text(path: str, text: str) -> None:
  tmp = _atomic_path(path)
  with open(tmp, 'w') as f:
    f.write(text)
  os.replace(tmp, path)


def generate_dynamic_dataset(out_dir, subjects: int = 10, classes: int | Sequence[str] = 12,
                             videos_per_class: int = 2, seed: int = 0, num_workers: int = 1,
                             progress: bool = True, overwrite: bool = False, *,
                             frames: tuple[int, int] = FRAMES, fps: float = FPS,
                             width: int = WIDTH, height: int = HEIGHT,
                             focal_px: float = FOCAL_PX,
                             distance_m: tuple[float, float] = DISTANCE_M) -> dict:
  """Writes a synthetic IsoGD-style data set (layout in the module docstring).

  Every subject performs every class `videos_per_class` times; subjects are
  split 3:1:1 into train/valid/test (`split_subjects`), so every class is in
  every split and no subject is in two. Within a split, videos are numbered
  subject by subject (in a seeded order of classes), 200 per folder.

  Ground truth `.npz` per video (T frames): joints3d [T, 14, 3] float32
  metres, camera frame (x right, y down, z forward; `body.KEYPOINT_NAMES`
  order); joints2d [T, 14, 2] float32 clean projected pixels; neck_depth
  [T] = joints3d[:, Neck, 2]; wrist_depth [T, 2] (left, right) camera z of
  the wrists; hand_boxes [T, 2, 4] (left, right) x (cx, cy, side_px,
  angle_rad): centre = mean of the 21 true hand joints (eq. 4.4), side =
  focal_px x 0.25 m / wrist_depth (SPEC 3), angle = atan2 of wrist - elbow
  in the image (`hands.forearm_box` convention); angles [T, 19]; subject,
  label (0-based), label_name, fps, focal_px, handedness ('left'/'right').
  Extras: hand_joints2d [T, 2, 21, 2], hand_shape [T, 2] (OpenSign label
  shown by each hand, 'None' when relaxed), head3d / head2d [T, 5, .] (head
  centre, REye, LEye, REar, LEar), camera_K / camera_R / camera_t (body ->
  camera: P_cam = R P + t), height_m, keypoint_jitter_px (sigma of the JSON
  pixel jitter), envelope [T] (0 rest .. 1 gesturing).

  Each video has its own RNG streams, so every file is byte-identical for a
  seed whatever `num_workers` is.

  Args:
    out_dir: destination folder; created, or empty.
    subjects: number of synthetic subjects (>= 5 for the 3:1:1 split).
    classes: number of classes (the first K of `CLASS_NAMES`) or a sequence
      of class names; labels follow this order.
    videos_per_class: videos per (subject, class).
    seed: non-negative integer.
    num_workers: processes rendering in parallel (1 = in this process).
    progress: show a tqdm progress bar.
    overwrite: replace a data set previously written to `out_dir` (only this
      generator's files are removed; any other file is an error).
    frames: (min, max) frames per video (IsoGD-like 40-80 at 10 fps).
    fps, width, height, focal_px: the camera (principal point at the centre).
    distance_m: (min, max) camera distance.

  Returns:
    dict: out_dir, num_videos, num_frames, classes, splits ({split: number
    of videos}), subjects ({split: subject indices}), seconds,
    frames_per_second.

  Raises:
    ValueError: bad arguments (too few subjects, unknown or too many
      classes, ...) or a non-empty `out_dir` without `overwrite`.
  """
  names = _resolve_classes(classes)
  if videos_per_class < 1:
    raise ValueError(f'videos_per_class must be >= 1, got {videos_per_class}')
  if seed < 0:
    raise ValueError(f'seed must be non-negative, got {seed}')
  if num_workers < 1:
    raise ValueError(f'num_workers must be >= 1, got {num_workers}')
  lo, hi = frames
  if not 1 <= lo <= hi:
    raise ValueError(f'frames must be (min, max) with 1 <= min <= max, got {frames}')
  if not 0 < distance_m[0] <= distance_m[1]:
    raise ValueError(f'distance_m must be (min, max) with 0 < min <= max, got {distance_m}')
  if fps <= 0 or focal_px <= 0 or width < 16 or height < 16:
    raise ValueError(f'need fps > 0, focal_px > 0 and an image of at least 16 x 16, got '
                     f'fps={fps}, focal_px={focal_px}, {width} x {height}')
  split_of = split_subjects(seed, subjects)
  out_dir = os.fspath(out_dir)
  if os.path.isdir(out_dir) and os.listdir(out_dir):
    if not overwrite:
      raise ValueError(f'{out_dir}: folder is not empty; pass overwrite=True to replace a '
                       f'previous synthetic data set')
    static_hands.clear_previous(out_dir, _OUTPUT_RE)
  os.makedirs(out_dir, exist_ok=True)
  start = time.perf_counter()
  people = {s: subject_params(seed, s) for s in range(subjects)}
  motion_kw = {'frames': (int(lo), int(hi)), 'fps': float(fps), 'width': int(width),
               'height': int(height), 'focal_px': float(focal_px),
               'distance_m': (float(distance_m[0]), float(distance_m[1]))}
  tasks, lists = [], {}
  for split in SPLITS:
    lines = []
    for s in split_of[split]:
      order = [(c, r) for c in range(len(names)) for r in range(videos_per_class)]
      perm = _rng(seed, _STREAM_SPLIT, 1, s).permutation(len(order))
      for c, r in (order[k] for k in perm):
        folder, m_name, k_name = video_name(len(lines) + 1)
        tasks.append((out_dir, seed, people[s], names[c], c, r, (split, folder, m_name, k_name),
                      motion_kw))
        lines.append(f'{split}/{folder}/{m_name}.avi {split}/{folder}/{k_name}.avi {c + 1}')
    lists[split] = lines
  bar = tqdm.tqdm(total=len(tasks), disable=not progress, desc='upper-body videos',
                  unit='video')
  num_frames = 0
  with bar:
    if num_workers <= 1:
      for task in tasks:
        num_frames += _render_task(task)
        bar.update(1)
    else:
      # 'spawn': safe even when the parent has started JAX threads.
      context = multiprocessing.get_context('spawn')
      with concurrent.futures.ProcessPoolExecutor(num_workers, mp_context=context) as pool:
        for count in pool.map(_render_task, tasks, chunksize=1):
          num_frames += count
          bar.update(1)
  # Lists and metadata last: a list only names videos that exist.
  for split in SPLITS:
    _write_text(os.path.join(out_dir, f'{split}_list.txt'), '\n'.join(lists[split]) + '\n')
  _write_text(os.path.join(out_dir, 'classes.txt'), '\n'.join(names) + '\n')
  split_by_subject = {s: split for split in SPLITS for s in split_of[split]}
  _write_text(os.path.join(out_dir, 'subjects.json'), json.dumps(
      {'subjects': [{**people[s], 'split': split_by_subject[s]} for s in range(subjects)]},
      indent=1, sort_keys=True) + '\n')
  info = {'seed': int(seed), 'classes': list(names),
          'hand_shapes': {n: _CLASS_BY_NAME[n].hand_shape for n in names},
          'two_handed': [n for n in names if _CLASS_BY_NAME[n].two_handed],
          'videos_per_class': int(videos_per_class), 'num_subjects': int(subjects),
          'fps': float(fps), 'width': int(width), 'height': int(height),
          'focal_px': float(focal_px), 'principal_point': [(width - 1) / 2.0, (height - 1) / 2.0],
          'frames': [int(lo), int(hi)], 'distance_m': [float(v) for v in distance_m],
          'hand_extent_m': HAND_EXTENT_M,
          'depth_encoding': {'near_m': DEPTH_NEAR_M, 'step_m': DEPTH_STEP_M,
                             'far_m': DEPTH_FAR_M,
                             'formula': 'grey = 255 - round((depth_m - near_m) / step_m), '
                                        'clipped to 1..255; 0 = no reading'},
          'label_base': 1, 'split_ratio': list(SPLIT_RATIO)}
  _write_text(os.path.join(out_dir, 'info.json'), json.dumps(info, indent=1, sort_keys=True) + '\n')
  seconds = time.perf_counter() - start
  return {'out_dir': out_dir, 'num_videos': len(tasks), 'num_frames': int(num_frames),
          'classes': list(names), 'splits': {k: len(v) for k, v in lists.items()},
          'subjects': split_of, 'seconds': seconds,
          'frames_per_second': num_frames / max(seconds, 1e-9)}


# ----------------------------------------------------------------------- CLI --


def add_generate_parser(subparsers) -> argparse.ArgumentParser:
  """Adds `dynamic` to the `gesture-jax generate KIND` subparsers."""
  p = subparsers.add_parser(
      'dynamic', help='IsoGD-style RGB + depth .avi videos, OpenPose JSON, 3D ground truth',
      description='Synthetic upper-body dynamic gestures in the ChaLearn IsoGD layout: '
      '<out>/{train,valid,test}/NNN/{M,K}_xxxxx.avi, *_list.txt, openpose/ JSON per frame '
      'and ground_truth/ .npz (3D joints, depths, hand boxes).')
  p.add_argument('--out', required=True)
  p.add_argument('--subjects', type=int, default=10, help='>= 5 (3:1:1 split by subject)')
  p.add_argument('--classes', type=int, default=12, help=f'1..{len(CLASSES)}')
  p.add_argument('--videos-per-class', type=int, default=2, help='per subject and class')
  p.add_argument('--seed', type=int, default=0)
  p.add_argument('--num-workers', type=int, default=1)
  p.add_argument('--overwrite', action='store_true')
  p.set_defaults(func=run_generate_dynamic)
  return p


def run_generate_dynamic(args, overrides=()) -> dict:
  """The `gesture-jax generate dynamic` action."""
  summary = generate_dynamic_dataset(
      args.out, subjects=args.subjects, classes=args.classes,
      videos_per_class=args.videos_per_class, seed=args.seed,
      num_workers=getattr(args, 'num_workers', 1), overwrite=getattr(args, 'overwrite', False),
      progress=True)
  print(f"wrote {summary['num_videos']} synthetic gesture videos "
        f"({summary['num_frames']} frames) to {os.path.abspath(args.out)}")
  return summary
