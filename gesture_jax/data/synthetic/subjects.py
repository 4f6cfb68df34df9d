"""Synthetic people: per-subject appearance, hands and body, a pure function of (seed, index).

Data sets are split by subject (SPEC 2.1), so what makes two people differ
lives here: skin tone, hand size, finger thickness, clothes, hair, a
personal way of forming signs, the room they are recorded in and, for the
moving body, sex, stature, bone lengths, handedness and how fast and wide
they gesture.

- `static_subject`: a person of the static hand frames (arm lengths scale
  with the hand; the wall a few metres behind).
- `dynamic_subject`: a person of the upper-body videos: the 19-angle body
  model with bones from the stature, plus the appearance of a
  `static_subject`.

    >>> from gesture_jax.data.synthetic import subjects
    >>> person = subjects.static_subject(seed=0, subject_index=3)
    >>> mover = subjects.dynamic_subject(seed=0, subject_index=3)
    >>> bones = subjects.subject_bones(mover)             # body.Bones
"""

from __future__ import annotations

import numpy as np

from gesture_jax.data import backgrounds
from gesture_jax.data.synthetic import seeding
from gesture_jax.kinematics import body

# Hand length, wrist crease to middle fingertip (adults).
HAND_LENGTH_M = (0.17, 0.21)
# Forearm (elbow to wrist) per hand length in the static frames.
FOREARM_PER_HAND = (1.32, 1.45)
_SKIN_LIGHT = np.array([238.0, 206.0, 180.0])
_SKIN_DARK = np.array([92.0, 58.0, 40.0])

# Subject body height, hard limits.
HEIGHT_M = (1.5, 1.95)
# Adult stature by sex, (mean, SD) in metres: typical of high-income Western
# populations (NCD Risk Factor Collaboration 2016, eLife 5:e13410; within-sex
# SD ~7 cm). Heights are drawn from these and redrawn outside HEIGHT_M, so the
# mixed population has SD ~9 cm instead of the 13 cm of a uniform draw over
# HEIGHT_M, which put as many 1.5 m as 1.72 m subjects in every split.
STATURE_M = {'female': (1.64, 0.065), 'male': (1.77, 0.07)}
# Winter's anthropometry: hand length = 0.108 x body height.
HAND_PER_HEIGHT = 0.108


def static_subject(seed: int, subject_index: int) -> dict:
  """Appearance and anatomy of a person in the static hand frames.

  Args:
    seed: data set seed (non-negative).
    subject_index: 0, 1, ...

  Returns:
    A JSON-ready dict of plain floats / lists: name (subject_NN), index,
    hand_length_m (`HAND_LENGTH_M`), palm width, finger thickness, forearm /
    upper-arm lengths, shoulder width, skin, shirt, trousers, hair colours,
    sleeve kind and length, a personal signing style (angle offsets added to
    every sign), jitter scale, and the room (background texture seed, wall
    depth and tilt).
  """
  rng = seeding.rng(seed, seeding.STATIC_SUBJECT, subject_index)
  hand_length = rng.uniform(*HAND_LENGTH_M)
  tone = rng.uniform(0.0, 1.0)
  skin = _SKIN_LIGHT * (1 - tone) + _SKIN_DARK * tone
  skin = skin * rng.uniform(0.94, 1.06, 3)
  sleeve = rng.choice(['short', 'three_quarter', 'long'])
  return {
      'name':
          f'subject_{subject_index:02d}',
      'index':
          int(subject_index),
      'hand_length_m':
          float(hand_length),
      'palm_width':
          float(rng.uniform(0.42, 0.48)),  # x hand length
      'finger_thickness':
          float(rng.uniform(0.85, 1.2)),
      'forearm_length_m':
          float(hand_length * rng.uniform(*FOREARM_PER_HAND)),
      'upper_arm_length_m':
          float(hand_length * rng.uniform(1.55, 1.75)),
      'shoulder_half_width_m':
          float(rng.uniform(0.16, 0.21)),
      'skin_rgb': [float(v) for v in np.clip(skin, 0, 255)],
      'shirt_rgb': [float(v) for v in backgrounds.random_colour(rng)],
      'trousers_rgb': [float(v) for v in backgrounds.random_colour(rng, saturation=0.3)],
      'hair_rgb': [float(v) for v in rng.uniform(10, 120) * np.array([1.0, 0.8, 0.6])],
      # Where the sleeve ends: fraction of the upper arm (short) or forearm.
      'sleeve':
          str(sleeve),
      'sleeve_end':
          float(
              rng.uniform(0.3, 0.8) if sleeve == 'short' else rng.uniform(0.3, 0.6) if sleeve ==
              'three_quarter' else rng.uniform(0.8, 0.95)),
      # Personal style: every person forms a sign a little differently.
      'style_flex_deg':
          rng.normal(0.0, 5.0, (4, 3)).tolist(),
      'style_spread_deg':
          rng.normal(0.0, 2.5, 4).tolist(),
      'style_thumb_deg':
          float(rng.normal(0.0, 5.0)),
      'jitter_scale':
          float(rng.uniform(0.8, 1.2)),
      'room_seed':
          int(rng.integers(0, 2**31)),
      'wall_depth_m':
          float(rng.uniform(2.7, 3.8)),
      'wall_tilt_m':
          rng.uniform(-0.15, 0.15, 2).tolist(),
  }


