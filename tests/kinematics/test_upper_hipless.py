"""Upper-body framing: 'upper' fits frames without usable hips (`normalize`'s upper-body reference).

The fits share few compiled programs: one fit_pose_3d 'upper' call on the
accuracy comparison's and the weak-hip case's frames together, fit_sequence
'upper' on a 32-frame clip (the pose3d CLI's chunk), 'lower' and 'full' on 8
frames.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax.kinematics import body, camera, fit, fk, modes, normalize, objective, starts
from gesture_jax.pose import skeleton
from tests.kinematics.synthetic import (body25, pa_mpjpe_mm, random_poses, smooth_motion,
                                        synthetic_frames, without_hips)

K = body.Keypoint
# The upper-body joints compared in 3D (the 'upper' keypoints without the hips).
UPPER_JOINTS = [k for k in modes.MODES['upper'].keypoints if k not in (K.RHIP, K.LHIP)]
BATCH = 256

observe_upper = jax.jit(lambda kp: normalize.observe(kp, hips_optional=True))
observe_hips = jax.jit(normalize.observe)

# -------------------------------------------------------- normalization --


def test_upper_reference_hand_computed():
  # Neck (120, 100); shoulders 25 and 35 px from it, the nose 5 px: the
  # scale is sqrt((25^2 + 35^2 + 5^2) / 3) = 25.
  kp = body25({
      skeleton.NECK: (120, 100, 1.0),
      skeleton.RSHOULDER: (95, 100, 0.9),
      skeleton.LSHOULDER: (155, 100, 0.9),
      skeleton.NOSE: (123, 96, 0.8),
      skeleton.LWRIST: (160, 150, 0.5),
      skeleton.RHIP: (100, 200, 0.2),  # weak: counts as missing
      skeleton.LHIP: (140, 200, 0.9),  # one hip and no MidHip: no hip centre
  })
  obs = observe_upper(kp)
  assert bool(obs.fittable) and bool(obs.upper_reference)
  np.testing.assert_allclose(obs.anchor, [120, 100])
  assert float(obs.scale) == pytest.approx(25.0)
  assert float(obs.weight[K.RHIP]) == 0 and float(obs.weight[K.LHIP]) == pytest.approx(0.9)
  # Model anchor (10, 20), scale 50: twice the observed offsets from the neck.
  p = normalize.normalize(obs, jnp.asarray([10.0, 20.0]), jnp.asarray(50.0))
  np.testing.assert_allclose(p[K.LWRIST], [10 + 2 * 40, 20 + 2 * 50])
  np.testing.assert_allclose(p[K.NECK], [10, 20])
  np.testing.assert_allclose(p[K.NOSE], [10 + 2 * 3, 20 - 2 * 4])
  np.testing.assert_allclose(p[K.RWRIST], [10, 20])  # missing: on the anchor
  # The model side: neck (0, 0), shoulders (+-40, 0), nose (0, -10) ->
  # sqrt((1600 + 1600 + 100) / 3); the model's hips do not enter.
  model = np.zeros((14, 2), np.float32)
  model[K.RSHOULDER], model[K.LSHOULDER], model[K.NOSE] = (-40, 0), (40, 0), (0, -10)
  model[K.RHIP], model[K.LHIP] = (-30, 300), (30, 300)
  anchor, scale = normalize.model_frame(jnp.asarray(model), obs)
  np.testing.assert_allclose(anchor, [0, 0])
  assert float(scale) == pytest.approx(np.sqrt(3300 / 3), rel=1e-6)
  # Its metric size (rest pose, frontal): RMS of shw, shw, head height.
  b = body.DEFAULT_BONES
  assert float(normalize.reference_size_m(obs, b)) == pytest.approx(
      np.sqrt((2 * b.shoulder_half_width**2 + b.head_height**2) / 3), rel=1e-6)
  # Without `hips_optional` ('lower', 'full') any detected hip counts, and
  # a frame without a hip centre is not fittable.
  assert bool(observe_hips(kp).fittable) and observe_hips(kp).upper_reference is None
  kp[[skeleton.RHIP, skeleton.LHIP]] = 0.0
  assert bool(observe_upper(kp).fittable) and not bool(observe_hips(kp).fittable)


@pytest.mark.parametrize(
    'change,fittable,upper',
    [
        ({}, True, False),  # good hips: the hip reference
        ({skeleton.RHIP: (100, 200, 0.29)}, True, False),  # MidHip stands in for the weak hip
        ({skeleton.RHIP: (100, 200, 0.29), skeleton.MIDHIP: (120, 200, 0.1)}, True, True),
        ({skeleton.NOSE: (0, 0, 0)}, True, False),
        ({skeleton.RHIP: (0, 0, 0), skeleton.MIDHIP: (0, 0, 0)}, True, True),
        ({skeleton.RHIP: (0, 0, 0), skeleton.MIDHIP: (0, 0, 0), skeleton.NOSE:
            (0, 0, 0)}, True, True),  # the two shoulders
        ({
            skeleton.RHIP: (0, 0, 0), skeleton.MIDHIP: (0, 0, 0), skeleton.NOSE:
                (0, 0, 0), skeleton.LSHOULDER: (0, 0, 0)
        }, False, False),  # one distance is not enough
        ({skeleton.RHIP: (0, 0, 0), skeleton.MIDHIP: (0, 0, 0), skeleton.NECK:
            (0, 0, 0)}, False, False),  # no neck
    ])
def test_which_reference(change, fittable, upper):
  frame = {
      skeleton.NECK: (120, 100, 1.0), skeleton.RSHOULDER: (95, 100, 0.9), skeleton.LSHOULDER:
          (145, 100, 0.9), skeleton.NOSE: (120, 80, 0.8), skeleton.RHIP: (100, 200, 0.9),
      skeleton.LHIP: (140, 200, 0.9), skeleton.MIDHIP: (120, 200, 0.9)
  }
  obs = observe_upper(body25({**frame, **change}))
  assert bool(obs.fittable) == fittable and bool(obs.upper_reference) == upper
  for leaf in obs:
    assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
  if fittable and not upper:
    np.testing.assert_allclose(obs.anchor, obs.hip)
    assert float(obs.scale) == float(obs.trunk) == pytest.approx(100.0)


def test_model_frame_measures_the_observed_reference():
  """Noiseless frames seen by the virtual camera itself: per frame, the
  model's reference (from `obs`) is exactly the observed one, for a batch
  that mixes both references and different scale keypoints."""
  cam = camera.default_camera()
  angles = random_poses(8, seed=3)
  uv = np.asarray(camera.project(fk.forward_kinematics(angles), cam.K, cam.R, cam.t))
  kp = np.zeros((8, 25, 3), np.float32)
  kp[:, body.BODY25_INDEX, :2], kp[:, body.BODY25_INDEX, 2] = uv, 0.9
  kp[4:] = without_hips(kp[4:])
  kp[6:, skeleton.NOSE] = 0.0  # the scale from the shoulders only
  obs = observe_upper(kp)
  np.testing.assert_array_equal(obs.upper_reference, [False] * 4 + [True] * 4)
  anchor, scale = normalize.model_frame(jnp.asarray(uv), obs)
  np.testing.assert_allclose(anchor, obs.anchor, atol=1e-3)
  np.testing.assert_allclose(scale, obs.scale, rtol=1e-5)
  np.testing.assert_allclose(anchor[4:], uv[4:, K.NECK], atol=1e-3)
  # The normalized observation is then the model projection itself.
  seen = np.asarray(obs.weight) > 0
  target = np.asarray(normalize.normalize(obs, anchor, scale))
  np.testing.assert_allclose(target[seen], uv[seen], atol=1e-2)
  # The hip-less scale differs from the trunk length: a model measured with
  # the hip reference would not match these frames.
  _, trunk = normalize.model_frame(jnp.asarray(uv))
  assert np.all(np.abs(np.asarray(trunk)[4:] / np.asarray(scale)[4:] - 1) > 0.2)


def test_normalization_round_trip():
  """denormalize(normalize(x)) == x at the detected keypoints, both references."""
  rng = np.random.default_rng(5)
  kp = synthetic_frames(random_poses(64, seed=6), noise_px=3.0, seed=7)
  kp[:, :, :2] = kp[:, :, :2] * rng.uniform(0.3, 3.0,
                                            (64, 1, 1)) + rng.uniform(-500, 500, (64, 1, 2))
  kp[32:] = without_hips(kp[32:])
  kp[48:, skeleton.NOSE] = 0.0
  kp[..., 2] = np.where(rng.random((64, 25)) < 0.1, 0.0, kp[..., 2])  # some dropped
  obs = observe_upper(kp)
  fittable = np.asarray(obs.fittable)
  assert np.all(np.asarray(obs.upper_reference)[32:][fittable[32:]])
  assert fittable.sum() > 50
  anchor = jnp.asarray(rng.uniform(0, 1000, (64, 2)), jnp.float32)
  scale = jnp.asarray(rng.uniform(20, 300, 64), jnp.float32)
  back = np.asarray(
      normalize.denormalize(normalize.normalize(obs, anchor, scale), obs, anchor, scale))
  seen = np.asarray(obs.weight) > 0
  np.testing.assert_allclose(back[seen], np.asarray(obs.xy)[seen], rtol=1e-5, atol=1e-2)


def test_observed_distance_without_hips():
  """The virtual camera of a hip-less frame of the rest pose lands at the
  observing camera's distance (3 m): the upper-body scale against its metric
  size. (Not exact: the nose is nearer the camera than the neck.)"""
  kp = without_hips(synthetic_frames(np.zeros((2, 19), np.float32)))
  kp[1, skeleton.NOSE] = 0.0
  obs = observe_upper(kp)
  assert np.all(obs.upper_reference)
  bones, cam = fit.bones_and_camera()
  cams = objective.frame_cameras(cam, obs, bones, 'observed')
  distance = np.asarray(camera.camera_centre(cams))[:, 0]
  np.testing.assert_allclose(distance, 3.0, rtol=0.03)
  np.testing.assert_allclose(distance[1], 3.0, rtol=1e-4)  # shoulders only: exact
  # Hand-computed: D = f * size_m / size_px.
  moved = camera.at_observed_distance(cam, jnp.asarray([100.0]), size_m=jnp.asarray([0.2]))
  np.testing.assert_allclose(camera.camera_centre(moved)[:, 0], cam.focal * 0.2 / 100, rtol=1e-6)


def test_analytic_jacobian_with_the_upper_reference():
  kp = without_hips(synthetic_frames(random_poses(2, seed=11), noise_px=3.0))
  kp[1, skeleton.NOSE] = 0.0
  obs = observe_upper(kp)
  assert np.all(obs.upper_reference)
  bones, cam = fit.bones_and_camera()
  cams = objective.frame_cameras(cam, obs, bones, 'observed')
  spec = modes.MODES['upper']
  m = jnp.asarray(random_poses(2, seed=12, spread=0.8))

  # Frames as arguments: one compile of each for both frames.
  def residuals(free, mm, o, c):
    return objective.residuals(modes.with_free(mm, spec.angles, free), o, c, bones, spec.keypoints)

  analytic = jax.jit(lambda mm, o, c: objective.residuals_and_jacobian(
      mm, o, c, bones, spec.keypoints, spec.angles))
  autodiff = jax.jit(jax.jacfwd(residuals))
  for i in range(2):
    o, c = jax.tree.map(lambda x, i=i: x[i], (obs, cams))
    r, jac = analytic(m[i], o, c)
    free = m[i][jnp.asarray(spec.angles)]
    np.testing.assert_allclose(r, residuals(free, m[i], o, c), atol=1e-6)
    np.testing.assert_allclose(jac, autodiff(free, m[i], o, c), atol=2e-6)


def test_rest_prior_only_on_hipless_frames():
  """The rest prior's residuals w / f * angle (objective.UPPER_REST_PRIOR_PX)
  on frames with the upper-body reference, 0 on the others of 'upper', none
  at all without `hips_optional`; a hip-less fit pays for the head's tilt."""
  truth = random_poses(2, seed=14)
  kp = synthetic_frames(truth)
  kp[1] = without_hips(kp[1])
  obs = observe_upper(kp)
  focal = jnp.float32(1000.0)
  spec = modes.MODES['upper']
  for i, on in ((0, 0.0), (1, 1.0)):
    o = jax.tree.map(lambda x, i=i: x[i], obs)
    angles, k = objective.rest_prior(o, spec.angles, focal)
    assert angles == (body.TRUNK_Z, body.NECK_X, body.NECK_Y)
    np.testing.assert_allclose(
        k,
        on * np.array([objective.UPPER_REST_PRIOR_PX[a] for a in angles]) / 1000.0, rtol=1e-6)
  assert objective.rest_prior(observe_hips(kp[0]), spec.angles, focal) is None
  assert objective.rest_prior(jax.tree.map(lambda x: x[1], obs), modes.MODES['upper'].angles[5:],
                              focal) is None  # no prior angle free
  # The solve's objective (LM's cost, 1/2 |r|^2) carries it: at the true
  # poses (noiseless frames, zero iterations), the hip-less frame's cost is
  # the prior's alone.
  bones, cam = fit.bones_and_camera()
  cams = objective.frame_cameras(cam, obs, bones, 'observed')
  solve = jax.jit(lambda o, m, c: objective.solve(o, m, m[None], m, None, c, bones, mode='upper',
                                                  solver='lm', max_iterations=0)[1])
  data_cost = jax.jit(
      lambda o, m, c: 0.5 * jnp.sum(objective.residuals(m, o, c, bones, spec.keypoints)**2))
  for i in range(2):
    o, c = jax.tree.map(lambda x, i=i: x[i], (obs, cams))
    m = jnp.asarray(truth[i])
    cost, data = float(solve(o, m, c)), float(data_cost(o, m, c))
    extra = 0.5 * sum((objective.UPPER_REST_PRIOR_PX[a] / float(c.focal) * float(m[a]))**2
                      for a in (body.TRUNK_Z, body.NECK_X, body.NECK_Y))
    assert data < 0.05 * extra
    assert float(cost) == pytest.approx(data + i * extra, rel=1e-4, abs=1e-3 * extra)


