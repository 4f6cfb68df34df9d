"""Monocular 3D pose: fit the 19 joint angles to 2D keypoints (thesis ch. 5.5).

    >>> from gesture_jax.kinematics import fit
    >>> r = fit.fit_pose_3d(body25, mode='upper')          # [..., 25, 3]
    >>> r.angles, r.joints3d, r.status                     # [..., 19], [..., 14, 3], [...]
    >>> seq = fit.fit_sequence(clip_body25, mode='full', smoothness=20.0)  # [T, 25, 3]

The fit minimizes the reprojection objective of `objective` (eq. 5.2,
confidence-weighted) over the angles of a mode (`modes`: 'upper', 'lower',
'full'); the angles a mode does not fit keep their `init` value (default:
the neutral pose `NEUTRAL_ANGLES`).

Starts (`starts`). Without `init`, each frame starts from a closed-form
guess (`initial_guesses`: limb directions from the 2D skeleton, inverse
FK). `multi_start` adds the guess's alternatives (the trunk turned the
other way, the other limb depths) and fixed START_POSES; the lowest
objective wins. `restart_above_px` fits the frames that came out badly
again, from their fitted trunk with every limb re-solved on both depth
branches (`limb_alternatives`), and those still bad from the trunk mirrored
in depth (`mirrored_trunk`), its limbs re-solved too.

Defaults. A short first budget with longer restarts is both the fastest
and the most reliable setting measured (benchmarks/pose3d_fit.py, 1000
frames, 2 px noise, full body: 0.075 against 0.34 ms/frame batched, 96.3 %
against 91.4 % of the frames within 1.5x the noise), so it is what
`fit_pose_3d` does unless told otherwise: `restart_above_px=
DEFAULT_RESTART_ABOVE_PX` (3 px: 1.5x the ~2 px noise of OpenPose at
1080p), LM budgets DEFAULT_FIRST_ITERATIONS (3) then
DEFAULT_RESTART_ITERATIONS (8) per restart. `restart_above_px=None` is the
single pass of DEFAULT_MAX_ITERATIONS (the behaviour before the adaptive
default; also what a noiseless input that must fit to a fraction of a pixel
wants).

Bones. `fit_sequence(..., estimate_bones=True)` estimates the subject's
`body.Bones` over the clip (`bones`: shared by every frame, each segment
within +-25 % of the given bones, the trunk fixed as the scale reference)
and fits the clip with them; every result carries the bones it used
(`PoseFit.bones`), which `fit_pose_3d(..., bones=result.bones)` takes back.

Joint limits hold exactly in every result (`objective`: LM in the Table 5.1
box, BFGS through a sine transform); the result is clipped to Table 5.1 at
the end against rounding.

Status per frame (int32): OK (0): the fit meets the tolerance: its
reprojection RMSE (`reprojection_rmse`, input pixels) is at most
DEFAULT_TOLERANCE_TRUNK (4 %) of the person's trunk in the image
(`trunk_px`), or what `tolerance_trunk` / `tolerance_px` set, whether or
not the solver used up its budget. Relative, as the keypoints' noise and
the model's misfit on a real body both grow with the person's size in the
image (ours, calibrated in docs/pose3d_tolerance.md: synthetic 2 px noise
is ~1 % of its 180 px trunk; on four real signers' clips the median is
0.2-3.1 %); NOT_FITTABLE (1): no neck, or no hip centre in 'lower' / 'full' ('upper'
takes its reference from the neck, shoulders and nose when the hips are
missing or weak; see `normalize`): the angles
are the start (`init`, or the last fitted pose in `fit_sequence`),
`projected` is zeros; NOT_CONVERGED (2): the fit does not meet the
tolerance (a local minimum, a budget too short, or keypoints no pose within
the limits explains); the angles are the best found. (The solver's own
criterion, the objective stopped improving within the budget, said
NOT_CONVERGED for 90 % of the frames of the short first pass that fit
within the noise; `finish(..., tolerance=None)` still applies it.)
No output is ever NaN.

The host-side wrappers (`fit_pose_3d`, `evaluate_pose`, `fit_sequence`) pad
each batch to a bucket size (`gesture_jax.batching`) and run it through
`PROGRAMS`, a bounded cache of compiled programs; `fit_batch` is the pure
jitted core, for use inside other JAX code.

Why one module: `fit_pose_3d`, `evaluate_pose` and `fit_sequence` share the
argument checks, the packed result layout and the program cache; apart,
those private pieces would have to become public API.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import batching
from gesture_jax.kinematics import body
from gesture_jax.kinematics import bones as bones_lib
from gesture_jax.kinematics import camera as camera_lib
from gesture_jax.kinematics import fk
from gesture_jax.kinematics import normalize as normalize_lib
from gesture_jax.kinematics import objective
from gesture_jax.kinematics import starts
from gesture_jax.kinematics.modes import (MODES, NEUTRAL_ANGLES, Mode, clip_to_limits,
                                          from_unbounded, to_unbounded)
from gesture_jax.kinematics.objective import LM_FTOL, LM_INITIAL_DAMPING, LM_WARM_DAMPING
from gesture_jax.kinematics.starts import (MAX_STARTS, NUM_ALTERNATIVES, START_POSES,
                                           initial_guesses, limb_alternatives, mirrored_trunk,
                                           sagittal_flips)

__all__ = [
    # Defined here.
    'OK',
    'NOT_FITTABLE',
    'NOT_CONVERGED',
    'STATUS_NAMES',
    'SOLVERS',
    'DEFAULT_MAX_ITERATIONS',
    'DEFAULT_RESTART_ABOVE_PX',
    'DEFAULT_FIRST_ITERATIONS',
    'DEFAULT_RESTART_ITERATIONS',
    'DEFAULT_TOLERANCE_TRUNK',
    'DISTANCES',
    'REFIT_ROUNDS',
    'MAX_RESTART_ROUNDS',
    'SEQUENCE_KEEP_WARM_START',
    'PROGRAMS',
    'PoseFit',
    'fit_pose_3d',
    'fit_sequence',
    'evaluate_pose',
    'fit_batch',
    'finish',
    'bones_and_camera',
    'compiler_options',
    # The building blocks' public names, importable from here too.
    'MODES',
    'NEUTRAL_ANGLES',
    'Mode',
    'clip_to_limits',
    'from_unbounded',
    'to_unbounded',
    'LM_FTOL',
    'LM_INITIAL_DAMPING',
    'LM_WARM_DAMPING',
    'MAX_STARTS',
    'NUM_ALTERNATIVES',
    'START_POSES',
    'initial_guesses',
    'limb_alternatives',
    'mirrored_trunk',
    'sagittal_flips',
]

OK, NOT_FITTABLE, NOT_CONVERGED = 0, 1, 2
STATUS_NAMES = ('OK', 'NOT_FITTABLE', 'NOT_CONVERGED')

SOLVERS = ('lm', 'bfgs')
DEFAULT_MAX_ITERATIONS = {'lm': 20, 'bfgs': 200}
DISTANCES = ('observed', 'fixed')
# The default adaptive setting of `fit_pose_3d` (module docstring: Defaults).
DEFAULT_RESTART_ABOVE_PX = 3.0
DEFAULT_FIRST_ITERATIONS = {'lm': 3, 'bfgs': 200}
DEFAULT_RESTART_ITERATIONS = {'lm': 8, 'bfgs': 200}
# A fit is OK when its reprojection RMSE is at most this fraction of the
# person's trunk in the image (`PoseFit.trunk_px`; module docstring: Status).
DEFAULT_TOLERANCE_TRUNK = 0.04

# In `fit_sequence`, an alternative start replaces the warm start's result
# only when its objective is below this fraction of it: noise alone makes
# depth-flipped branches win by a little, and taking them flips the 3D pose
# back and forth between frames.
SEQUENCE_KEEP_WARM_START = 0.5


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
    trunk_px: [...] the person's trunk (neck to hip centre) in input pixels,
      the scale of the relative tolerance: measured, or with the upper-body
      reference the trunk its scale implies (`normalize.reference_size_m`);
      0 for NOT_FITTABLE frames.
    bones: `body.Bones` of [...] float32 arrays: each frame's bone lengths
      (metres; the same for every frame of a call or clip: the given bones,
      or those `fit_sequence(estimate_bones=True)` estimated). Pass it back
      as `fit_pose_3d(..., bones=result.bones)`.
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
  trunk_px: np.ndarray
  bones: body.Bones


def finish(angles, cost, iterations, converged, obs, cam, bones, mode, tolerance=None):
  """PoseFit of a batch of solved frames [B] (vectorized, jittable).

  Args:
    angles: [B, 19] solved angles (clipped to the limits here).
    cost: [B] objective values; iterations: [B] int; converged: [B] bool.
    obs: `normalize.Observation` of the frames [B].
    cam: their virtual cameras [B]; bones: `body.Bones` of scalars.
    mode: a key of `MODES` (static).
    tolerance: [2] the status rule (module docstring): OK where the
      reprojection RMSE is at most both tolerance[0] pixels and tolerance[1]
      x the trunk (`trunk_px`; inf: no such bound); None: where `converged`.
  """
  angles = clip_to_limits(angles)
  joints = fk.forward_kinematics(angles, bones)
  p = camera_lib.project(joints, cam.K, cam.R, cam.t)
  anchor, scale = normalize_lib.model_frame(p, obs)
  normalized = normalize_lib.normalize(obs, anchor, scale)
  projected = normalize_lib.denormalize(p, obs, anchor, scale)
  kp = jnp.asarray(MODES[mode].keypoints)
  seen = (obs.weight[..., kp] > 0).astype(p.dtype)
  err = jnp.sum((projected[..., kp, :] - obs.xy[..., kp, :])**2, axis=-1)
  count = jnp.sum(seen, axis=-1)
  rmse = jnp.sqrt(jnp.sum(err * seen, axis=-1) / jnp.maximum(2.0 * count, 1.0))
  fittable = obs.fittable
  trunk_px = jnp.where(fittable,
                       obs.scale * bones.trunk / normalize_lib.reference_size_m(obs, bones), 0.0)
  if tolerance is None:
    good = converged
  else:
    tolerance = jnp.asarray(tolerance, rmse.dtype)
    good = (rmse <= tolerance[0]) & (rmse <= tolerance[1] * trunk_px)
  status = jnp.where(~fittable, NOT_FITTABLE, jnp.where(good, OK, NOT_CONVERGED)).astype(jnp.int32)
  return PoseFit(
      angles=angles, joints3d=joints, projected=projected, loss=jnp.where(fittable, cost, 0.0),
      iterations=jnp.where(fittable, iterations, 0).astype(jnp.int32), status=status,
      reprojection_rmse=jnp.where(fittable, rmse, 0.0), normalized=normalized, model2d=p,
      trunk_px=trunk_px, bones=body.Bones(
          *(jnp.broadcast_to(jnp.asarray(v, angles.dtype), cost.shape) for v in bones)))


# ---------------------------------------------------------- jitted cores --


def _fit_batch(keypoints, init, guess, cam, bones, max_iterations, tolerance, *, mode, solver,
               num_starts, distance, refit=0):
  """The jitted core of `fit_pose_3d`: pure, for use inside other JAX code.

  Args:
    keypoints: [B, 25, 3] BODY_25 keypoints.
    init: [B, 19] start angles (within the limits) and values of the angles
      the mode does not fit; with `refit`, each frame's earlier fit.
    guess: [] bool: start from the closed-form guess instead of `init`.
    cam: the virtual camera (`camera.Camera`).
    bones: `body.Bones` of arrays.
    max_iterations: [] int, per start (traced: no recompile per budget).
    tolerance: [2] float, the status rule (`finish`; traced).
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
  obs = normalize_lib.observe(keypoints, hips_optional=MODES[mode].hips_optional)
  cams = objective.frame_cameras(cam, obs, bones, distance)
  fixed = jnp.asarray(START_POSES, init.dtype)

  def one(args):
    o, m0, c = args
    if refit:
      if refit == 1:
        tries = starts.ranked(limb_alternatives(o, bones, m0, c), o, bones, c, mode)
      else:
        tries = limb_alternatives(o, bones, mirrored_trunk(m0), c)
      if num_starts > 1:
        tries = jnp.concatenate([tries, starts.ranked_guesses(o, bones, m0, c, mode), fixed])
      tries = tries[:num_starts]
    else:
      guesses = starts.ranked_guesses(o, bones, m0, c, mode)
      # `guess` is traced (one compiled program with and without `init`).
      first = jnp.where(guess, guesses[0], m0)
      pool = jnp.where(guess, jnp.concatenate([guesses[1:], fixed], axis=0),
                       jnp.concatenate([guesses, fixed[:-1]], axis=0))  # [MAX_STARTS, 19]
      tries = jnp.concatenate([first[None], pool[:num_starts - 1]], axis=0)
    angles, cost, its, conv = objective.solve(o, m0, tries, m0, None, c, bones, mode=mode,
                                              solver=solver, max_iterations=max_iterations)
    return jnp.where(o.fittable, angles, m0), cost, its, conv

  if solver == 'lm':
    angles, cost, its, conv = jax.vmap(lambda *a: one(a))(obs, init, cams)
  else:
    angles, cost, its, conv = jax.lax.map(one, (obs, init, cams))
  return finish(angles, cost, its, conv, obs, cams, bones, mode, tolerance)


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
                     model2d=(body.NUM_KEYPOINTS, 2), trunk_px=())
