"""Tests for gesture_jax.pose.features: the 97 / 54 / 129 augmented pose vectors."""

import importlib.util
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.pose import features as F
from gesture_jax.pose import skeleton

_BENCH = pathlib.Path(__file__).resolve().parents[2] / 'benchmarks' / 'pose_features.py'
_spec = importlib.util.spec_from_file_location('pose_features_reference', _BENCH)
ref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ref)

N97 = F.UPPER_BODY_97_NAMES
PI = math.pi

# A mirror-symmetric upper body (x about 100): arms hang down, the left
# forearm points sideways. UPPER_8 order: Nose, Neck, RSh, REl, RWr, LSh, LEl, LWr.
POSE = np.array(
    [[100, 60], [100, 100], [60, 100], [60, 140], [60, 180], [140, 100], [140, 140], [180, 140]],
    np.float32)
# Same but with the left forearm hanging down too: exactly symmetric.
SYMMETRIC = POSE.copy()
SYMMETRIC[7] = (140, 180)


def _get(vec, name, names=N97):
  return float(vec[names.index(name)])


def _random_poses(rng, n, dropout=0.2):
  p = rng.uniform(100, 700, (n, 8, 3)).astype(np.float32)
  p[..., 2] = rng.uniform(0.1, 1, (n, 8))
  p[rng.random((n, 8)) < dropout] = 0
  return p


def test_sizes_names_and_batching():
  assert len(N97) == 97 and len(set(N97)) == 97
  assert len(F.HAND_54_NAMES['left']) == 54 and len(F.DYNAMIC_129_NAMES) == 129
  assert N97[:2] == ('vec:Neck->Nose:x', 'vec:Neck->Nose:y')
  assert N97[56] == 'len:Neck->Nose' and N97[84] == 'angle:Nose-Neck-RShoulder'
  assert N97[90] == 'fit_angle:Neck->Nose' and N97[96] == 'fit_angle:LElbow->LWrist'
  # Shapes shared with the other tests (each new shape costs a compile).
  assert F.upper_body_97(np.zeros((64, 8, 3), np.float32)).shape == (64, 97)
  assert F.hand_54(np.zeros((64, 8, 3), np.float32), 'left').shape == (64, 54)
  assert F.dynamic_129(np.zeros((3, 10, 8, 3), np.float32), 10.0).shape == (3, 10, 129)
  body25 = np.zeros((25, 3), np.float32)
  body25[:8, :2] = POSE
  body25[8:, :2] = 999.0  # joints beyond UPPER_8 are ignored
  np.testing.assert_allclose(F.upper_body_97(body25), F.upper_body_97(POSE), rtol=1e-6)


def test_hand_computed_pose():
  x = np.asarray(F.upper_body_97(SYMMETRIC))
  # Pair vectors and lengths.
  assert (_get(x, 'vec:Neck->Nose:x'), _get(x, 'vec:Neck->Nose:y')) == (0, -40)
  assert (_get(x, 'vec:Neck->RShoulder:x'), _get(x, 'vec:Neck->RShoulder:y')) == (-40, 0)
  assert (_get(x, 'vec:Nose->RWrist:x'), _get(x, 'vec:Nose->RWrist:y')) == (-40, 120)
  np.testing.assert_allclose(_get(x, 'len:Nose->RWrist'), math.sqrt(40**2 + 120**2), rtol=1e-6)
  np.testing.assert_allclose(_get(x, 'len:RWrist->LWrist'), 80, rtol=1e-6)
  np.testing.assert_allclose(x[56:63], 40, rtol=1e-6)  # every link is 40 px long
  # Triplet angles: right angles at the neck and shoulders, straight elbows.
  np.testing.assert_allclose(x[84:90], [PI / 2, PI / 2, PI / 2, PI, PI / 2, PI], rtol=1e-6)
  # Symmetric about a vertical axis with s_yy = 12600 > s_xx = 9600: the fit
  # line is vertical; horizontal links are at pi/2 from it, vertical ones at 0.
  np.testing.assert_allclose(x[90:97], [0, PI / 2, 0, 0, PI / 2, 0, 0], atol=1e-6)
  # With the left forearm sideways, its elbow angle is pi/2.
  y = np.asarray(F.upper_body_97(POSE))
  np.testing.assert_allclose(_get(y, 'angle:LShoulder-LElbow-LWrist'), PI / 2, rtol=1e-6)
  np.testing.assert_allclose(_get(y, 'len:LElbow->LWrist'), 40, rtol=1e-6)


