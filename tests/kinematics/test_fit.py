"""fit_pose_3d / fit_sequence: recovery of synthetic poses, limits, bad input.

The fits compile once per configuration (mode, solver, batch bucket), so the
tests share three: LM 'full' and BFGS 'upper' on batches of 2..8 frames, and
fit_sequence 'full' on clips of 17..32 frames (the CLI test reuses it).
"""

import functools
import gc
import os

import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax import batching
from gesture_jax.kinematics import body, camera, fit, fk, modes, objective
from gesture_jax.pose import skeleton
from tests.kinematics.synthetic import (CAMERA, HI, LO, random_poses, smooth_motion,
                                        synthetic_frames, without_hips)


def assert_within_limits(angles):
  a = np.asarray(angles)
  assert np.all(np.isfinite(a))
  assert np.all(a >= LO) and np.all(a <= HI)


def assert_finite(result):
  for name, leaf in result._asdict().items():
    assert np.all(np.isfinite(np.asarray(leaf, np.float64))), name


# ------------------------------------------------------------------ LM --


def test_lm_recovers_noiseless_poses():
  truth = random_poses(6, seed=1)
  kp = synthetic_frames(truth)
  r = fit.fit_pose_3d(kp, mode='full', multi_start=0, restart_above_px=None)  # 20 iterations
  assert r.angles.shape == (6, 19) and r.joints3d.shape == (6, 14, 3)
  assert r.projected.shape == (6, 14, 2) and r.status.dtype == jnp.int32
  np.testing.assert_array_equal(r.status, fit.OK)
  # 2D: the projection lands on the keypoints (in the input image's pixels).
  assert float(np.max(r.reprojection_rmse)) < 0.2
  np.testing.assert_allclose(r.projected, kp[:, body.BODY25_INDEX, :2], atol=0.6)
  # The fitted 3D pose reproduces the keypoints: its projection with the
  # observing camera is the observation.
  again = camera.project(r.joints3d, CAMERA.K, CAMERA.R, CAMERA.t)
  np.testing.assert_allclose(again, kp[:, body.BODY25_INDEX, :2], atol=1.0)
  assert_within_limits(r.angles)
  assert np.all(r.iterations >= 1) and np.all(r.iterations <= fit.DEFAULT_MAX_ITERATIONS['lm'])


def test_lm_noisy_fit_reaches_the_noise_level():
  truth = random_poses(8, seed=2, upright=False, spread=0.8)
  kp = synthetic_frames(truth, noise_px=2.0, seed=3)
  r = fit.fit_pose_3d(kp, mode='full')
  # RMS over x and y of 2 px noise, fitted by 19 angles on 28 coordinates:
  # about 2 * sqrt(9 / 28) ~ 1.1 px when the global minimum is found.
  assert np.median(r.reprojection_rmse) < 2.0
  assert np.mean(np.asarray(r.reprojection_rmse) <= 3.0) >= 0.75


def test_limits_hold_for_any_input():
  rng = np.random.default_rng(0)
  good = synthetic_frames(random_poses(1, seed=4))[0]
  cases = [
      rng.uniform(-1e4, 1e4, (25, 3)),  # garbage
      np.concatenate([rng.uniform(-1e30, 1e30,
                                  (25, 2)), np.ones((25, 1))], 1),  # huge
      np.zeros((25, 3)),  # no person
      np.full((25, 3), np.nan),  # NaN
      np.where(rng.random((25, 3)) < 0.3, np.inf, good),  # some inf
      good * np.array([1e6, 1e6, 1.0]),  # huge but valid
      np.concatenate([good[:, :2] + rng.normal(0, 300, (25, 2)), good[:, 2:]], 1),  # wild
      good,
  ]
  kp = np.stack(cases).astype(np.float32)
  init = rng.uniform(-10, 10, (8, 19)).astype(np.float32)  # far outside the limits too
  init[3] = np.nan
  for start in (None, init):
    r = fit.fit_pose_3d(kp, mode='full', init=start)
    assert_within_limits(r.angles)
    assert_finite(r)
    assert set(np.asarray(r.status).tolist()) <= {fit.OK, fit.NOT_FITTABLE, fit.NOT_CONVERGED}
    np.testing.assert_array_equal(np.asarray(r.status)[[1, 2, 3]], fit.NOT_FITTABLE)
    assert int(r.status[7]) != fit.NOT_FITTABLE