_INT_FIELDS = ('iterations', 'status')
# `bones` is not packed: the host knows the bones it passed.
_FLOAT_FIELDS = tuple(f for f in _FIELD_SHAPES if f not in _INT_FIELDS)


def _fit_batch_packed(*args, **kwargs):
  """`_fit_batch` with its results packed into one float32 [B, F] and one
  int32 [B, 2] array: two device-to-host copies instead of nine (~25 us
  each, a sizeable part of a single frame's latency)."""
  out = _fit_batch(*args, **kwargs)
  b = out.loss.shape[0]
  floats = jnp.concatenate([getattr(out, f).reshape(b, -1) for f in _FLOAT_FIELDS], axis=1)
  return floats, jnp.stack([getattr(out, f) for f in _INT_FIELDS], axis=1)


def _per_frame_bones(bones: body.Bones, lead) -> body.Bones:
  """Host bones (floats) as the `PoseFit.bones` of frames [*lead]."""
  return body.Bones(*(np.full(lead, v, np.float32) for v in bones))


def _unpack(floats, ints, bones: body.Bones) -> PoseFit:
  fields, start = {}, 0
  for f in _FLOAT_FIELDS:
    size = int(np.prod(_FIELD_SHAPES[f], dtype=np.int64))
    fields[f] = floats[:, start:start + size].reshape((-1,) + _FIELD_SHAPES[f])
    start += size
  for k, f in enumerate(_INT_FIELDS):
    fields[f] = ints[:, k]
  return PoseFit(**fields, bones=_per_frame_bones(bones, ints.shape[:1]))