def test_hand_computed_hand_54():
  r = np.asarray(F.hand_54(SYMMETRIC, 'right'))
  names = F.HAND_54_NAMES['right']
  assert names[8:10] == ('vec:Neck->LShoulder:x', 'vec:Neck->LShoulder:y')  # the 5th link
  assert (_get(r, 'vec:RElbow->RWrist:x', names), _get(r, 'vec:RElbow->RWrist:y', names)) == (0, 40)
  np.testing.assert_allclose(_get(r, 'len:RWrist->LShoulder', names), math.hypot(80, 80), rtol=1e-6)
  # Nose-Neck-Sh, Nose-Neck-OtherSh, Neck-Sh-El, Sh-El-Wr.
  np.testing.assert_allclose(r[45:49], [PI / 2, PI / 2, PI / 2, PI], rtol=1e-6)
  # 6 joints (no left arm): mean x = 93.3, the spread is still mostly vertical.
  pts = SYMMETRIC[[0, 1, 2, 3, 4, 5]].astype(np.float64)
  evals, evecs = np.linalg.eigh(np.cov(pts.T))
  u = evecs[:, 1]
  for k, (a, b) in enumerate([(1, 0), (1, 2), (2, 3), (3, 4), (1, 5)]):
    d = pts[b] - pts[a]
    expected = math.atan2(abs(d[0] * u[1] - d[1] * u[0]), abs(d @ u))
    np.testing.assert_allclose(r[49 + k], expected, rtol=1e-5, atol=1e-6)


def test_vertical_line_of_best_fit():
  # All joints on x = 50: an ordinary y = a x + b fit is undefined; TLS gives
  # the vertical line, so every link is at angle 0 from it.
  p = np.stack([np.full(8, 50.0), np.arange(8) * 20.0 + 10], -1).astype(np.float32)
  x = np.asarray(F.upper_body_97(p))
  np.testing.assert_allclose(x[90:97], 0, atol=1e-6)  # float32 cos(pi/2) = -4.4e-8
  # Turned by 90 degrees (all on a horizontal line): same angles.
  np.testing.assert_allclose(F.upper_body_97(p[:, ::-1].copy())[90:97], 0, atol=1e-6)
  # A vertical column plus a horizontal link (Neck->RShoulder moved sideways
  # by a small amount): that link is nearly perpendicular to the line.
  q = p.copy()
  q[2] = (q[1, 0] - 5.0, q[1, 1])
  y = np.asarray(F.upper_body_97(q))
  assert abs(_get(y, 'fit_angle:Neck->RShoulder') - PI / 2) < 0.1


def test_rotation_keeps_lengths_and_angles():
  rng = np.random.default_rng(3)
  p = rng.uniform(100, 500, (8, 2)).astype(np.float32)
  theta = 0.7
  rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
  q = ((p - 300) @ rot.T + 300).astype(np.float32)
  a, b = np.asarray(F.upper_body_97(p)), np.asarray(F.upper_body_97(q))
  np.testing.assert_allclose(b[56:], a[56:], rtol=1e-4, atol=1e-4)  # lengths, all angles
  va, vb = a[:56].reshape(28, 2), b[:56].reshape(28, 2)
  np.testing.assert_allclose(vb, va @ rot.T, rtol=1e-4, atol=1e-3)


def _translated(p, offset=(37.5, -12.25)):
  out = p.copy()
  out[..., :2] += np.where(skeleton.present_mask(p)[..., None], np.float32(offset), 0)
  return out


def test_translation_invariance():
  rng = np.random.default_rng(4)
  poses = _random_poses(rng, 64)
  for fn in (F.upper_body_97, lambda p: F.hand_54(p, 'left'), lambda p: F.hand_54(p, 'right')):
    np.testing.assert_allclose(fn(_translated(poses)), fn(poses), rtol=1e-4, atol=2e-3)
  seq = _random_poses(rng, 30).reshape(3, 10, 8, 3)
  np.testing.assert_allclose(F.dynamic_129(_translated(seq), 15.0), F.dynamic_129(seq, 15.0),
                             rtol=1e-4, atol=2e-3)