def test_analytic_jacobian_matches_autodiff():
  """The solver's hand-derived Jacobian (FK -> projection -> the ch. 5.4
  normalization, which moves with the pose) against forward-mode autodiff."""
  import jax
  from gesture_jax.kinematics import normalize
  kp = synthetic_frames(random_poses(1, seed=11, upright=False), noise_px=3.0)[0]
  kp[skeleton.LWRIST, 2] = 0.0  # a missing keypoint too
  obs = normalize.observe(kp)
  cam = camera.at_observed_distance(camera.default_camera(), obs.trunk)
  bones = body.Bones(*(jnp.float32(v) for v in body.DEFAULT_BONES))
  m = jnp.asarray(random_poses(1, seed=12, upright=False)[0])
  for mode in ('full',):  # every angle and keypoint (one compile per mode)
    spec = fit.MODES[mode]

    def residuals(free_values, spec=spec):
      return objective.residuals(modes.with_free(m, spec.angles, free_values), obs, cam, bones,
                                 spec.keypoints)

    r, jac = jax.jit(lambda mm, spec=spec: objective.residuals_and_jacobian(
        mm, obs, cam, bones, spec.keypoints, spec.angles))(m)
    free = m[jnp.asarray(spec.angles)]
    np.testing.assert_allclose(r, residuals(free), atol=1e-6)
    np.testing.assert_allclose(jac, jax.jit(jax.jacfwd(residuals))(free), atol=2e-6)
    assert float(jnp.abs(jac).max()) > 1e-2


def _with(kp, **changes):
  kp = kp.copy()
  for name, value in changes.items():
    kp[getattr(skeleton, name.upper())] = value
  return kp


def test_bad_input_gets_a_status_not_nan():
  good = synthetic_frames(random_poses(1, seed=5))[0]
  frames = np.stack([
      good,
      np.zeros_like(good),  # 1 no person
      _with(good, neck=(0, 0, 0)),  # 2 missing neck
      _with(good, lhip=(0, 0, 0), midhip=(0, 0, 0)),  # 3 missing hip centre
      _with(good, lhip=(0, 0, 0)),  # 4 MidHip stands in
      _with(good, rhip=(good[skeleton.RHIP, 0], good[skeleton.RHIP, 1], -1.0),
            midhip=(0, 0, 0)),  # 5 negative confidence
      _with(good, lwrist=(good[skeleton.LWRIST, 0], good[skeleton.LWRIST, 1], np.nan)),
      _with(good, neck=(np.nan, np.nan, 0.9)),  # 7 NaN coordinates
  ])
  r = fit.fit_pose_3d(frames, mode='full', restart_above_px=None)
  assert_finite(r)
  np.testing.assert_array_equal(r.status, [
      fit.OK, fit.NOT_FITTABLE, fit.NOT_FITTABLE, fit.NOT_FITTABLE, fit.OK, fit.NOT_FITTABLE,
      fit.OK, fit.NOT_FITTABLE
  ])
  bad = np.asarray(r.status) == fit.NOT_FITTABLE
  np.testing.assert_array_equal(np.asarray(r.projected)[bad], 0.0)
  np.testing.assert_array_equal(np.asarray(r.loss)[bad], 0.0)
  # Unfittable frames return the start (the neutral pose).
  np.testing.assert_allclose(
      np.asarray(r.angles)[bad], np.broadcast_to(fit.NEUTRAL_ANGLES, (int(bad.sum()), 19)))
  # The NaN-confidence wrist counts as missing: the same fit as without it.
  without = fit.fit_pose_3d(np.stack([frames[0], _with(good, lwrist=(0, 0, 0))] + [frames[0]] * 6),
                            mode='full', restart_above_px=None)
  np.testing.assert_array_equal(r.angles[6], without.angles[1])
  assert np.isfinite(r.reprojection_rmse[6])
  # The rest still fits (noiseless input: to a fraction of a pixel).
  assert float(r.reprojection_rmse[0]) < 0.2 and float(r.reprojection_rmse[4]) < 0.2


