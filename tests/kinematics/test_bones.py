"""fit_sequence(estimate_bones=True): a subject's bones back from a clip.

Synthetic subjects (a 1.62 m body, each segment but the trunk scaled on its
own) seen by a 1080p camera at 3.5 m with 2 px noise over 64 frames of
smooth motion; the fits compile once per configuration, shared by the tests
('full', 64-frame clips).
"""

import numpy as np
import pytest

from gesture_jax.kinematics import body, camera, fit, fk, modes
from gesture_jax.kinematics import bones as bones_lib
from tests.kinematics.synthetic import pa_mpjpe_mm, random_poses, synthetic_frames

LO, HI = body.JOINT_LIMITS[:, 0], body.JOINT_LIMITS[:, 1]
FRAMES = 64
NOISE_PX = 2.0
REFERENCE = body.bone_lengths(1.62)  # the subject's height, Winter's proportions
FREE = [n for n in body.Bones._fields if n not in bones_lib.FIXED_SEGMENTS]
# The segments the data determine within 5 % (the head is a single
# keypoint on a two-angle joint: see bones.HELD_SEGMENTS).
MEASURED = [n for n in FREE if n not in bones_lib.HELD_SEGMENTS]


def motion(seed, t=FRAMES):
  """[t, 19] slow sinusoids over 60 % of each range, the trunk nearly upright."""
  rng = np.random.default_rng(seed)
  mid, half = (LO + HI) / 2, (HI - LO) / 2
  m = mid + 0.6 * half * np.sin(2 * np.pi * rng.uniform(0.2, 0.6, 19) * np.arange(t)[:, None] / 30 +
                                rng.uniform(0, 2 * np.pi, 19))
  m[:, [body.TRUNK_X, body.TRUNK_Y]] *= 0.3
  return m.astype(np.float32)


def subject(factors: dict) -> body.Bones:
  return body.Bones(*(v * factors.get(n, 1.0) for n, v in zip(body.Bones._fields, REFERENCE)))


def observe(angles, bones, seed):
  """BODY_25 keypoints [T, 25, 3] of the subject `bones` and its true joints [T, 14, 3]."""
  cam = camera.kinect_v2_camera(3.5, bones=bones)
  kp = synthetic_frames(angles, NOISE_PX, seed, cam=cam, bones=bones)
  return kp, np.asarray(fk.forward_kinematics(angles, bones))


def median_pa_mpjpe_mm(pred, gt):
  """Median over frames of the mean joint error after a similarity alignment."""
  return float(np.median(pa_mpjpe_mm(pred, gt)))


def relative(bones: body.Bones) -> np.ndarray:
  """Each free segment over the trunk (what a monocular fit can see), / REFERENCE's."""
  b = np.array([float(np.asarray(v).ravel()[0]) for v in bones])
  r = np.array(REFERENCE)
  i = body.Bones._fields.index('trunk')
  return (b / b[i]) / (r / r[i])


@pytest.fixture(scope='module')
def scaled_subject():
  rng = np.random.default_rng(7)
  factors = {n: float(rng.uniform(0.8, 1.2)) for n in FREE}
  factors['head_depth'] = float(rng.uniform(0.8, 1.2))  # kept fixed by the estimate
  truth = subject(factors)
  kp, joints = observe(motion(3), truth, seed=4)
  same = fit.fit_sequence(kp, mode='full', bones=truth)  # knowing the subject's bones
  fixed = fit.fit_sequence(kp, mode='full', bones=REFERENCE)
  est = fit.fit_sequence(kp, mode='full', bones=REFERENCE, estimate_bones=True)
  return dict(truth=truth, kp=kp, joints=joints, same=same, fixed=fixed, est=est)


def test_estimated_bones_recover_the_subject(scaled_subject):
  s = scaled_subject
  same, fixed, est = s['same'], s['fixed'], s['est']
  names = list(body.Bones._fields)
  want, got = relative(s['truth']), relative(est.bones)
  measured = [names.index(n) for n in MEASURED]
  # The fixed-bones fit is far off (the test would pass without estimating).
  assert np.max(np.abs(want[measured] - 1)) > 0.1
  np.testing.assert_allclose(got[measured], want[measured], rtol=0.05)
  # One set of bones for the whole clip, the trunk and head depth as given.
  for name, v in zip(names, est.bones):
    assert v.shape == (FRAMES,) and np.all(v == v[0]), name
  assert float(est.bones.trunk[0]) == pytest.approx(REFERENCE.trunk, rel=1e-6)
  assert float(est.bones.head_depth[0]) == pytest.approx(REFERENCE.head_depth, rel=1e-6)
  # 2D: back at the noise level of the same-bones fit; fixed bones are not.
  rmse = {
      k: float(np.median(r.reprojection_rmse))
      for k, r in (('same', same), ('fixed', fixed), ('est', est))
  }
  assert rmse['est'] <= 1.1 * rmse['same'] < rmse['fixed'] / 1.5, rmse
  # 3D: PA-MPJPE within 10 % of the same-bones fit.
  pa = {
      k: median_pa_mpjpe_mm(r.joints3d, s['joints'])
      for k, r in (('same', same), ('fixed', fixed), ('est', est))
  }
  assert pa['est'] <= 1.1 * pa['same'], pa
  assert pa['est'] < pa['fixed'], pa