def test_missing_joint_gives_zeros_where_used():
  p = POSE.copy()
  p[3] = 0  # RElbow missing
  x, full = np.asarray(F.upper_body_97(p)), np.asarray(F.upper_body_97(POSE))
  for i, name in enumerate(N97):
    if 'RElbow' in name:
      assert x[i] == 0, name
    elif not name.startswith('fit_angle'):  # the fit line itself moves
      np.testing.assert_allclose(x[i], full[i], rtol=1e-6, err_msg=name)
  assert np.any(x[90:] != 0)


def test_agrees_with_numpy_reference():
  rng = np.random.default_rng(5)
  poses = _random_poses(rng, 64)
  poses[0, 2] = (np.nan, 5.0, 0.5)
  poses[1, 4, 2] = -1.0
  poses[2] = 0
  poses[3, :, :2] = 250.0  # all joints coincident
  got = {
      '97': np.asarray(F.upper_body_97(poses)), 'left': np.asarray(F.hand_54(poses, 'left')),
      'right': np.asarray(F.hand_54(poses, 'right'))
  }
  for i, pose in enumerate(poses):
    np.testing.assert_allclose(got['97'][i], ref.reference_upper_body_97(pose), rtol=1e-5,
                               atol=1e-4)
    for side in ('left', 'right'):
      np.testing.assert_allclose(got[side][i], ref.reference_hand_54(pose, side), rtol=1e-5,
                                 atol=1e-4)


def test_mirroring_maps_right_hand_to_left():
  rng = np.random.default_rng(6)
  poses = _random_poses(rng, 64)
  mirrored = skeleton.mirror_keypoints(poses, 640, skeleton.UPPER_8_MIRROR)
  right, left_of_mirror = F.hand_54(poses, 'right'), F.hand_54(mirrored, 'left')
  np.testing.assert_allclose(left_of_mirror, right * F.MIRROR_SIGN_54, rtol=1e-5, atol=1e-3)
  np.testing.assert_allclose(F.hand_54(mirrored, 'right'),
                             F.hand_54(poses, 'left') * F.MIRROR_SIGN_54, rtol=1e-5, atol=1e-3)
  assert (F.MIRROR_SIGN_54 == -1).sum() == 15  # exactly the dx components


def test_mirror_dynamic_129_equals_features_of_the_mirrored_video():
  # Independent reference: mirror the keypoints, recompute the features.
  rng = np.random.default_rng(7)
  seq = _random_poses(rng, 30, dropout=0.1) + np.float32(0)
  seq[..., :2] += np.cumsum(rng.normal(0, 8, (30, 8, 2)), axis=0).astype(np.float32)
  seq[rng.random((30, 8)) < 0.1] = 0
  mirrored = skeleton.mirror_keypoints(seq, 640, skeleton.UPPER_8_MIRROR)
  want = np.asarray(F.dynamic_129(mirrored, 10.0))
  got = np.asarray(F.mirror_dynamic_129(F.dynamic_129(seq, 10.0)))
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
  assert sorted(F.DYNAMIC_129_MIRROR) == list(range(129))  # a permutation
  np.testing.assert_array_equal(F.DYNAMIC_129_MIRROR[F.DYNAMIC_129_MIRROR], np.arange(129))
  # Outside the pair vectors (whose pairs may reverse), exactly the x components negate.
  names = F.DYNAMIC_129_NAMES
  other = np.array([not n.startswith('vec:') for n in names])
  x = np.array([n.endswith(':x') for n in names])
  np.testing.assert_array_equal(F.DYNAMIC_129_MIRROR_SIGN[other], np.where(x, -1, 1)[other])
  with pytest.raises(ValueError, match='129'):
    F.mirror_dynamic_129(np.zeros((4, 97)))


def _all_features(q):
  # dynamic_129 holds upper_body_97 (the same guarded code as hand_54); the
  # frames scale differently so that the motion terms are non-trivial.
  moving = q[None] * jnp.arange(1.0, 4.0)[:, None, None]  # 3 frames, missing stays 0
  return F.dynamic_129(moving, 10.0).sum() + F.hand_54(q, 'right').sum()