# XLA:CPU hands small reductions to YNNPACK, which costs microseconds per
# call on these [frames, few] shapes (~10 us per frame of the closed-form
# starts, measured): `fit_pose_3d` compiles without that (an option of its
# own compilation, not a global flag), where this jaxlib knows the option.
_CPU_OPTIONS = {'xla_cpu_experimental_ynn_fusion_type': 'LIBRARY_FUSION_TYPE_DOT'}


@functools.lru_cache(maxsize=None)
def compiler_options() -> dict:
  """The options the host-side wrappers compile with: _CPU_OPTIONS on CPU where
  this jaxlib knows them, else none."""
  if jax.default_backend() == 'cpu':
    try:
      jax.jit(lambda x: jnp.sum(x, -1), compiler_options=_CPU_OPTIONS).lower(jnp.zeros(
          (2, 2))).compile()
      return _CPU_OPTIONS
    except Exception:  # noqa: BLE001  (an unknown option: any XLA error type)
      pass
  return {}


# Compiled programs kept at once by the host-side wrappers (`fit_pose_3d`,
# `fit_sequence`, `evaluate_pose`), least recently used dropped first
# (`batching.CompiledCache`: on CPU each fit program holds ~1,500 memory
# mappings, and a job that kept every batch size, mode and restart round
# would run out of them). A dropped program compiles again (~15 s) when it
# is needed again. Set `PROGRAMS.max_programs` to change the bound.
PROGRAMS = batching.CompiledCache(max_programs=24, compiler_options=compiler_options)

