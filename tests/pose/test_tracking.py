"""Tests for gesture_jax.pose.tracking: track ids in synthetic crowds, the user, following one."""

from __future__ import annotations

import numpy as np
import pytest

from gesture_jax.pose import skeleton
from gesture_jax.pose import tracking

# A standing person, BODY_25 offsets from the neck in pixels at scale 1:
# neck-to-midhip 120 px, shoulder to shoulder 80 px, so the default gate is 60 px.
_TEMPLATE = np.array(
    [
        (0, -40),  # Nose
        (0, 0),  # Neck
        (-40, 0),  # RShoulder
        (-50, 50),  # RElbow
        (-55, 100),  # RWrist
        (40, 0),  # LShoulder
        (50, 50),  # LElbow
        (55, 100),  # LWrist
        (0, 120),  # MidHip
        (-20, 120),  # RHip
        (-22, 200),  # RKnee
        (-24, 280),  # RAnkle
        (20, 120),  # LHip
        (22, 200),  # LKnee
        (24, 280),  # LAnkle
        (-8, -48),  # REye
        (8, -48),  # LEye
        (-18, -44),  # REar
        (18, -44),  # LEar
        (34, 295),  # LBigToe
        (40, 292),  # LSmallToe
        (22, 290),  # LHeel
        (-34, 295),  # RBigToe
        (-40, 292),  # RSmallToe
        (-22, 290),  # RHeel
    ],
    np.float64)
# Bounding box 110 x 343 px at scale 1.
_DIAGONAL = float(np.hypot(110, 343))


def _person(x, y=200.0, scale=1.0, confidence=0.8):
  """[25, 3] the template with its neck at (x, y)."""
  pose = np.zeros((25, 3))
  pose[:, :2] = np.array([x, y]) + scale * _TEMPLATE
  pose[:, 2] = confidence
  return pose


def _frame(*people):
  return np.stack(people) if people else np.zeros((0, 25, 3))


def _id_of(ids, order, who):
  """The id given to identity `who` in a frame whose people are `order` (identities)."""
  return int(ids[list(order).index(who)])


def test_person_size_is_the_longer_of_torso_and_shoulders_else_the_box():
  pose = _person(300)
  present = tracking.joints_present(pose)
  assert tracking.person_size(pose, present) == pytest.approx(120.0)
  no_hips = present.copy()
  no_hips[[skeleton.MIDHIP]] = False
  assert tracking.person_size(pose, no_hips) == pytest.approx(80.0)
  # Only the head: the box of Nose, REye, LEye, REar, LEar is 36 x 8 px.
  head = np.zeros(25, bool)
  head[[skeleton.NOSE, skeleton.REYE, skeleton.LEYE, skeleton.REAR, skeleton.LEAR]] = True
  assert tracking.person_size(pose, head) == pytest.approx(np.hypot(36, 8))


def test_joints_present_drops_zero_confidence_nan_and_zero_coordinates():
  pose = _person(300)
  pose[skeleton.NOSE, 2] = 0.0
  pose[skeleton.RWRIST] = (np.nan, np.nan, np.nan)
  pose[skeleton.LWRIST] = (0.0, 0.0, 0.0)
  present = tracking.joints_present(pose)
  assert present.sum() == 22
  assert not present[[skeleton.NOSE, skeleton.RWRIST, skeleton.LWRIST]].any()
  assert not tracking.joints_present(pose, min_confidence=0.8).any()


def test_two_people_crossing_keep_their_ids_with_shuffled_order():
  rng = np.random.default_rng(0)
  frames, orders = [], []
  for t in range(21):
    # A walks right, B (further back: smaller, higher) walks left; they swap x at t = 10.
    a = _person(100 + 20 * t, 220, 1.0, 0.8)
    b = _person(500 - 20 * t, 180, 0.8, 0.8)
    order = rng.permutation(2)
    frames.append(_frame(*[(a, b)[i] for i in order]))
    orders.append(order)
  ids = tracking.track_people(frames)
  id_a = _id_of(ids[0], orders[0], 0)
  id_b = _id_of(ids[0], orders[0], 1)
  assert id_a != id_b
  assert all(_id_of(i, o, 0) == id_a and _id_of(i, o, 1) == id_b for i, o in zip(ids, orders))
  pose, present = tracking.follow(frames, id_a, ids)
  assert present.all()
  np.testing.assert_allclose(pose[:, skeleton.NECK, 0], 100 + 20 * np.arange(21))


def test_assignment_takes_the_most_matches_not_the_greedy_nearest():
  # Tracks at x = 0 and 50 (gate 40 px); detections at 30 and 80. Greedy would give 30 to the
  # track at 50 (20 px) and leave 80 a new person; the assignment pairs 30-0 and 80-50.
  frames = [_frame(_person(300), _person(350)), _frame(_person(330), _person(380))]
  ids = tracking.track_people(frames, gate_px=40.0)
  np.testing.assert_array_equal(ids[0], [0, 1])
  np.testing.assert_array_equal(ids[1], [0, 1])


