"""Forward kinematics of the 19-angle body model (thesis ch. 5.2, eq. 5.2 FK).

`forward_kinematics(angles[..., 19], bones) -> joints[..., 14, 3]`: the 3D
keypoints in metres in the body frame. Pure jnp; works under jit, vmap and
grad (also with respect to the bone lengths).

    >>> from gesture_jax.kinematics import body, fk
    >>> joints = fk.forward_kinematics(jnp.zeros(19))          # the rest pose
    >>> joints[body.Keypoint.LWRIST]   # (0, w, L - ua - fa): hanging straight down
    >>> m = jnp.zeros(19).at[body.LSHOULDER_X].set(jnp.pi / 2)
    >>> fk.forward_kinematics(m)[body.Keypoint.LWRIST]  # arm stretched out sideways
    >>> joints, jac = fk.forward_kinematics_and_jacobian(m)    # jac: [14, 3, 19]

Body frame (right-handed, metres), origin at the hip centre (mid-point of
the hips):  x forward (out of the chest, towards the virtual camera),
y to the subject's left, z up.

Rest pose (all 19 angles zero): standing upright facing +x, arms hanging
straight down at the sides, legs straight down, head upright.
With L = trunk, w = shoulder_half_width, h = hip_half_width, ua = upper_arm,
fa = forearm, th = thigh, sh = shank, hd/hh = head_depth/head_height:

    Nose (hd, 0, L + hh)       Neck (0, 0, L)
    RShoulder (0, -w, L)       LShoulder (0, w, L)
    RElbow (0, -w, L - ua)     LElbow (0, w, L - ua)
    RWrist (0, -w, L - ua - fa)  LWrist (0, w, L - ua - fa)
    RHip (0, -h, 0)            LHip (0, h, 0)
    RKnee (0, -h, -th)         LKnee (0, h, -th)
    RAnkle (0, -h, -th - sh)   LAnkle (0, h, -th - sh)

      front view (camera's view, x towards you)       side view (from the left, +y towards you)

                   z                                        z
                   ^     Nose                               ^   Nose
            RSh ---o--- LSh   Neck                          |  o
            |      |      |                                 o--'  Neck
  RElbow    o      |      o   LElbow                        |
            |      |      |                                 |
  RWrist    o  RHip o LHip o  LWrist      y <---  (left)    o  hip centre ---> x (forward)
               |  -+-  |                                    |
       RKnee   o   |   o   LKnee                            o  knee
               |       |                                    |
       RAnkle  o       o   LAnkle                           o  ankle
       (subject's right)  (subject's left, +y)

Each joint rotates the parts below it in the chain about the axes of its
parent part, which at rest are the body axes; X is about the forward axis
(coronal-plane motion), Y about the left-right axis (sagittal plane), Z about
the vertical axis. Signs are chosen so that the positive range of every
Table 5.1 limit is the anatomical direction:

  Trunk (at the hip centre), applied as Rz(Z) Rx(X) Ry(Y):
    Z  turns the whole body (pelvis and legs too: the legs have no Z joint)
       about the vertical; + turns the chest towards the subject's left.
    X  bends the upper body sideways; + leans towards the subject's right.
    Y  bends the upper body forward (+) or backward (-).
  Neck (at the neck), Rx(X) Ry(Y) on the head:
    X  + tilts the head towards the subject's right.  Y  + nods forward.
  Shoulders, Rx(+-X) Ry(-Y) Rz(Z):
    X  abduction: + raises the arm sideways, away from the body (both arms;
       the right arm uses -X about the body axis), - swings it across.
    Y  flexion: + raises the arm forward (the limit 0 allows no extension).
    Z  rotation about the upper arm's own axis (body-frame right-hand rule,
       the same for both arms, so the table's mirrored limits mean the same
       range for both: up to 135 deg one way, 45 deg the other). It moves
       no keypoint by itself; it turns the elbow's hinge.
  Elbows, Rx(+-X) in the upper arm's frame:
    X  bends the forearm in the arm's local coronal plane: with the arm
       hanging, + swings the forearm outward (left arm towards +y); with
       the arm abducted 90 deg, + raises the forearm ("hands up"); with
       shoulder Z = -90 deg (left) / +90 deg (right), + points it forward.
  Hips, Rx(+-X) Ry(-Y):
    X  abduction: + moves the leg sideways, away from the body.
    Y  flexion: + swings the thigh forward.
  Knees, Ry(Y) in the thigh's frame:
    Y  flexion: + bends the shank backward (heel towards the buttock).
"""