# ------------------------------------------------------ argument checks --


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


def _host_bones(bones) -> body.Bones:
  """`bones` as Python floats (hashable: one device copy per value, no
  recompile). Each field may be a number or an array of one repeated value
  (a `PoseFit.bones`)."""
  if bones is None:
    return body.DEFAULT_BONES
  if not isinstance(bones, body.Bones):
    raise ValueError(f'bones must be a body.Bones, got {type(bones).__name__}')
  out = []
  for name, v in zip(body.Bones._fields, bones):
    a = np.asarray(v, np.float32).ravel()
    if a.size == 0 or not np.all(a == a[0]) or not np.isfinite(a[0]) or a[0] <= 0:
      raise ValueError(f'bones.{name} must be one positive length (or an array repeating it, '
                       f'as in a PoseFit of one clip), got {np.asarray(v)!r}')
    out.append(float(a[0]))
  return body.Bones(*out)


def bones_and_camera(bones: body.Bones | None = None, camera: camera_lib.Camera | None = None):
  """(`body.Bones` of float32 device arrays, the virtual camera) that the fit uses.

  Defaults: `body.DEFAULT_BONES`, `camera.default_camera(bones)`. `bones`
  may also be a `PoseFit.bones` (per-frame arrays of one value each).
  """
  bones_tree, cam = _defaults(_host_bones(bones))
  return bones_tree, (cam if camera is None else camera)