def test_batch_shapes_and_errors():
  kp = synthetic_frames(random_poses(6, seed=6)).reshape(2, 3, 25, 3)
  r = fit.fit_pose_3d(kp, mode='full')
  assert r.angles.shape == (2, 3, 19) and r.joints3d.shape == (2, 3, 14, 3)
  assert r.status.shape == (2, 3) and r.iterations.shape == (2, 3)
  flat = fit.fit_pose_3d(kp.reshape(6, 25, 3), mode='full')
  np.testing.assert_allclose(np.asarray(r.angles).reshape(6, 19), flat.angles, atol=1e-5)
  empty = fit.fit_pose_3d(np.zeros((0, 25, 3), np.float32), mode='full')
  assert empty.angles.shape == (0, 19)
  with pytest.raises(ValueError, match='BODY_25'):
    fit.fit_pose_3d(np.zeros((4, 18, 3)))
  with pytest.raises(ValueError, match='mode'):
    fit.fit_pose_3d(kp, mode='arms')
  with pytest.raises(ValueError, match='solver'):
    fit.fit_pose_3d(kp, solver='adam')
  with pytest.raises(ValueError, match='multi_start'):
    fit.fit_pose_3d(kp, multi_start=99)
  with pytest.raises(ValueError, match='distance'):
    fit.fit_pose_3d(kp, distance='near')


def test_closed_form_start_is_near_the_truth():
  truth = random_poses(8, seed=7)
  kp = synthetic_frames(truth)
  # With no iterations the fit returns its start: the best-ranked guess.
  start = fit.fit_pose_3d(kp, mode='full', max_iterations=0, restart_above_px=None)
  assert np.all(start.iterations == 0)
  assert_within_limits(start.angles)
  # Perspective inverse kinematics from the trunk: near the truth already
  # (the trunk's forward bend is taken as 0, the nose's depth as rest's).
  err = np.abs(np.asarray(start.angles) - truth).mean(-1)
  assert np.median(err) < 0.1
  assert np.median(start.reprojection_rmse) < 5.0
  solved = fit.fit_pose_3d(kp, mode='full', restart_above_px=None)
  assert np.median(solved.reprojection_rmse) < 0.1 < np.median(start.reprojection_rmse)


# ---------------------------------------------------------------- BFGS --


def test_bfgs_recovers_noiseless_poses_and_modes_keep_other_angles():
  truth = random_poses(2, seed=8)
  kp = synthetic_frames(truth)
  r = fit.fit_pose_3d(kp, mode='upper', solver='bfgs')
  assert float(np.max(r.reprojection_rmse)) < 0.5
  np.testing.assert_array_equal(np.asarray(r.status), fit.OK)
  assert np.all(r.iterations > 1)
  # The legs are not fitted in 'upper' mode: they stay at the neutral pose
  # (the closed-form start has its own leg angles, which must not leak in).
  legs = list(body.LEG_ANGLES)
  np.testing.assert_array_equal(
      np.asarray(r.angles)[:, legs], np.broadcast_to(fit.NEUTRAL_ANGLES[legs], (2, 6)))
  assert np.abs(truth[:, legs] - fit.NEUTRAL_ANGLES[legs]).max() > 0.3
  assert_within_limits(r.angles)
  assert fit.MODES['upper'].angles == body.TRUNK_ANGLES + body.NECK_ANGLES + body.ARM_ANGLES
  assert fit.MODES['lower'].angles == body.TRUNK_ANGLES + body.LEG_ANGLES
  assert body.Keypoint.LANKLE not in fit.MODES['upper'].keypoints
  assert body.Keypoint.LWRIST not in fit.MODES['lower'].keypoints


# ------------------------------------------------------------ sequences --


