"""read_sequence / read_people on crowds in OpenPose's on-disk format (several people per file)."""

import numpy as np
import pytest

from gesture_jax.pose import openpose, skeleton
from tests.pose import crowds


def _necks(seq):
  return seq.pose[:, skeleton.NECK, :2]


def test_people_crossing_keep_their_tracks(tmp_path):
  # A (near, large) walks right, B (far, smaller, more confident) walks left;
  # they pass each other at t = 30.
  rng = np.random.default_rng(0)
  t = 60
  xs = np.linspace(200.0, 1000.0, t)
  frames = [[
      crowds.person((xs[i], 300.0), 150.0, 0.7, rng, 1.0),
      crowds.person((xs[::-1][i], 330.0), 100.0, 0.95, rng, 1.0)
  ] for i in range(t)]
  orders = crowds.write_crowd(tmp_path, frames, rng)
  # The fixture is hard: the most confident person of each file is always B.
  assert all(
      abs(
          openpose.read_frame(tmp_path / openpose.frame_filename('crowd', i))[0][1, 0] -
          xs[::-1][i]) < 5 for i in (0, 29, 59))

  crowd = openpose.read_people(tmp_path)
  ids_a = {int(ids[order.index(0)]) for ids, order in zip(crowd.track_ids, orders)}
  ids_b = {int(ids[order.index(1)]) for ids, order in zip(crowd.track_ids, orders)}
  assert len(ids_a) == 1 and len(ids_b) == 1 and ids_a != ids_b  # one id each, all along

  seq = openpose.read_sequence(tmp_path)  # default: the largest, most confident
  assert seq.present.all() and seq.track_id == ids_a.pop()
  np.testing.assert_allclose(_necks(seq)[:, 0], xs, atol=5.0)  # A all along, never B
  np.testing.assert_array_equal(seq.num_people, np.full(t, 2))
  far = openpose.read_sequence(tmp_path, person=(1000.0, 330.0))  # the one starting there: B
  np.testing.assert_allclose(_necks(far)[:, 0], xs[::-1], atol=5.0)


def test_confidence_order_swapping_does_not_switch_people(tmp_path):
  rng = np.random.default_rng(1)
  t = 40
  frames = []
  for i in range(t):
    hi, lo = (0.9, 0.6) if i % 2 else (0.6, 0.9)
    frames.append([
        crowds.person((300.0, 250.0), 150.0, hi, rng, 1.5),
        crowds.person((800.0, 250.0), 140.0, lo, rng, 1.5)
    ])
  crowds.write_crowd(tmp_path, frames, rng)
  picked = [openpose.read_frame(p)[0][1, 0] for _, p in openpose.list_frames(tmp_path)]
  assert np.ptp(picked) > 400  # the per-file rule jumps between them

  seq = openpose.read_sequence(tmp_path)
  assert seq.present.all()
  np.testing.assert_allclose(_necks(seq)[:, 0], 300.0, atol=6.0)  # one person throughout
  assert np.max(np.abs(np.diff(_necks(seq), axis=0))) < 20.0
  second = openpose.read_sequence(tmp_path, person=(800.0, 250.0))
  np.testing.assert_allclose(_necks(second)[:, 0], 800.0, atol=6.0)


@pytest.mark.parametrize('gap', [10, 15])
def test_leaving_and_coming_back_is_missing_then_the_same_person(tmp_path, gap):
  rng = np.random.default_rng(2)
  t = 50
  away = range(20, 20 + gap)
  frames = []
  for i in range(t):
    user = None if i in away else crowds.person(
        (400.0 + 2 * (i >= 20 + gap), 260.0), 160.0, 0.85, rng, 1.0)
    frames.append([user, crowds.person((900.0, 300.0), 90.0, 0.9, rng, 1.0)])
  crowds.write_crowd(tmp_path, frames, rng)
  seq = openpose.read_sequence(tmp_path)
  expected = np.array([i not in away for i in range(t)])
  np.testing.assert_array_equal(seq.present, expected)
  assert not seq.pose[~expected].any()  # missing, never the bystander
  np.testing.assert_allclose(_necks(seq)[expected, 0], 401.0, atol=6.0)
  crowd = openpose.read_people(tmp_path)
  user_ids = {
      int(ids[np.argmin(np.abs(p[:, skeleton.NECK, 0] - 400))])
      for p, ids in zip(crowd.pose, crowd.track_ids)
      if len(p) == 2
  }
  assert user_ids == {seq.track_id}  # the same id before and after the gap