def fit_pose_3d(keypoints, mode: str = 'upper', init=None, solver: str = 'lm', *,
                camera: camera_lib.Camera | None = None, bones: body.Bones | None = None,
                max_iterations: int | None = None, multi_start: int = 0,
                restart_above_px: float | None = DEFAULT_RESTART_ABOVE_PX,
                restart_iterations: int | None = None, restart_rounds: int = MAX_RESTART_ROUNDS,
                distance: str = 'observed', tolerance_trunk: float | None = None,
                tolerance_px: float | None = None) -> PoseFit:
  """Fits the body model to every frame independently (thesis ch. 5.5).

  Args:
    keypoints: [..., 25, 3] BODY_25 (x, y, confidence) in pixels; missing
      points (0, 0, 0); NaN / negative confidences count as missing.
    mode: 'upper', 'lower' or 'full' (`modes`: which keypoints and angles).
    init: [19] or [..., 19] start angles, also the values of the angles the
      mode does not fit; default: start from the closed-form guess
      (`initial_guesses`), with NEUTRAL_ANGLES for the unfitted angles.
      Clipped to the limits.
    solver: 'lm' (Levenberg-Marquardt) or 'bfgs'.
    camera: the virtual camera; default `camera.default_camera(bones)`
      (Kinect V2 intrinsics: pass one with your camera's K, ch. 5.3).
    bones: bone lengths; default `body.DEFAULT_BONES`; a `PoseFit.bones`
      (e.g. `fit_sequence(..., estimate_bones=True).bones`) works too. A
      new value compiles nothing new.
    max_iterations: per start of the first pass; default
      DEFAULT_FIRST_ITERATIONS[solver] (3 for LM) with restarts,
      DEFAULT_MAX_ITERATIONS[solver] (20) without.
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
      Default DEFAULT_RESTART_ABOVE_PX (3 px, module docstring: Defaults;
      scale it with your keypoint noise); None: no restarts, one pass of
      DEFAULT_MAX_ITERATIONS (the behaviour before the adaptive default).
    restart_iterations: each restart round's budget per start (default
      `max_iterations` where given, else DEFAULT_RESTART_ITERATIONS[solver]:
      8 for LM): the frames it refits are the hard ones, and a short first
      pass (3 iterations) with longer restarts (8) spends the iterations
      where they are needed.
    restart_rounds: 1 (limb alternatives only) or 2 (default: then the
      mirrored trunk).
    tolerance_trunk, tolerance_px: a frame is OK when its reprojection RMSE
      is at most `tolerance_trunk` x its `trunk_px` and at most
      `tolerance_px` input pixels (each where given), else NOT_CONVERGED
      (module docstring: Status); default (neither given):
      DEFAULT_TOLERANCE_TRUNK (4 % of the trunk).

  Returns:
    PoseFit of NumPy arrays with leading shape [...] (host-side wrapper:
    batches are padded to a few sizes so that each compiles once; the
    jitted core is `fit_batch`).

  Raises:
    ValueError: wrong shapes, unknown mode or solver.
  """
  keypoints = _check(keypoints, mode, solver, multi_start)
  _check_distance(distance)
  host_bones = _host_bones(bones)
  bones_tree, cam = bones_and_camera(host_bones, camera)
  lead = keypoints.shape[:-2]
  n = int(np.prod(lead, dtype=np.int64))
  if n == 0:
    return _empty(lead, host_bones)
  if restart_above_px is not None and not float(restart_above_px) >= 0.0:  # NaN too
    raise ValueError(f'restart_above_px must be >= 0 pixels, got {restart_above_px}')
  if restart_iterations is not None and restart_above_px is None:
    raise ValueError('restart_iterations needs restart_above_px (the frames to refit)')
  tolerance = _tolerance(tolerance_trunk, tolerance_px)
  if restart_above_px is None:
    budget = _budget(max_iterations, solver)
    restart_budget = budget
  else:
    budget = _budget(max_iterations, solver, default=DEFAULT_FIRST_ITERATIONS)
    restart_budget = _budget(max_iterations if restart_iterations is None else restart_iterations,
                             solver, 'restart_iterations', DEFAULT_RESTART_ITERATIONS)
  if not (isinstance(restart_rounds,
                     (int, np.integer)) and 1 <= restart_rounds <= MAX_RESTART_ROUNDS):
    raise ValueError(f'restart_rounds must be an int in [1, {MAX_RESTART_ROUNDS}], '
                     f'got {restart_rounds!r}')
  rounds = int(restart_rounds)
  flat = keypoints.reshape((n, 25, 3))
  m0 = _init(init, lead).reshape((n, body.NUM_ANGLES))
  run = functools.partial(_fit_padded, guess=init is None, cam=cam, bones=bones_tree, mode=mode,
                          solver=solver, distance=distance, tolerance=tolerance,
                          host_bones=host_bones)
  if restart_above_px is None:
    out = run(flat, m0, num_starts=1 + int(multi_start), budget=budget)
  else:
    out = run(flat, m0, num_starts=1, budget=budget)
    for refit in range(1, rounds + 1):
      redo = np.nonzero((out.status != NOT_FITTABLE) &
                        (out.reprojection_rmse > restart_above_px))[0]
      if not redo.size:
        break
      again = run(flat[redo], out.angles[redo], num_starts=1 + int(multi_start), refit=refit,
                  budget=restart_budget)
      better = again.loss < out.loss[redo]
      for field in _FLOAT_FIELDS + _INT_FIELDS:  # (the bones are the same)
        getattr(out, field)[redo[better]] = getattr(again, field)[better]
  return jax.tree.map(lambda a: a.reshape(lead + a.shape[1:]), out)


