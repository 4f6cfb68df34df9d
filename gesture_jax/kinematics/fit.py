"""Monocular 3D pose: fit the 19 joint angles to 2D keypoints (thesis ch. 5.5).

The objective (eq. 5.2, confidence-weighted as SPEC 6 asks) is

    E(m) = 1/2 sum_j w_j || P(FK(m))_j - p_n,j(m) ||^2 / f^2

over the keypoints j of the mode, where P is the virtual camera (ch. 5.3),
p_n the observation normalized onto the model projection (ch. 5.4;
re-normalized at every m, as its anchor and scale come from the projection)
and f the focal length: residuals in pixels / f keep BFGS's line search
well scaled.

    >>> from gesture_jax.kinematics import fit
    >>> r = fit.fit_pose_3d(body25, mode='upper')          # [..., 25, 3]
    >>> r.angles, r.joints3d, r.status                     # [..., 19], [..., 14, 3], [...]
    >>> seq = fit.fit_sequence(clip_body25, mode='full', smoothness=20.0)  # [T, 25, 3]

Modes (ch. 5.7: "3 individual modes of operation ... with individual
objective functions"). The thesis names the modes only; the split here:

  upper: keypoints Nose, Neck, shoulders, elbows, wrists and both hips (the
         hips anchor the trunk); angles Trunk XYZ, Neck XY, both arms (13).
  lower: keypoints Neck, shoulders (the trunk's orientation), hips, knees,
         ankles; angles Trunk XYZ and both legs (9).
  full:  all 14 keypoints, all 19 angles.

Angles a mode does not fit keep their `init` value (default: the neutral
pose `NEUTRAL_ANGLES`).

Starts. Without `init`, each frame starts from a closed-form guess
(`initial_guesses`: limb directions from the 2D skeleton, inverse FK);
ch. 5.7 notes that "a pose-initialization step may be required to initiate
convergence". `multi_start` adds the guess's alternatives (the trunk turned
the other way, the other limb depths: the sagittal-plane minima of ch. 5.7)
and fixed START_POSES; the lowest objective wins. `restart_above_px` fits
the frames that came out badly again, from their fitted trunk with every
limb re-solved on both depth branches (`limb_alternatives`), and those still
bad from the trunk mirrored in depth (`mirrored_trunk`), its limbs re-solved
too: with a short first budget and longer restarts (e.g. `max_iterations=3,
restart_above_px=1.5 * noise, restart_iterations=8`) this is both the
fastest and the most reliable setting measured (benchmarks/pose3d_fit.py).

Joint limits hold exactly in every result: LM works on the angles inside
their Table 5.1 box (projected Newton steps, `solvers.levenberg_marquardt`);
BFGS, which has no bounds, on u with m = mid + half * sin(u) (the
bounded-parameter transform of MINUIT, James & Roos 1975), which maps every
u onto [lo, hi] and reaches the limits at finite u (measured: the box needs
fewer LM iterations, as the sine's gradient vanishes near the limits). The
result is clipped to Table 5.1 at the end against rounding.

Status per frame (int32): OK (0); NOT_FITTABLE (1): neck or hip centre
missing (see `normalize`): the angles are the start (`init`, or the last
fitted pose in `fit_sequence`), `projected` is zeros; NOT_CONVERGED (2): the
iteration budget ran out before the objective stopped improving (the angles
are the best found). No output is ever NaN.

Solvers: 'lm' (Levenberg-Marquardt with the analytic Jacobian, vmapped over
frames) or 'bfgs' (jax.scipy.optimize.minimize, lax.map over frames).
"""

from __future__ import annotations

import collections
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax.kinematics import body
from gesture_jax.kinematics import camera as camera_lib
from gesture_jax.kinematics import fk
from gesture_jax.kinematics import normalize as normalize_lib
from gesture_jax.kinematics import solvers

OK, NOT_FITTABLE, NOT_CONVERGED = 0, 1, 2
STATUS_NAMES = ('OK', 'NOT_FITTABLE', 'NOT_CONVERGED')

SOLVERS = ('lm', 'bfgs')
DEFAULT_MAX_ITERATIONS = {'lm': 20, 'bfgs': 200}
# LM stops once an iteration lowers the objective by less than 0.1 %: past
# that point the fit moves the joints by far less than a pixel (measured on
# the synthetic benchmark, 8 iterations fit as many frames as 60 do).
LM_FTOL = 1e-3
# Nielsen's tau (initial damping tau * max diag J^T J): 1e-2 from a cold
# start (measured best from the closed-form guess), 1e-4 from the previous
# frame's pose in `fit_sequence`, which is already near the minimum.
LM_INITIAL_DAMPING = 1e-2
LM_WARM_DAMPING = 1e-4


class Mode(NamedTuple):
  """Which model keypoints enter the objective and which angles are free."""
  keypoints: tuple[int, ...]
  angles: tuple[int, ...]


_UPPER_KEYPOINTS = (body.NOSE, body.NECK, body.RSHOULDER, body.RELBOW, body.RWRIST,
                    body.LSHOULDER, body.LELBOW, body.LWRIST, body.RHIP, body.LHIP)
_LOWER_KEYPOINTS = (body.NECK, body.RSHOULDER, body.LSHOULDER, body.RHIP, body.RKNEE,
                    body.RANKLE, body.LHIP, body.LKNEE, body.LANKLE)
MODES = {
    'upper': Mode(_UPPER_KEYPOINTS, body.TRUNK_ANGLES + body.NECK_ANGLES + body.ARM_ANGLES),
    'lower': Mode(_LOWER_KEYPOINTS, body.TRUNK_ANGLES + body.LEG_ANGLES),
    'full': Mode(tuple(range(body.NUM_KEYPOINTS)), tuple(range(body.NUM_ANGLES))),
}

# A relaxed standing pose: the default start and the value of angles a mode
# does not fit. Arms slightly out and forward, elbows and knees slightly
# bent, so that no angle sits on a limit (where the sine transform's
# gradient vanishes).
NEUTRAL_ANGLES = np.zeros(body.NUM_ANGLES, np.float32)
for _i, _v in ((body.LSHOULDER_X, 0.2), (body.RSHOULDER_X, 0.2),
               (body.LSHOULDER_Y, 0.2), (body.RSHOULDER_Y, 0.2),
               (body.LELBOW_X, 0.3), (body.RELBOW_X, 0.3),
               (body.LHIP_Y, 0.1), (body.RHIP_Y, 0.1),
               (body.LKNEE_Y, 0.1), (body.RKNEE_Y, 0.1)):
  NEUTRAL_ANGLES[_i] = _v
NEUTRAL_ANGLES.setflags(write=False)


def _pose(**angles) -> np.ndarray:
  m = NEUTRAL_ANGLES.copy()
  for name, value in angles.items():
    m[getattr(body, name.upper())] = value
  return m


# Fixed extra starts for `multi_start`, after the closed-form guesses: the
# neutral pose turned either way, arms forward with the elbows' hinges
# turned forward, arms raised sideways, legs flexed, and asymmetric mixes.
START_POSES = np.stack([
    _pose(trunk_z=0.8),
    _pose(trunk_z=-0.8),
    _pose(lshoulder_y=1.2, rshoulder_y=1.2, lshoulder_z=-1.2, rshoulder_z=1.2,
          lelbow_x=0.8, relbow_x=0.8, lhip_y=0.8, rhip_y=0.8, lknee_y=1.0, rknee_y=1.0),
    _pose(lshoulder_x=1.6, rshoulder_x=1.6, lshoulder_z=0.4, rshoulder_z=-0.4,
          lelbow_x=0.8, relbow_x=0.8, lhip_x=0.4, rhip_x=0.4),
    _pose(trunk_z=0.5, lshoulder_y=0.9, rshoulder_x=1.0, lshoulder_z=-0.8,
          relbow_x=1.0, lhip_y=1.5, lknee_y=1.5),
    _pose(trunk_z=-0.5, rshoulder_y=0.9, lshoulder_x=1.0, rshoulder_z=0.8,
          lelbow_x=1.0, rhip_y=1.2, rknee_y=1.5),
    _pose(lshoulder_x=-0.6, rshoulder_x=-0.6, lshoulder_y=1.0, rshoulder_y=1.0,
          lelbow_x=1.2, relbow_x=1.2),
]).astype(np.float32)
START_POSES.setflags(write=False)
# Closed-form guesses (`initial_guesses`) + START_POSES.
MAX_STARTS = 3 + len(START_POSES)

# In `fit_sequence`, an alternative start replaces the warm start's result
# only when its objective is below this fraction of it: noise alone makes
# depth-flipped branches win by a little, and taking them flips the 3D pose
# back and forth between frames.
SEQUENCE_KEEP_WARM_START = 0.5