def _stature(rng: np.random.Generator, mean: float, sd: float) -> float:
  """A normal height redrawn until it lies in HEIGHT_M (a truncated normal)."""
  while True:
    h = float(rng.normal(mean, sd))
    if HEIGHT_M[0] <= h <= HEIGHT_M[1]:
      return h


def dynamic_subject(seed: int, subject_index: int) -> dict:
  """Anatomy, appearance, style and room of a person in the upper-body videos.

  Args:
    seed: data set seed (non-negative).
    subject_index: 0, 1, ...

  Returns:
    A JSON-ready dict: name (subject_NNN), index, sex, height_m
    (`STATURE_M` for the sex, truncated to `HEIGHT_M`), bones
    (`body.bone_lengths` with +-5-8 % per-bone variation), dominant_hand,
    speed / amplitude style factors, wrist-position offsets, wall distance
    behind the subject, plus the appearance fields of `static_subject`
    (skin, shirt, trousers, hair, sleeve, hand proportions, room texture
    seed) with hand_length_m = `HAND_PER_HEIGHT` x height (+-5 %).
  """
  if seed < 0 or subject_index < 0:
    raise ValueError(f'seed and subject_index must be non-negative, got {seed}, {subject_index}')
  rng = seeding.rng(seed, seeding.DYNAMIC_SUBJECT, subject_index)
  sex = 'female' if rng.random() < 0.5 else 'male'
  height = _stature(rng, *STATURE_M[sex])
  scale = {
      'upper_arm': float(rng.uniform(0.95, 1.05)), 'forearm': float(rng.uniform(0.95, 1.05)),
      'shoulder_half_width': float(rng.uniform(0.92, 1.08)),
      'hip_half_width': float(rng.uniform(0.92, 1.08))
  }
  bones = body.bone_lengths(height, scale)
  appearance_seed = int(rng.integers(0, 2**31))
  subject = static_subject(appearance_seed, subject_index)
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
      'hand_length_m': float(HAND_PER_HEIGHT * height * rng.uniform(0.95, 1.05)),
      'dominant_hand': 'right' if rng.random() < 0.8 else 'left',
      'speed': float(rng.uniform(0.85, 1.15)),
      'amplitude': float(rng.uniform(0.85, 1.15)),
      'offset': rng.uniform(-0.05, 0.05, 3).tolist(),  # (forward, outward, up), arm lengths
      'wall_behind_m': float(rng.uniform(0.8, 2.0)),
  })
  return subject


def subject_bones(subject: dict) -> body.Bones:
  """The subject's `body.Bones` (from `dynamic_subject(...)['bones']`)."""
  return body.Bones(**subject['bones'])