def test_estimated_bones_fed_back_to_fit_pose_3d(scaled_subject):
  s = scaled_subject
  est = s['est']
  # Frame by frame (20 LM iterations each, as the sequence fit's frames get).
  again = fit.fit_pose_3d(s['kp'], mode='full', bones=est.bones, restart_above_px=None)
  for name, v in zip(body.Bones._fields, again.bones):
    np.testing.assert_array_equal(v, getattr(est.bones, name), err_msg=name)
  assert np.median(again.reprojection_rmse) <= 1.1 * np.median(est.reprojection_rmse)
  # 3D within 1.25x: the frame-by-frame and the sequence fits take different LM paths, whose
  # median over 64 frames moves with the CPU's rounding (20.4 and 22.5 mm on an AVX-512 EPYC).
  assert median_pa_mpjpe_mm(again.joints3d,
                            s['joints']) <= 1.25 * median_pa_mpjpe_mm(est.joints3d, s['joints'])
  # The default (adaptive) fit with them: within 1.5x the noise, like with the true bones.
  default = fit.fit_pose_3d(s['kp'], mode='full', bones=est.bones)
  assert np.mean(default.reprojection_rmse <= 1.5 * NOISE_PX) >= 0.9
  np.testing.assert_array_equal(
      default.status == fit.OK, default.reprojection_rmse
      <= fit.DEFAULT_TOLERANCE_TRUNK * default.trunk_px)
  # Another bones value reuses the compiled programs.
  programs = fit.PROGRAMS.max_programs
  fit.PROGRAMS.max_programs = 10**6
  try:
    before = len(fit.PROGRAMS)
    other = body.Bones(*(np.asarray(v) * 1.01 for v in est.bones))
    fit.fit_pose_3d(s['kp'], mode='full', bones=other)
    assert len(fit.PROGRAMS) == before
  finally:
    fit.PROGRAMS.max_programs = programs
  with pytest.raises(ValueError, match='one positive length'):
    fit.fit_pose_3d(s['kp'][:2], mode='full',
                    bones=body.Bones(*(np.array([v, 2 * v]) for v in REFERENCE)))


def test_bounds_hold_exactly():
  # +40 % arms and -40 % thighs: beyond the +-25 % bound, which they reach.
  truth = subject({'upper_arm': 1.4, 'forearm': 1.4, 'thigh': 0.6})
  kp, _ = observe(motion(5), truth, seed=6)
  est = fit.fit_sequence(kp, mode='full', bones=REFERENCE, estimate_bones=True)
  factors = bones_lib.factors_of([v[0] for v in est.bones], REFERENCE)
  names = list(body.Bones._fields)
  assert np.all(factors >= 1 - bones_lib.BOUND) and np.all(factors <= 1 + bones_lib.BOUND)
  for name, bound in (('upper_arm', 1.25), ('forearm', 1.25), ('thigh', 0.75)):
    assert factors[names.index(name)] == pytest.approx(bound, abs=1e-6), name


def test_scaled_and_clipped_factors():
  factors = np.array([1.3, 0.5, 1.1, 1.0, 0.9, 1.26, 0.74, 1.0, 2.0], np.float32)
  clipped = np.asarray(bones_lib.clip_factors(factors))
  # The fixed segments (trunk, head depth) stay at 1; the others within the bound.
  np.testing.assert_allclose(clipped, [1.0, 0.75, 1.1, 1.0, 0.9, 1.25, 0.75, 1.0, 1.0], atol=1e-6)
  assert clipped.min() >= 0.75 and clipped.max() <= 1.25
  b = bones_lib.scaled(REFERENCE, clipped)
  np.testing.assert_allclose(np.asarray(b), np.asarray(REFERENCE) * clipped, rtol=1e-6)
  np.testing.assert_allclose(bones_lib.factors_of(b, REFERENCE), clipped, rtol=1e-6)


def test_the_image_bounds_the_arms_from_below_only():
  """Why estimated arms stay short of the issue's 1.10x in 'upper'
  (`bones`: What a clip cannot show). Noiseless frames of the default body,
  fitted in one pass (one program): with the upper arms and forearms 20 %
  too long the fit reproduces the image as exactly as with the true ones
  (median 0.005 against 0.006 px: every arm angle has an image coordinate,
  and a longer arm turns into depth), yet its 3D pose is far off (64
  against 0.3 mm); 10 % too short, the arms no longer reach and the image
  says so (1.9 px)."""
  truth = random_poses(64, seed=40)
  kp = synthetic_frames(truth)
  upper = list(modes.MODES['upper'].keypoints)  # the legs are not fitted
  joints = np.asarray(fk.forward_kinematics(truth))[:, upper]
  rmse, pa = {}, {}
  for factor in (1.0, 0.9, 1.2):
    arms = body.bone_lengths(scale={'upper_arm': factor, 'forearm': factor})
    r = fit.fit_pose_3d(kp, mode='upper', bones=arms, restart_above_px=None)
    rmse[factor] = float(np.median(r.reprojection_rmse))
    # Joints of the fitted angles on the true body: the pose, not the lengths.
    pa[factor] = median_pa_mpjpe_mm(np.asarray(fk.forward_kinematics(r.angles))[:, upper], joints)
  assert rmse[1.0] < 0.05 and rmse[1.2] < 0.05, rmse
  assert rmse[0.9] > 1.0, rmse
  assert pa[1.0] < 2.0 and pa[1.2] > 30.0, pa