from __future__ import annotations

import jax.numpy as jnp

from gesture_jax.kinematics import body

# A rotation is kept as its three columns, each [..., 3]: right-multiplying
# by an elementary rotation then only mixes two columns, and the world
# direction of a joint's local axis i is simply column i.


def _times_rx(rot, c, s):
  r0, r1, r2 = rot
  return r0, c * r1 + s * r2, c * r2 - s * r1


def _times_ry(rot, c, s):
  r0, r1, r2 = rot
  return c * r0 - s * r2, r1, s * r0 + c * r2


def _times_rz(rot, c, s):
  r0, r1, r2 = rot
  return c * r0 + s * r1, c * r1 - s * r0, r2


def _fk(angles, bones, with_jacobian: bool, columns=None):
  """Keypoints [..., 14, 3] and, optionally, the geometric Jacobian [..., 14, 3, C]."""
  b = body.DEFAULT_BONES if bones is None else bones
  angles = jnp.asarray(angles)
  if angles.shape[-1:] != (body.NUM_ANGLES,):
    raise ValueError(f'angles must be [..., {body.NUM_ANGLES}], got {angles.shape}')
  if not jnp.issubdtype(angles.dtype, jnp.floating):
    angles = angles.astype(jnp.float32)
  cos, sin = jnp.cos(angles), jnp.sin(angles)

  def cs(i, sign=1.0):
    return cos[..., i, None], sign * sin[..., i, None]

  zero = jnp.zeros(angles.shape[:-1] + (3,), angles.dtype)
  one = zero + jnp.asarray([1.0, 0.0, 0.0], angles.dtype)
  identity = (one, jnp.roll(one, 1, axis=-1), jnp.roll(one, 2, axis=-1))

  def length(v):
    return jnp.asarray(v, angles.dtype)[..., None]

  # Each rotation k contributes (axis_k, pivot_k, keypoints it moves):
  # d keypoint_j / d angle_k = axis_k x (keypoint_j - pivot_k).
  joints_of = {}
  p = [None] * body.NUM_KEYPOINTS

  def rotate(rot, k, local_axis, sign, pivot, moved):
    joints_of[k] = (sign * rot[local_axis], pivot, moved)
    c, s = cs(k, sign)
    return (_times_rx, _times_ry, _times_rz)[local_axis](rot, c, s)

  K, KP = body, body.Keypoint  # angle indices, model keypoint indices
  upper = (KP.NOSE, KP.NECK, KP.RSHOULDER, KP.RELBOW, KP.RWRIST, KP.LSHOULDER, KP.LELBOW, KP.LWRIST)
  # Trunk: Rz(Z) turns everything about the hip centre, Rx(X) Ry(Y) bend the upper body.
  root = rotate(identity, K.TRUNK_Z, 2, 1.0, zero, tuple(range(K.NUM_KEYPOINTS)))
  spine = rotate(root, K.TRUNK_X, 0, 1.0, zero, upper)
  spine = rotate(spine, K.TRUNK_Y, 1, 1.0, zero, upper)
  neck = length(b.trunk) * spine[2]
  p[KP.NECK] = neck
  head = rotate(spine, K.NECK_X, 0, 1.0, neck, (KP.NOSE,))
  head = rotate(head, K.NECK_Y, 1, 1.0, neck, (KP.NOSE,))
  p[KP.NOSE] = neck + length(b.head_depth) * head[0] + length(b.head_height) * head[2]

  def arm(side, shoulder_kp, elbow_kp, wrist_kp, ax, ay, az, ae):
    shoulder = neck + side * length(b.shoulder_half_width) * spine[1]
    moved = (elbow_kp, wrist_kp)
    rot = rotate(spine, ax, 0, side, shoulder, moved)  # abduction
    rot = rotate(rot, ay, 1, -1.0, shoulder, moved)  # flexion
    rot = rotate(rot, az, 2, 1.0, shoulder, moved)  # axial rotation
    elbow = shoulder - length(b.upper_arm) * rot[2]
    rot = rotate(rot, ae, 0, side, elbow, (wrist_kp,))  # elbow
    p[shoulder_kp], p[elbow_kp] = shoulder, elbow
    p[wrist_kp] = elbow - length(b.forearm) * rot[2]

  arm(1.0, KP.LSHOULDER, KP.LELBOW, KP.LWRIST, K.LSHOULDER_X, K.LSHOULDER_Y, K.LSHOULDER_Z,
      K.LELBOW_X)
  arm(-1.0, KP.RSHOULDER, KP.RELBOW, KP.RWRIST, K.RSHOULDER_X, K.RSHOULDER_Y, K.RSHOULDER_Z,
      K.RELBOW_X)

  def leg(side, hip_kp, knee_kp, ankle_kp, ax, ay, ak):
    hip = side * length(b.hip_half_width) * root[1]
    rot = rotate(root, ax, 0, side, hip, (knee_kp, ankle_kp))  # abduction
    rot = rotate(rot, ay, 1, -1.0, hip, (knee_kp, ankle_kp))  # flexion
    knee = hip - length(b.thigh) * rot[2]
    rot = rotate(rot, ak, 1, 1.0, knee, (ankle_kp,))  # knee flexion
    p[hip_kp], p[knee_kp] = hip, knee
    p[ankle_kp] = knee - length(b.shank) * rot[2]

  leg(1.0, KP.LHIP, KP.LKNEE, KP.LANKLE, K.LHIP_X, K.LHIP_Y, K.LKNEE_Y)
  leg(-1.0, KP.RHIP, KP.RKNEE, KP.RANKLE, K.RHIP_X, K.RHIP_Y, K.RKNEE_Y)

  joints = jnp.stack(p, axis=-2)
  if not with_jacobian:
    return joints
  # All requested columns at once (a few large ops compile far faster than
  # one small op per (keypoint, angle) pair).
  cols = tuple(range(K.NUM_ANGLES)) if columns is None else columns
  axes = jnp.stack([joints_of[k][0] for k in cols], axis=-2)  # [..., C, 3]
  pivots = jnp.stack([joints_of[k][1] for k in cols], axis=-2)  # [..., C, 3]
  moves = jnp.asarray([[j in joints_of[k][2] for j in range(K.NUM_KEYPOINTS)] for k in cols],
                      angles.dtype)  # [C, 14]
  arm_ = joints[..., None, :, :] - pivots[..., :, None, :]  # [..., C, 14, 3]
  jac = jnp.cross(axes[..., :, None, :], arm_) * moves[..., None]
  return joints, jnp.moveaxis(jac, -3, -1)  # [..., 14, 3, C]