# ------------------------------------------------------------------ fits --


def test_closed_form_start_without_hips():
  """The closed-form guesses of hip-less frames: the trunk's turn from the
  shoulders' width against the upper-body scale, the arms from the neck
  (measured medians: 0.08 rad turn, 0.14 rad arm error; 0.001 and 0.02 with
  hips; 0.49 for the neutral pose)."""
  truth = random_poses(64, seed=8)
  kp = without_hips(synthetic_frames(truth))
  obs = observe_upper(kp)
  assert np.all(obs.upper_reference)
  bones, cam = fit.bones_and_camera()
  cams = objective.frame_cameras(cam, obs, bones, 'observed')
  neutral = jnp.asarray(modes.NEUTRAL_ANGLES)
  guesses = np.asarray(
      jax.jit(jax.vmap(lambda o, c: starts.initial_guesses(o, bones, neutral, c)))(obs, cams))
  assert np.all(np.isfinite(guesses))
  # Guess 0 or its mirror 1 has the turn's sign right.
  yaw_err = np.minimum(np.abs(guesses[:, 0, body.TRUNK_Z] - truth[:, body.TRUNK_Z]),
                       np.abs(guesses[:, 1, body.TRUNK_Z] - truth[:, body.TRUNK_Z]))
  assert np.median(yaw_err) < 0.15
  arms = list(body.ARM_ANGLES)
  err = np.min(np.abs(guesses[:, :, arms] - truth[:, None, arms]).mean(-1), axis=1)
  assert np.median(err) < 0.25
  assert np.median(np.abs(modes.NEUTRAL_ANGLES[arms] - truth[:, arms]).mean(-1)) > 0.4