def test_swapping_confidence_order_does_not_move_the_track():
  frames, orders = [], []
  for t in range(12):
    high, low = 0.9 - 0.05 * t, 0.35 + 0.05 * t  # the most confident person changes at t = 6
    a = _person(150 + (t % 2), confidence=high)
    b = _person(450 - (t % 2), confidence=low)
    # OpenPose-like: the most confident person first.
    order = (0, 1) if high >= low else (1, 0)
    frames.append(_frame(*[(a, b)[i] for i in order]))
    orders.append(order)
  assert orders[0] != orders[-1]
  ids = tracking.track_people(frames)
  id_a = _id_of(ids[0], orders[0], 0)
  assert all(_id_of(i, o, 0) == id_a for i, o in zip(ids, orders))
  pose, present = tracking.follow(frames, id_a, ids)
  assert present.all()
  assert np.all(np.abs(pose[:, skeleton.NECK, 0] - 150) <= 1)


def _leave_and_return(absent):
  """A stands at x = 100 but is absent in frames [5, 5 + absent); B walks from 400 to 300."""
  frames = []
  for t in range(20):
    b = _person(400 - 5 * t)
    a = _person(100 + (t % 2))
    frames.append(_frame(b) if 5 <= t < 5 + absent else _frame(b, a))
  return frames


@pytest.mark.parametrize('absent, max_missed, same', [(5, 15, True), (5, 5, True), (5, 4, False),
                                                      (1, 0, False)])
def test_a_person_leaving_comes_back_with_the_same_id_within_max_missed(absent, max_missed, same):
  frames = _leave_and_return(absent)
  ids = tracking.track_people(frames, max_missed=max_missed)
  id_a, id_b = int(ids[0][1]), int(ids[0][0])
  back = int(ids[5 + absent][1])
  assert (back == id_a) == same
  assert all(int(i[0]) == id_b for i in ids)
  if not same:
    assert back not in (id_a, id_b)


def test_follow_gives_zeros_while_the_person_is_away_never_the_other_person():
  frames = _leave_and_return(5)
  ids = tracking.track_people(frames)
  pose, present = tracking.follow(frames, int(ids[0][1]), ids)
  np.testing.assert_array_equal(present, [not 5 <= t < 10 for t in range(20)])
  assert np.all(pose[5:10] == 0)
  np.testing.assert_allclose(pose[10, skeleton.NECK, :2], (100, 200))
  assert np.all(np.abs(pose[present, skeleton.NECK, 0] - 100) <= 1)


def test_a_person_appearing_beyond_the_gate_gets_a_new_id():
  # A leaves at t = 3; someone appears at t = 4 on the far side of the image.
  frames = [_frame(_person(100))] * 3 + [_frame(), _frame(_person(600)), _frame(_person(600))]
  ids = tracking.track_people(frames)
  assert [i.tolist() for i in ids] == [[0], [0], [0], [], [1], [1]]
  _, present = tracking.follow(frames, 0, ids)
  np.testing.assert_array_equal(present, [True, True, True, False, False, False])


@pytest.mark.parametrize(
    'scale, step, gate_px, same',
    [
        (1.0, 55.0, None, True),  # gate 0.5 x 120 px = 60 px
        (1.0, 65.0, None, False),
        (0.5, 25.0, None, True),  # a smaller person: gate 30 px
        (0.5, 35.0, None, False),
        (0.5, 35.0, 40.0, True),  # an absolute gate overrides the size
        (1.0, 45.0, 40.0, False),
    ])
def test_the_gate_is_half_the_person_size_or_absolute_pixels(scale, step, gate_px, same):
  frames = [_frame(_person(300, scale=scale)), _frame(_person(300 + step, scale=scale))]
  ids = tracking.track_people(frames, gate_px=gate_px)
  assert (int(ids[1][0]) == 0) == same


def test_people_with_too_few_joints_are_untracked_and_start_no_track():
  few = np.zeros((25, 3))
  few[[skeleton.NECK, skeleton.NOSE]] = (300, 200, 0.9), (300, 160, 0.9)
  frames = [_frame(few, _person(100)), _frame(_person(100), few), _frame(_person(300))]
  ids = tracking.track_people(frames)
  assert [i.tolist() for i in ids] == [[-1, 0], [0, -1], [1]]
  assert tracking.track_people(frames, min_joints=2)[0].tolist() == [0, 1]


def test_largest_confident_is_neither_the_largest_nor_the_most_confident():
  # Scores (box diagonal x confidence): 1.0 x 0.4 = 0.40, 0.5 x 0.9 = 0.45, 0.8 x 0.7 = 0.56.
  people = [
      _person(100, scale=1.0, confidence=0.4),
      _person(400, scale=0.5, confidence=0.9),
      _person(700, scale=0.8, confidence=0.7)
  ]
  frames = [_frame()] * 3 + [_frame(*people)] * 10
  ids = tracking.track_people(frames)
  assert tracking.select_track(frames, ids) == int(ids[3][2])