_value_and_grad_all = jax.jit(jax.value_and_grad(_all_features))  # one compile for all cases


@pytest.mark.parametrize('case',
                         ['all_missing', 'coincident', 'two_coincident', 'nan', 'one_joint'])
def test_degenerate_inputs_finite_values_and_gradients(case):
  p = POSE.copy()
  if case == 'all_missing':
    p[:] = 0
  elif case == 'coincident':
    p[:] = (120, 130)
  elif case == 'two_coincident':
    p[3] = p[2]  # RElbow on RShoulder
  elif case == 'nan':
    p[4] = (np.nan, np.inf)
  elif case == 'one_joint':
    p[1:] = 0
  value, grad = _value_and_grad_all(jnp.asarray(p))
  assert np.isfinite(float(value)), case
  assert np.all(np.isfinite(np.asarray(grad))), case
  x = np.asarray(F.upper_body_97(p))
  for side in ('left', 'right'):
    assert np.all(np.isfinite(np.asarray(F.hand_54(p, side)))), case
  if case in ('all_missing', 'one_joint'):
    np.testing.assert_array_equal(x, 0)
  if case == 'coincident':
    np.testing.assert_array_equal(x, 0)  # zero vectors, no line, no angles
  if case == 'two_coincident':
    assert _get(x, 'len:RShoulder->RElbow') == 0
    assert _get(x, 'angle:Neck-RShoulder-RElbow') == 0 and _get(
        x, 'angle:RShoulder-RElbow-RWrist') == 0
  if case == 'nan':
    np.testing.assert_array_equal([_get(x, n) for n in N97 if 'RWrist' in n], 0)


def test_bad_inputs():
  with pytest.raises(ValueError, match='UPPER_8'):
    F.upper_body_97(np.zeros((7, 2)))
  with pytest.raises(ValueError, match='UPPER_8'):
    F.upper_body_97(np.zeros((8, 1)))
  with pytest.raises(ValueError, match="'left' or 'right'"):
    F.hand_54(POSE, 'both')
  with pytest.raises(ValueError, match='T, 8'):
    F.dynamic_129(POSE, 10.0)


# ---------------------------------------------------------------------------
# Dynamic 129
# ---------------------------------------------------------------------------


def test_dynamic_velocity_and_acceleration_hand_computed():
  t = np.arange(6, dtype=np.float32)
  seq = np.repeat(POSE[None], 6, 0)
  seq[:, 4, 0] = 60 + 10 * t  # RWrist x: linear
  seq[:, 4, 1] = 180 + t**2  # RWrist y: quadratic
  out = np.asarray(F.dynamic_129(seq, fps=5.0))
  names = F.DYNAMIC_129_NAMES
  vx, vy = names.index('vel:RWrist:x'), names.index('vel:RWrist:y')
  ax, ay = names.index('acc:RWrist:x'), names.index('acc:RWrist:y')
  clamp = lambda i: min(max(i, 0), 5)
  px, py = seq[:, 4, 0], seq[:, 4, 1]
  exp_vx = [(px[clamp(i + 1)] - px[clamp(i - 1)]) * 5 for i in range(6)]
  exp_vy = [(py[clamp(i + 1)] - py[clamp(i - 1)]) * 5 for i in range(6)]
  exp_ax = [(px[clamp(i + 2)] + px[clamp(i - 2)] - 2 * px[i]) * 5 for i in range(6)]
  exp_ay = [(py[clamp(i + 2)] + py[clamp(i - 2)] - 2 * py[i]) * 5 for i in range(6)]
  np.testing.assert_allclose(out[:, vx], exp_vx, rtol=1e-6)
  np.testing.assert_allclose(out[:, vx], [50, 100, 100, 100, 100, 50], rtol=1e-6)
  np.testing.assert_allclose(out[:, vy], exp_vy, rtol=1e-6)
  np.testing.assert_allclose(out[2:4, vy], [(9 - 1) * 5, (16 - 4) * 5], rtol=1e-6)
  np.testing.assert_allclose(out[:, ax], exp_ax, atol=1e-4)
  np.testing.assert_allclose(out[2:4, ax], 0, atol=1e-4)  # linear: no acceleration
  np.testing.assert_allclose(out[:, ay], exp_ay, rtol=1e-6)
  np.testing.assert_allclose(out[2:4, ay], 8 * 5, rtol=1e-6)  # (t+2)^2 + (t-2)^2 - 2t^2 = 8
  # Joints that do not move: zero motion; the static part is per frame.
  assert np.all(out[:, 97:][:, [i for i in range(32) if 'RWrist' not in names[97 + i]]] == 0)
  for i in range(6):
    # (Two programs, a few float32 ulps apart: rtol 1e-5.)
    np.testing.assert_allclose(out[i, :97], F.upper_body_97(seq[i]), rtol=1e-5)