# The weak-hip frames of `test_weak_hips_count_as_missing`: the first WEAK
# frames with their hips displaced, at confidence 0.1 and at 0.9.
WEAK = 8
HIPS = [skeleton.RHIP, skeleton.LHIP, skeleton.MIDHIP]


@pytest.fixture(scope='module')
def with_and_without_hips():
  """The test frames with hips, without, with weak and with strong displaced
  hips, fitted in one fit_pose_3d call (one set of compiled programs)."""
  truth = random_poses(BATCH, seed=40)
  kp = synthetic_frames(truth, noise_px=2.0, seed=41)
  displaced = kp[:WEAK].copy()
  displaced[:, HIPS, :2] += [60.0, -40.0]
  weak = displaced.copy()
  weak[:, HIPS, 2] = 0.1
  r = fit.fit_pose_3d(np.concatenate([kp, without_hips(kp), weak, displaced]), mode='upper')
  part = lambda start, n: jax.tree.map(lambda a: a[start:start + n], r)  # noqa: E731
  return dict(truth=truth, hips=part(0, BATCH), hipless=part(BATCH, BATCH),
              weak=part(2 * BATCH, WEAK), strong=part(2 * BATCH + WEAK, WEAK))


def upper_error_mm(res, truth):
  joints = np.asarray(fk.forward_kinematics(truth), np.float64)[:, UPPER_JOINTS]
  return pa_mpjpe_mm(np.asarray(res.joints3d, np.float64)[:, UPPER_JOINTS], joints)