# Starts are moved this far (fraction of the half-range) inside the limits,
# where the sine transform has a usable gradient.
_INTERIOR = 0.95


class PoseFit(NamedTuple):
  """Fitted poses; every field has the input's leading shape [...].

  Attributes:
    angles: [..., 19] radians, within JOINT_LIMITS exactly.
    joints3d: [..., 14, 3] FK(angles), metres, body frame (`fk`).
    projected: [..., 14, 2] the model's projection mapped into the input
      image (pixels; the inverse of the ch. 5.4 normalization); zeros for
      NOT_FITTABLE frames.
    loss: [...] final objective E (module docstring; plus the smoothness
      term in `fit_sequence`); 0 for NOT_FITTABLE frames.
    iterations: [...] int32 solver iterations (of the winning start).
    status: [...] int32 OK / NOT_FITTABLE / NOT_CONVERGED.
    reprojection_rmse: [...] RMS over x and y of `projected` - input, over
      the mode's detected keypoints, in input pixels; 0 if none.
    normalized: [..., 14, 2] the normalized observation p_n in virtual-camera
      pixels (thesis Fig. 5.3's yellow dots); missing keypoints sit on the
      model's hip centre.
    model2d: [..., 14, 2] the model projection in virtual-camera pixels.
  """
  angles: np.ndarray
  joints3d: np.ndarray
  projected: np.ndarray
  loss: np.ndarray
  iterations: np.ndarray
  status: np.ndarray
  reprojection_rmse: np.ndarray
  normalized: np.ndarray
  model2d: np.ndarray


# ------------------------------------------------------------ transforms --


def _take(x, indices, axis=0):
  """x at static `indices` along `axis`, as slices + stack: inside the
  vmapped solver loop this is much cheaper on CPU than a gather (and, measured,
  than slicing runs of consecutive indices at once)."""
  axis = axis % x.ndim
  return jnp.stack([jax.lax.index_in_dim(x, i, axis, keepdims=False) for i in indices],
                   axis=axis)


def _with_free(init, free, values):
  """init [..., 19] with the `free` angles replaced by values [..., P] (no scatter)."""
  pos = {k: n for n, k in enumerate(free)}
  lead = jnp.broadcast_shapes(init.shape[:-1], values.shape[:-1])
  init = jnp.broadcast_to(init, lead + init.shape[-1:])
  values = jnp.broadcast_to(values, lead + values.shape[-1:])
  return jnp.stack([values[..., pos[k]] if k in pos else init[..., k]
                    for k in range(body.NUM_ANGLES)], axis=-1)


_LO = jnp.asarray(body.JOINT_LIMITS_F32[:, 0])
_HI = jnp.asarray(body.JOINT_LIMITS_F32[:, 1])


def to_unbounded(angles, free):
  """u of the free angles (moved `_INTERIOR` inside the limits first)."""
  mid, half = 0.5 * (_HI[free] + _LO[free]), 0.5 * (_HI[free] - _LO[free])
  return jnp.arcsin(jnp.clip((angles[..., free] - mid) / half, -_INTERIOR, _INTERIOR))


def from_unbounded(u, free):
  """Angles in [lo, hi] of the free angles from u (any real)."""
  mid, half = 0.5 * (_HI[free] + _LO[free]), 0.5 * (_HI[free] - _LO[free])
  return mid + half * jnp.sin(u)


def clip_to_limits(angles):
  """[..., 19] angles clipped to Table 5.1 (NaN -> the neutral pose)."""
  angles = jnp.where(jnp.isfinite(angles), angles, jnp.asarray(NEUTRAL_ANGLES))
  return jnp.clip(angles, _LO, _HI)


# ------------------------------------------------------- analytic starts --
#
# A closed-form guess (`initial_guesses`) that puts the solver next to a
# minimum: the trunk from the 2D skeleton, each limb point where its camera
# ray meets the sphere of its bone around the point before it (two depths:
# the monocular ambiguity), the angles from the FK of `fk` inverted joint by
# joint.


def _rot(axis, a):
  """[..., 3, 3] rotations by angles a [...] about body axis 0, 1 or 2."""
  c, s = jnp.cos(a), jnp.sin(a)
  o, z = jnp.ones_like(a), jnp.zeros_like(a)
  rows = {0: ((o, z, z), (z, c, -s), (z, s, c)),
          1: ((c, z, s), (z, o, z), (-s, z, c)),
          2: ((c, -s, z), (s, c, z), (z, z, o))}[axis]
  return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _t(m):
  return jnp.swapaxes(m, -1, -2)


def _mv(m, v):
  return jnp.sum(m * v[..., None, :], axis=-1)


def _mm(a, b):
  """a @ b for [..., 3, 3] matrices as broadcast sums (elementwise work that
  fuses with its neighbours, instead of batched dot calls under vmap)."""
  return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


_TAN_PI_8 = 0.41421356237309503


def _atan2(y, x):
  """arctan2 to within 5e-7 rad from adds, multiplies and one division.

  XLA:CPU's arctan2 / arcsin / arccos cost 17-25 ns per element (against
  ~1 ns for a multiply) and were most of the closed-form starts' time. This
  is the Cephes atanf polynomial on [0, tan(pi/8)] after octant reduction.
  _atan2(0, 0) = 0; signed zeros are not told apart (the starts do not care).
  """
  ax, ay = jnp.abs(x), jnp.abs(y)
  hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
  a = lo / jnp.where(hi > 0, hi, 1.0)                       # [0, 1]
  big = a > _TAN_PI_8
  z = jnp.where(big, (a - 1.0) / (a + 1.0), a)
  z2 = z * z
  r = ((((8.05374449538e-2 * z2 - 1.38776856032e-1) * z2 + 1.99777106478e-1) * z2
        - 3.33329491539e-1) * z2 * z + z)
  r = jnp.where(big, r + 0.25 * jnp.pi, r)
  r = jnp.where(ay > ax, 0.5 * jnp.pi - r, r)
  r = jnp.where(x < 0, jnp.pi - r, r)
  return jnp.where(y < 0, -r, r)


def _arccos(v):
  v = jnp.clip(v, -1.0, 1.0)
  return _atan2(jnp.sqrt(jnp.maximum(1.0 - v * v, 0.0)), v)


def _smallest_two(values):
  """Indices [..., 2] of the two smallest of values [..., N] (first on ties).

  Two argmins: a sort of a few values per frame costs microseconds under
  vmap on CPU, an argmin tens of nanoseconds.
  """
  first = jnp.argmin(values, axis=-1)
  n = values.shape[-1]
  masked = jnp.where(jnp.arange(n) == first[..., None], jnp.inf, values)
  return jnp.stack([first, jnp.argmin(masked, axis=-1)], axis=-1)


def _rank_order(values):
  """argsort of a short vector [N] (stable) by counting: order[k] = index of
  the k-th smallest."""
  n = values.shape[-1]
  i = jnp.arange(n)
  before = (values[None, :] < values[:, None]) | ((values[None, :] == values[:, None])
                                                  & (i[None, :] < i[:, None]))
  rank = jnp.sum(before, axis=-1)                           # rank of each value
  return jnp.argmax(rank[None, :] == i[:, None], axis=-1)


def _rotate_vec(axis, c, s, v):
  """R v for the rotation about body axis 0, 1 or 2 with cosine c and sine s
  [...] (broadcast against v [..., 3]), without any trigonometry."""
  shape = jnp.broadcast_shapes(c.shape, v.shape[:-1])
  x, y, z = (jnp.broadcast_to(v[..., i], shape) for i in range(3))
  if axis == 0:
    out = (x, c * y - s * z, s * y + c * z)
  elif axis == 1:
    out = (c * x + s * z, y, -s * x + c * z)
  else:
    out = (c * x - s * y, s * x + c * y, z)
  return jnp.stack(out, axis=-1)


def _solve2(a, b):
  """x with a x = b for [..., 2, 2] a and [..., 2] b (Cramer's rule)."""
  det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
  det = jnp.where(jnp.abs(det) > 1e-12, det, 1e-12)
  return jnp.stack([a[..., 1, 1] * b[..., 0] - a[..., 0, 1] * b[..., 1],
                    a[..., 0, 0] * b[..., 1] - a[..., 1, 0] * b[..., 0]], axis=-1) / det[..., None]


def _pixel_rays(K, pix):
  """K^-1 pix for an upper-triangular pinhole K [..., 3, 3] and pix [..., N, 3]."""
  fx, s, cx = K[..., 0, 0, None], K[..., 0, 1, None], K[..., 0, 2, None]
  fy, cy = K[..., 1, 1, None], K[..., 1, 2, None]
  y = (pix[..., 1] - cy * pix[..., 2]) / fy
  x = (pix[..., 0] - s * y - cx * pix[..., 2]) / fx
  return jnp.stack([x, y, pix[..., 2]], axis=-1)