def _fit_padded(keypoints, m0, *, num_starts, guess, cam, bones, budget, mode, solver, distance,
                tolerance, host_bones, refit=0) -> PoseFit:
  """`fit_batch` on [n] frames padded to a bucket size; NumPy results [n]."""
  n = keypoints.shape[0]
  # Padded frames are empty (unfittable); their results are dropped.
  size = batching.bucket_size(n)
  floats, ints = jax.device_get(
      PROGRAMS('fit', _fit_batch_packed, batching.pad_to(keypoints, size),
               batching.pad_to(m0, size, NEUTRAL_ANGLES), np.asarray(guess), cam, bones,
               np.int32(budget), tolerance, mode=mode, solver=solver, num_starts=num_starts,
               distance=distance, refit=refit))
  return _unpack(np.array(floats[:n]), np.array(ints[:n]), host_bones)


def _tolerance(tolerance_trunk, tolerance_px) -> np.ndarray:
  """The traced status rule [2] (pixels, fraction of the trunk) of the public arguments."""
  if tolerance_trunk is None and tolerance_px is None:
    tolerance_trunk = DEFAULT_TOLERANCE_TRUNK
  bounds = []
  for name, value, unit in (('tolerance_px', tolerance_px, 'pixels'),
                            ('tolerance_trunk', tolerance_trunk, '(a fraction of the trunk)')):
    if value is not None and not float(value) >= 0.0:  # NaN too
      raise ValueError(f'{name} must be >= 0 {unit}, got {value}')
    bounds.append(np.inf if value is None else float(value))
  return np.asarray(bounds, np.float32)