def test_upper_fits_without_hips(with_and_without_hips):
  """Every hip-less frame is fitted, to the noise level in the image; in 3D
  the hips are missed. Without them the image leaves the trunk's turn
  against the head's tilt and nod open (`normalize`: What the hips carry;
  `objective.UPPER_REST_PRIOR_PX` decides it): measured here 1.45x the
  upper-body PA-MPJPE of the same frames with hips (45 against 31 mm)
  without that prior, 1.32x (41 mm) with it, hence the bound 1.4x (the
  issue's 1.2x is not reached: an information limit, not the search. From
  the true poses the fit drifts to 28.1 against 13.4 mm, 2.1x; with Trunk
  Z, Neck X and Neck Y held at the truth it reaches 12.0 against 10.1 mm,
  1.19x; `normalize`: What the hips carry)."""
  f = with_and_without_hips
  truth, hips, hipless = f['truth'], f['hips'], f['hipless']
  assert np.all(hips.status != fit.NOT_FITTABLE) and np.all(hipless.status != fit.NOT_FITTABLE)
  err_hips, err_hipless = upper_error_mm(hips, truth), upper_error_mm(hipless, truth)
  assert err_hipless.mean() <= 1.4 * err_hips.mean(), (err_hipless.mean(), err_hips.mean())
  assert np.median(hipless.reprojection_rmse) < 1.5  # 2 px noise, 13 angles on 16 coordinates
  # Not the neutral pose's error: the fit did recover the arms.
  neutral = np.broadcast_to(fit.NEUTRAL_ANGLES, truth.shape)
  assert err_hipless.mean() < 0.5 * pa_mpjpe_mm(
      np.asarray(fk.forward_kinematics(neutral), np.float64)[:, UPPER_JOINTS],
      np.asarray(fk.forward_kinematics(truth), np.float64)[:, UPPER_JOINTS]).mean()
  assert np.all(np.isfinite(hipless.projected)) and np.abs(hipless.projected).max() > 100