# The four limbs: (proximal, middle, distal keypoint), angle indices (the
# legs' fourth is a placeholder), side (+1 left, -1 right), is an arm.
_LIMB_KEYPOINTS = ((body.LSHOULDER, body.LELBOW, body.LWRIST),
                   (body.RSHOULDER, body.RELBOW, body.RWRIST),
                   (body.LHIP, body.LKNEE, body.LANKLE),
                   (body.RHIP, body.RKNEE, body.RANKLE))
_LIMB_ANGLES = ((body.LSHOULDER_X, body.LSHOULDER_Y, body.LSHOULDER_Z, body.LELBOW_X),
                (body.RSHOULDER_X, body.RSHOULDER_Y, body.RSHOULDER_Z, body.RELBOW_X),
                (body.LHIP_X, body.LHIP_Y, body.LKNEE_Y, None),
                (body.RHIP_X, body.RHIP_Y, body.RKNEE_Y, None))
_LIMB_SIDE = np.array([1.0, -1.0, 1.0, -1.0], np.float32)
_LIMB_IS_ARM = np.array([True, True, False, False])
_LIMB_LO = np.array([[body.JOINT_LIMITS_F32[i, 0] if i is not None else -np.inf for i in a]
                     for a in _LIMB_ANGLES], np.float32)
_LIMB_HI = np.array([[body.JOINT_LIMITS_F32[i, 1] if i is not None else np.inf for i in a]
                     for a in _LIMB_ANGLES], np.float32)


def _sphere_points(centre, origin, ray, radius):
  """Where rays origin + s ray meet spheres |p - centre| = radius: [..., 2, 3].

  Near and far intersection; a ray that misses (noise, or a limb that looks
  longer than it is) gives its closest point to the centre, twice.
  """
  oc = origin - centre
  a = jnp.sum(ray * ray, axis=-1)
  b = jnp.sum(ray * oc, axis=-1)
  c = jnp.sum(oc * oc, axis=-1) - radius ** 2
  root = jnp.sqrt(jnp.maximum(b * b - a * c, 0.0))
  s = jnp.stack([(-b - root) / a, (-b + root) / a], axis=-1)
  return origin[..., None, :] + s[..., None] * ray[..., None, :]


def _unit(v):
  return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True) + 1e-12)


def initial_guesses(obs: normalize_lib.Observation, bones: body.Bones, fallback,
                    cam: camera_lib.Camera):
  """[4, 19] closed-form starts for one frame.

  Trunk (orthographic, upright): Trunk X from the neck's lean, |Trunk Z|
  from the shoulders' (else the hips') apparent width, its sign from the
  nose. Limbs (perspective): the observation is normalized onto the model
  projection of that trunk; each elbow / knee lies where its camera ray meets
  the sphere of the upper segment's length around the model's shoulder /
  hip, each wrist / ankle where its ray meets the sphere around that point:
  two points each (nearer / farther: the monocular depth ambiguity).
  Inverting the FK of `fk` joint by joint gives each limb 8 solutions (two
  middle points x two Euler solutions x two end points), ranked by how far
  they break the joint limits (legs: also how far the shank leaves the
  knee's plane); see `_limb_solutions`.
  0: the best guess (trunk yaw sign from the nose, each limb's best);
  1: the trunk turned the other way; 2 and 3: 0 and 1 with each limb's
  best solution of another depth (the sagittal-plane alternatives of
  ch. 5.7).
  Keypoints that are missing leave the corresponding angles at `fallback`.

  Args:
    obs: Observation of one frame.
    bones: bone lengths.
    fallback: [19] angles for what the keypoints do not determine.
    cam: the frame's virtual camera.
  """
  b = bones
  dt = fallback.dtype
  seen = obs.weight > 0
  # Observed offsets from the hip centre in metres, body axes (y left, z up).
  q = (obs.xy - obs.hip) / obs.trunk * b.trunk
  yz = jnp.stack([q[:, 0], -q[:, 1]], axis=-1)                       # [14, 2]
  neck = yz[body.NECK]
  tx = jnp.clip(jnp.arctan2(-neck[0], neck[1]), _LO[body.TRUNK_X], _HI[body.TRUNK_X])
  sh = seen[body.LSHOULDER] & seen[body.RSHOULDER]
  hp = seen[body.LHIP] & seen[body.RHIP]
  ratio = jnp.where(sh, (yz[body.LSHOULDER, 0] - yz[body.RSHOULDER, 0])
                    / (2 * b.shoulder_half_width * jnp.cos(tx)),
                    jnp.where(hp, (yz[body.LHIP, 0] - yz[body.RHIP, 0]) / (2 * b.hip_half_width),
                              1.0))
  yaw = jnp.arccos(jnp.clip(ratio, 0.0, 1.0))
  sign = jnp.where(seen[body.NOSE] & (yz[body.NOSE, 0] < neck[0]), -1.0, 1.0)
  tz = jnp.clip(jnp.stack([sign * yaw, -sign * yaw]), _LO[body.TRUNK_Z], _HI[body.TRUNK_Z])
  spine = _mm(_rot(2, tz), _rot(0, tx))                               # [2, 3, 3]

  # Head: (hd, 0, hh) turned by Rx(X) Ry(Y) in the trunk frame. The nose's
  # depth in that frame is about hd; solve the seen (y, z) for the rest.
  seen_yz = yz[body.NOSE] - neck - b.head_depth * spine[:, 1:, 0]     # [2, 2]
  head_yz = _solve2(spine[:, 1:, 1:], seen_yz)
  up = jnp.hypot(head_yz[:, 0], head_yz[:, 1])
  nx = jnp.arctan2(-head_yz[:, 0], head_yz[:, 1])
  ny = (jnp.arccos(jnp.clip(up / jnp.hypot(b.head_depth, b.head_height), -1.0, 1.0))
        - jnp.arctan2(b.head_depth, b.head_height))
  nx = jnp.where(seen[body.NOSE], nx, fallback[body.NECK_X])
  ny = jnp.where(seen[body.NOSE], ny, fallback[body.NECK_Y])

  trunk_pose = _with_free(fallback, body.TRUNK_ANGLES + body.NECK_ANGLES,
                          jnp.stack([jnp.broadcast_to(tx, (2,)), jnp.zeros((2,), dt), tz,
                                     nx, ny], axis=-1))                 # [2, 19]
  picks = _limb_solutions(obs, bones, trunk_pose, cam)                # [2, 4, 2alt, 4]
  # [tz, alt, 19]: every limb's best (alt 0) or every limb's other depth (1).
  m = _with_limbs(trunk_pose[:, None], jnp.swapaxes(picks, 1, 2), seen)
  return clip_to_limits(jnp.stack([m[0, 0], m[1, 0], m[0, 1], m[1, 1]]))


