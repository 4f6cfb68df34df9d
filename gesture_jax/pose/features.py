"""Augmented pose vectors: 97 (upper body), 54 (per hand), 129 (dynamic).

Thesis ch. 4.3.1-4.3.2 and 4.4.2 (eqs. 4.7, 4.8), SPEC 4. The depth
estimators f_n, f_l, f_r and the CNN-LSTM read these hand-made features of
the 8 upper-body joints (``skeleton.UPPER_8``: Nose, Neck, RShoulder, RElbow,
RWrist, LShoulder, LElbow, LWrist; Neck is the root).

Layout of ``upper_body_97`` (names in ``UPPER_BODY_97_NAMES``):

  [0:56)   28 pair vectors, (dx, dy) interleaved: first the 7 anatomical
           links directed away from the Neck (Neck->Nose, Neck->RSh,
           RSh->REl, REl->RWr, Neck->LSh, LSh->LEl, LEl->LWr), then the other
           21 joint pairs (a, b), a < b in UPPER_8 order, as p_b - p_a;
  [56:84)  their 28 lengths, same order;
  [84:90)  6 angles at joint triplets, vertex in the middle: Nose-Neck-RSh,
           Nose-Neck-LSh, Neck-RSh-REl, RSh-REl-RWr, Neck-LSh-LEl,
           LSh-LEl-LWr;
  [90:97)  7 angles between each link (same order as above) and the line of
           best fit through the present joints.

This layout is the author's code, not the thesis text. Ch. 4.3.1 counts 21
non-anatomical pair vectors (42 values), 21 lengths, 6 triplet angles and
28 link-to-fit-line angles (42 + 21 + 34 = 97); the author's
create_descriptor_each_video.py (``get_link_distances``, ``get_angles``)
builds all 28 pairs, their 28 lengths, 6 triplet and 7 link-to-line angles
(56 + 28 + 13 = 97), as here (SPEC 4): the vectors his models were trained on.

``hand_54(p, side)`` uses 6 joints (Nose, Neck, same-side Shoulder, Elbow,
Wrist, other Shoulder) with the same construction: 15 pair vectors (30; the
5 links Neck->Nose, Neck->Sh, Sh->El, El->Wr, Neck->OtherSh first), 15
lengths, 4 triplet angles (Nose-Neck-Sh, Nose-Neck-OtherSh, Neck-Sh-El,
Sh-El-Wr), 5 link-to-fit-line angles. ``hand_54(p, 'left')`` uses the image
coordinates as they are (f_l is its own network), so for a mirrored pose
``hand_54(mirror(p), 'left')`` equals ``hand_54(p, 'right')`` with every dx
negated (``MIRROR_SIGN_54``); lengths and angles are mirror-invariant.

``dynamic_129(seq, fps)`` per frame: the 97 above, then the velocities
(eq. 4.7: p(t+1) - p(t-1)) and accelerations (eq. 4.8: p(t+2) + p(t-2) -
2 p(t)) of the 8 joints, (x, y) interleaved in UPPER_8 order (16 + 16), both
multiplied by the frame rate (SPEC 4). Indices past either end of the
sequence are clamped (edges replicated), so a video of any length T >= 0
gives [T, 129].

Definitions.
  * Neck subtraction: every component is a difference of two joints or a
    function of such differences, so the vector is translation invariant;
    the pairs (Neck, j) are exactly the neck-relative positions.
  * Angles are unsigned. A triplet angle is the interior angle in [0, pi]
    (atan2(|u x v|, u . v)); a link-to-line angle is in [0, pi/2]
    (atan2(|d x n|, |d . n|)), since the fitted line has no direction. Both
    are invariant under mirroring and under the sign of the line direction.
  * Line of best fit: total least squares (the principal axis of the 2x2
    covariance of the present joints, angle 0.5 atan2(2 s_xy, s_xx - s_yy)),
    so vertical and horizontal arrangements are handled alike, unlike
    y = a x + b regression. It is undefined with fewer than 2 distinct joints
    or an isotropic spread; the fit angles are then 0.
  * Missing joints ((0, 0), NaN/inf, negative confidence:
    ``skeleton.present_mask``) give 0 in every component that uses them; a
    zero-length vector (coincident joints) gives zero angles. Divisions,
    sqrt and atan2 are guarded with the double-where trick, so values AND
    gradients are finite for every input, NaN included.

Shapes: ``p`` is [..., 8, C] (UPPER_8) or [..., 25, C] (BODY_25; the first 8
joints are UPPER_8), C >= 2 (a third channel, the confidence, only decides
missingness). Everything is pure ``jnp``: jit it, vmap it over frames and
videos, or just pass leading axes.

Example::

    from gesture_jax.pose import features, filtering

    pose = filtering.filter_sequence(raw_pose)          # [T, 25, 3]
    x_n = features.upper_body_97(pose)                  # [T, 97] -> f_n
    x_r = features.hand_54(pose, 'right')               # [T, 54] -> f_r
    x_dyn = features.dynamic_129(normalized_pose, fps=10.0)  # [T, 129]
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax.pose import skeleton

# Positions inside UPPER_8.
_NOSE, _NECK, _RSH, _REL, _RWR, _LSH, _LEL, _LWR = range(8)
UPPER_8_NAMES = tuple(skeleton.BODY_25[j] for j in skeleton.UPPER_8)

# Fit angles are reported only when the covariance is this far from isotropic
# (relative to its trace): below it the principal direction is noise.
_FIT_ANISOTROPY = 1e-6


def _layout(links, triplets, joints):
  """Index tables over UPPER_8 for features of ``joints`` (local indices in links/triplets)."""
  pairs = list(links)
  linked = {frozenset(p) for p in links}
  pairs += [p for p in itertools.combinations(range(len(joints)), 2) if frozenset(p) not in linked]
  glob = np.asarray(joints, np.int32)
  fit_mask = np.zeros(8, np.float32)
  fit_mask[glob] = 1.0
  return (glob[np.array(pairs)], glob[np.array(links)], glob[np.array(triplets)], fit_mask)


# ch. 4.3.1 / SPEC 4: the 97-vector over UPPER_8.
_LINKS_97 = ((_NECK, _NOSE), (_NECK, _RSH), (_RSH, _REL), (_REL, _RWR), (_NECK, _LSH), (_LSH, _LEL),
             (_LEL, _LWR))
_TRIPLETS_97 = ((_NOSE, _NECK, _RSH), (_NOSE, _NECK, _LSH), (_NECK, _RSH, _REL), (_RSH, _REL, _RWR),
                (_NECK, _LSH, _LEL), (_LSH, _LEL, _LWR))
_LAYOUT_97 = _layout(_LINKS_97, _TRIPLETS_97, range(8))

# ch. 4.3.2 / SPEC 4: the 54-vector over 6 joints, local order
# (Nose, Neck, Sh, El, Wr, OtherSh).
_HAND_JOINTS = {
    'right': (_NOSE, _NECK, _RSH, _REL, _RWR, _LSH),
    'left': (_NOSE, _NECK, _LSH, _LEL, _LWR, _RSH),
}
_LINKS_54 = ((1, 0), (1, 2), (2, 3), (3, 4), (1, 5))
_TRIPLETS_54 = ((0, 1, 2), (0, 1, 5), (1, 2, 3), (2, 3, 4))
_LAYOUT_54 = {
    side: _layout(_LINKS_54, _TRIPLETS_54, joints) for side, joints in _HAND_JOINTS.items()
}


def _names(layout, joint_names=UPPER_8_NAMES):
  pairs, links, triplets, _ = layout
  vec = [f'vec:{joint_names[a]}->{joint_names[b]}:{c}' for a, b in pairs for c in 'xy']
  length = [f'len:{joint_names[a]}->{joint_names[b]}' for a, b in pairs]
  tri = [f'angle:{joint_names[a]}-{joint_names[b]}-{joint_names[c]}' for a, b, c in triplets]
  fit = [f'fit_angle:{joint_names[a]}->{joint_names[b]}' for a, b in links]
  return tuple(vec + length + tri + fit)


UPPER_BODY_97_NAMES = _names(_LAYOUT_97)
HAND_54_NAMES = {side: _names(layout) for side, layout in _LAYOUT_54.items()}
DYNAMIC_129_NAMES = UPPER_BODY_97_NAMES + tuple(
    f'{kind}:{name}:{c}' for kind in ('vel', 'acc') for name in UPPER_8_NAMES for c in 'xy')

# +1 / -1 per component of hand_54: the map from hand_54(p, 'right') to
# hand_54(mirror(p), 'left') (dx flips sign, the rest is invariant).
MIRROR_SIGN_54 = np.array([-1.0 if n.endswith(':x') else 1.0 for n in HAND_54_NAMES['right']],
                          np.float32)

assert len(UPPER_BODY_97_NAMES) == 97 and len(DYNAMIC_129_NAMES) == 129
assert len(HAND_54_NAMES['right']) == 54


def _mirror_table(names, joint_names=UPPER_8_NAMES, mirror=skeleton.UPPER_8_MIRROR):
  """(index, sign): ``f(mirror(p)) == f(p)[..., index] * sign`` for the features `names`.

  Derived from the names alone: a mirror image swaps the R and L joints and
  negates x. Feature ``vec:A->B:c`` of the mirrored pose is ``vec:m(A)->m(B):c``
  of the pose (or minus ``vec:m(B)->m(A):c`` where only that pair is in the
  layout), times -1 for c = x; lengths and (unsigned) angles only move;
  velocities and accelerations move and negate x.
  """
  swap = {joint_names[i]: joint_names[j] for i, j in enumerate(mirror)}
  position = {n: i for i, n in enumerate(names)}
  index, sign = [], []
  for name in names:
    kind, body, *comp = name.split(':')
    s = -1.0 if comp == ['x'] else 1.0
    sep = '->' if '->' in body else '-'  # 'A->B' pairs and links, 'A-B-C' triplets, 'J'.
    joints = [swap[j] for j in body.split(sep)]
    target = ':'.join([kind, sep.join(joints), *comp])
    if target not in position:  # The layout holds the reverse pair (or triplet).
      target = ':'.join([kind, sep.join(joints[::-1]), *comp])
      if kind == 'vec':
        s = -s
    index.append(position[target])
    sign.append(s)
  return np.asarray(index, np.int32), np.asarray(sign, np.float32)


# ``dynamic_129`` of a mirrored video: x[..., DYNAMIC_129_MIRROR] * DYNAMIC_129_MIRROR_SIGN.
DYNAMIC_129_MIRROR, DYNAMIC_129_MIRROR_SIGN = _mirror_table(DYNAMIC_129_NAMES)


def mirror_dynamic_129(x):
  """The 129-d pose vectors of the horizontally mirrored video, from those of the video.

  ``mirror_dynamic_129(dynamic_129(seq, fps)) == dynamic_129(mirror(seq), fps)``,
  where ``mirror`` swaps the left and right joints and negates x (any image
  width: the features are translation invariant). Mirroring twice is the
  identity. Pure; [..., 129] -> [..., 129].
  """
  x = jnp.asarray(x)
  if x.shape[-1] != len(DYNAMIC_129_NAMES):
    raise ValueError(f'mirror_dynamic_129: expected [..., 129] pose vectors, got {x.shape}')
  return x[..., DYNAMIC_129_MIRROR] * DYNAMIC_129_MIRROR_SIGN


# ---------------------------------------------------------------------------
# Guarded primitives (finite values and gradients everywhere)
# ---------------------------------------------------------------------------


def _safe_atan2(y, x, ok=None):
  """atan2(y, x), 0 where (x, y) = (0, 0) or ``ok`` is False."""
  nonzero = (x != 0) | (y != 0)
  ok = nonzero if ok is None else ok & nonzero
  return jnp.where(ok, jnp.arctan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0)), 0.0)


def _abs(x):
  # |x| with gradient 0 at 0 (jnp.abs would give 1 there; either is finite,
  # but 0 keeps the gradient of a degenerate angle symmetric).
  return jnp.where(x > 0, x, -x) * (x != 0)


def _matrix(columns, num_joints):
  """[N, len(columns)] with column k = sum of coefficient * one-hot(joint)."""
  m = np.zeros((num_joints, len(columns)), np.float32)
  for k, terms in enumerate(columns):
    for joint, coefficient in terms:
      m[joint, k] += coefficient
  return m


def _mix(a, matrix):
  # Joint combinations (pair differences, sums of masks) as one small matmul
  # over the joint axis instead of index gathers: gathers are slow on CPU,
  # and when the input comes from another stage (the filter) XLA re-fuses it
  # into each gather. Coefficients are 0/+-1 with at most 3 non-zeros, so the
  # result is the plain difference. HIGHEST: no TF32 passes on accelerators.
  return jnp.matmul(a, matrix, precision=jax.lax.Precision.HIGHEST)


def _fit_direction(x, y, m):
  """Unit direction (ux, uy) [...] of the TLS line through present joints, and validity."""
  n = jnp.sum(m, axis=-1)
  inv_n = 1.0 / jnp.maximum(n, 1.0)
  cx = (x - (jnp.sum(x * m, axis=-1) * inv_n)[..., None]) * m
  cy = (y - (jnp.sum(y * m, axis=-1) * inv_n)[..., None]) * m
  sxx = jnp.sum(cx * cx, axis=-1)
  syy = jnp.sum(cy * cy, axis=-1)
  sxy = jnp.sum(cx * cy, axis=-1)
  diff, twice = sxx - syy, 2.0 * sxy
  aniso_sq = diff * diff + twice * twice
  trace = sxx + syy
  valid = (n >= 2) & (trace > 0) & (aniso_sq > (_FIT_ANISOTROPY * trace)**2)
  theta = 0.5 * _safe_atan2(twice, diff, valid)
  return jnp.cos(theta), jnp.sin(theta), valid


def _augmented(xy, present, layout):
  """Pair vectors, lengths, triplet angles, fit angles of UPPER_8 joints xy [..., 8, 2]."""
  pairs, links, triplets, fit_mask = layout
  num_joints, num_pairs, num_links = xy.shape[-2], len(pairs), len(links)
  x, y = xy[..., 0], xy[..., 1]
  m = present.astype(xy.dtype)
  # Columns: pair vectors b - a, then triplet arms a - b and c - b.
  vectors = _matrix([((a, -1.0), (b, 1.0)) for a, b in pairs] +
                    [((a, 1.0), (b, -1.0)) for a, b, _ in triplets] +
                    [((c, 1.0), (b, -1.0)) for _, b, c in triplets], num_joints)
  # Columns: how many of the joints each component uses are present.
  counts = _matrix([((a, 1.0), (b, 1.0)) for a, b in pairs] +
                   [((a, 1.0), (b, 1.0), (c, 1.0)) for a, b, c in triplets], num_joints)
  vx_all, vy_all = _mix(x, vectors), _mix(y, vectors)
  count = _mix(m, counts)
  pair_ok = count[..., :num_pairs] > 1.5  # [..., P]
  tri_ok = count[..., num_pairs:] > 2.5  # [..., 3-angles]

  vx = jnp.where(pair_ok, vx_all[..., :num_pairs], 0.0)
  vy = jnp.where(pair_ok, vy_all[..., :num_pairs], 0.0)
  sq = vx * vx + vy * vy
  length = jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)

  n_tri = len(triplets)
  ux, uy = vx_all[..., num_pairs:num_pairs + n_tri], vy_all[..., num_pairs:num_pairs + n_tri]
  wx, wy = vx_all[..., num_pairs + n_tri:], vy_all[..., num_pairs + n_tri:]
  tri_angle = _safe_atan2(_abs(ux * wy - uy * wx), ux * wx + uy * wy, tri_ok)

  dx, dy, fit_ok = _fit_direction(x, y, m * fit_mask)
  lx, ly = vx[..., :num_links], vy[..., :num_links]  # links come first
  link_ok = pair_ok[..., :num_links] & fit_ok[..., None]
  cross = lx * dy[..., None] - ly * dx[..., None]
  dot = lx * dx[..., None] + ly * dy[..., None]
  fit_angle = _safe_atan2(_abs(cross), _abs(dot), link_ok)

  vec = jnp.stack([vx, vy], axis=-1).reshape(vx.shape[:-1] + (-1,))  # (dx, dy) interleaved
  return jnp.concatenate([vec, length, tri_angle, fit_angle], axis=-1)


@functools.partial(jax.jit, static_argnums=1)
def _augmented_jit(p, which):
  # Jitted internally: eagerly, the ~100 small ops would each dispatch (and
  # compile per shape) on their own.
  layout = _LAYOUT_97 if which == 'upper_body' else _LAYOUT_54[which]
  return _augmented(*_upper8(p), layout)


def _shift_time(a, offset, axis):
  """a[..., clip(t + offset, 0, T - 1), ...] along ``axis`` with static slices."""
  a = jnp.moveaxis(a, axis, 0)
  t_len = a.shape[0]
  n = min(abs(offset), t_len)
  if n and offset > 0:
    a = jnp.concatenate([a[n:], jnp.broadcast_to(a[-1:], (n,) + a.shape[1:])])
  elif n:
    a = jnp.concatenate([jnp.broadcast_to(a[:1], (n,) + a.shape[1:]), a[:t_len - n]])
  return jnp.moveaxis(a, 0, axis)


def _checked(p, what):
  p = jnp.asarray(p)
  if not jnp.issubdtype(p.dtype, jnp.floating):
    p = p.astype(jnp.float32)
  if p.ndim < 2 or p.shape[-2] not in (8, skeleton.NUM_BODY_25) or p.shape[-1] < 2:
    raise ValueError(f'{what}: keypoints must be [..., 8, C] (UPPER_8) or [..., 25, C] '
                     f'(BODY_25) with C >= 2, got {p.shape}')
  return p


def _upper8(p):
  """Cleaned UPPER_8 (x, y) [..., 8, 2] (missing: 0) and the present mask [..., 8]."""
  p = p[..., :8, :]  # UPPER_8 = BODY_25 indices 0..7
  present = skeleton.present_mask(p)
  return jnp.where(present[..., None], p[..., :2], 0.0), present


# ---------------------------------------------------------------------------
# Public features
# ---------------------------------------------------------------------------


def upper_body_97(p):
  """97-component augmented pose vector of the upper body (ch. 4.3.1).

  Args:
    p: [..., 8, C] UPPER_8 keypoints (or [..., 25, C] BODY_25), pixels.

  Returns:
    float [..., 97], layout in the module docstring / ``UPPER_BODY_97_NAMES``.
  """
  return _augmented_jit(_checked(p, 'upper_body_97'), 'upper_body')


def hand_54(p, side: str):
  """54-component augmented pose vector for one hand's depth (ch. 4.3.2).

  Args:
    p: [..., 8, C] UPPER_8 keypoints (or [..., 25, C] BODY_25).
    side: 'right' or 'left' (static).

  Returns:
    float [..., 54], layout in the module docstring / ``HAND_54_NAMES[side]``.
  """
  if side not in _HAND_JOINTS:
    raise ValueError(f"hand_54: side must be 'left' or 'right', got {side!r}")
  return _augmented_jit(_checked(p, 'hand_54'), side)


def dynamic_129(seq, fps, relative_to_neck: bool = False):
  """129-component dynamic augmented pose per frame (ch. 4.4.2, eqs. 4.7-4.8).

  Args:
    seq: [..., T, 8, C] scale-normalized UPPER_8 keypoints
      (``focus.normalize_scale``), or [..., T, 25, C].
    fps: frame rate, scalar or [...] (one per video).
    relative_to_neck: differentiate neck-relative positions instead of the
      image positions (then the Neck's own velocity is 0). Default False:
      the thesis differentiates the scale-normalized positions, and the 97
      part is already translation invariant.

  Returns:
    float [..., T, 129]: 97 | velocity (16) | acceleration (16), both times
    ``fps``; a component is 0 when any joint it uses is missing. Indices
    outside the sequence are clamped, so the first/last frames use one-sided
    differences and T = 1 gives zero motion; T = 0 gives [..., 0, 129].
  """
  seq = _checked(seq, 'dynamic_129')
  if seq.ndim < 3:
    raise ValueError(f'dynamic_129: seq must be [..., T, 8, C], got {seq.shape}')
  fps = jnp.asarray(fps, seq.dtype)
  if seq.shape[-3] == 0:
    return jnp.zeros(seq.shape[:-2] + (129,), seq.dtype)
  return _dynamic_129(seq, fps, bool(relative_to_neck))


@functools.partial(jax.jit, static_argnums=2)
def _dynamic_129(seq, fps, relative_to_neck):
  xy, present = _upper8(seq)
  static = _augmented(xy, present, _LAYOUT_97)
  if relative_to_neck:
    # Motion of neck-relative positions (a missing Neck leaves no motion);
    # the 97 part above is translation invariant anyway.
    neck = xy[..., _NECK:_NECK + 1, :]
    present = present & present[..., _NECK:_NECK + 1]
    xy = jnp.where(present[..., None], xy - neck, 0.0)

  def at(offset):
    return _shift_time(xy, offset, -3), _shift_time(present, offset, -2)

  (p_next, m_next), (p_prev, m_prev) = at(1), at(-1)
  (p_next2, m_next2), (p_prev2, m_prev2) = at(2), at(-2)
  scale = fps[..., None, None, None]
  velocity = jnp.where((m_next & m_prev)[..., None], p_next - p_prev, 0.0) * scale
  acc_ok = m_next2 & m_prev2 & present
  acceleration = jnp.where(acc_ok[..., None], p_next2 + p_prev2 - 2.0 * xy, 0.0) * scale
  lead = xy.shape[:-2]
  return jnp.concatenate(
      [static, velocity.reshape(lead + (16,)),
       acceleration.reshape(lead + (16,))], axis=-1)