def test_weak_hips_count_as_missing(with_and_without_hips):
  """Hips at confidence 0.1, displaced 60 px: the fit is the hip-less one;
  at confidence 0.9 the same displaced hips pull the fit elsewhere."""
  f = with_and_without_hips
  weak, strong = f['weak'], f['strong']
  hipless = jax.tree.map(lambda a: a[:WEAK], f['hipless'])
  np.testing.assert_array_equal(weak.angles, hipless.angles)
  np.testing.assert_array_equal(weak.reprojection_rmse, hipless.reprojection_rmse)
  np.testing.assert_array_equal(weak.status, hipless.status)
  truth = f['truth'][:WEAK]
  assert upper_error_mm(strong, truth).mean() > 1.5 * upper_error_mm(hipless, truth).mean()


def test_lower_and_full_need_the_hips():
  kp = synthetic_frames(random_poses(8, seed=13))
  kp[4:] = without_hips(kp[4:])
  kp[2, [skeleton.RHIP, skeleton.LHIP, skeleton.MIDHIP], 2] = 0.1  # weak but detected
  for mode in ('lower', 'full'):
    r = fit.fit_pose_3d(kp, mode=mode, restart_above_px=None)  # one program each
    np.testing.assert_array_equal(r.status[4:], fit.NOT_FITTABLE)
    assert np.all(r.status[:4] != fit.NOT_FITTABLE)
    np.testing.assert_array_equal(np.asarray(r.projected)[4:], 0.0)