def test_dynamic_missing_joint_and_short_sequences():
  seq = np.repeat(POSE[None], 6, 0)  # same shape as the test above: no recompile
  seq[:, 4, 0] += np.arange(6) * 3
  seq[2, 4] = 0  # RWrist missing in frame 2
  out = np.asarray(F.dynamic_129(seq, 10.0))
  names = F.DYNAMIC_129_NAMES
  v, a = names.index('vel:RWrist:x'), names.index('acc:RWrist:x')
  np.testing.assert_array_equal(out[[1, 3], v], 0)  # p(t-1) or p(t+1) missing
  np.testing.assert_allclose(out[[0, 4, 5], v], [30, 60, 30], rtol=1e-6)
  np.testing.assert_array_equal(out[[0, 2, 4], a], 0)  # p(t-2), p(t) or p(t+2) missing
  # x = 60 + 3t, clamped: t=1: 69 + 60 - 126; t=3: 75 + 63 - 138; t=5: 75 + 69 - 150.
  np.testing.assert_allclose(out[[1, 3, 5], a], [30, 0, -60], rtol=1e-6)
  assert F.dynamic_129(np.zeros((0, 8, 2)), 10.0).shape == (0, 129)
  assert F.dynamic_129(np.zeros((3, 0, 8, 3)), 10.0).shape == (3, 0, 129)
  one = np.asarray(F.dynamic_129(POSE[None], 10.0))
  np.testing.assert_array_equal(one[0, 97:], 0)  # one frame: no motion
  np.testing.assert_allclose(one[0, :97], F.upper_body_97(POSE), rtol=1e-6)


def test_dynamic_per_video_fps_relative_to_neck_and_vmap():
  rng = np.random.default_rng(8)
  seqs = np.stack([_random_poses(rng, 10, dropout=0.1) for _ in range(3)])
  fps = np.array([10.0, 20.0, 30.0], np.float32)
  out = np.asarray(F.dynamic_129(seqs, fps))
  for i in range(3):
    # float32 motion of ~700 px coordinates times 30 fps: atol 2e-2 is ~1e-6 relative.
    np.testing.assert_allclose(out[i], ref.reference_dynamic_129(seqs[i], fps[i]), rtol=1e-5,
                               atol=2e-2)
  np.testing.assert_allclose(
      jax.vmap(jax.vmap(F.upper_body_97))(seqs), out[..., :97], rtol=1e-6, atol=1e-5)
  rel = np.asarray(F.dynamic_129(seqs, fps, relative_to_neck=True))
  names = F.DYNAMIC_129_NAMES
  np.testing.assert_array_equal(rel[..., [names.index('vel:Neck:x'), names.index('acc:Neck:y')]], 0)
  np.testing.assert_allclose(rel[..., :97], out[..., :97], rtol=1e-5, atol=1e-4)
  # Motion of the neck-relative joints (all missing where the Neck is).
  ok = skeleton.present_mask(seqs) & skeleton.present_mask(seqs[..., 1:2, :])
  relative = np.where(ok[..., None], seqs[..., :2] - seqs[..., 1:2, :2], 0).astype(np.float32)
  for i in range(3):
    expected = ref.reference_dynamic_129(relative[i], fps[i])[:, 97:]
    np.testing.assert_allclose(rel[i, :, 97:], expected, rtol=1e-5, atol=2e-2)