def test_fit_sequence_warm_start_gaps_and_smoothness():
  truth = smooth_motion(24, seed=9)
  kp = synthetic_frames(truth, noise_px=2.0, seed=10)
  kp[5] = 0.0  # a frame without a person
  r = fit.fit_sequence(kp, mode='full', multi_start=False)
  assert r.angles.shape == (24, 19) and r.status.shape == (24,)
  assert_finite(r)
  assert_within_limits(r.angles)
  assert int(r.status[5]) == fit.NOT_FITTABLE
  # The gap carries the previous fitted pose.
  np.testing.assert_allclose(r.angles[5], r.angles[4], atol=1e-6)
  ok = np.asarray(r.status) != fit.NOT_FITTABLE
  assert np.median(np.asarray(r.reprojection_rmse)[ok]) < 2.5
  # Smoothness trades reprojection error for less frame-to-frame jitter.
  smooth = fit.fit_sequence(kp, mode='full', multi_start=False, smoothness=200.0)

  def jitter(res):
    j = np.asarray(res.joints3d)[ok]
    return np.linalg.norm(np.diff(j, axis=0), axis=-1).mean()

  assert jitter(smooth) < jitter(r)
  assert np.mean(smooth.reprojection_rmse) > np.mean(r.reprojection_rmse)
  with pytest.raises(ValueError, match='non-empty clip'):
    fit.fit_sequence(np.zeros((0, 25, 3)), mode='full')
  with pytest.raises(ValueError, match='smoothness'):
    fit.fit_sequence(kp, mode='full', smoothness=-1.0)


def test_sagittal_flips_mirror_depth_only():
  m = np.zeros(19, np.float32)
  m[body.LSHOULDER_Z], m[body.LELBOW_X] = -0.5, 1.0  # hanging arm, bent elbow
  m[body.LHIP_Y], m[body.LKNEE_Y] = 0.6, 0.2
  m[body.TRUNK_Z] = 0.4
  flips = np.asarray(fit.sagittal_flips(m))
  assert flips.shape == (3, 19)
  assert flips[0, body.TRUNK_Z] == pytest.approx(-0.4)
  upright = m.copy()
  upright[body.TRUNK_Z] = 0.0
  base = np.asarray(fk.forward_kinematics(upright))
  limbs = ((1, (body.Keypoint.LELBOW, body.Keypoint.LWRIST)), (2, (body.Keypoint.LKNEE,
                                                                   body.Keypoint.LANKLE)))
  for k, (mid, end) in limbs:
    f = flips[k].copy()
    f[body.TRUNK_Z] = 0.0
    flipped = np.asarray(fk.forward_kinematics(f))
    seg, seg_f = base[end] - base[mid], flipped[end] - flipped[mid]
    # Same image-plane (y, z) offsets, mirrored depth (x).
    np.testing.assert_allclose(seg_f[1:], seg[1:], atol=1e-6)
    np.testing.assert_allclose(seg_f[0], -seg[0], atol=1e-6)
    assert abs(seg[0]) > 0.05