def test_fit_sequence_when_the_hips_leave_the_picture():
  """A clip (as `gesture-jax pose3d` fits it: 32 frames, its chunk) whose
  subject comes close: from frame 8 on the hips are gone; every frame with a
  person is fitted."""
  t = 32
  truth = smooth_motion(t, seed=9)
  kp = synthetic_frames(truth, noise_px=2.0, seed=10)
  kp[8:] = without_hips(kp[8:])
  kp[15] = 0.0  # nobody
  r = fit.fit_sequence(kp, mode='upper')
  status = np.asarray(r.status)
  assert status[15] == fit.NOT_FITTABLE
  assert np.all(np.delete(status, 15) != fit.NOT_FITTABLE)
  assert np.median(np.delete(np.asarray(r.reprojection_rmse), 15)) < 2.5
  for leaf in r:
    assert np.all(np.isfinite(np.asarray(leaf, np.float64)))


# ---------------------------------------------------- what the image shows --


def _normalized_image(uv, keypoints, hips):
  """uv [n, 14, 2] moved and scaled as `normalize` frames it (the hip
  reference, or the upper-body one), in pixels of the first argument's scale."""
  if hips:
    anchor = 0.5 * (uv[:, K.RHIP] + uv[:, K.LHIP])
    scale = np.linalg.norm(uv[:, K.NECK] - anchor, axis=-1)
  else:
    anchor = uv[:, K.NECK]
    offsets = uv[:, list(normalize.UPPER_SCALE_KEYPOINTS)] - anchor[:, None]
    scale = np.sqrt((offsets**2).sum(-1).mean(-1))
  return ((uv - anchor[:, None]) / scale[:, None, None])[:, keypoints], scale


def test_without_hips_the_image_leaves_a_direction_open():
  """Why the hip-less fit stays above the issue's 1.2x (`normalize`: What the
  hips carry), shown on the model with no fit involved. At the true poses of
  noiseless hip-less frames, the objective's Jacobian over the 13 'upper'
  angles has an exact null direction (the forward bend, which the shoulders
  and the nod make up for) and a second one of gain ~0.6 px/rad (the
  trunk's turn with the head's tilt and nod and the arms). A 0.3 rad step
  along it moves the hip-less image by 0.85 px RMS (median; under the 2 px
  noise the fit sees) but the upper joints by ~12 mm in 3D after Procrustes:
  the size of the measured gap (41 against 31 mm). With hips the same step
  moves the image 4.4 px, which the fit does see."""
  n, step = 64, 0.3
  spec = modes.MODES['upper']
  truth = random_poses(n, seed=40)
  obs = observe_upper(without_hips(synthetic_frames(truth)))
  bones, cam = fit.bones_and_camera()
  cams = objective.frame_cameras(cam, obs, bones, 'observed')
  jac = jax.jit(
      jax.vmap(lambda m, o, c: objective.residuals_and_jacobian(m, o, c, bones, spec.keypoints, spec
                                                                .angles)[1]))
  gains = np.asarray(jac(jnp.asarray(truth), obs, cams), np.float64) * np.asarray(
      cams.focal, np.float64)[:, None, None]  # [n, 2K, 13] pixels per radian
  _, s, vt = np.linalg.svd(gains)
  assert np.median(s[:, -1]) < 1e-3  # the forward bend
  assert np.median(s[:, -2]) < 1.0 < 4.0 < np.median(s[:, -3])
  direction = vt[:, -2]
  # The turn and the head carry a real part of it (the arms the rest).
  assert np.median(np.linalg.norm(direction[:, [2, 3, 4]], axis=-1)) > 0.25
  moved = truth.copy()
  moved[:, list(spec.angles)] += step * direction.astype(np.float32)
  moved = np.clip(moved, body.JOINT_LIMITS_F32[:, 0], body.JOINT_LIMITS_F32[:, 1])
  seen, seen_moved = (
      synthetic_frames(m)[:, body.BODY25_INDEX, :2].astype(np.float64) for m in (truth, moved))
  shift = {}
  for hips, keypoints in ((False, UPPER_JOINTS), (True, list(spec.keypoints))):
    (a, scale), (b, _) = (_normalized_image(uv, keypoints, hips) for uv in (seen, seen_moved))
    shift[hips] = np.sqrt(((b - a)**2).sum(-1).mean(-1)) * scale
  moved_3d = pa_mpjpe_mm(
      *(np.asarray(fk.forward_kinematics(m), np.float64)[:, UPPER_JOINTS] for m in (moved, truth)))
  assert np.median(shift[False]) < 1.0  # under the noise
  assert np.median(shift[True]) > 3.0
  assert np.median(moved_3d) > 9.0  # yet the body moved