def test_gone_longer_than_max_missed_hands_over_to_a_new_arrival_only(tmp_path):
  rng = np.random.default_rng(3)
  # The user leaves for 10 frames (> max_missed = 5): back under a new id.
  # A bystander stands there all along; a stranger arrives while the user is away.
  frames = []
  for i in range(30):
    user = None if 5 <= i < 15 else crowds.person((400.0, 260.0), 160.0, 0.85, rng, 1.0)
    stranger = crowds.person((150.0, 250.0), 120.0, 0.9, rng, 1.0) if 8 <= i < 12 else None
    frames.append([user, crowds.person((900.0, 300.0), 90.0, 0.9, rng, 1.0), stranger])
  crowds.write_crowd(tmp_path, frames, rng)
  crowd = openpose.read_people(tmp_path, max_missed=5)
  assert len({int(i) for ids in crowd.track_ids for i in ids}) == 4  # user twice, 2 others
  user = (400.0, 260.0)  # (by default the bystander, seen in all 30 frames, would be chosen)
  seq = openpose.read_sequence(tmp_path, max_missed=5, person=user)
  # The stranger (starting after the user was last seen) is handed over to,
  # then the user's second track; the bystander never.
  expected = (np.arange(30) < 5) | ((np.arange(30) >= 8) &
                                    (np.arange(30) < 12)) | (np.arange(30) >= 15)
  np.testing.assert_array_equal(seq.present, expected)
  assert len(seq.handed_over_to) == 2
  assert np.all(np.abs(_necks(seq)[seq.present, 0] - 900.0) > 300)  # never the bystander
  alone = openpose.read_sequence(tmp_path, max_missed=5, person=user, hand_over=False)
  np.testing.assert_array_equal(alone.present, np.arange(30) < 5)


def test_person_index_and_errors(tmp_path):
  rng = np.random.default_rng(4)
  frames = [[crowds.person((300.0, 250.0), 150.0, 0.8),
             crowds.person((800.0, 250.0), 100.0, 0.8)] for _ in range(5)]
  orders = crowds.write_crowd(tmp_path, frames, rng)
  first = orders[0]  # the written order of frame 0
  seq = openpose.read_sequence(tmp_path, person=1)
  np.testing.assert_allclose(_necks(seq)[:, 0], 300.0 if first[1] == 0 else 800.0)
  with pytest.raises(ValueError, match='person 2 is not a tracked person of 2'):
    openpose.read_sequence(tmp_path, person=2)
  with pytest.raises(ValueError, match='an index or an'):
    openpose.read_sequence(tmp_path, person=(1.0, 2.0, 3.0))


def test_nobody_in_any_frame_reads_as_missing(tmp_path):
  for i in range(3):
    openpose.write_people(tmp_path / openpose.frame_filename('empty', i), np.zeros((0, 25, 3)))
  seq = openpose.read_sequence(tmp_path)
  assert seq.pose.shape == (3, 25, 3) and not seq.pose.any() and not seq.present.any()
  assert seq.track_id == -1


def test_write_people_round_trip_in_order(tmp_path):
  rng = np.random.default_rng(5)
  poses = np.stack([crowds.person((100.0 * k, 50.0), 80.0, 0.5 + 0.1 * k) for k in range(1, 4)])
  hands = rng.uniform(1, 100, (3, 21, 3)).astype(np.float32)
  hands[..., 2] = 0.9
  path = tmp_path / openpose.frame_filename('x', 0)
  openpose.write_people(path, poses, hand_left=hands)
  people = openpose.parse_people(path.read_text(), str(path), thresholds=None)
  np.testing.assert_allclose(people.pose, poses, rtol=1e-6)
  np.testing.assert_allclose(people.hand_left, hands, rtol=1e-6)
  assert not people.hand_right.any()
  with pytest.raises(ValueError, match=r'hand_left_keypoints_2d must be \[3, 21, 3\]'):
    openpose.write_people(path, poses, hand_left=hands[:2])


def test_streaming_tracker_matches_the_batch_one_and_keeps_its_input_state(tmp_path):
  from gesture_jax.pose import tracking
  rng = np.random.default_rng(6)
  t = 30
  xs = np.linspace(200.0, 1000.0, t)
  frames = [[
      crowds.person((xs[i], 300.0), 150.0, 0.7, rng, 1.0), None if 10 <= i < 14 else crowds.person(
          (xs[::-1][i], 330.0), 100.0, 0.9, rng, 1.0)
  ] for i in range(t)]
  crowds.write_crowd(tmp_path, frames, rng)
  crowd = openpose.read_people(tmp_path)
  state = tracking.init_tracker()
  for people, batch_ids in zip(crowd.pose, crowd.track_ids):
    before = state
    state, ids = tracking.track_step(state, people)
    np.testing.assert_array_equal(ids, batch_ids)
    assert before.frame == state.frame - 1 and len(before.last) <= len(state.last)
  again, ids = tracking.track_step(before, crowd.pose[-1])  # a step does not change its input
  np.testing.assert_array_equal(ids, crowd.track_ids[-1])