def test_adaptive_restarts_refit_only_the_bad_frames():
  # 'full' on 8 frames: the first pass is the other 'full' tests' program.
  import jax
  from gesture_jax.kinematics import normalize
  rng = np.random.default_rng(3)
  kp = synthetic_frames(random_poses(8, seed=9, upright=False, spread=0.8))
  kp[..., :2] += rng.normal(0, 2.0, kp[..., :2].shape).astype(np.float32)
  # The single 20-iteration pass (restart_above_px=None; the default restarts).
  single = fit.fit_pose_3d(kp, mode='full', restart_above_px=None)
  never = fit.fit_pose_3d(kp, mode='full', multi_start=3, restart_above_px=np.inf,
                          max_iterations=20)
  for a, b in zip(never, single):
    np.testing.assert_array_equal(a, b)
  threshold = float(np.median(single.reprojection_rmse))
  # multi_start=3 with the restart: all four limb alternatives (round 1).
  some = fit.fit_pose_3d(kp, mode='full', multi_start=3, restart_above_px=threshold,
                         restart_rounds=1, max_iterations=20)
  good = single.reprojection_rmse <= threshold
  assert 0 < good.sum() < len(kp)
  np.testing.assert_array_equal(some.angles[good], single.angles[good])  # untouched
  assert np.all(some.loss <= single.loss * (1 + 1e-4) + 1e-12)  # never worse
  # The restarted frames: the best of the first fit and one fit from each
  # of its limb_alternatives, each run here as a separate fit_pose_3d call
  # on all frames (the same batch size as above: no new compile; float
  # slack: the restart's batch compiles to another program).
  bad = np.nonzero(~good)[0]
  obs = normalize.observe(kp)
  bones, cam = fit.bones_and_camera()
  cams = camera.at_observed_distance(cam, obs.trunk)
  alternatives = np.asarray(
      jax.jit(jax.vmap(lambda o, a, c: fit.limb_alternatives(o, bones, a, c)))(
          obs, jnp.asarray(single.angles), cams))
  assert alternatives.shape == (len(kp), fit.NUM_ALTERNATIVES, 19)
  assert_within_limits(alternatives)
  losses = [single.loss]
  losses += [
      fit.fit_pose_3d(kp, mode='full', init=alternatives[:, k], restart_above_px=None).loss
      for k in range(fit.NUM_ALTERNATIVES)
  ]
  best = np.min(losses, axis=0)
  np.testing.assert_allclose(some.loss[bad], best[bad], rtol=1e-3, atol=1e-10)
  assert np.sum(some.loss[bad] < 0.99 * single.loss[bad]) >= 1  # restarts help
  # The second pass's own budget: with 0 iterations the restart can only
  # take an alternative as it is (and reports 0 iterations where it did).
  start_only = fit.fit_pose_3d(kp, mode='full', multi_start=3, restart_above_px=threshold,
                               max_iterations=20, restart_iterations=0, restart_rounds=1)
  taken = start_only.loss < single.loss
  np.testing.assert_array_equal(start_only.iterations[taken], 0)
  np.testing.assert_array_equal(start_only.iterations[~taken], single.iterations[~taken])
  assert np.all(start_only.loss[bad] >= some.loss[bad] * (1 - 1e-4) - 1e-12)
  with pytest.raises(ValueError, match='restart_iterations needs'):
    fit.fit_pose_3d(kp, restart_above_px=None, restart_iterations=5)
  with pytest.raises(ValueError, match='tolerance_px'):
    fit.fit_pose_3d(kp, tolerance_px=-1.0)
  with pytest.raises(ValueError, match='restart_iterations must be >= 0'):
    fit.fit_pose_3d(kp, restart_above_px=3.0, restart_iterations=-1)
  with pytest.raises(ValueError, match='restart_above_px'):
    fit.fit_pose_3d(kp, multi_start=1, restart_above_px=float('nan'))
  for rounds in (0, 3, 1.5):
    with pytest.raises(ValueError, match='restart_rounds must be an int in'):
      fit.fit_pose_3d(kp, restart_above_px=3.0, restart_rounds=rounds)


def test_second_restart_round_recovers_a_fit_stuck_on_the_mirrored_trunk():
  # Fits stuck on the depth-mirrored trunk (the start, kept with 0
  # iterations): round 1 re-solves the limbs on that wrong trunk and stays
  # far off; round 2 mirrors it back and lands on the noiseless keypoints.
  rng = np.random.default_rng(0)
  truth = random_poses(8, seed=5)
  truth[:, body.TRUNK_Z] = rng.choice([-1, 1], 8) * rng.uniform(0.4, 1.2, 8)
  truth[:, body.TRUNK_Y] = rng.uniform(-0.17, 0.17, 8)
  kp = synthetic_frames(truth)
  stuck = np.asarray(fit.mirrored_trunk(truth))
  run = functools.partial(fit.fit_pose_3d, kp, mode='full', init=stuck, max_iterations=0,
                          restart_above_px=1.0, restart_iterations=0)
  one, two = run(restart_rounds=1), run()
  assert np.all(one.reprojection_rmse > 5.0)
  assert np.all(two.reprojection_rmse < 1.0)
  np.testing.assert_allclose(two.angles[:, body.TRUNK_ANGLES], truth[:, body.TRUNK_ANGLES],
                             atol=1e-5)
  assert np.all(two.loss < one.loss)