def _budget(max_iterations, solver, name='max_iterations', default=DEFAULT_MAX_ITERATIONS) -> int:
  if max_iterations is None:
    return default[solver]
  if int(max_iterations) < 0:
    raise ValueError(f'{name} must be >= 0, got {max_iterations}')
  return int(max_iterations)


def _evaluate(keypoints, angles, cam, bones, *, mode, distance):
  obs = normalize_lib.observe(keypoints, hips_optional=MODES[mode].hips_optional)
  cams = objective.frame_cameras(cam, obs, bones, distance)
  angles = clip_to_limits(angles)
  cost = jax.vmap(
      lambda m, o, c: 0.5 * jnp.sum(objective.residuals(m, o, c, bones, MODES[mode].keypoints)**2))(
          angles, obs, cams)
  n = angles.shape[0]
  return finish(angles, cost, jnp.zeros(n, jnp.int32), jnp.ones(n, bool), obs, cams, bones, mode)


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
  bones_tree, cam = bones_and_camera(bones, camera)
  lead = keypoints.shape[:-2]
  n = int(np.prod(lead, dtype=np.int64))
  m = np.broadcast_to(np.asarray(angles, np.float32), lead + (body.NUM_ANGLES,))
  if n == 0:
    return _empty(lead, _host_bones(bones))
  size = batching.bucket_size(n)  # padded with empty frames: fewer programs
  out = jax.device_get(
      PROGRAMS('evaluate', _evaluate, batching.pad_to(keypoints.reshape((n, 25, 3)), size),
               batching.pad_to(m.reshape((n, body.NUM_ANGLES)), size), cam, bones_tree, mode=mode,
               distance=distance))
  return jax.tree.map(lambda a: np.asarray(a)[:n].reshape(lead + a.shape[1:]), out)


def _empty(lead, bones: body.Bones) -> PoseFit:
  return PoseFit(
      **{
          f: np.zeros(lead + _FIELD_SHAPES[f], np.int32 if f in _INT_FIELDS else np.float32)
          for f in _FIELD_SHAPES
      }, bones=_per_frame_bones(bones, lead))


# ------------------------------------------------------------- sequences --


def _fit_track(keypoints, init, guess_first, smoothness, cam, bones, max_iterations, tolerance, *,
               mode, solver, multi_start, distance):
  """keypoints [T, 25, 3], init [19] -> PoseFit [T] (warm-started scan)."""
  obs = normalize_lib.observe(keypoints, hips_optional=MODES[mode].hips_optional)
  cams = objective.frame_cameras(cam, obs, bones, distance)
  neutral = jnp.asarray(NEUTRAL_ANGLES, keypoints.dtype)

  def step(carry, frame):
    o, c = frame
    prev, have_prev = carry
    guess = starts.ranked_guesses(o, bones, prev, c, mode)[0]
    # Until a frame has been fitted, start where `fit_pose_3d` would.
    first = jnp.where(have_prev | ~guess_first, prev, guess)
    tries = first[None]
    if multi_start:
      # The previous pose's sagittal flips, and the closed-form guess and
      # the neutral pose (which recover after a wrong branch or a gap).
      tries = jnp.concatenate([tries, sagittal_flips(prev), guess[None], neutral[None]], axis=0)
    smooth = jnp.where(have_prev, smoothness, 0.0)
    angles, cost, its, conv = objective.solve(
        o, prev, tries, prev, smooth, c, bones, mode=mode, solver=solver,
        max_iterations=max_iterations, keep_first=SEQUENCE_KEEP_WARM_START,
        first_damping=jnp.where(have_prev, LM_WARM_DAMPING, LM_INITIAL_DAMPING))
    fitted = o.fittable
    new = jnp.where(fitted, clip_to_limits(angles), prev)
    return (new, have_prev | fitted), (new, cost, its, conv)

  _, (angles, cost, its, conv) = jax.lax.scan(step, (init, jnp.asarray(False)), (obs, cams))
  return finish(angles, cost, its, conv, obs, cams, bones, mode, tolerance)