def forward_kinematics(angles, bones: body.Bones | None = None):
  """3D keypoints of the body model.

  Args:
    angles: [..., 19] joint angles in radians, order `body.ANGLE_NAMES`. Not
      clipped here: limits are the fitter's job.
    bones: segment lengths in metres (`body.Bones`; fields may be arrays
      broadcastable to the leading shape); default `body.DEFAULT_BONES`.

  Returns:
    [..., 14, 3] keypoints (x forward, y left, z up) in metres, body frame,
    hip centre at the origin, order `body.KEYPOINT_NAMES`.
  """
  return _fk(angles, bones, with_jacobian=False)


def forward_kinematics_and_jacobian(angles, bones: body.Bones | None = None,
                                    columns: tuple[int, ...] | None = None):
  """Keypoints and their analytic Jacobian with respect to the angles.

  For a revolute joint k with world axis a_k and pivot o_k, every keypoint j
  it moves has d p_j / d m_k = a_k x (p_j - o_k) (the geometric Jacobian);
  the others 0. About as cheap as the keypoints themselves, where forward-
  mode autodiff costs one pass per angle.

  Args:
    angles, bones: as in `forward_kinematics`.
    columns: optional angle indices (a static tuple): only these columns of
      the Jacobian, in this order.

  Returns:
    joints [..., 14, 3] and jacobian [..., 14, 3, 19] (or [..., 14, 3, C]).
  """
  return _fk(angles, bones, with_jacobian=True,
             columns=None if columns is None else tuple(int(c) for c in columns))


def rest_pose(bones: body.Bones | None = None):
  """[14, 3] keypoints of the all-zero pose (see the module docstring)."""
  return forward_kinematics(jnp.zeros(body.NUM_ANGLES, jnp.float32), bones)