def test_mirrored_trunk_reflects_the_body_through_the_frontal_plane():
  # With the neck and limbs at 0 every joint but the nose lies in the trunk's
  # frontal plane, so the mirrored trunk (X, -Y, -Z) puts each of them at
  # its reflection x -> -x (body x: forward, the depth of a frontal view).
  rng = np.random.default_rng(4)
  angles = np.zeros((32, 19), np.float32)
  angles[:, body.TRUNK_X] = rng.uniform(-0.3, 0.3, 32)
  angles[:, body.TRUNK_Y] = rng.uniform(-0.17, 0.17, 32)  # both signs within the limits
  angles[:, body.TRUNK_Z] = rng.uniform(-1.5, 1.5, 32)
  mirrored = np.asarray(fit.mirrored_trunk(angles))
  np.testing.assert_allclose(mirrored[:, body.TRUNK_ANGLES],
                             angles[:, body.TRUNK_ANGLES] * np.array([1, -1, -1]), atol=1e-7)
  a, b = (np.asarray(fk.forward_kinematics(m)) for m in (angles, mirrored))
  others = [k for k in range(body.NUM_KEYPOINTS) if k != body.Keypoint.NOSE]
  np.testing.assert_allclose(b[:, others], a[:, others] * np.array([-1.0, 1.0, 1.0]), atol=1e-5)
  assert np.abs(a[:, others, 0]).max() > 0.05  # the trunks do lean in depth
  # Outside the limits' symmetric part it clips: Trunk Y 20 deg -> -10 deg.
  bent = np.zeros(19, np.float32)
  bent[body.TRUNK_Y] = body.JOINT_LIMITS[body.TRUNK_Y, 1]
  assert np.isclose(fit.mirrored_trunk(bent)[body.TRUNK_Y], body.JOINT_LIMITS[body.TRUNK_Y, 0])
  assert_within_limits(np.asarray(fit.mirrored_trunk(rng.uniform(-4, 4, (64, 19)))))


def test_limb_alternatives_re_solve_the_limbs_on_both_branches():
  """Given the true trunk, alternative 0 re-solves every limb in closed form
  onto its (noiseless) keypoints; 1 and 2 move the left / right limbs to
  their other depth branch and leave the other side as in 0; 3 moves both;
  the trunk and neck stay as given."""
  import jax
  from gesture_jax.kinematics import normalize
  truth = random_poses(6, seed=21, spread=0.5)
  kp = synthetic_frames(truth)
  obs = normalize.observe(kp)
  bones, cam = fit.bones_and_camera()
  cams = camera.at_observed_distance(cam, obs.trunk)
  alts = np.asarray(
      jax.jit(jax.vmap(lambda o, a, c: fit.limb_alternatives(o, bones, a, c)))(obs,
                                                                               jnp.asarray(truth),
                                                                               cams))  # [6, 4, 19]
  assert alts.shape == (6, fit.NUM_ALTERNATIVES, 19)
  assert_within_limits(alts)
  keep = list(body.TRUNK_ANGLES + body.NECK_ANGLES)
  np.testing.assert_allclose(alts[..., keep], np.repeat(truth[:, None, keep], 4, axis=1), atol=1e-6)
  left = [body.Keypoint.LELBOW, body.Keypoint.LWRIST, body.Keypoint.LKNEE, body.Keypoint.LANKLE]
  right = [body.Keypoint.RELBOW, body.Keypoint.RWRIST, body.Keypoint.RKNEE, body.Keypoint.RANKLE]
  # The model's projection mapped into the input image (as the fit reports it).
  uv = fit.evaluate_pose(np.broadcast_to(kp[:, None], (6, 4, 25, 3)), alts, mode='full').projected
  err = np.linalg.norm(uv - kp[:, None, list(body.BODY25_INDEX), :2], axis=-1)  # [6, 4, 14]
  assert err[:, 0][:, left + right].max() < 0.5  # pixels, of ~200 px limbs
  joints = np.asarray(fk.forward_kinematics(jnp.asarray(alts)))  # [6, 4, 14, 3]
  np.testing.assert_allclose(joints[:, 1][:, right], joints[:, 0][:, right], atol=1e-5)
  np.testing.assert_allclose(joints[:, 2][:, left], joints[:, 0][:, left], atol=1e-5)
  np.testing.assert_allclose(joints[:, 3][:, left], joints[:, 1][:, left], atol=1e-5)
  np.testing.assert_allclose(joints[:, 3][:, right], joints[:, 2][:, right], atol=1e-5)
  # The other branch is another limb: some joint of each side moves.
  moved = np.abs(joints[:, 3] - joints[:, 0]).max(axis=-1)  # [6, 14]
  assert np.all(moved[:, left].max(-1) > 0.02) and np.all(moved[:, right].max(-1) > 0.02)


