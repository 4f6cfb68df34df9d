"""The subject's bone lengths from a clip: one body shape shared by every frame.

Fixed Winter proportions (`body.HEIGHT_FRACTIONS`) do not fit real people:
the fit then bends the joints to make up for a long forearm or narrow
shoulders, and the 3D pose is wrong where the 2D fit looks good.
`fit.fit_sequence(..., estimate_bones=True)` estimates the subject's
`body.Bones` jointly over a clip with `estimate` (SMPLify, Bogo et al. 2016,
estimates body shape for the same reason):

    >>> from gesture_jax.kinematics import bones as bones_lib
    >>> factors, angles, cost = bones_lib.estimate(obs, cam, angles, reference, mode='full')
    >>> subject = bones_lib.scaled(reference, factors)     # body.Bones

Parameters. One factor per `body.Bones` field (`factors [9]`, in
`Bones._fields` order) multiplies the reference length (the bones the fit
was given, by default `body.DEFAULT_BONES`); each factor stays within
[1 - BOUND, 1 + BOUND] (an anthropometric range: adult segment proportions
vary by about +-10 % (1 sd up to ~5 %), Winter ch. 4; the bound leaves room
for keypoint-definition offsets, e.g. where a detector puts the hips).

Scale. The monocular fit cannot see absolute size: the ch. 5.4
normalization scales the observation onto the model's trunk, and the
'observed' virtual camera stands at the distance where the model's trunk
looks as long as the subject's, so a body scaled by s (camera distance s
times too) projects exactly as before. The trunk (hip centre to neck,
REFERENCE_SEGMENT) therefore keeps its reference length, and the other
eight segments are estimated *relative to it*: a subject whose trunk is
10 % longer than Winter's appears as one whose limbs are 10 % shorter. For
metric lengths, scale the result by (known height or trunk) / reference.

Method (variable projection, Golub & Pereyra 1973). The objective is the
sum of the frames' fit objectives (`objective.residuals`, eq. 5.2) plus a
weak prior (PRIOR_PX / f)^2 (factor - 1)^2 per segment. Each round takes a
Levenberg-Marquardt step on the factors with every frame's angles
eliminated to first order (the Schur complement of the per-frame angle
blocks: the step accounts for the angles moving with the bones, which plain
alternation does not), clips it to the bounds, refits every frame's angles
from its last pose with the new bones (warm-started LM, REFIT_ITERATIONS),
and keeps the step only where the total objective went down (the damping
adapts as in LM). Pure and jittable: `fit` runs it inside its programs.

What a clip cannot show (benchmarks/pose3d_fit.py --sections bones, 4 clips
of 120 frames, 2 px noise; PA-MPJPE estimated / true 1.21x in 'full', 1.53x
in 'upper', against the issue's 1.10x). A REACH_SEGMENTS length is seen
only as a lower bound, tight only in frames that bring the segment near the
image plane (tests/kinematics/test_bones.py::
test_the_image_bounds_the_arms_from_below_only: arms 20 % too long fit
noiseless frames to 0.005 px like the true arms, with 64 mm of 3D error
against 0.3). In one of the four clips no frame shows the upper arm at more
than 0.88 of its length (largest in-plane fraction: the motion keeps it
turned >= 28 deg into depth); there the estimate is 0.85-0.86 of the truth
(the shortest that reaches every frame; per clip 1.85x 'full', 2.14x
'upper'), and every length from there up fits the keypoints. The other
three clips, each showing both segments at >= 0.98: 1.18, 0.93, 0.96x
('full'). Tried and measured worse: a weaker pull to the shortest length
(SHRINK_PX 5: 1.34x 'full', 1.50x 'upper'; 3: 1.45x, 1.55x: the arms then
drift long in the other clips); more rounds (16: the same estimate). In
'upper', whose arms fit exactly with any length, the trunk's turn against
the shoulders' and hips' widths is the other open direction: two clips
estimate both widths 3-5 % narrow (1.54x, 1.52x there; 1.18x, 0.96x in
'full', whose legs fix the pelvis' turn).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax.kinematics import body
from gesture_jax.kinematics import modes
from gesture_jax.kinematics import objective
from gesture_jax.kinematics import starts

__all__ = [
    'BOUND',
    'REFERENCE_SEGMENT',
    'PRIOR_PX',
    'ROUNDS',
    'REFIT_ITERATIONS',
    'LOWER_FACTOR',
    'UPPER_FACTOR',
    'scaled',
    'factors_of',
    'clip_factors',
    'reduced_step',
    'estimate',
]

# Each segment within +-25 % of its reference length (module docstring).
BOUND = 0.25
# The segment that fixes the (unobservable) global scale.
REFERENCE_SEGMENT = 'trunk'
# Segments kept at their reference length: the trunk (scale), and the
# nose's depth in front of the neck: only the neck-nose distance is seen,
# its split into height and depth trades against the nod (Neck Y).
FIXED_SEGMENTS = (REFERENCE_SEGMENT, 'head_depth')
# Segments the data bound from below only: the fit has as many angles as
# image coordinates there (shoulder XYZ + elbow for the elbow and wrist,
# neck XY for the nose), so every length that reaches the keypoints fits
# them exactly (measured: the clip's objective falls by 10 % from the true
# arm length to +30 %). Their prior pulls towards the shortest length
# (1 - BOUND): the estimate is the shortest one that reaches every frame.
REACH_SEGMENTS = ('upper_arm', 'forearm')
# The nose is bound from below too, but the head may lean back (Neck Y down
# to -10 deg) to reach a higher nose, which softens that bound (measured:
# pulled to the shortest head, the estimate fell 12-15 % below the truth):
# its prior holds the reference unless the nose is out of reach.
HELD_SEGMENTS = ('head_height',)
# Prior weight: a segment 10 % off its reference costs as much as a
# 0.1 * PRIOR_PX = 2 pixel error on one keypoint of one frame (virtual
# camera pixels), against tens of keypoints per frame over a clip: weak,
# it only decides segments the clip does not show (the legs in 'upper').
PRIOR_PX = 20.0
# Rounds of (bone step, angle refit), and the refit's LM budget per frame
# (measured on the 96-frame test clips: the bones settle in 4-6 rounds).
ROUNDS = 8
REFIT_ITERATIONS = 5

# float32 bounds of the factors, rounded inwards: a factor clipped to them
# is within [1 - BOUND, 1 + BOUND] exactly.
LOWER_FACTOR = float(np.nextafter(np.float32(1.0 - BOUND), np.float32(2.0)))
UPPER_FACTOR = float(np.nextafter(np.float32(1.0 + BOUND), np.float32(0.0)))

# Initial LM damping of the bone step (times max diag of the reduced
# normal matrix), and its adaptation on success / failure.
_DAMPING = 1e-3
_DOWN, _UP = 1.0 / 3.0, 4.0
# Relative Tikhonov term on each frame's angle block (angles the frame
# does not determine, e.g. a forearm pointing at the camera).
_ANGLE_RIDGE = 1e-4


def _free_mask(dtype):
  return jnp.asarray([n not in FIXED_SEGMENTS for n in body.Bones._fields], dtype)


# Per fittable frame, the pull of a REACH_SEGMENTS factor towards 1 - BOUND
# and of a HELD_SEGMENTS factor towards 1 (virtual camera pixels per unit
# factor): it grows with the clip as the data's evidence does, so the
# estimate does not drift with the clip length.
SHRINK_PX = 10.0

_REACH = np.array([n in REACH_SEGMENTS for n in body.Bones._fields])
_PER_FRAME = np.array([n in REACH_SEGMENTS + HELD_SEGMENTS for n in body.Bones._fields])


def scaled(reference: body.Bones, factors) -> body.Bones:
  """`body.Bones` with each field of `reference` times its factor (factors [9])."""
  return body.Bones(*(jnp.asarray(v, factors.dtype) * factors[i] for i, v in enumerate(reference)))


def factors_of(bones: body.Bones, reference: body.Bones) -> np.ndarray:
  """[9] float64 factors bones / reference, `Bones._fields` order (host side)."""
  return np.array([float(np.asarray(b)) / float(np.asarray(r)) for b, r in zip(bones, reference)])


def clip_factors(factors):
  """factors [9] within [LOWER_FACTOR, UPPER_FACTOR], the reference segment at 1."""
  clipped = jnp.clip(factors, LOWER_FACTOR, UPPER_FACTOR)
  return jnp.where(_free_mask(bool), clipped, jnp.ones_like(factors))


def _prior(factors, focal, frames):
  """Prior residuals [9] and their (diagonal) derivative [9] w.r.t. the factors."""
  reach = jnp.asarray(_REACH)
  weight = jnp.where(jnp.asarray(_PER_FRAME), SHRINK_PX * jnp.sqrt(frames), PRIOR_PX) / focal
  weight = weight * _free_mask(factors.dtype)
  centre = jnp.where(reach, 1.0 - BOUND, 1.0)
  return weight * (factors - centre), weight


def reduced_step(angles, obs, cam, reference, factors, damping, *, mode, distance):
  """One Levenberg-Marquardt step on the factors, the angles eliminated.

  With r_t the residuals of frame t, J_t = d r_t / d angles (the mode's
  angles; those at a limit held fixed) and G_t = d r_t / d factors:
  S = sum_t G_t^T (I - J_t (J_t^T J_t)^-1 J_t^T) G_t + prior, and the same
  projection on the gradient; the step solves (S + damping max diag S) d = -g.

  Args:
    angles: [T, 19] the frames' current poses.
    obs: `normalize.Observation` [T].
    cam: the virtual camera; distance: 'observed' or 'fixed' (static), as in
      `fit.fit_pose_3d` (the frames' cameras follow the bones:
      `objective.frame_cameras`).
    reference: `body.Bones` the factors multiply; factors: [9].
    damping: [] the LM damping factor.
    mode: a key of `modes.MODES` (static).

  Returns:
    (step [9], 0 for the reference segment; cost [] of the current state:
    the frames' objectives plus the prior).
  """
  spec = modes.MODES[mode]
  free = spec.angles
  bones = scaled(reference, factors)
  lo, hi = modes.LOWER_LIMITS[jnp.asarray(free)], modes.UPPER_LIMITS[jnp.asarray(free)]
  mask = _free_mask(factors.dtype)

  def residuals(f, m, o):
    b = scaled(reference, f)
    return objective.residuals(m, o, objective.frame_cameras(cam, o, b, distance), b,
                               spec.keypoints)

  def frame(m, o):
    c = objective.frame_cameras(cam, o, bones, distance)
    r, ja = objective.residuals_and_jacobian(m, o, c, bones, spec.keypoints, free)
    jb = jax.jacfwd(residuals)(factors, m, o) * mask
    a = m[jnp.asarray(free)]
    at_limit = (a <= lo + 1e-4) | (a >= hi - 1e-4)
    ja = ja * (~at_limit).astype(ja.dtype)
    jta = ja.T @ ja
    ridge = _ANGLE_RIDGE * jnp.max(jnp.diag(jta)) + 1e-12
    a_inv = jnp.linalg.solve(jta + ridge * jnp.eye(len(free), dtype=ja.dtype),
                             jnp.concatenate([ja.T @ jb, (ja.T @ r)[:, None]], axis=1))
    cross = ja.T @ jb  # [P, 9]
    s = jb.T @ jb - cross.T @ a_inv[:, :-1]
    g = jb.T @ r - cross.T @ a_inv[:, -1]
    return s, g, 0.5 * jnp.sum(r * r)

  s, g, cost = jax.vmap(frame)(angles, obs)
  prior, weight = _prior(factors, cam.focal, jnp.sum(obs.fittable))
  s = jnp.sum(s, 0) + jnp.diag(weight * weight)
  g = jnp.sum(g, 0) + weight * prior
  s = 0.5 * (s + s.T)
  scale = jnp.max(jnp.diag(s))
  lhs = s + damping * scale * jnp.eye(s.shape[0], dtype=s.dtype)
  # The reference segment does not move.
  lhs = jnp.where(mask[:, None] * mask[None, :] > 0, lhs, jnp.eye(s.shape[0], dtype=s.dtype))
  step = -jnp.linalg.solve(lhs, g * mask) * mask
  return step, jnp.sum(cost) + 0.5 * jnp.sum(prior * prior)


def _refit(angles, obs, cam, bones, mode, distance, iterations):
  """Every frame refitted with `bones`, from its pose and from that pose's
  limbs re-solved in closed form for the new bones on both depth branches
  (`starts.limb_alternatives`: a limb that changed length may need the
  other branch): (angles [T, 19], cost [T]), the lowest objective per frame."""

  def one(m, o):
    c = objective.frame_cameras(cam, o, bones, distance)
    tries = jnp.concatenate([m[None], starts.limb_alternatives(o, bones, m, c)], axis=0)
    a, cost, _, _ = objective.solve(o, m, tries, m, None, c, bones, mode=mode, solver='lm',
                                    max_iterations=iterations,
                                    first_damping=objective.LM_WARM_DAMPING)
    return jnp.where(o.fittable, modes.clip_to_limits(a), m), jnp.where(o.fittable, cost, 0.0)

  return jax.vmap(one)(angles, obs)


def estimate(obs, cam, angles, reference: body.Bones, *, mode, distance: str = 'observed',
             rounds: int = ROUNDS, refit_iterations: int = REFIT_ITERATIONS):
  """The subject's bone factors over a clip (module docstring: the method).

  Args:
    obs: `normalize.Observation` [T] of the clip's frames (unfittable and
      padded frames carry weight 0 and change nothing).
    cam: the virtual camera (`fit.bones_and_camera`).
    angles: [T, 19] a first fit of the clip with `reference` (e.g. the
      warm-started `fit_sequence`).
    reference: `body.Bones` (arrays or floats) the factors multiply.
    mode: a key of `modes.MODES` (static): its keypoints and angles.
    distance: as in `fit.fit_pose_3d` (static).
    rounds, refit_iterations: (static) ROUNDS, REFIT_ITERATIONS.

  Returns:
    (factors [9] within [1 - BOUND, 1 + BOUND], the trunk's 1; angles
    [T, 19] refitted with `scaled(reference, factors)`; cost [] the final
    objective: frames plus prior).
  """
  dtype = angles.dtype
  focal = cam.focal
  ones = jnp.ones(len(body.Bones._fields), dtype)
  angles, costs = _refit(angles, obs, cam, scaled(reference, ones), mode, distance,
                         refit_iterations)
  frames = jnp.sum(obs.fittable)
  prior, _ = _prior(ones, focal, frames)
  state = (ones, angles, jnp.sum(costs) + 0.5 * jnp.sum(prior * prior),
           jnp.asarray(_DAMPING, dtype))

  def round_(state, _):
    factors, angles, cost, damping = state
    step, _ = reduced_step(angles, obs, cam, reference, factors, damping, mode=mode,
                           distance=distance)
    trial = clip_factors(factors + step)
    new_angles, new_costs = _refit(angles, obs, cam, scaled(reference, trial), mode, distance,
                                   refit_iterations)
    prior, _ = _prior(trial, focal, frames)
    new_cost = jnp.sum(new_costs) + 0.5 * jnp.sum(prior * prior)
    better = jnp.isfinite(new_cost) & (new_cost < cost)
    kept = jax.tree.map(lambda new, old: jnp.where(better, new, old), (trial, new_angles, new_cost),
                        (factors, angles, cost))
    return kept + (jnp.where(better, damping * _DOWN, damping * _UP),), None

  (factors, angles, cost, _), _ = jax.lax.scan(round_, state, None, length=rounds)
  return factors, angles, cost