def test_largest_confident_averages_over_the_first_frames_absences_counting_zero():
  user = _person(200, scale=0.5, confidence=0.8)  # 0.4 x diagonal, in all frames
  passer = _person(600, scale=1.0, confidence=0.9)  # 0.9 x diagonal, in 2 of the first 10
  late = _person(900, scale=1.5, confidence=0.9)  # large, but only after the first 10 frames
  frames = [_frame(user, passer)] * 2 + [_frame(user)] * 8 + [_frame(user, late)] * 30
  ids = tracking.track_people(frames)
  assert tracking.select_track(frames, ids, first_frames=10) == int(ids[0][0])
  # Over the first 2 frames only, the passer-by wins (0.9 > 0.4).
  assert tracking.select_track(frames, ids, first_frames=2) == int(ids[0][1])


def test_largest_confident_counts_missing_joints_as_zero_confidence():
  whole = _person(100, confidence=0.6)
  half = _person(500, confidence=0.9)
  half[13:] = 0.0  # 12 of 25 joints left: mean confidence 0.9 x 12 / 25 = 0.43 < 0.6
  frames = [_frame(half, whole)]
  ids = tracking.track_people(frames)
  assert tracking.select_track(frames, ids) == int(ids[0][1])


def test_index_is_the_openpose_order_of_the_first_frame_with_anyone_tracked():
  few = np.zeros((25, 3))
  few[skeleton.NECK] = (50, 50, 0.9)
  frames = [_frame(), _frame(few, _person(100), _person(400)), _frame(_person(400), _person(100))]
  ids = tracking.track_people(frames)
  assert tracking.select_track(frames, ids, index=2) == int(ids[1][2])
  assert tracking.select_track(frames, ids, index=2) == int(ids[2][0])
  with pytest.raises(ValueError, match='not a tracked person'):
    tracking.select_track(frames, ids, index=0)
  with pytest.raises(ValueError, match='not a tracked person'):
    tracking.select_track(frames, ids, index=3)


def test_point_picks_the_track_whose_first_neck_is_nearest():
  # A starts at x = 100 and walks to x = 390; B stands at x = 400. The point (390, 200) is where
  # A ends, but B's first neck is nearer to it than A's.
  frames = [_frame(_person(100 + 10 * t), _person(400 + (t % 2))) for t in range(30)]
  ids = tracking.track_people(frames)
  assert tracking.select_track(frames, ids, point=(390, 200)) == int(ids[0][1])
  assert tracking.select_track(frames, ids, point=(120, 150)) == int(ids[0][0])
  assert tracking.select_track(frames, ids, rule='point', point=(120, 150)) == int(ids[0][0])


def test_select_track_errors():
  frames = [_frame(_person(100))]
  ids = tracking.track_people(frames)
  with pytest.raises(ValueError, match='needs index'):
    tracking.select_track(frames, ids, rule='index')
  with pytest.raises(ValueError, match='not both'):
    tracking.select_track(frames, ids, index=0, point=(0, 0))
  with pytest.raises(ValueError, match='unknown rule'):
    tracking.select_track(frames, ids, rule='nearest')
  with pytest.raises(ValueError, match='no person'):
    tracking.select_track([_frame()], [np.zeros(0, int)])


def test_follow_carries_hands_along_with_the_same_ids():
  frames, hands = [], []
  for t in range(6):
    a, b = _person(100 + t), _person(400 - t)
    hand_a, hand_b = np.full((2, 21, 3), 1.0 + t), np.full((2, 21, 3), -1.0 - t)
    pair = [(a, hand_a), (b, hand_b)][::(-1)**t]  # the order flips every frame
    frames.append(_frame(*[p for p, _ in pair]))
    hands.append(np.stack([h for _, h in pair]))
  ids = tracking.track_people(frames)
  id_a = _id_of(ids[0], (0, 1), 0)
  got, present = tracking.follow(hands, id_a, ids)
  assert got.shape == (6, 2, 21, 3) and present.all()
  np.testing.assert_array_equal(got[:, 0, 0, 0], 1.0 + np.arange(6))


def test_follow_rejects_a_track_twice_in_one_frame():
  with pytest.raises(ValueError, match='appears 2 times'):
    tracking.follow([_frame(_person(1), _person(2))], 0, [np.array([0, 0])])


def test_tracks_seen_last_frame_are_matched_before_lost_ones():
  # A was last seen at x = 300 two frames ago; B, seen last frame at 350, steps to 310. B is
  # nearer to A's old place (10 px) than to its own (40 px), but a continuing track comes first.
  frames = [_frame(_person(300), _person(360)), _frame(_person(350)), _frame(_person(310))]
  ids = tracking.track_people(frames)
  assert [i.tolist() for i in ids] == [[0, 1], [1], [1]]