@pytest.mark.skipif(not os.path.exists('/proc/self/maps'), reason='counts Linux memory mappings')
def test_compiled_programs_are_bounded_and_freed(monkeypatch):
  # XLA:CPU maps every kernel of a program apart; a process that kept every
  # program would run out of mappings (vm.max_map_count). With room for one
  # program, four batch buckets leave about one program's mappings behind.
  def mappings():
    with open('/proc/self/maps') as f:
      return sum(1 for _ in f)

  monkeypatch.setattr(fit, 'PROGRAMS', batching.CompiledCache(1, fit.compiler_options))
  truth = random_poses(16, seed=2)
  kp = synthetic_frames(truth)
  before = mappings()
  first = fit.evaluate_pose(kp[:1], truth[:1], mode='upper')  # bucket 1
  one_program = mappings() - before
  assert one_program > 50
  for n in (2, 12, 16):  # buckets 8, 12, 16
    out = fit.evaluate_pose(kp[:n], truth[:n], mode='upper')
    np.testing.assert_allclose(out.reprojection_rmse, 0.0, atol=0.05)  # still right
  gc.collect()
  assert len(fit.PROGRAMS) == 1
  assert mappings() - before < 2 * one_program
  np.testing.assert_allclose(first.loss, out.loss[:1], rtol=1e-5, atol=1e-12)


# ------------------------------------------------- defaults and status --


def test_default_is_the_adaptive_setting_and_none_the_single_pass():
  kp = synthetic_frames(random_poses(8, seed=31, upright=False, spread=0.8), noise_px=2.0, seed=32)
  default = fit.fit_pose_3d(kp, mode='full')
  adaptive = fit.fit_pose_3d(kp, mode='full', max_iterations=3, restart_above_px=3.0,
                             restart_iterations=8, tolerance_trunk=fit.DEFAULT_TOLERANCE_TRUNK)
  for name, a, b in zip(fit.PoseFit._fields, default, adaptive):
    np.testing.assert_array_equal(a, b, err_msg=name)
  # The first pass stops at 3 iterations; only frames worse than 3 px go on.
  restarted = default.iterations > 3
  assert np.all(default.iterations <= 8)
  single = fit.fit_pose_3d(kp, mode='full', restart_above_px=None)
  first = fit.fit_pose_3d(kp, mode='full', max_iterations=3, restart_above_px=None)
  np.testing.assert_array_equal(default.angles[~restarted], first.angles[~restarted])
  assert np.all(first.reprojection_rmse[restarted] > 3.0)
  assert single.iterations.max() > 8  # 20 iterations, no restarts