def _limb_solutions(obs, bones, trunk_pose, cam):
  """[T, 4 limbs, 2, 4 angles]: each limb's two best closed-form solutions.

  For trunk poses [T, 19] (their trunk angles place the shoulders and hips;
  the other angles do not matter). Each elbow / knee lies where its camera
  ray meets the sphere of the upper segment's length around the shoulder /
  hip, each wrist / ankle where its ray meets the sphere around that point:
  four geometries (near / far middle point x near / far end point), each
  with two Euler solutions of the upper segment. A geometry scores by its
  better Euler solution's break of the joint limits (legs: plus how far the
  shank leaves the knee's plane); returned are the best geometry's angles
  and the second best's (a real depth alternative, not the same limb
  written with other angles). Legs' fourth angle is 0.
  """
  b = bones
  dt = trunk_pose.dtype
  t = trunk_pose.shape[0]
  root = _rot(2, trunk_pose[:, body.TRUNK_Z])                          # [T, 3, 3]
  spine = _mm(_mm(root, _rot(0, trunk_pose[:, body.TRUNK_X])),
              _rot(1, trunk_pose[:, body.TRUNK_Y]))
  # The trunk's model projection, and the observation normalized onto it.
  joints = fk.forward_kinematics(trunk_pose, bones)                    # [T, 14, 3]
  model2d = camera_lib.project(joints, cam.K, cam.R, cam.t)
  hip_m, trunk_m = normalize_lib.model_frame(model2d)
  target = normalize_lib.normalize(jax.tree.map(lambda x: x[None], obs), hip_m, trunk_m)
  # Camera rays (body frame) through the normalized keypoints.
  pix = jnp.concatenate([target, jnp.ones(target.shape[:-1] + (1,), dt)], axis=-1)
  rays = _mv(_t(cam.R), _pixel_rays(cam.K, pix))            # [T, 14, 3]
  centre = camera_lib.camera_centre(cam)

  # Limbs, all at once: [T, limb 4, ...].
  kps = np.array(_LIMB_KEYPOINTS)
  upper_len = jnp.stack([b.upper_arm, b.upper_arm, b.thigh, b.thigh]).astype(dt)
  lower_len = jnp.stack([b.forearm, b.forearm, b.shank, b.shank]).astype(dt)
  p0 = joints[:, kps[:, 0]]                                            # [T, 4, 3]
  p1 = _sphere_points(p0, centre, rays[:, kps[:, 1]], upper_len)       # [T, 4, 2, 3]
  p2 = _sphere_points(p1, centre, rays[:, kps[:, 2]][:, :, None], lower_len[:, None])
  v = _unit(p1 - p0[:, :, None])                                       # [T, 4, 2vd, 3]
  w = _unit(p2 - p1[..., None, :])                                     # [T, 4, 2vd, 2wd, 3]
  parent = jnp.stack([spine, spine, root, root], axis=1)               # [T, 4, 3, 3]
  side = jnp.asarray(_LIMB_SIDE, dt)[:, None]                          # [4, 1]
  local = _mv(_t(parent)[:, :, None], v)                               # [T, 4, 2vd, 3]
  # Rx(side X) Ry(-Y) (0, 0, -1) = (sin Y, side cos Y sin X, -cos Y cos X):
  # Y and pi - Y.
  sin_y = jnp.clip(local[..., 0], -1.0, 1.0)
  cos_y = jnp.sqrt(jnp.maximum(1.0 - sin_y * sin_y, 0.0))
  y1 = _atan2(sin_y, cos_y)
  x1 = _atan2(side * local[..., 1], -local[..., 2])
  x2 = jnp.where(x1 > 0, x1 - jnp.pi, x1 + jnp.pi)       # atan2 of (-y, -x)
  ax = jnp.stack([x1, x2], axis=-1)                                    # [T, 4, 2vd, 2sol]
  ay = jnp.stack([y1, jnp.pi - y1], axis=-1)
  # Their cosines and sines, from the same vectors (no trigonometry): X + pi
  # flips both, pi - Y flips the cosine.
  norm = jnp.sqrt(local[..., 1] ** 2 + local[..., 2] ** 2)
  ok = norm > 1e-12
  cos_x = jnp.where(ok, -local[..., 2] / jnp.where(ok, norm, 1.0), 1.0)
  sin_x = jnp.where(ok, side * local[..., 1] / jnp.where(ok, norm, 1.0), 0.0)
  cx, sx = jnp.stack([cos_x, -cos_x], -1), jnp.stack([sin_x, -sin_x], -1)
  cy, sy = jnp.stack([cos_y, -cos_y], -1), jnp.stack([sin_y, sin_y], -1)
  # [T, 4, 2vd, 2sol, 2wd, 3]: the forearm / shank in the upper segment's
  # frame parent Rx(side X) Ry(-Y), i.e. Ry(Y) Rx(-side X) parent^T w.
  pw = _mv(_t(parent)[:, :, None, None], w)[:, :, :, None]           # [T, 4, 2vd, 1, 2wd, 3]
  sd = side[..., None, None]
  wl = _rotate_vec(1, cy[..., None], sy[..., None],
                   _rotate_vec(0, cx[..., None], -sd * sx[..., None], pw))
  s3 = side[..., None, None]
  # Arms: wl = Rz(Z) (0, side sin E, -cos E).  Legs: wl = (-sin K, 0, -cos K).
  # Limbs 0, 1 are the arms, 2, 3 the legs (_LIMB_KEYPOINTS).
  is_arm = jnp.asarray(_LIMB_IS_ARM)[:, None, None, None]
  wa, wg = wl[:, :2], wl[:, 2:]
  a3 = jnp.concatenate([_atan2(-s3[:2] * wa[..., 0], s3[:2] * wa[..., 1]),
                        _atan2(-wg[..., 0], -wg[..., 2])], axis=1)
  a4 = jnp.concatenate([_arccos(-wa[..., 2]), jnp.zeros_like(wg[..., 2])], axis=1)
  shape = a3.shape                                                     # [T, 4, 2, 2, 2]
  options = jnp.stack([jnp.broadcast_to(ax[..., None], shape),
                       jnp.broadcast_to(ay[..., None], shape), a3, a4], axis=-1)
  options = options.reshape(t, 4, 8, 4)
  lo, hi = jnp.asarray(_LIMB_LO)[:, None], jnp.asarray(_LIMB_HI)[:, None]
  bad = jnp.sum(jnp.maximum(lo - options, 0.0) + jnp.maximum(options - hi, 0.0), axis=-1)
  bad = bad + jnp.where(is_arm[..., 0, 0], 0.0, jnp.abs(wl[..., 1]).reshape(t, 4, 8))
  # Per geometry (middle depth vd, end depth wd) its better Euler solution.
  bad = bad.reshape(t, 4, 2, 2, 2)                                     # [T, 4, vd, sol, wd]
  second = bad[:, :, :, 1] < bad[:, :, :, 0]                           # [T, 4, 2vd, 2wd]
  options = options.reshape(t, 4, 2, 2, 2, 4)
  options = jnp.where(second[..., None], options[:, :, :, 1], options[:, :, :, 0])
  options = options.reshape(t, 4, 4, 4)
  bad = jnp.minimum(bad[:, :, :, 0], bad[:, :, :, 1]).reshape(t, 4, 4)
  order = _smallest_two(bad)                                           # [T, 4, 2alt]
  return jnp.take_along_axis(options, order[..., None], axis=2)        # [T, 4, 2alt, 4]


def _with_limbs(pose, limbs, seen):
  """pose [..., 19] with each limb's angles from limbs [..., 4, 4] (order
  _LIMB_ANGLES) where its keypoints are seen (the shoulder / hip comes from
  the model: only the elbow / knee and wrist / ankle need to be)."""
  shape = jnp.broadcast_shapes(pose.shape[:-1], limbs.shape[:-2])
  pose = jnp.broadcast_to(pose, shape + pose.shape[-1:])
  cols = {}
  for limb, (_, k1, k2) in enumerate(_LIMB_KEYPOINTS):
    has_mid = seen[k1]
    has_end = has_mid & seen[k2]
    for n, i in enumerate(_LIMB_ANGLES[limb]):
      if i is not None:
        cols[i] = jnp.where(has_mid if n < 2 else has_end, limbs[..., limb, n], pose[..., i])
  return jnp.stack([cols[k] if k in cols else pose[..., k] for k in range(body.NUM_ANGLES)],
                   axis=-1)


