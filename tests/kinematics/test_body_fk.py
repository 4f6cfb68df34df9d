"""Body model constants and forward kinematics against hand-computed poses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import test_util

from gesture_jax.kinematics import body, fk
from gesture_jax.pose import skeleton

B = body.DEFAULT_BONES
L, W, HW = B.trunk, B.shoulder_half_width, B.hip_half_width
UA, FA, TH, SH, HD, HH = B.upper_arm, B.forearm, B.thigh, B.shank, B.head_depth, B.head_height


def test_table_5_1_limits_literally():
  # Thesis Table 5.1 (radians), rows Trunk, Neck, LS, LE, RS, RE, LH, LK, RH, RK.
  table = {
      'Trunk X': (-0.3491, 0.3491),
      'Trunk Y': (-0.1745, 0.3491),
      'Trunk Z': (-1.5708, 1.5708),
      'Neck X': (-1.0472, 1.0472),
      'Neck Y': (-0.1745, 0.7854),
      'LShoulder X': (-2.3562, 2.3562),
      'LShoulder Y': (0.0, 2.3562),
      'LShoulder Z': (-2.3562, 0.7854),
      'LElbow X': (0.0, 1.5708),
      'RShoulder X': (-2.3562, 2.3562),
      'RShoulder Y': (0.0, 2.3562),
      'RShoulder Z': (-0.7854, 2.3562),
      'RElbow X': (0.0, 1.5708),
      'LHip X': (-1.0472, 1.0472),
      'LHip Y': (0.0, 2.7925),
      'LKnee Y': (0.0, 2.3562),
      'RHip X': (-1.0472, 1.0472),
      'RHip Y': (0.0, 1.5708),
      'RKnee Y': (0.0, 2.3562),
  }
  assert body.ANGLE_NAMES == tuple(table)  # the SPEC order
  assert body.JOINT_LIMITS.shape == (19, 2)
  np.testing.assert_array_equal(body.JOINT_LIMITS, np.array(list(table.values())))
  assert not body.JOINT_LIMITS.flags.writeable
  # The float32 copy the fit clips to lies inside, within one ulp.
  f32 = body.JOINT_LIMITS_F32
  assert f32.dtype == np.float32
  assert np.all(f32[:, 0] >= body.JOINT_LIMITS[:, 0])
  assert np.all(f32[:, 1] <= body.JOINT_LIMITS[:, 1])
  np.testing.assert_allclose(f32, body.JOINT_LIMITS, rtol=1.2e-7, atol=0)


def test_keypoints_map_to_body25():
  assert body.KEYPOINT_NAMES == ('Nose', 'Neck', 'RShoulder', 'RElbow', 'RWrist', 'LShoulder',
                                 'LElbow', 'LWrist', 'RHip', 'RKnee', 'RAnkle', 'LHip', 'LKnee',
                                 'LAnkle')
  assert body.BODY25_INDEX == (0, 1, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14)
  for k, i in enumerate(body.BODY25_INDEX):
    assert skeleton.BODY_25[i] == body.KEYPOINT_NAMES[k]
  assert skeleton.MIDHIP not in body.BODY25_INDEX


def test_model_keypoint_indices_are_their_own_namespace():
  # The enum follows KEYPOINT_NAMES; the same joint has another BODY_25 index.
  assert [k.name for k in body.Keypoint] == [n.upper() for n in body.KEYPOINT_NAMES]
  assert [int(k) for k in body.Keypoint] == list(range(body.NUM_KEYPOINTS))
  assert body.Keypoint.RHIP == 8 and skeleton.RHIP == 9
  for k in body.Keypoint:
    assert body.BODY25_INDEX[k] == getattr(skeleton, k.name)
  # No bare model indices next to BODY_25's names: body.RHIP would read as either.
  for name in body.Keypoint.__members__:
    assert not hasattr(body, name), name
  assert all(
      isinstance(a, body.Keypoint) and isinstance(b, body.Keypoint) for a, b in body.SKELETON_EDGES)


def test_bone_lengths_follow_winter_and_scale():
  b = body.bone_lengths(2.0)
  assert b.upper_arm == pytest.approx(0.186 * 2.0)
  assert b.forearm == pytest.approx(0.146 * 2.0)
  assert b.thigh == pytest.approx((0.530 - 0.285) * 2.0)
  assert b.shoulder_half_width == pytest.approx(0.259 * 2.0 / 2)
  assert b.trunk == pytest.approx((0.818 - 0.530) * 2.0)
  assert body.bone_lengths(1.75, scale=1.1).shank == pytest.approx(1.1 * B.shank)
  one = body.bone_lengths(1.75, scale={'upper_arm': 1.2})
  assert one.upper_arm == pytest.approx(1.2 * B.upper_arm) and one.forearm == B.forearm
  for bad in (dict(height_m=0.0), dict(height_m=float('nan')), dict(scale=-1.0),
              dict(scale={'tail': 2.0})):
    with pytest.raises(ValueError):
      body.bone_lengths(**bad)


def test_rest_pose_exact_coordinates():
  expected = np.array(
      [[HD, 0, L + HH], [0, 0, L], [0, -W, L], [0, -W, L - UA], [0, -W, L - UA - FA], [0, W, L],
       [0, W, L - UA], [0, W, L - UA - FA], [0, -HW, 0], [0, -HW, -TH], [0, -HW, -TH - SH],
       [0, HW, 0], [0, HW, -TH], [0, HW, -TH - SH]], np.float32)
  np.testing.assert_allclose(fk.rest_pose(), expected, atol=1e-6)


def _pose(**angles):
  m = np.zeros(19, np.float32)
  for name, v in angles.items():
    m[getattr(body, name)] = v
  return jnp.asarray(m)


R90 = np.pi / 2


@pytest.mark.parametrize(
    'angles,keypoint,expected',
    [
        # Elbow X 90 deg with the arm hanging: the forearm swings outward, horizontal.
        (dict(LELBOW_X=R90), body.Keypoint.LWRIST, (0, W + FA, L - UA)),
        (dict(RELBOW_X=R90), body.Keypoint.RWRIST, (0, -W - FA, L - UA)),
        # Shoulder abduction 90: the arm straight out sideways.
        (dict(LSHOULDER_X=R90), body.Keypoint.LWRIST, (0, W + UA + FA, L)),
        (dict(RSHOULDER_X=R90), body.Keypoint.RELBOW, (0, -W - UA, L)),
        # Shoulder flexion 90: the arm straight forward.
        (dict(LSHOULDER_Y=R90), body.Keypoint.LWRIST, (UA + FA, W, L)),
        # "Hands up": abducted 90, elbow 90 -> forearm vertical.
        (dict(LSHOULDER_X=R90, LELBOW_X=R90), body.Keypoint.LWRIST, (0, W + UA, L + FA)),
        # Shoulder Z -90 (left) turns the elbow hinge: the forearm points forward.
        (dict(LSHOULDER_Z=-R90, LELBOW_X=R90), body.Keypoint.LWRIST, (FA, W, L - UA)),
        (dict(RSHOULDER_Z=R90, RELBOW_X=R90), body.Keypoint.RWRIST, (FA, -W, L - UA)),
        # Hip flexion 90: thigh forward; knee flexion 90: shank backward.
        (dict(LHIP_Y=R90), body.Keypoint.LANKLE, (TH + SH, HW, 0)),
        (dict(RKNEE_Y=R90), body.Keypoint.RANKLE, (-SH, -HW, -TH)),
        (dict(RHIP_X=R90), body.Keypoint.RKNEE, (0, -HW - TH, 0)),
        # Nod 90: the nose goes forward and down.
        (dict(NECK_Y=R90), body.Keypoint.NOSE, (HH, 0, L - HD)),
        # Trunk Z 90 turns the whole body towards its left: (x, y, z) -> (-y, x, z).
        (dict(TRUNK_Z=R90), body.Keypoint.LSHOULDER, (-W, 0, L)),
        (dict(TRUNK_Z=R90), body.Keypoint.RANKLE, (HW, 0, -TH - SH)),
        # Trunk X leans the upper body to the subject's right.
        (dict(TRUNK_X=0.3), body.Keypoint.NECK, (0, -L * np.sin(0.3), L * np.cos(0.3))),
        (dict(TRUNK_Y=0.3), body.Keypoint.NECK, (L * np.sin(0.3), 0, L * np.cos(0.3))),
    ])
def test_single_joint_rotations_hand_computed(angles, keypoint, expected):
  np.testing.assert_allclose(fk.forward_kinematics(_pose(**angles))[keypoint], expected, atol=1e-6)


# Which keypoints each angle moves (its subtree), written out.
_UPPER = {'Nose', 'Neck', 'RShoulder', 'RElbow', 'RWrist', 'LShoulder', 'LElbow', 'LWrist'}
SUBTREE = {
    'Trunk X': _UPPER,
    'Trunk Y': _UPPER,
    'Trunk Z': set(body.KEYPOINT_NAMES) - {'Neck'},
    'Neck X': {'Nose'},
    'Neck Y': {'Nose'},
    'LShoulder X': {'LElbow', 'LWrist'},
    'LShoulder Y': {'LElbow', 'LWrist'},
    'LShoulder Z': {'LWrist'},
    'LElbow X': {'LWrist'},
    'RShoulder X': {'RElbow', 'RWrist'},
    'RShoulder Y': {'RElbow', 'RWrist'},
    'RShoulder Z': {'RWrist'},
    'RElbow X': {'RWrist'},
    'LHip X': {'LKnee', 'LAnkle'},
    'LHip Y': {'LKnee', 'LAnkle'},
    'LKnee Y': {'LAnkle'},
    'RHip X': {'RKnee', 'RAnkle'},
    'RHip Y': {'RKnee', 'RAnkle'},
    'RKnee Y': {'RAnkle'},
}


@pytest.mark.parametrize('k', range(19), ids=body.ANGLE_NAMES)
def test_each_angle_moves_only_its_subtree(k):
  # A bent start (elbows / knees at 45 deg) so that axial rotations move the wrist.
  base = _pose(LELBOW_X=0.8, RELBOW_X=0.8, LKNEE_Y=0.8, RKNEE_Y=0.8)
  moved_pose = base.at[k].add(0.3)
  before, after = fk.forward_kinematics(base), fk.forward_kinematics(moved_pose)
  moved = {body.KEYPOINT_NAMES[j] for j in range(14) if np.linalg.norm(after[j] - before[j]) > 1e-6}
  assert moved == SUBTREE[body.ANGLE_NAMES[k]]
  # Rigid: every bone keeps its length.
  for a, b in body.SKELETON_EDGES:
    assert np.linalg.norm(after[a] - after[b]) == pytest.approx(
        np.linalg.norm(before[a] - before[b]), abs=1e-6)


def test_bone_scaling_scales_joints():
  m = jnp.asarray(
      np.random.default_rng(0).uniform(body.JOINT_LIMITS[:, 0], body.JOINT_LIMITS[:, 1], (5, 19)),
      jnp.float32)
  tall = body.bone_lengths(1.75 * 1.3)
  np.testing.assert_allclose(fk.forward_kinematics(m, tall), 1.3 * fk.forward_kinematics(m),
                             rtol=1e-5, atol=1e-6)
  long_arm = B._replace(forearm=2 * FA)
  d = fk.forward_kinematics(m, long_arm) - fk.forward_kinematics(m)
  # Only the wrists move, each by one more forearm length.
  wrists = [body.Keypoint.LWRIST, body.Keypoint.RWRIST]
  assert np.abs(np.delete(np.asarray(d), wrists, axis=1)).max() < 1e-6
  np.testing.assert_allclose(np.linalg.norm(d[:, body.Keypoint.LWRIST], axis=-1), FA, rtol=1e-5)


def test_gradients_match_numerical_and_analytic_jacobian():
  rng = np.random.default_rng(1)
  with jax.enable_x64(True):
    m = jnp.asarray(rng.uniform(body.JOINT_LIMITS[:, 0], body.JOINT_LIMITS[:, 1]), jnp.float64)
    bones = body.Bones(*(jnp.float64(v) for v in B))
    # With respect to the angles and the bone lengths at once; jitted because
    # check_grads evaluates it many times (numerical differences).
    test_util.check_grads(jax.jit(fk.forward_kinematics), (m, bones), order=1, modes=('fwd', 'rev'))
    joints, jac = jax.jit(fk.forward_kinematics_and_jacobian)(m, bones)
    np.testing.assert_allclose(joints, fk.forward_kinematics(m, bones), atol=1e-12)
    autodiff = jax.jit(jax.jacfwd(fk.forward_kinematics))(m, bones)
    np.testing.assert_allclose(jac, autodiff, atol=1e-10)
    cols = (body.LELBOW_X, body.TRUNK_Z)
    _, sub = fk.forward_kinematics_and_jacobian(m, bones, columns=cols)
    np.testing.assert_allclose(sub, jac[..., list(cols)], atol=1e-12)


def test_fk_is_batched_jittable_and_checks_shapes():
  m = jnp.zeros((2, 3, 19))
  out = jax.jit(jax.vmap(fk.forward_kinematics))(m)
  assert out.shape == (2, 3, 14, 3)
  np.testing.assert_allclose(out[1, 2], fk.rest_pose(), atol=1e-6)
  with pytest.raises(ValueError, match=r'\[\.\.\., 19\]'):
    fk.forward_kinematics(jnp.zeros(18))