def test_the_tolerance_follows_the_person_s_size_in_the_image():
  """The same people filmed at twice the resolution (pixel coordinates and noise x2, the camera's
  focal length given): the trunk, the reprojection error and so the status scale together; a
  fixed 3 px would fail the large ones."""
  truth = random_poses(16, seed=35)
  small = synthetic_frames(truth, noise_px=3.0, seed=36)
  large = small.copy()
  large[..., :2] *= 2.0
  size = tuple(2 * v for v in camera.KINECT_V2_IMAGE_SIZE)
  a = fit.fit_pose_3d(small, mode='upper')
  b = fit.fit_pose_3d(
      large, mode='upper', restart_above_px=2.0 * fit.DEFAULT_RESTART_ABOVE_PX,
      camera=camera.default_camera(focal=2.0 * camera.KINECT_V2_FOCAL_PX, image_size=size))
  np.testing.assert_allclose(b.trunk_px, 2.0 * a.trunk_px, rtol=1e-3)
  np.testing.assert_allclose(b.reprojection_rmse, 2.0 * a.reprojection_rmse, rtol=0.05, atol=0.05)
  np.testing.assert_array_equal(a.status, fit.OK)
  np.testing.assert_array_equal(b.status, fit.OK)
  assert np.mean(b.reprojection_rmse > 3.0) > 0.25
  # Without hips (the upper-body reference) the trunk is the one the shoulders and nose imply:
  # within 25 % frame by frame (the turn the shoulders show is noisy), 5 % over the frames.
  hipless = fit.fit_pose_3d(without_hips(small), mode='upper')
  np.testing.assert_allclose(hipless.trunk_px, a.trunk_px, rtol=0.25)
  assert np.median(hipless.trunk_px / a.trunk_px) == pytest.approx(1.0, abs=0.05)


def test_status_means_the_fit_meets_the_tolerance():
  truth = random_poses(8, seed=33)
  kp = synthetic_frames(truth)
  # Noiseless frames with a single iteration each: the budget runs out
  # before the solver converges, but the fit explains the keypoints.
  short = fit.fit_pose_3d(kp, mode='full', max_iterations=1, restart_above_px=None)
  np.testing.assert_array_equal(short.iterations, 1)
  # OK: within 4 % of the trunk in the image (180 px here, 3 m from a Kinect V2).
  np.testing.assert_allclose(short.trunk_px, 1081.37 * body.DEFAULT_BONES.trunk / 3.0, rtol=0.02)
  close = short.reprojection_rmse <= fit.DEFAULT_TOLERANCE_TRUNK * short.trunk_px
  assert close.sum() >= 4
  np.testing.assert_array_equal(short.status[close], fit.OK)
  np.testing.assert_array_equal(short.status[~close], fit.NOT_CONVERGED)
  # An impossible pose: both wrists 3 arm lengths out from the shoulders.
  bad = kp.copy()
  for shoulder, wrist in ((skeleton.LSHOULDER, skeleton.LWRIST), (skeleton.RSHOULDER,
                                                                  skeleton.RWRIST)):
    bad[:, wrist, :2] = bad[:, shoulder, :2] + 3.0 * (bad[:, wrist, :2] - bad[:, shoulder, :2])
  r = fit.fit_pose_3d(bad, mode='full')
  assert np.all(r.reprojection_rmse > fit.DEFAULT_TOLERANCE_TRUNK * r.trunk_px)
  np.testing.assert_array_equal(r.status, fit.NOT_CONVERGED)
  # The tolerance is the rule: generous enough, the same fits are OK.
  lenient = fit.fit_pose_3d(bad, mode='full', tolerance_px=1e6)
  np.testing.assert_array_equal(lenient.status, fit.OK)
  np.testing.assert_array_equal(lenient.angles, r.angles)
  # The rule in the jitted core: tolerance=None is the solver's own criterion; else
  # (pixels, fraction of the trunk), both bounds holding.
  import jax
  from gesture_jax.kinematics import normalize
  obs = normalize.observe(kp)
  bones, cam = fit.bones_and_camera()
  cams = objective.frame_cameras(cam, obs, bones, 'observed')
  m = jax.numpy.asarray(short.angles)
  n = len(kp)
  kw = dict(cost=np.zeros(n, np.float32), iterations=np.ones(n, np.int32),
            converged=np.zeros(n, bool), obs=obs, cam=cams, bones=bones, mode='full')
  np.testing.assert_array_equal(fit.finish(m, **kw).status, fit.NOT_CONVERGED)
  for tolerance, bound in (((3.0, np.inf), 3.0), ((np.inf, 0.01), 0.01 * short.trunk_px),
                           ((3.0, 0.01), np.minimum(3.0, 0.01 * short.trunk_px))):
    np.testing.assert_array_equal(
        fit.finish(m, **kw, tolerance=np.float32(tolerance)).status,
        np.where(short.reprojection_rmse <= bound, fit.OK, fit.NOT_CONVERGED))