# Which solution (0 best, 1 other depth) each limb (_LIMB_KEYPOINTS order)
# takes in `limb_alternatives`: all best, the left limbs' other depth, the
# right limbs', both.
_ALTERNATIVES = np.array([[0, 0, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [1, 1, 1, 1]])
NUM_ALTERNATIVES = len(_ALTERNATIVES)


def limb_alternatives(obs: normalize_lib.Observation, bones: body.Bones, angles,
                      cam: camera_lib.Camera):
  """[4, 19] restarts for one frame's fit: its limbs re-solved in closed form.

  A fit in a wrong local minimum usually has a limb on the wrong depth
  branch, bent to make up for a trunk that the first guess got slightly
  wrong (the first guess assumes no forward bend). With the fitted trunk
  the closed-form limb solutions are far more accurate. 0: `angles` with
  every limb's best solution; 1: the left arm and leg on their other depth;
  2: the right ones; 3: both.

  Args:
    obs: Observation of one frame.
    bones: bone lengths.
    angles: [19] the frame's fit (its trunk and neck are kept).
    cam: the frame's virtual camera.
  """
  picks = _limb_solutions(obs, bones, angles[None], cam)[0]           # [4, 2alt, 4]
  chosen = picks[np.arange(4)[None, :], _ALTERNATIVES]                # [4 alternatives, 4, 4]
  return clip_to_limits(_with_limbs(angles, chosen, obs.weight > 0))


def mirrored_trunk(angles):
  """`angles` [..., 19] with the trunk mirrored in depth, clipped to the limits.

  Mirroring the body through a plane facing the camera (body x, the depth
  axis of a frontal view, -> -x) keeps a rotation about that axis (Trunk X,
  the sideways lean) and reverses the two about the other axes: the forward
  bend (Trunk Y) and the turn (Trunk Z). In a near-orthographic view both
  trunks project alike, so a fit can settle on the wrong one with its limbs
  bent to make up for it: `fit_pose_3d`'s second restart round starts from
  this trunk with its limbs re-solved (`limb_alternatives`). The other
  angles are kept as they are.
  """
  a = jnp.asarray(angles)
  return clip_to_limits(a.at[..., body.TRUNK_Y].multiply(-1.0)
                        .at[..., body.TRUNK_Z].multiply(-1.0))


# ------------------------------------------------------------- objective --


def _model2d(angles, cam, bones):
  return camera_lib.project(fk.forward_kinematics(angles, bones), cam.K, cam.R, cam.t)


def _residuals(angles, obs, cam, bones, keypoints):
  """[2K] weighted residuals (pixels / f) of one frame at `angles`."""
  p = _model2d(angles, cam, bones)
  hip, trunk = normalize_lib.model_frame(p)
  target = normalize_lib.normalize(obs, hip, trunk)
  w = jnp.sqrt(_take(obs.weight, keypoints))
  return ((_take(p, keypoints) - _take(target, keypoints))
          * (w / cam.focal)[:, None]).reshape(-1)


def _residuals_and_jacobian(angles, obs, cam, bones, keypoints, free):
  """`_residuals` and their analytic Jacobian [2K, P] w.r.t. the free angles.

  The chain: geometric FK Jacobian -> pinhole projection -> the ch. 5.4
  normalization, whose model hip centre and trunk length move with m:
  target_j = q_j * trunk(m) + hip(m), q_j = (o_j - o_hip) / trunk_obs.
  """
  joints, j3 = fk.forward_kinematics_and_jacobian(angles, bones, columns=free)
  p, jp = camera_lib.project_and_jacobian(joints, j3, cam.K, cam.R, cam.t)
  hip = 0.5 * (p[body.RHIP] + p[body.LHIP])
  jhip = 0.5 * (jp[body.RHIP] + jp[body.LHIP])                  # [2, P]
  d = p[body.NECK] - hip
  trunk = jnp.sqrt(jnp.sum(d * d) + 1e-12)
  jtrunk = (d @ (jp[body.NECK] - jhip)) / trunk                 # [P]
  weight = _take(obs.weight, keypoints)
  seen = weight > 0
  q = (_take(obs.xy, keypoints) - obs.hip) / obs.trunk           # [K, 2]
  target = jnp.where(seen[:, None], q * trunk + hip, hip)
  jtarget = jnp.where(seen[:, None, None], q[:, :, None] * jtrunk + jhip, jhip)
  w = (jnp.sqrt(weight) / cam.focal)[:, None]
  r = ((_take(p, keypoints) - target) * w).reshape(-1)
  jac = ((_take(jp, keypoints) - jtarget) * w[..., None]).reshape(-1, len(free))
  return r, jac


def _exact_fit_cost(num_residuals, focal):
  # Stop once the fit is exact to 0.01 virtual pixels RMS (noiseless input).
  return 0.5 * num_residuals * (0.01 / focal) ** 2


def _solve(obs, init, starts, prior, smooth, cam, bones, *, mode, solver, max_iterations,
           keep_first=1.0, first_damping=None):
  """Fits one frame from several starts; returns (angles, cost, iterations, converged).

  Args:
    obs: Observation of one frame.
    init: [19] values of the angles the mode does not fit.
    starts: [S, 19] start poses (their free angles are used).
    prior: [19] angles the smoothness term pulls towards.
    smooth: [] smoothness weight in pixels per radian, or None (no term).
    keep_first: another start's result wins only if its objective is below
      keep_first times the first start's (1 = plain minimum; < 1 keeps a
      warm start unless an alternative is clearly better).
    first_damping: LM's initial damping for the first start (a warm start
      is near its minimum: less damping converges in fewer iterations).
  """
  spec = MODES[mode]
  free_t = spec.angles
  free = jnp.asarray(free_t)
  mid = 0.5 * (_HI[free] + _LO[free])
  half = 0.5 * (_HI[free] - _LO[free])
  prior_free = _take(prior, free_t, -1)

  # LM works on the angles within their box (projected Newton steps); BFGS,
  # which has no bounds, on the sine transform (module docstring).
  box = solver == 'lm'

  def angles_of(u):
    return _with_free(init, free_t, u if box else mid + half * jnp.sin(u))

  def residual(u):
    angles = angles_of(u)
    r = _residuals(angles, obs, cam, bones, spec.keypoints)
    if smooth is None:
      return r
    return jnp.concatenate([r, (smooth / cam.focal) * (_take(angles, free_t, -1) - prior_free)])

  def value_and_jacobian(u):
    angles = angles_of(u)
    r, jac = _residuals_and_jacobian(angles, obs, cam, bones, spec.keypoints, free_t)
    dm_du = jnp.ones_like(u) if box else half * jnp.cos(u)
    if not box:
      jac = jac * dm_du
    if smooth is None:
      return r, jac
    k = smooth / cam.focal
    return (jnp.concatenate([r, k * (_take(angles, free_t, -1) - prior_free)]),
            jnp.concatenate([jac, jnp.diag(k * dm_du)], axis=0))

  u0 = _take(starts, free_t, -1) if box else to_unbounded(starts, free)   # [S, P]
  atol = _exact_fit_cost(2 * len(spec.keypoints), cam.focal)
  if solver == 'lm':
    run = functools.partial(solvers.levenberg_marquardt, residual,
                            lower=_LO[free], upper=_HI[free], max_iterations=max_iterations,
                            atol=atol, ftol=LM_FTOL,
                            value_and_jacobian=value_and_jacobian)
    tau = jnp.full(u0.shape[:1], LM_INITIAL_DAMPING, u0.dtype)
    if first_damping is not None:
      tau = tau.at[0].set(first_damping)
    sols = jax.vmap(lambda x0, t: run(x0, initial_damping=t))(u0, tau)
  else:
    run = functools.partial(solvers.bfgs, residual, max_iterations=max_iterations,
                            value_and_jacobian=value_and_jacobian)
    sols = jax.lax.map(run, u0)           # sequential, not vmap: see solvers.bfgs
  cost = jnp.where(jnp.isfinite(sols.cost), sols.cost, jnp.inf)
  best = jnp.argmin(cost.at[0].multiply(keep_first))
  sol = jax.tree.map(lambda a: a[best], sols)
  angles = angles_of(sol.x)
  ok = jnp.all(jnp.isfinite(angles)) & jnp.isfinite(sol.cost)
  angles = jnp.where(ok, angles, init)
  return angles, jnp.where(ok, sol.cost, 0.0), sol.iterations, sol.converged & ok


def _ranked(starts, obs, bones, cam, mode):
  """starts [S, 19] sorted by their objective value (best first)."""
  spec = MODES[mode]

  def cost(m):
    r = _residuals(m, obs, cam, bones, spec.keypoints)
    return jnp.sum(r * r)

  return jnp.take(starts, _rank_order(jax.vmap(cost)(starts)), axis=0)


def _ranked_guesses(obs, bones, init, cam, mode):
  """`initial_guesses` sorted by their objective value (best first).

  The closed-form guesses match the limbs in 2D by construction; what tells
  them apart (above all the trunk's yaw sign, which the nose alone often
  gets wrong) is the rest of the objective.
  """
  spec = MODES[mode]
  guesses = initial_guesses(obs, bones, init, cam)
  return _ranked(_with_free(init, spec.angles, _take(guesses, spec.angles, -1)), obs, bones,
                 cam, mode)


def _finish(angles, cost, iterations, converged, obs, cam, bones, mode):
  """PoseFit fields of a batch of solved frames (vectorized)."""
  angles = clip_to_limits(angles)
  joints = fk.forward_kinematics(angles, bones)
  p = camera_lib.project(joints, cam.K, cam.R, cam.t)
  hip, trunk = normalize_lib.model_frame(p)
  normalized = normalize_lib.normalize(obs, hip, trunk)
  projected = normalize_lib.denormalize(p, obs, hip, trunk)
  kp = jnp.asarray(MODES[mode].keypoints)
  seen = (obs.weight[..., kp] > 0).astype(p.dtype)
  err = jnp.sum((projected[..., kp, :] - obs.xy[..., kp, :]) ** 2, axis=-1)
  count = jnp.sum(seen, axis=-1)
  rmse = jnp.sqrt(jnp.sum(err * seen, axis=-1) / jnp.maximum(2.0 * count, 1.0))
  status = jnp.where(~obs.fittable, NOT_FITTABLE,
                     jnp.where(converged, OK, NOT_CONVERGED)).astype(jnp.int32)
  fittable = obs.fittable
  return PoseFit(
      angles=angles, joints3d=joints, projected=projected,
      loss=jnp.where(fittable, cost, 0.0),
      iterations=jnp.where(fittable, iterations, 0).astype(jnp.int32),
      status=status, reprojection_rmse=jnp.where(fittable, rmse, 0.0),
      normalized=normalized, model2d=p)


# --------------------------------------------------------------- frames --


def _frame_cameras(cam, obs, bones, distance):
  """[B] cameras: the virtual camera, or one per frame at the observed distance."""
  if distance == 'observed':
    return camera_lib.at_observed_distance(cam, obs.trunk, bones)
  lead = obs.trunk.shape
  return camera_lib.Camera(jnp.broadcast_to(cam.K, lead + (3, 3)),
                           jnp.broadcast_to(cam.R, lead + (3, 3)),
                           jnp.broadcast_to(cam.t, lead + (3,)))


def _fit_batch(keypoints, init, guess, cam, bones, max_iterations, *, mode, solver, num_starts,
               distance, refit=0):
  """The jitted core of `fit_pose_3d`: pure, for use inside other JAX code.

  Args:
    keypoints: [B, 25, 3] BODY_25 keypoints.
    init: [B, 19] start angles (within the limits) and values of the angles
      the mode does not fit; with `refit`, each frame's earlier fit.
    guess: [] bool: start from the closed-form guess instead of `init`.
    cam: the virtual camera (`camera.Camera`).
    bones: `body.Bones` of arrays.
    max_iterations: [] int, per start (traced: no recompile per budget).
    mode, solver, distance: as in `fit_pose_3d` (static).
    num_starts: 1 + multi_start (static).
    refit: (static) 0: a first fit (below). 1: fit again from the best
      (lowest objective) of the `limb_alternatives` of `init`, then
      `num_starts - 1` of: the other alternatives, the closed-form guesses,
      START_POSES. 2: the same from the `limb_alternatives` of
      `mirrored_trunk(init)`, every limb's best solution first (measured on
      the benchmark's hard frames, three seeds: 31 fixed, against 28 when
      the lowest objective goes first). `guess` is not used.

  Returns:
    PoseFit of [B] arrays. The starts of a frame are its `init` (guess
    False) or its best closed-form guess (guess True), then the next
    `num_starts - 1` of: the (other) closed-form guesses, START_POSES.
  """
  if refit not in REFIT_ROUNDS:
    raise ValueError(f'refit must be one of {REFIT_ROUNDS}, got {refit!r}')
  obs = normalize_lib.observe(keypoints)
  cams = _frame_cameras(cam, obs, bones, distance)
  fixed = jnp.asarray(START_POSES, init.dtype)

  def one(args):
    o, m0, c = args
    if refit:
      if refit == 1:
        starts = _ranked(limb_alternatives(o, bones, m0, c), o, bones, c, mode)
      else:
        starts = limb_alternatives(o, bones, mirrored_trunk(m0), c)
      if num_starts > 1:
        starts = jnp.concatenate([starts, _ranked_guesses(o, bones, m0, c, mode), fixed])
      starts = starts[:num_starts]
    else:
      guesses = _ranked_guesses(o, bones, m0, c, mode)
      # `guess` is traced (one compiled program with and without `init`).
      first = jnp.where(guess, guesses[0], m0)
      pool = jnp.where(guess, jnp.concatenate([guesses[1:], fixed], axis=0),
                       jnp.concatenate([guesses, fixed[:-1]], axis=0))    # [MAX_STARTS, 19]
      starts = jnp.concatenate([first[None], pool[:num_starts - 1]], axis=0)
    angles, cost, its, conv = _solve(o, m0, starts, m0, None, c, bones, mode=mode,
                                     solver=solver, max_iterations=max_iterations)
    return jnp.where(o.fittable, angles, m0), cost, its, conv

  if solver == 'lm':
    angles, cost, its, conv = jax.vmap(lambda *a: one(a))(obs, init, cams)
  else:
    angles, cost, its, conv = jax.lax.map(one, (obs, init, cams))
  return _finish(angles, cost, its, conv, obs, cams, bones, mode)


# `_fit_batch(refit=...)`: a first fit, then the restart rounds of
# `fit_pose_3d(restart_above_px=...)`.
REFIT_ROUNDS = (0, 1, 2)
MAX_RESTART_ROUNDS = len(REFIT_ROUNDS) - 1
_STATIC = ('mode', 'solver', 'num_starts', 'distance', 'refit')
fit_batch = jax.jit(_fit_batch, static_argnames=_STATIC)


# Per-frame shapes of the PoseFit fields; `iterations` and `status` are int32.
_FIELD_SHAPES = dict(angles=(body.NUM_ANGLES,), joints3d=(body.NUM_KEYPOINTS, 3),
                     projected=(body.NUM_KEYPOINTS, 2), loss=(), iterations=(), status=(),
                     reprojection_rmse=(), normalized=(body.NUM_KEYPOINTS, 2),
                     model2d=(body.NUM_KEYPOINTS, 2))
_INT_FIELDS = ('iterations', 'status')
_FLOAT_FIELDS = tuple(f for f in PoseFit._fields if f not in _INT_FIELDS)


def _fit_batch_packed(*args, **kwargs):
  """`_fit_batch` with its results packed into one float32 [B, F] and one
  int32 [B, 2] array: two device-to-host copies instead of nine (~25 us
  each, a sizeable part of a single frame's latency)."""
  out = _fit_batch(*args, **kwargs)
  b = out.loss.shape[0]
  floats = jnp.concatenate([getattr(out, f).reshape(b, -1) for f in _FLOAT_FIELDS], axis=1)
  return floats, jnp.stack([getattr(out, f) for f in _INT_FIELDS], axis=1)


def _unpack(floats, ints) -> PoseFit:
  fields, start = {}, 0
  for f in _FLOAT_FIELDS:
    size = int(np.prod(_FIELD_SHAPES[f], dtype=np.int64))
    fields[f] = floats[:, start:start + size].reshape((-1,) + _FIELD_SHAPES[f])
    start += size
  for k, f in enumerate(_INT_FIELDS):
    fields[f] = ints[:, k]
  return PoseFit(**fields)


# XLA:CPU hands small reductions to YNNPACK, which costs microseconds per
# call on these [frames, few] shapes (~10 us per frame of the closed-form
# starts, measured): `fit_pose_3d` compiles without that (an option of its
# own compilation, not a global flag), where this jaxlib knows the option.
_CPU_OPTIONS = {'xla_cpu_experimental_ynn_fusion_type': 'LIBRARY_FUSION_TYPE_DOT'}


@functools.lru_cache(maxsize=None)
def _compiler_options():
  """_CPU_OPTIONS on CPU where this jaxlib knows them, else none."""
  if jax.default_backend() == 'cpu':
    try:
      jax.jit(lambda x: jnp.sum(x, -1), compiler_options=_CPU_OPTIONS).lower(
          jnp.zeros((2, 2))).compile()
      return _CPU_OPTIONS
    except Exception:  # noqa: BLE001  (an unknown option: any XLA error type)
      pass
  return {}


# Compiled programs kept at once by the host-side wrappers (`fit_pose_3d`,
# `fit_sequence`, `evaluate_pose`), least recently used dropped first. On
# CPU each fit program holds ~1,500 memory mappings (XLA's JIT maps each of
# its ~500 kernels' code and data apart), and Linux allows 65,530 per
# process by default (vm.max_map_count): kept without bound, a long job that
# meets many batch sizes, modes and restart rounds dies inside LLVM with
# "Cannot allocate memory" after ~40 programs (it happened to
# benchmarks/pose3d_fit.py). A dropped program compiles again (~15 s) when
# it is needed again.
MAX_COMPILED = 24
_PROGRAMS: collections.OrderedDict = collections.OrderedDict()


def _call(name, *args, **static):
  """One of the jitted cores on `args` (static options as keywords), compiled
  ahead of time and kept in an LRU of at most MAX_COMPILED programs.

  Each program is compiled from a fresh wrapper of the function: JAX's own
  caches hold a compiled program only while that wrapper lives, so the
  programs this drops are freed (a plain `jax.jit` keeps every one).
  """
  leaves, treedef = jax.tree.flatten(args)
  key = (name, treedef, tuple((tuple(x.shape), np.dtype(x.dtype)) for x in leaves),
         tuple(sorted(static.items())))
  program = _PROGRAMS.pop(key, None)
  if program is None:
    fn = {'fit': _fit_batch_packed, 'track': _fit_track, 'evaluate': _evaluate}[name]
    jitted = jax.jit(functools.partial(fn), static_argnames=tuple(static),
                     compiler_options=_compiler_options())
    program = jitted.lower(*args, **static).compile()
  _PROGRAMS[key] = program                     # most recently used last
  while len(_PROGRAMS) > max(int(MAX_COMPILED), 1):
    _PROGRAMS.popitem(last=False)
  return program(*args)


DISTANCES = ('observed', 'fixed')


def _check_distance(distance):
  if distance not in DISTANCES:
    raise ValueError(f'unknown distance {distance!r}; expected one of {list(DISTANCES)}')


def _check(keypoints, mode, solver, multi_start):
  keypoints = np.asarray(keypoints)
  if keypoints.ndim < 2 or keypoints.shape[-2:] != (25, 3):
    raise ValueError(f'keypoints must be BODY_25 [..., 25, 3] (x, y, confidence), '
                     f'got shape {tuple(keypoints.shape)}')
  if mode not in MODES:
    raise ValueError(f'unknown mode {mode!r}; expected one of {sorted(MODES)}')
  if solver not in SOLVERS:
    raise ValueError(f'unknown solver {solver!r}; expected one of {list(SOLVERS)}')
  if not 0 <= int(multi_start) <= MAX_STARTS:
    raise ValueError(f'multi_start must be in [0, {MAX_STARTS}], got {multi_start}')
  return keypoints.astype(np.float32, copy=False)


def _init(init, lead):
  """[*lead, 19] float32 start angles on the host (NaN -> neutral, clipped)."""
  m0 = np.asarray(NEUTRAL_ANGLES if init is None else init, np.float32)
  if m0.shape[-1:] != (body.NUM_ANGLES,):
    raise ValueError(f'init must be [..., {body.NUM_ANGLES}] angles, got {m0.shape}')
  m0 = np.where(np.isfinite(m0), m0, NEUTRAL_ANGLES)
  m0 = np.clip(m0, body.JOINT_LIMITS_F32[:, 0], body.JOINT_LIMITS_F32[:, 1])
  return np.broadcast_to(m0, lead + (body.NUM_ANGLES,))


def _bones_tree(bones):
  return body.Bones(*(jnp.asarray(v, jnp.float32) for v in bones))


@functools.lru_cache(maxsize=16)
def _defaults(bones: body.Bones):
  """Device copies of the bones and the default camera (one per bones value)."""
  return _bones_tree(bones), camera_lib.default_camera(bones)


def _prepare(bones, camera):
  bones = body.DEFAULT_BONES if bones is None else bones
  try:
    bones_tree, cam = _defaults(bones)
  except TypeError:          # unhashable (array-valued) bones
    bones_tree, cam = _bones_tree(bones), camera_lib.default_camera(bones)
  return bones_tree, (cam if camera is None else camera)


def fit_pose_3d(keypoints, mode: str = 'upper', init=None, solver: str = 'lm', *,
                camera: camera_lib.Camera | None = None, bones: body.Bones | None = None,
                max_iterations: int | None = None, multi_start: int = 0,
                restart_above_px: float | None = None,
                restart_iterations: int | None = None,
                restart_rounds: int = MAX_RESTART_ROUNDS,
                distance: str = 'observed') -> PoseFit:
  """Fits the body model to every frame independently (thesis ch. 5.5).

  Args:
    keypoints: [..., 25, 3] BODY_25 (x, y, confidence) in pixels; missing
      points (0, 0, 0); NaN / negative confidences count as missing.
    mode: 'upper', 'lower' or 'full' (module docstring).
    init: [19] or [..., 19] start angles, also the values of the angles the
      mode does not fit; default: start from the closed-form guess
      (`initial_guesses`), with NEUTRAL_ANGLES for the unfitted angles.
      Clipped to the limits.
    solver: 'lm' (Levenberg-Marquardt) or 'bfgs'.
    camera: the virtual camera; default `camera.default_camera(bones)`
      (Kinect V2 intrinsics: pass one with your camera's K, ch. 5.3).
    bones: bone lengths; default `body.DEFAULT_BONES`.
    max_iterations: per start; default DEFAULT_MAX_ITERATIONS[solver].
    distance: 'observed' (default) places the virtual camera, per frame, at
      the distance where the model's trunk looks as long as the observed one
      (`camera.at_observed_distance`), so that the model sees the subject's
      perspective; 'fixed' keeps `camera` where it is (ch. 5.3 literally).
    multi_start: number of extra starts, in this order: the other
      closed-form guesses (trunk turned the other way, the other forearm /
      shank depths: the trunk-yaw and sagittal-plane local minima of
      ch. 5.7), then START_POSES; the lowest objective wins. Costs about
      `1 + multi_start` times one start. At most MAX_STARTS. With
      `restart_above_px`, used only on the frames that are fitted again.
    restart_above_px: fit the frames whose fit is worse than this
      reprojection RMSE (pixels; e.g. 1.5x your keypoint noise) again, in
      up to `restart_rounds` rounds, each on the frames still worse than
      this, keeping whichever result has the lower objective. Round 1
      starts from the best of the fit's `limb_alternatives` (its trunk,
      each limb re-solved on both depth branches), round 2 from its
      `mirrored_trunk` with the limbs re-solved; each plus `multi_start`
      more starts (the other alternatives, then as above). Most frames fit
      well at once, so this costs a fraction of multi-starting them all.
      None: no restarts.
    restart_iterations: each restart round's budget per start (default
      `max_iterations`): the frames it refits are the hard ones, and a
      short first pass (e.g. 3 iterations) with longer restarts (e.g. 8)
      spends the iterations where they are needed.
    restart_rounds: 1 (limb alternatives only) or 2 (default: then the
      mirrored trunk).

  Returns:
    PoseFit of NumPy arrays with leading shape [...] (host-side wrapper:
    batches are padded to a few sizes so that each compiles once; the
    jitted core is `fit_batch`).

  Raises:
    ValueError: wrong shapes, unknown mode or solver.
  """
  keypoints = _check(keypoints, mode, solver, multi_start)
  _check_distance(distance)
  bones_tree, cam = _prepare(bones, camera)
  lead = keypoints.shape[:-2]
  n = int(np.prod(lead, dtype=np.int64))
  if n == 0:
    return _empty(lead)
  if restart_above_px is not None and not float(restart_above_px) >= 0.0:   # NaN too
    raise ValueError(f'restart_above_px must be >= 0 pixels, got {restart_above_px}')
  if restart_iterations is not None and restart_above_px is None:
    raise ValueError('restart_iterations needs restart_above_px (the frames to refit)')
  budget = _budget(max_iterations, solver)
  restart_budget = (budget if restart_iterations is None
                    else _budget(restart_iterations, solver, 'restart_iterations'))
  if not (isinstance(restart_rounds, (int, np.integer))
          and 1 <= restart_rounds <= MAX_RESTART_ROUNDS):
    raise ValueError(f'restart_rounds must be an int in [1, {MAX_RESTART_ROUNDS}], '
                     f'got {restart_rounds!r}')
  rounds = int(restart_rounds)
  flat = keypoints.reshape((n, 25, 3))
  m0 = _init(init, lead).reshape((n, body.NUM_ANGLES))
  run = functools.partial(_fit_padded, guess=init is None, cam=cam, bones=bones_tree,
                          mode=mode, solver=solver, distance=distance)
  if restart_above_px is None:
    out = run(flat, m0, num_starts=1 + int(multi_start), budget=budget)
  else:
    out = run(flat, m0, num_starts=1, budget=budget)
    for refit in range(1, rounds + 1):
      redo = np.nonzero((out.status != NOT_FITTABLE)
                        & (out.reprojection_rmse > restart_above_px))[0]
      if not redo.size:
        break
      again = run(flat[redo], out.angles[redo], num_starts=1 + int(multi_start), refit=refit,
                  budget=restart_budget)
      better = again.loss < out.loss[redo]
      for field, a in zip(PoseFit._fields, again):
        getattr(out, field)[redo[better]] = a[better]
  return jax.tree.map(lambda a: a.reshape(lead + a.shape[1:]), out)


def _fit_padded(keypoints, m0, *, num_starts, guess, cam, bones, budget, mode, solver,
                distance, refit=0) -> PoseFit:
  """`fit_batch` on [n] frames padded to a bucket size; NumPy results [n]."""
  n = keypoints.shape[0]
  size = _bucket(n)   # padded batch sizes: fewer recompiles
  # Host-side padding: a single frame costs one dispatch, not dozens.
  floats, ints = jax.device_get(_call(
      'fit', _padded(keypoints, size), _padded(m0, size, NEUTRAL_ANGLES), np.asarray(guess),
      cam, bones, np.int32(budget), mode=mode,
      solver=solver, num_starts=num_starts, distance=distance, refit=refit))
  return _unpack(np.array(floats[:n]), np.array(ints[:n]))


def _padded(x, size, fill=0.0, axis=0):
  """float32 `x` padded with `fill` (broadcast) to `size` along `axis`: the
  padded frames of a batch bucket (empty keypoints: unfittable)."""
  x = np.asarray(x, np.float32)
  shape = list(x.shape)
  shape[axis] = size
  out = np.empty(shape, np.float32)
  out[...] = fill
  out[(slice(None),) * axis + (slice(0, x.shape[axis]),)] = x
  return out


def _budget(max_iterations, solver, name='max_iterations') -> int:
  if max_iterations is None:
    return DEFAULT_MAX_ITERATIONS[solver]
  if int(max_iterations) < 0:
    raise ValueError(f'{name} must be >= 0, got {max_iterations}')
  return int(max_iterations)


def _evaluate(keypoints, angles, cam, bones, *, mode, distance):
  obs = normalize_lib.observe(keypoints)
  cams = _frame_cameras(cam, obs, bones, distance)
  angles = clip_to_limits(angles)
  cost = jax.vmap(lambda m, o, c: 0.5 * jnp.sum(
      _residuals(m, o, c, bones, MODES[mode].keypoints) ** 2))(angles, obs, cams)
  n = angles.shape[0]
  return _finish(angles, cost, jnp.zeros(n, jnp.int32), jnp.ones(n, bool), obs, cams, bones,
                 mode)


def evaluate_pose(keypoints, angles, mode: str = 'upper', *,
                  camera: camera_lib.Camera | None = None, bones: body.Bones | None = None,
                  distance: str = 'observed') -> PoseFit:
  """The PoseFit fields of given angles without fitting (scores a pose).

  Args:
    keypoints: [..., 25, 3] BODY_25 observations.
    angles: [..., 19] poses (clipped to the limits).
    mode, camera, bones, distance: as in `fit_pose_3d`.

  Returns:
    PoseFit; `loss` is the objective at `angles`, `iterations` 0, `status`
    OK or NOT_FITTABLE.
  """
  keypoints = _check(keypoints, mode, 'lm', 0)
  _check_distance(distance)
  bones_tree, cam = _prepare(bones, camera)
  lead = keypoints.shape[:-2]
  n = int(np.prod(lead, dtype=np.int64))
  m = np.broadcast_to(np.asarray(angles, np.float32), lead + (body.NUM_ANGLES,))
  if n == 0:
    return _empty(lead)
  size = _bucket(n)                      # padded with empty frames: fewer programs
  out = jax.device_get(_call('evaluate', _padded(keypoints.reshape((n, 25, 3)), size),
                             _padded(m.reshape((n, body.NUM_ANGLES)), size), cam, bones_tree,
                             mode=mode, distance=distance))
  return jax.tree.map(lambda a: np.asarray(a)[:n].reshape(lead + a.shape[1:]), out)


def _empty(lead) -> PoseFit:
  return PoseFit(**{f: np.zeros(lead + _FIELD_SHAPES[f],
                                np.int32 if f in _INT_FIELDS else np.float32)
                    for f in PoseFit._fields})


def _bucket(n: int) -> int:
  """Batch size n rounded up to 1 (single frames: latency), 8, 12, 16, 24,
  32, 48, ... 1024 (powers of two and 1.5 times them: at most a third of a
  batch is padding), then to a multiple of 1024. Each size compiles once;
  the padded frames are empty (unfittable) and their results dropped."""
  if n <= 1:
    return 1
  if n <= 1024:
    power = max(8, 1 << (n - 1).bit_length())
    return power * 3 // 4 if n <= power * 3 // 4 and power > 8 else power
  return -(-n // 1024) * 1024


# ------------------------------------------------------------- sequences --


def sagittal_flips(angles):
  """[3, 19] alternatives to a pose that project almost the same in a frontal view.

  Used as extra warm starts by `fit_sequence(multi_start=True)`:
    0. the trunk turned the other way (Trunk Z -> -Z);
    1. both forearms mirrored in depth (Shoulder Z -> -Z: for a hanging arm
       this mirrors the bent forearm through the image plane);
    2. both shanks mirrored in depth (Knee -> 2 * Hip Y - Knee: the shank's
       angle to the vertical changes sign).
  Results are clipped to the limits.
  """
  a = jnp.asarray(angles)
  flip_trunk = a.at[..., body.TRUNK_Z].multiply(-1.0)
  flip_arms = a.at[..., body.LSHOULDER_Z].multiply(-1.0).at[..., body.RSHOULDER_Z].multiply(-1.0)
  flip_legs = (a.at[..., body.LKNEE_Y].set(2 * a[..., body.LHIP_Y] - a[..., body.LKNEE_Y])
               .at[..., body.RKNEE_Y].set(2 * a[..., body.RHIP_Y] - a[..., body.RKNEE_Y]))
  return clip_to_limits(jnp.stack([flip_trunk, flip_arms, flip_legs], axis=-2))


def _fit_track(keypoints, init, guess_first, smoothness, cam, bones, max_iterations, *, mode,
               solver, multi_start, distance):
  """keypoints [T, 25, 3], init [19] -> PoseFit [T] (warm-started scan)."""
  obs = normalize_lib.observe(keypoints)
  cams = _frame_cameras(cam, obs, bones, distance)
  neutral = jnp.asarray(NEUTRAL_ANGLES, keypoints.dtype)

  def step(carry, frame):
    o, c = frame
    prev, have_prev = carry
    guess = _ranked_guesses(o, bones, prev, c, mode)[0]
    # Until a frame has been fitted, start where `fit_pose_3d` would.
    first = jnp.where(have_prev | ~guess_first, prev, guess)
    starts = first[None]
    if multi_start:
      # The previous pose's sagittal flips, and the closed-form guess and
      # the neutral pose (which recover after a wrong branch or a gap).
      starts = jnp.concatenate([starts, sagittal_flips(prev), guess[None], neutral[None]],
                               axis=0)
    smooth = jnp.where(have_prev, smoothness, 0.0)
    angles, cost, its, conv = _solve(o, prev, starts, prev, smooth, c, bones, mode=mode,
                                     solver=solver, max_iterations=max_iterations,
                                     keep_first=SEQUENCE_KEEP_WARM_START,
                                     first_damping=jnp.where(have_prev, LM_WARM_DAMPING,
                                                             LM_INITIAL_DAMPING))
    fitted = o.fittable
    new = jnp.where(fitted, clip_to_limits(angles), prev)
    return (new, have_prev | fitted), (new, cost, its, conv)

  _, (angles, cost, its, conv) = jax.lax.scan(step, (init, jnp.asarray(False)), (obs, cams))
  return _finish(angles, cost, its, conv, obs, cams, bones, mode)


def fit_sequence(keypoints, mode: str = 'upper', init=None, solver: str = 'lm', *,
                 smoothness: float = 0.0, multi_start: bool = True,
                 camera: camera_lib.Camera | None = None, bones: body.Bones | None = None,
                 max_iterations: int | None = None, distance: str = 'observed') -> PoseFit:
  """Fits a clip frame by frame, each frame warm-started from the last fit.

  Args:
    keypoints: [T, 25, 3] (or [..., T, 25, 3]) BODY_25 keypoints of a clip.
    mode, solver, camera, bones, max_iterations, distance: as in `fit_pose_3d`.
    init: [19] start of the first frame and the values of the angles the
      mode does not fit (default: the closed-form guess, NEUTRAL_ANGLES).
    smoothness: weight s of the temporal term sum_k (s / f)^2 (m_t,k -
      m_{t-1},k)^2 added to the objective: one radian of change costs as
      much as an s-pixel joint error in the virtual camera. 0 = off.
    multi_start: besides the previous frame's angles, also start from its
      `sagittal_flips`, the frame's closed-form guess and the neutral pose,
      keeping the lowest objective (6 starts per frame).

  Returns:
    PoseFit of NumPy arrays with leading shape [..., T]. Unfittable frames
    keep the last fitted pose as their (status NOT_FITTABLE) angles and carry
    it on.
  """
  keypoints = _check(keypoints, mode, solver, 0)
  _check_distance(distance)
  if keypoints.ndim < 3 or keypoints.shape[-3] == 0:
    raise ValueError(f'keypoints must be a non-empty clip [T, 25, 3], got '
                     f'{tuple(keypoints.shape)}')
  if not np.isfinite(smoothness) or smoothness < 0:
    raise ValueError(f'smoothness must be >= 0, got {smoothness}')
  bones_tree, cam = _prepare(bones, camera)
  lead, t = keypoints.shape[:-3], keypoints.shape[-3]
  if any(d == 0 for d in lead):
    raise ValueError(f'keypoints has an empty leading axis: {tuple(keypoints.shape)}')
  m0 = _init(init, ())
  if init is not None and np.shape(init) != (body.NUM_ANGLES,):
    raise ValueError(f'init must be [{body.NUM_ANGLES}] angles, got {np.shape(init)}')
  n = int(np.prod(lead, dtype=np.int64))
  size = _bucket(t)   # padded with empty (unfittable) frames at the end: fewer recompiles
  flat = _padded(keypoints.reshape((n, t, 25, 3)), size, axis=1)
  dynamic = (m0, np.asarray(init is None), np.float32(smoothness), cam, bones_tree,
             np.int32(_budget(max_iterations, solver)))
  outs = jax.device_get([_call('track', flat[i], *dynamic, mode=mode, solver=solver,
                               multi_start=bool(multi_start), distance=distance)
                         for i in range(n)])
  out = jax.tree.map(lambda *xs: np.stack(xs)[:, :t], *outs)
  return jax.tree.map(lambda a: a.reshape(lead + a.shape[1:]), out)