def _fit_track_bones(keypoints, init, guess_first, smoothness, cam, bones, max_iterations,
                     tolerance, **static):
  """`_fit_track` with the clip's bones estimated (`bones_lib.estimate`, from a
  first track with `bones`), then the clip tracked again with them."""
  args = (init, guess_first, smoothness, cam)
  first = _fit_track(keypoints, *args, bones, max_iterations, tolerance, **static)
  mode = static['mode']
  obs = normalize_lib.observe(keypoints, hips_optional=MODES[mode].hips_optional)
  factors, _, _ = bones_lib.estimate(obs, cam, first.angles, bones, mode=mode,
                                     distance=static['distance'])
  return _fit_track(keypoints, *args, bones_lib.scaled(bones, factors), max_iterations, tolerance,
                    **static)


def fit_sequence(keypoints, mode: str = 'upper', init=None, solver: str = 'lm', *,
                 smoothness: float = 0.0, multi_start: bool = True,
                 camera: camera_lib.Camera | None = None, bones: body.Bones | None = None,
                 max_iterations: int | None = None, distance: str = 'observed',
                 estimate_bones: bool = False, tolerance_trunk: float | None = None,
                 tolerance_px: float | None = None) -> PoseFit:
  """Fits a clip frame by frame, each frame warm-started from the last fit.

  Args:
    keypoints: [T, 25, 3] (or [..., T, 25, 3]) BODY_25 keypoints of a clip.
    mode, solver, camera, distance: as in `fit_pose_3d`.
    bones: as in `fit_pose_3d`; with `estimate_bones`, the reference the
      estimate scales.
    max_iterations: per start and frame; default DEFAULT_MAX_ITERATIONS.
    init: [19] start of the first frame and the values of the angles the
      mode does not fit (default: the closed-form guess, NEUTRAL_ANGLES).
    smoothness: weight s of the temporal term sum_k (s / f)^2 (m_t,k -
      m_{t-1},k)^2 added to the objective: one radian of change costs as
      much as an s-pixel joint error in the virtual camera. 0 = off.
    multi_start: besides the previous frame's angles, also start from its
      `sagittal_flips`, the frame's closed-form guess and the neutral pose,
      keeping the lowest objective (6 starts per frame).
    estimate_bones: estimate the subject's bones, one set per clip (module
      `bones`: each segment within +-BOUND (25 %) of `bones`, the trunk
      fixed, as a monocular fit cannot see absolute size; a weak prior
      towards `bones`): a first fit, `bones.ROUNDS` rounds of a bone step
      and a refit of every frame (LM), then the clip fitted again with the
      estimate (`PoseFit.bones`). Costs 3-6x a fit (benchmarks/pose3d_fit.py).
    tolerance_trunk, tolerance_px: the status rule, as in `fit_pose_3d`.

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
  tolerance = _tolerance(tolerance_trunk, tolerance_px)
  bones_tree, cam = bones_and_camera(bones, camera)
  lead, t = keypoints.shape[:-3], keypoints.shape[-3]
  if any(d == 0 for d in lead):
    raise ValueError(f'keypoints has an empty leading axis: {tuple(keypoints.shape)}')
  m0 = _init(init, ())
  if init is not None and np.shape(init) != (body.NUM_ANGLES,):
    raise ValueError(f'init must be [{body.NUM_ANGLES}] angles, got {np.shape(init)}')
  n = int(np.prod(lead, dtype=np.int64))
  size = batching.bucket_size(t)  # padded with empty (unfittable) frames at the end
  flat = batching.pad_to(keypoints.reshape((n, t, 25, 3)), size, axis=1)
  dynamic = (m0, np.asarray(init is None), np.float32(smoothness), cam, bones_tree,
             np.int32(_budget(max_iterations, solver)), tolerance)
  name, track = ('track_bones', _fit_track_bones) if estimate_bones else ('track', _fit_track)
  outs = jax.device_get([
      PROGRAMS(name, track, flat[i], *dynamic, mode=mode, solver=solver,
               multi_start=bool(multi_start), distance=distance) for i in range(n)
  ])
  out = jax.tree.map(lambda *xs: np.stack(xs)[:, :t], *outs)
  return jax.tree.map(lambda a: a.reshape(lead + a.shape[1:]), out)
