"""One person per sequence: track ids for everyone, and the one person to follow.

Example::

    from gesture_jax.pose import tracking

    # frames: list over time of [P_t, 25, 3] (x, y, confidence), P_t may be 0
    ids = tracking.track_people(frames)            # list of int [P_t], -1 = untracked
    state = tracking.init_tracker()                # the same, frame by frame (camera loop):
    state, ids_t = tracking.track_step(state, people_t)
    user = tracking.select_track(frames, ids)      # or index=0, or point=(320, 240)
    pose, present = tracking.follow(frames, user, ids)   # [T, 25, 3], bool [T]
    hands, _ = tracking.follow(hand_frames, user, ids)   # [T, 2, 21, 3], same rule

OpenPose lists the people of each frame in an arbitrary order, so "person 0"
or "the most confident person" of one frame need not be the same person in the
next. This module links the detections of consecutive frames into tracks,
picks the track that is "the user", and reads that person's keypoints out,
leaving a frame empty (never filled with someone else) when the user is not
in it. It is host-side numpy bookkeeping of variable-size per-frame lists.

Rules (``track_people``):

- A joint is present when ``skeleton.present_mask`` says so and its
  confidence is above ``min_confidence`` (default 0: OpenPose writes 0 for
  "not found", and a zero-confidence joint is no evidence of where a person is).
- A detection with fewer than ``min_joints`` (default 3) present joints is not
  tracked: its id is -1, and it never starts, continues or revives a track.
- The distance between a detection and a track is the mean Euclidean pixel
  distance over the joints present both in the detection and in the track's
  last seen pose; with fewer than ``min_joints`` joints in common it is no
  match.
- The gate: a pair farther apart than the gate is no match. The gate is
  ``gate_px`` pixels when given, else ``gate_fraction`` (default 0.5) times the
  size of the track's last seen pose (``person_size``: the larger of the
  neck-to-midhip and the shoulder-to-shoulder length, which stays right when
  the hips are out of frame or the person turns sideways; the diagonal of the
  bounding box of the present joints when neither is seen).
- Each frame is matched in two stages, each a Hungarian assignment
  (``scipy.optimize.linear_sum_assignment``) that takes as many pairs inside
  the gate as it can and, among those, the smallest total distance: first the
  tracks seen in the previous frame, then, for the detections left over, the
  tracks missing for 1 to ``max_missed`` (default 15, half a second at 30 fps)
  frames, compared with where they were last seen. A person thus comes back
  under the same id when they return within ``max_missed`` frames near (within
  the gate of) their last seen pose; a track missing for longer is closed.
- Detections left unmatched start new tracks, numbered 0, 1, 2, ... in order
  of appearance (within a frame, in OpenPose's order).

Rules (``select_track``), on tracked detections only:

- ``'largest_confident'`` (default): the track with the largest mean of
  (bounding-box diagonal of its present joints x mean confidence over all 25
  joints, missing joints counting 0) over the first ``first_frames`` (default
  30) frames in which anyone is tracked; a frame in which the track is absent
  counts 0, so a person present throughout beats a passer-by. Ties go to the
  smaller id.
- ``'index'``: the ``index``-th person, in OpenPose's order, of the first frame
  in which anyone is tracked.
- ``'point'``: the track whose neck, where first seen, is nearest to the pixel
  ``point`` (x, y); a track whose neck is never seen is placed at the mean of
  its first pose's present joints.

Hand-over (``hand_over_chain``): a track closes when its person is missing
for more than ``max_missed`` frames, and a person who comes back later gets a
new id. To keep following a lone user through such a gap, the followed
track hands over to a track that *starts after it was last seen*, the
earliest such start first (between tracks starting in the same frame:
``'largest_confident'`` over their first frames), and so on. A track that
existed while the followed one was alive is never taken: that is someone
else, standing beside the user. (So a stranger who arrives after the user
has left is followed; pass ``hand_over=False`` to the readers to stop at
the first track's end.)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from scipy import optimize

from gesture_jax.pose import skeleton

UNTRACKED = -1
RULES = ('largest_confident', 'index', 'point')
# Stands in for "outside the gate" in the assignment: any finite number larger than
# every sum of in-gate distances makes the solver prefer more matches over shorter ones.
_NO_MATCH = 1e12


def _as_people(frame) -> np.ndarray:
  """[P, 25, 3] float64 for one frame; an empty frame of any shape becomes [0, 25, 3]."""
  people = np.asarray(frame, np.float64)
  if people.size == 0:
    return np.zeros((0, skeleton.NUM_BODY_25, 3))
  if people.ndim != 3 or people.shape[1:] != (skeleton.NUM_BODY_25, 3):
    raise ValueError(f'expected people [P, 25, 3], got shape {people.shape}')
  return people


def joints_present(people: np.ndarray, min_confidence: float = 0.0) -> np.ndarray:
  """Joints that count for tracking.

  Args:
    people: [..., 25, 3] (x, y, confidence).
    min_confidence: a joint counts when its confidence is above this.

  Returns:
    bool [..., 25]: ``skeleton.present_mask`` and confidence > ``min_confidence``.
  """
  people = np.asarray(people)
  with np.errstate(invalid='ignore'):
    return np.asarray(skeleton.present_mask(people)) & (people[..., 2] > min_confidence)


def person_size(pose: np.ndarray, present: np.ndarray) -> float:
  """A person's size in pixels, the unit of the default gate.

  Args:
    pose: [25, 3] (x, y, confidence).
    present: bool [25], the joints to use (``joints_present``).

  Returns:
    The larger of |Neck - MidHip| and |RShoulder - LShoulder| over those whose
    two joints are present; else the diagonal of the bounding box of the
    present joints; 0 when no joint is present.
  """
  lengths = [
      float(np.linalg.norm(pose[a, :2] - pose[b, :2]))
      for a, b in ((skeleton.NECK, skeleton.MIDHIP), (skeleton.RSHOULDER, skeleton.LSHOULDER))
      if present[a] and present[b]
  ]
  if lengths:
    return max(lengths)
  return _box_diagonal(pose, present)


def _box_diagonal(pose: np.ndarray, present: np.ndarray) -> float:
  if not present.any():
    return 0.0
  xy = pose[present, :2]
  return float(np.linalg.norm(xy.max(axis=0) - xy.min(axis=0)))


def _distances(people, present, last, last_present, min_common) -> np.ndarray:
  """[P, K] mean distance over common joints; inf where fewer than min_common are common."""
  common = present[:, None, :] & last_present[None, :, :]  # [P, K, 25]
  diff = np.where(common[..., None], people[:, None, :, :2] - last[None, :, :, :2], 0.0)
  norms = np.linalg.norm(diff, axis=-1)  # [P, K, 25]
  count = common.sum(axis=-1)
  with np.errstate(invalid='ignore', divide='ignore'):
    mean = norms.sum(axis=-1) / count
  return np.where(count >= min_common, mean, np.inf)


def _assign(dist: np.ndarray, gate: np.ndarray) -> list[tuple[int, int]]:
  """(row, column) pairs inside the gate: most pairs, then the least total distance."""
  if dist.size == 0:
    return []
  inside = dist <= gate[None, :]
  if not inside.any():
    return []
  cost = np.where(inside, dist, _NO_MATCH)
  rows, cols = optimize.linear_sum_assignment(cost)
  return [(r, c) for r, c in zip(rows, cols) if inside[r, c]]


class TrackerState(NamedTuple):
  """What ``track_step`` carries from frame to frame (one entry per track ever started).

  Attributes:
    last: [K, 25, 3] each track's last seen pose.
    last_present: bool [K, 25] its joints that counted.
    last_seen: int [K] the frame index it was last seen in.
    gates: [K] its gate in pixels.
    frame: the index of the next frame.
  """
  last: np.ndarray
  last_present: np.ndarray
  last_seen: np.ndarray
  gates: np.ndarray
  frame: int


def init_tracker() -> TrackerState:
  """The state before the first frame."""
  return TrackerState(last=np.zeros((0, skeleton.NUM_BODY_25, 3)), last_present=np.zeros(
      (0, skeleton.NUM_BODY_25), bool), last_seen=np.zeros((0,), int), gates=np.zeros((0,)),
                      frame=0)


def _check_options(max_missed, min_joints):
  if max_missed < 0 or min_joints < 1:
    raise ValueError(f'need max_missed >= 0 and min_joints >= 1, got {max_missed}, {min_joints}')


def track_step(state: TrackerState, people, *, gate_px: float | None = None,
               gate_fraction: float = 0.5, max_missed: int = 15, min_joints: int = 3,
               min_confidence: float = 0.0) -> tuple[TrackerState, np.ndarray]:
  """One frame of ``track_people``, for a camera loop: ``(state, people) -> (state, ids)``.

  Args:
    state: ``init_tracker()`` or the previous step's state (not modified).
    people: [P, 25, 3] this frame's people (x, y, confidence), any order.
    gate_px, gate_fraction, max_missed, min_joints, min_confidence: as in
      ``track_people``.

  Returns:
    (the next state, int [P] track ids, -1 for untracked people).
  """
  _check_options(max_missed, min_joints)
  people = _as_people(people)
  last, last_present = state.last.copy(), state.last_present.copy()
  last_seen, gates, t = state.last_seen.copy(), state.gates.copy(), state.frame
  present = joints_present(people, min_confidence)
  ids = np.full(len(people), UNTRACKED, int)
  trackable = np.flatnonzero(present.sum(axis=-1) >= min_joints)
  missed = t - 1 - last_seen
  dist = _distances(people[trackable], present[trackable], last, last_present, min_joints)
  left = list(range(len(trackable)))
  for stage in (missed == 0, (missed >= 1) & (missed <= max_missed)):
    tracks = np.flatnonzero(stage)
    pairs = _assign(dist[np.ix_(left, tracks)], gates[tracks])
    for r, c in pairs:
      ids[trackable[left[r]]] = tracks[c]
    taken = {left[r] for r, _ in pairs}
    left = [i for i in left if i not in taken]
  for i in left:
    ids[trackable[i]] = len(last)
    last = np.concatenate([last, people[trackable[i]][None]])
    last_present = np.concatenate([last_present, present[trackable[i]][None]])
    last_seen = np.append(last_seen, t)
    gates = np.append(gates, 0.0)
  for p in np.flatnonzero(ids >= 0):
    k = ids[p]
    last[k], last_present[k], last_seen[k] = people[p], present[p], t
    size = person_size(people[p], present[p])
    gates[k] = gate_px if gate_px is not None else gate_fraction * size
  return TrackerState(last, last_present, last_seen, gates, t + 1), ids


def track_people(frames: Sequence[np.ndarray], **options) -> list[np.ndarray]:
  """Track ids for every person of every frame (rules in the module docstring).

  Args:
    frames: T arrays [P_t, 25, 3] (x, y, confidence), BODY_25, people in any
      order; P_t may be 0 (an empty array of any shape).
    **options: gate_px (the gate in pixels; None: gate_fraction x
      ``person_size``), gate_fraction (default 0.5), max_missed (frames a
      track may be missing and still be picked up; default 15), min_joints
      (present joints a detection needs to be tracked, and joints a detection
      and a track need in common to match; default 3), min_confidence (a
      joint counts when its confidence is above this; default 0). The
      streaming form is ``track_step``.

  Returns:
    T int arrays [P_t]: the track id of each person, -1 for untracked ones.
  """
  _check_options(options.get('max_missed', 15), options.get('min_joints', 3))
  state, out = init_tracker(), []
  for frame in frames:
    state, ids = track_step(state, frame, **options)
    out.append(ids)
  return out


def _check_ids(frames, track_ids) -> list[np.ndarray]:
  if len(frames) != len(track_ids):
    raise ValueError(f'{len(frames)} frames but {len(track_ids)} id arrays')
  people = [_as_people(f) for f in frames]
  for t, (p, ids) in enumerate(zip(people, track_ids)):
    if len(p) != len(ids):
      raise ValueError(f'frame {t}: {len(p)} people but {len(ids)} ids')
  return people


def select_track(frames: Sequence[np.ndarray], track_ids: Sequence[np.ndarray], *,
                 rule: str | None = None, first_frames: int = 30, index: int | None = None,
                 point: tuple[float, float] | None = None, min_confidence: float = 0.0) -> int:
  """The track of "the user" (rules in the module docstring).

  Args:
    frames: T arrays [P_t, 25, 3] (x, y, confidence), as given to ``track_people``.
    track_ids: T int arrays [P_t] from ``track_people``.
    rule: one of ``RULES``; None: ``'index'`` when ``index`` is given,
      ``'point'`` when ``point`` is given, else ``'largest_confident'``.
    first_frames: frames (counted from the first with anyone tracked) that
      ``'largest_confident'`` looks at.
    index: the person's position in OpenPose's order, for ``'index'``.
    point: (x, y) pixel, for ``'point'``.
    min_confidence: a joint counts when its confidence is above this.

  Returns:
    The chosen track id.

  Raises:
    ValueError: no one is tracked, the rule lacks its argument, or ``index``
      is out of range or names an untracked person.
  """
  if rule is None:
    if index is not None and point is not None:
      raise ValueError('give index or point, not both')
    rule = 'index' if index is not None else 'point' if point is not None else RULES[0]
  if rule not in RULES:
    raise ValueError(f'unknown rule {rule!r}; expected one of {RULES}')
  people = _check_ids(frames, track_ids)
  seen = [t for t, ids in enumerate(track_ids) if np.any(np.asarray(ids) >= 0)]
  if not seen:
    raise ValueError('no person is tracked in any frame')
  if rule == 'index':
    if index is None:
      raise ValueError("rule 'index' needs index")
    ids = np.asarray(track_ids[seen[0]])
    if not 0 <= index < len(ids) or ids[index] < 0:
      raise ValueError(f'frame {seen[0]}: person {index} is not a tracked person of {len(ids)}')
    return int(ids[index])
  if rule == 'point':
    if point is None:
      raise ValueError("rule 'point' needs point")
    return _nearest_neck(people, track_ids, np.asarray(point, np.float64), min_confidence)
  score: dict[int, float] = {}
  window = seen[:first_frames]
  for t in window:
    present = joints_present(people[t], min_confidence)
    for p, k in enumerate(np.asarray(track_ids[t])):
      if k >= 0:
        confidence = np.where(present[p], people[t][p, :, 2], 0.0).mean()
        size = _box_diagonal(people[t][p], present[p])
        score[int(k)] = score.get(int(k), 0.0) + size * confidence / len(window)
  return min(score, key=lambda k: (-score[k], k))


def _nearest_neck(people, track_ids, point, min_confidence) -> int:
  where: dict[int, np.ndarray] = {}  # track -> neck where first seen
  fallback: dict[int, np.ndarray] = {}  # track -> centroid of its first pose
  for frame, ids in zip(people, track_ids):
    present = joints_present(frame, min_confidence)
    for p, k in enumerate(np.asarray(ids)):
      k = int(k)
      if k < 0 or k in where:
        continue
      if present[p, skeleton.NECK]:
        where[k] = frame[p, skeleton.NECK, :2]
      elif k not in fallback:
        fallback[k] = frame[p, present[p], :2].mean(axis=0)
  where = {**fallback, **where}
  return min(where, key=lambda k: (float(np.linalg.norm(where[k] - point)), k))


def follow(frames: Sequence[np.ndarray], track_id: int,
           track_ids: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
  """One track's per-person data over time, zeros where that person is absent.

  Works for any per-person arrays that run parallel to the tracked poses, e.g.
  both hands [P_t, 2, 21, 3] from the same OpenPose files.

  Args:
    frames: T arrays [P_t, ...] in the order ``track_ids`` describes, e.g.
      poses [P_t, 25, 3] (x, y, confidence).
    track_id: the track to follow (``select_track``).
    track_ids: T int arrays [P_t] from ``track_people``.

  Returns:
    (data [T, ...], present bool [T]): the track's entry in each frame, and
    whether the track is in that frame; all zeros where it is not. The
    trailing shape is that of the frames' arrays (of [25, 3] when every frame
    is empty).
  """
  if len(frames) != len(track_ids):
    raise ValueError(f'{len(frames)} frames but {len(track_ids)} id arrays')
  arrays = [np.asarray(f) for f in frames]
  shapes = {a.shape[1:] for a in arrays if a.ndim >= 2 and a.size}
  if len(shapes) > 1:
    raise ValueError(f'frames of different per-person shapes: {sorted(shapes)}')
  shape = shapes.pop() if shapes else (skeleton.NUM_BODY_25, 3)
  dtypes = [a.dtype for a in arrays if a.size]
  dtype = np.result_type(*dtypes) if dtypes else np.float64
  data = np.zeros((len(arrays), *shape), dtype)
  present = np.zeros(len(arrays), bool)
  for t, (a, ids) in enumerate(zip(arrays, track_ids)):
    hits = np.flatnonzero(np.asarray(ids) == track_id)
    if len(hits) > 1:
      raise ValueError(f'frame {t}: track {track_id} appears {len(hits)} times')
    if a.size and len(a) != len(ids):
      raise ValueError(f'frame {t}: {len(a)} people but {len(ids)} ids')
    if len(hits):
      data[t], present[t] = a[hits[0]], True
  return data, present


def hand_over_chain(frames: Sequence[np.ndarray], track_ids: Sequence[np.ndarray], track_id: int, *,
                    first_frames: int = 30, min_confidence: float = 0.0) -> list[int]:
  """The tracks to follow in turn, starting with ``track_id`` (module docstring: hand-over).

  Args:
    frames: T arrays [P_t, 25, 3], as given to ``track_people``.
    track_ids: T int arrays [P_t] from ``track_people``.
    track_id: the first track (``select_track``).
    first_frames, min_confidence: as in ``select_track``, to choose between
      tracks that start in the same frame.

  Returns:
    [track_id, next, ...]: tracks that do not overlap in time, in order.
  """
  people = _check_ids(frames, track_ids)
  first: dict[int, int] = {}
  last: dict[int, int] = {}
  for t, ids in enumerate(track_ids):
    for k in np.asarray(ids):
      if k >= 0:
        first.setdefault(int(k), t)
        last[int(k)] = t
  if track_id not in last:
    raise ValueError(f'track {track_id} is in no frame')
  chain = [int(track_id)]
  while True:
    later = [k for k in first if first[k] > last[chain[-1]]]
    if not later:
      return chain
    start = min(first[k] for k in later)
    starting = {k for k in later if first[k] == start}
    if len(starting) == 1:
      chain.append(starting.pop())
      continue
    masked = [np.where(np.isin(ids, list(starting)), ids, UNTRACKED) for ids in track_ids[start:]]
    chain.append(
        select_track(people[start:], masked, first_frames=first_frames,
                     min_confidence=min_confidence))
