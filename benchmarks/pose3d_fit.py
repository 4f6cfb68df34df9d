"""Monocular 3D pose fit (thesis ch. 5) on synthetic ground truth, with a SciPy baseline.

The thesis reports ~14 ms per frame and qualitative results only (ch. 5.7).
This script measures, on poses drawn uniformly within the Table 5.1 limits
and seen by a realistic 1080p camera (Kinect V2 colour intrinsics, 3-4.5 m
away, near neck height, up to 0.3 m off-centre), with 2 px Gaussian noise on
every coordinate and 5 % of the keypoints dropped (confidence 0):

  * per mode and solver: 2D reprojection RMSE (px, RMS over x and y, against
    the noisy input and against the clean projection), 3D MPJPE and
    PA-MPJPE (mm, over the mode's keypoints, hip-centred body frame; PA =
    after a similarity Procrustes alignment), the fraction of fittable
    frames that end OK, the fraction within 1.5x the noise (RMSE <= 3 px),
    single-frame latency (ms, after compile) and batched throughput; rows:
    LM (default budget of 20 iterations), LM with 10 and 3 iterations, LM
    refitting the frames whose fit is worse than 3 px (``restart_above_px``:
    round 1 from their limb alternatives, round 2 from the mirrored trunk)
    with the default budget, then with a 3-iteration first pass and
    8-iteration restarts (``restart_iterations``; round 1 only, then both
    rounds), LM with 3 extra starts on every frame, the short restart
    setting with 3 extra starts per restart, then BFGS;
  * the same objective (a NumPy re-implementation of FK, projection and the
    ch. 5.4 normalization, checked against the JAX one) solved by
    scipy.optimize L-BFGS-B with its finite-difference gradient, from the
    same closed-form start, on a subset, with the speed ratio;
  * fit_sequence on smooth synthetic motion: iterations per frame and
    frame-to-frame jitter (mean |delta joints3d|) against independent fits.

Usage::

    PYTHONPATH=. python benchmarks/pose3d_fit.py [--num 1000] [--scipy-num 100] [--json PATH]

``--json PATH`` also writes the printed ratios as a table
(``benchmarks/table.py``): ours (LM) against SciPy, and the scaled-bone
subjects' fits against the fixed and the true bones; the per-row figures
of the first section are in the details.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from gesture_jax.kinematics import body, camera, fit, fk, normalize, objective
from gesture_jax.kinematics import bones as bones_lib
from gesture_jax.pose import skeleton

import table

SECTIONS = ('frames', 'scipy', 'sequences', 'bones')
NOISE_PX = 2.0
RESTART_PX = 1.5 * NOISE_PX  # adaptive multi-start: restart frames fitting worse than this
DROP = 0.05
GOAL_BATCHED_MS, GOAL_SINGLE_MS, GOAL_WITHIN = 0.1, 2.0, 0.95
LO, HI = body.JOINT_LIMITS[:, 0].astype(np.float64), body.JOINT_LIMITS[:, 1].astype(np.float64)

# ------------------------------------------------------------------ data --


def random_cameras(rng, n):
  """Per-frame 1080p cameras facing the subject: [n] Camera."""
  b = body.DEFAULT_BONES
  dist = rng.uniform(3.0, 4.5, n)
  height = b.trunk + rng.uniform(-0.15, 0.15, n)
  lateral = rng.uniform(-0.3, 0.3, n)
  cams = [camera.kinect_v2_camera(d, h, side) for d, h, side in zip(dist, height, lateral)]
  return camera.Camera(*(jnp.stack(x) for x in zip(*cams)))


def observe(angles, cams, rng, drop=DROP, bones=body.DEFAULT_BONES):
  """BODY_25 keypoints [n, 25, 3] of `angles` seen by `cams`, noisy, some dropped."""
  joints = fk.forward_kinematics(jnp.asarray(angles, jnp.float32), bones)
  clean = np.asarray(camera.project(joints, cams.K, cams.R, cams.t), np.float64)
  n = angles.shape[0]
  kp = np.zeros((n, 25, 3), np.float32)
  idx = list(body.BODY25_INDEX)
  kp[:, idx, :2] = clean + rng.normal(0, NOISE_PX, clean.shape)
  mid = 0.5 * (clean[:, body.Keypoint.RHIP] + clean[:, body.Keypoint.LHIP])
  kp[:, skeleton.MIDHIP, :2] = mid + rng.normal(0, NOISE_PX, mid.shape)
  kp[:, idx + [skeleton.MIDHIP], 2] = rng.uniform(0.5, 1.0, (n, 15))
  dropped = rng.random((n, 25)) < drop
  kp[dropped] = 0.0
  return kp, clean, np.asarray(joints, np.float64)


def smooth_motion(rng, t, fps=30.0):
  """[t, 19] angles: each a slow sinusoid within its limits (trunk nearly upright)."""
  mid, half = (LO + HI) / 2, (HI - LO) / 2
  phase = rng.uniform(0, 2 * np.pi, 19)
  freq = rng.uniform(0.1, 0.4, 19)
  amp = rng.uniform(0.3, 0.8, 19)
  m = mid + amp * half * np.sin(2 * np.pi * freq * np.arange(t)[:, None] / fps + phase)
  return m.astype(np.float32)


# --------------------------------------------------------------- metrics --


def procrustes_aligned(pred, gt):
  """pred [n, k, 3] aligned to gt by a similarity transform (per frame)."""
  mp, mg = pred.mean(1, keepdims=True), gt.mean(1, keepdims=True)
  p, g = pred - mp, gt - mg
  u, s, vt = np.linalg.svd(np.einsum('nki,nkj->nij', p, g))
  d = np.sign(np.linalg.det(np.einsum('nij,njk->nik', u, vt)))
  s[:, -1] *= d
  u[:, :, -1] *= d[:, None]
  rot = np.einsum('nij,njk->nik', u, vt)
  scale = s.sum(1) / np.maximum((p**2).sum((1, 2)), 1e-12)
  return scale[:, None, None] * np.einsum('nki,nij->nkj', p, rot) + mg


def metrics(res, kp, clean, gt3d, mode):
  keys = list(fit.MODES[mode].keypoints)
  obs = normalize.observe(kp)
  fittable = np.asarray(obs.fittable)
  status = np.asarray(res.status)
  proj = np.asarray(res.projected, np.float64)[:, keys]
  seen = np.asarray(obs.weight)[:, keys] > 0
  rmse_obs = np.asarray(res.reprojection_rmse)
  err = ((proj - clean[:, keys])**2).sum(-1)
  rmse_clean = np.sqrt((err * seen).sum(-1) / np.maximum(2 * seen.sum(-1), 1))
  pred = np.asarray(res.joints3d, np.float64)[:, keys]
  gt = gt3d[:, keys]
  mpjpe = 1000 * np.linalg.norm(pred - gt, axis=-1).mean(-1)
  pa = 1000 * np.linalg.norm(procrustes_aligned(pred, gt) - gt, axis=-1).mean(-1)
  f = fittable
  return {
      'fittable': f.mean(),
      'rmse_med': np.median(rmse_obs[f]),
      'rmse_mean': rmse_obs[f].mean(),
      'rmse_clean_med': np.median(rmse_clean[f]),
      'mpjpe': np.median(mpjpe[f]),
      'mpjpe_mean': mpjpe[f].mean(),
      'pa_mpjpe': np.median(pa[f]),
      'ok': (status[f] == fit.OK).mean(),
      'within': (rmse_obs[f] <= 1.5 * NOISE_PX).mean(),
      'iters': np.asarray(res.iterations)[f].mean(),
  }


def block(res):
  jax.block_until_ready(res)
  return res


def timed(fn, repeats=1):
  best = np.inf
  out = None
  for _ in range(repeats):
    t0 = time.perf_counter()
    out = block(fn())
    best = min(best, time.perf_counter() - t0)
  return out, best


# ------------------------------------------------------- NumPy reference --


def _rx(a):
  c, s = np.cos(a), np.sin(a)
  return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def numpy_fk(m, b=body.DEFAULT_BONES):
  """The FK of `gesture_jax.kinematics.fk`, written with plain rotation matrices."""
  kp = body.Keypoint
  root = _rz(m[body.TRUNK_Z])
  spine = root @ _rx(m[body.TRUNK_X]) @ _ry(m[body.TRUNK_Y])
  neck = spine @ [0, 0, b.trunk]
  out = np.zeros((14, 3))
  out[kp.NECK] = neck
  out[kp.NOSE] = neck + spine @ _rx(m[body.NECK_X]) @ _ry(
      m[body.NECK_Y]) @ [b.head_depth, 0, b.head_height]
  for side, (s, e, w), (ax, ay, az, ae) in ((1, (kp.LSHOULDER, kp.LELBOW, kp.LWRIST),
                                             (body.LSHOULDER_X, body.LSHOULDER_Y, body.LSHOULDER_Z,
                                              body.LELBOW_X)),
                                            (-1, (kp.RSHOULDER, kp.RELBOW, kp.RWRIST),
                                             (body.RSHOULDER_X, body.RSHOULDER_Y, body.RSHOULDER_Z,
                                              body.RELBOW_X))):
    out[s] = neck + spine @ [0, side * b.shoulder_half_width, 0]
    arm = spine @ _rx(side * m[ax]) @ _ry(-m[ay]) @ _rz(m[az])
    out[e] = out[s] + arm @ [0, 0, -b.upper_arm]
    out[w] = out[e] + arm @ _rx(side * m[ae]) @ [0, 0, -b.forearm]
  for side, (h, k, a), (ax, ay, ak) in ((1, (kp.LHIP, kp.LKNEE, kp.LANKLE),
                                         (body.LHIP_X, body.LHIP_Y, body.LKNEE_Y)),
                                        (-1, (kp.RHIP, kp.RKNEE, kp.RANKLE),
                                         (body.RHIP_X, body.RHIP_Y, body.RKNEE_Y))):
    out[h] = root @ [0, side * b.hip_half_width, 0]
    leg = root @ _rx(side * m[ax]) @ _ry(-m[ay])
    out[k] = out[h] + leg @ [0, 0, -b.thigh]
    out[a] = out[k] + leg @ _ry(m[ak]) @ [0, 0, -b.shank]
  return out


def numpy_objective(free_values, base, free, xy, weight, obs_hip, obs_trunk, K, R, t, keys):
  """E(m) of `fit` (ch. 5.2-5.5) in NumPy float64."""
  m = base.copy()
  m[free] = free_values
  uvw = (K @ (R @ numpy_fk(m).T + t[:, None])).T
  p = uvw[:, :2] / uvw[:, 2:]
  hip = 0.5 * (p[body.Keypoint.RHIP] + p[body.Keypoint.LHIP])
  trunk = np.linalg.norm(p[body.Keypoint.NECK] - hip)
  target = (xy - obs_hip) * (trunk / obs_trunk) + hip
  r = (p[keys] - target[keys]) * np.sqrt(weight[keys])[:, None] / K[0, 0]
  return 0.5 * np.sum(r * r)


def scipy_baseline(kp, starts, cams, mode, limit):
  """L-BFGS-B (finite-difference gradient) per frame; returns angles, seconds/frame."""
  spec = fit.MODES[mode]
  free, keys = list(spec.angles), list(spec.keypoints)
  obs = jax.tree.map(np.asarray, normalize.observe(kp))
  bounds = list(zip(LO[free], HI[free]))
  out, elapsed, count = [], 0.0, 0
  for i in range(min(limit, kp.shape[0])):
    base = np.asarray(starts[i], np.float64)
    if not obs.fittable[i]:
      out.append(base)
      continue
    args = (base, free, obs.xy[i].astype(np.float64), obs.weight[i].astype(np.float64),
            obs.hip[i].astype(np.float64), float(obs.trunk[i]),
            *(np.asarray(x[i], np.float64) for x in cams), keys)
    t0 = time.perf_counter()
    sol = scipy.optimize.minimize(numpy_objective, base[free], args=args, method='L-BFGS-B',
                                  bounds=bounds, options={'maxiter': 500})
    elapsed += time.perf_counter() - t0
    count += 1
    m = base.copy()
    m[free] = sol.x
    out.append(m)
  return np.stack(out), elapsed / max(count, 1)


def check_numpy_reference(kp, cams, mode):
  """Max |E_numpy - E_jax| / E at a few poses (a mismatch would void the baseline)."""
  spec = fit.MODES[mode]
  free, keys = list(spec.angles), list(spec.keypoints)
  obs = normalize.observe(kp[:5])
  o = jax.tree.map(np.asarray, obs)
  rng = np.random.default_rng(1)
  worst = 0.0
  bones, _ = fit.bones_and_camera()
  for i in range(5):
    if not o.fittable[i]:
      continue
    m = rng.uniform(LO, HI)
    cam_i = jax.tree.map(lambda x: x[i], cams)
    r = objective.residuals(jnp.asarray(m, jnp.float32), jax.tree.map(lambda x: x[i], obs), cam_i,
                            bones, spec.keypoints)
    e_jax = 0.5 * float(jnp.sum(r * r))
    e_np = numpy_objective(m[free], m, free, o.xy[i], o.weight[i], o.hip[i], float(o.trunk[i]),
                           *(np.asarray(x, np.float64) for x in cam_i), keys)
    worst = max(worst, abs(e_np - e_jax) / max(e_np, 1e-12))
  return worst


# ------------------------------------------------------------------ main --


def fit_cameras(kp):
  """The virtual cameras the fit uses (for the NumPy baseline)."""
  obs = normalize.observe(kp)
  return camera.at_observed_distance(camera.default_camera(), obs.trunk)


def main():
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--num', type=int, default=1000, help='synthetic poses')
  parser.add_argument('--scipy-num', type=int, default=100, help='frames for the SciPy baseline')
  parser.add_argument('--bfgs-num', type=int, default=None,
                      help='frames for the BFGS solver (default: all)')
  parser.add_argument('--seq-len', type=int, default=300, help='frames of synthetic motion')
  parser.add_argument('--modes', nargs='+', default=['upper', 'lower', 'full'])
  parser.add_argument('--multi-start', type=int, default=3,
                      help='extra starts for the "lm+ms" row (0 to skip it)')
  parser.add_argument('--fast-budget', type=int, default=3,
                      help='LM iteration budget of the "fast" rows (their first pass)')
  parser.add_argument('--restart-budget', type=int, default=8,
                      help='restart_iterations of the "r" rows (each restart round\'s budget)')
  parser.add_argument('--seed', type=int, default=0)
  parser.add_argument('--sections', nargs='+', default=list(SECTIONS), choices=SECTIONS,
                      help='what to run (default: all)')
  parser.add_argument('--subjects', type=int, default=4,
                      help='scaled-bone subjects of the "bones" section')
  parser.add_argument('--bones-len', type=int, default=120, help='frames per subject clip')
  parser.add_argument('--json', default='', help='also write the table (and details) here')
  args = parser.parse_args()

  load = os.getloadavg()[0] if hasattr(os, 'getloadavg') else float('nan')
  print(f'jax {jax.__version__} on {jax.devices()[0].platform} ({jax.devices()[0].device_kind}), '
        f'{os.cpu_count()} CPUs, load average {load:.1f}, {platform.processor() or "cpu"}')
  rng = np.random.default_rng(args.seed)
  angles = rng.uniform(LO, HI, (args.num, 19)).astype(np.float32)
  cams = random_cameras(rng, args.num)
  kp, clean, gt3d = observe(angles, cams, rng)
  fittable = np.asarray(normalize.observe(kp).fittable)
  print(f'{args.num} poses uniform within Table 5.1, 1080p Kinect V2 camera at 3-4.5 m, '
        f'noise {NOISE_PX} px, {DROP:.0%} keypoints dropped -> {fittable.mean():.1%} fittable '
        f'(neck and hip centre seen)')

  header = (f'{"mode":6s} {"solver":14s} {"2D RMSE px":>11s} {"vs clean":>8s} {"MPJPE":>7s} '
            f'{"PA-MPJPE":>8s} {"OK":>6s} {"<=1.5sd":>7s} {"iters":>6s} {"1 frame":>9s} '
            f'{"batched":>14s}')
  print('\n' + header + '\n' + '-' * len(header))
  rows = {}
  for mode in args.modes:
    # (row name, fit_pose_3d keyword arguments)
    fb, ms, rp, rb = args.fast_budget, args.multi_start, RESTART_PX, args.restart_budget
    # Every row spells out its setting (the defaults of fit_pose_3d changed:
    # "lm" is the old default, one 20-iteration pass); "default" is what a
    # user gets with no arguments.
    single = dict(solver='lm', restart_above_px=None)
    short = dict(solver='lm', max_iterations=fb, restart_above_px=rp, restart_iterations=rb)
    configs = [('lm', single), ('lm 10it', dict(single, max_iterations=10)),
               (f'lm {fb}it', dict(single, max_iterations=fb)),
               (f'lm>{rp:g}', dict(solver='lm', max_iterations=20, restart_above_px=rp)),
               (f'lm{fb}>{rp:g} r{rb} 1rd', dict(short, restart_rounds=1)),
               (f'lm{fb}>{rp:g} r{rb}', short), ('default', {})]
    if ms:
      configs += [(f'lm+ms{ms}', dict(single, multi_start=ms)),
                  (f'lm{fb}+ms{ms}>{rp:g} r{rb}', dict(short, multi_start=ms))]
    configs.append(('bfgs', dict(solver='bfgs', restart_above_px=None)))
    if 'frames' not in args.sections:
      configs = []
    for name, kw in configs:
      n = args.num if kw.get('solver', 'lm') == 'lm' else min(args.bfgs_num or args.num, args.num)
      x = kp[:n]
      run = functools.partial(fit.fit_pose_3d, x, mode=mode, **kw)
      _, compile_s = timed(run)
      res, batch_s = timed(run, repeats=2)
      block(fit.fit_pose_3d(kp[0], mode=mode, **kw))
      lat = []
      for i in range(30):  # 10 frames, 3 times each: this machine's timing jitter
        frame = kp[i % 10]
        t0 = time.perf_counter()
        block(fit.fit_pose_3d(frame, mode=mode, **kw))
        lat.append(time.perf_counter() - t0)
      m = metrics(res, x, clean[:n], gt3d[:n], mode)
      rows[(mode, name)] = (m, batch_s / n, np.median(lat))
      print(f'{mode:6s} {name:14s} {m["rmse_med"]:5.2f}/{m["rmse_mean"]:5.2f} '
            f'{m["rmse_clean_med"]:8.2f} {m["mpjpe"]:6.0f}mm {m["pa_mpjpe"]:6.0f}mm '
            f'{m["ok"]:6.1%} {m["within"]:7.1%} {m["iters"]:6.1f} {1e3 * np.median(lat):7.2f}ms '
            f'{n / batch_s:8.0f} fr/s ({1e3 * batch_s / n:.3f} ms/fr; compile {compile_s:.0f} s)')
  print('2D RMSE: median/mean over fittable frames, RMS over x and y against the noisy input '
        '(noise alone: 2.00); "vs clean": against the noiseless projection. MPJPE / PA-MPJPE: '
        'medians. OK: status OK. <=1.5sd: RMSE <= 3 px. 1 frame: median latency of 30 one-frame '
        'calls (10 frames) after compile. Rows: lmK>3 rN = K iterations, then the frames worse '
        'than 3 px refitted with N iterations per restart round (1rd: round 1 only); +msS: S '
        'extra starts.')
  print(f'\nGoals (issue 3): batched <= {GOAL_BATCHED_MS} ms/frame with >= {GOAL_WITHIN:.0%} of '
        f'fittable frames within 1.5x the noise, and single-frame <= {GOAL_SINGLE_MS} ms:')
  for mode in args.modes:
    met = [
        name for (md, name), (m, per_frame, lat) in rows.items() if md == mode and per_frame *
        1e3 <= GOAL_BATCHED_MS and m['within'] >= GOAL_WITHIN and lat * 1e3 <= GOAL_SINGLE_MS
    ]
    print(f'  {mode:6s} rows meeting all three: {", ".join(met) if met else "none"}')

  # ----------------------------------------------------- SciPy baseline --
  perf = []  # the table's rows
  if 'scipy' in args.sections and rows:
    perf += scipy_section(args, kp, clean, gt3d, rows)
  if 'sequences' in args.sections:
    sequence_section(args, rng)
  if 'bones' in args.sections:
    perf += bones_section(args)
  if args.json:
    frames = {
        f'{mode} {name}':
            dict({k: float(v) for k, v in m.items()}, batched_ms_per_frame=1e3 * per_frame,
                 single_frame_ms=1e3 * lat) for (mode, name), (m, per_frame, lat) in rows.items()
    }
    table.write_json(args.json, perf, {'args': vars(args), 'frames': frames})


def scipy_section(args, kp, clean, gt3d, rows):
  """Prints SciPy against ours per mode; returns the speed-ups as table rows."""
  perf, machine = [], table.machine()
  print(f'\nSciPy L-BFGS-B (NumPy float64 objective, finite-difference gradient, Table 5.1 '
        f'bounds, same closed-form start) on the first {args.scipy_num} frames:')
  sub = slice(0, args.scipy_num)
  vcams = fit_cameras(kp[sub])
  for mode in args.modes:
    worst = check_numpy_reference(kp[sub], vcams, mode)
    guess = fit.fit_pose_3d(kp[sub], mode=mode, max_iterations=0,
                            restart_above_px=None)  # the closed-form start
    starts = np.asarray(guess.angles)
    sp_angles, sp_s = scipy_baseline(kp[sub], starts, vcams, mode, args.scipy_num)
    ours = fit.fit_pose_3d(kp[sub], mode=mode, restart_above_px=None)
    # The SciPy result, measured exactly like ours (projection + metrics of `fit`).
    sp_res = fit.evaluate_pose(kp[sub], sp_angles.astype(np.float32), mode=mode)
    m_sp = metrics(sp_res, kp[sub], clean[sub], gt3d[sub], mode)
    m_us = metrics(ours, kp[sub], clean[sub], gt3d[sub], mode)
    lm, per_frame_batched, latency = rows[(mode, 'lm')]
    print(f'  {mode:6s} numpy-vs-jax objective rel. diff {worst:.1e}; scipy {1e3 * sp_s:7.1f} '
          f'ms/frame, 2D RMSE {m_sp["rmse_med"]:.2f} px (<=1.5sd {m_sp["within"]:.0%}), MPJPE '
          f'{m_sp["mpjpe"]:.0f} mm | ours (lm) RMSE {m_us["rmse_med"]:.2f} px (<=1.5sd '
          f'{m_us["within"]:.0%}) | speed-up {sp_s / latency:.0f}x single-frame, '
          f'{sp_s / per_frame_batched:.0f}x batched')
    baseline = (f'SciPy L-BFGS-B (NumPy float64 objective, finite-difference gradient; '
                f'{args.scipy_num} frames) {1e3 * sp_s:.1f} ms/frame')
    perf += [
        table.row(f'3D pose fit ({mode}), LM (20 iterations, no restarts), single frame',
                  f'{1e3 * latency:.2f} ms/frame', baseline, f'{sp_s / latency:.0f}x faster',
                  machine),
        table.row(
            f'3D pose fit ({mode}), LM (20 iterations, no restarts), batched '
            f'({args.num} frames)', f'{1e3 * per_frame_batched:.3f} ms/frame', baseline,
            f'{sp_s / per_frame_batched:.0f}x faster', machine),
    ]
  return perf


def sequence_section(args, rng):
  print(f'\nfit_sequence on {args.seq_len} frames of smooth synthetic motion (30 fps, one camera '
        f'at 3.5 m), noise {NOISE_PX} px, {DROP:.0%} dropped:')
  motion = smooth_motion(rng, args.seq_len)
  one_cam = camera.kinect_v2_camera(3.5)
  seq_cams = jax.tree.map(lambda x: jnp.broadcast_to(x, (args.seq_len,) + x.shape), one_cam)
  skp, sclean, sgt = observe(motion, seq_cams, rng)
  gt_jitter = 1000 * np.linalg.norm(np.diff(sgt, axis=0), axis=-1).mean()
  print(f'  ground-truth motion: mean |delta joints3d| {gt_jitter:.1f} mm/frame')
  for mode in args.modes:
    variants = [
        ('independent fit_pose_3d (default)', lambda: fit.fit_pose_3d(skp, mode=mode)),
        ('fit_sequence warm start', lambda: fit.fit_sequence(skp, mode=mode, multi_start=False)),
        ('fit_sequence + flips', lambda: fit.fit_sequence(skp, mode=mode)),
        ('fit_sequence + flips, smoothness 10',
         lambda: fit.fit_sequence(skp, mode=mode, smoothness=10.0)),
    ]
    for name, fn in variants:
      block(fn())
      res, secs = timed(fn)
      m = metrics(res, skp, sclean, sgt, mode)
      keys = list(fit.MODES[mode].keypoints)
      ok = np.asarray(res.status) != fit.NOT_FITTABLE
      j = np.asarray(res.joints3d)[ok][:, keys]
      jitter = 1000 * np.linalg.norm(np.diff(j, axis=0), axis=-1).mean()
      print(f'  {mode:6s} {name:36s} iters/frame {m["iters"]:5.1f}  jitter {jitter:6.1f} mm  '
            f'2D RMSE {m["rmse_med"]:.2f} px  MPJPE {m["mpjpe"]:.0f} mm  <=1.5sd '
            f'{m["within"]:.0%}  {1e3 * secs / args.seq_len:.2f} ms/frame')


# A clip "shows" an arm segment when in some frame the segment's projection
# onto the image plane is at least this fraction of its length (within 18
# degrees of the plane).
SHOWN = 0.95


def arm_shown(gt, rotation):
  """(upper arm, forearm): the largest fraction of each segment's length that
  the clip's frames show in the image plane (either side; `gt` [T, 14, 3]
  body-frame joints, `rotation` the camera's body-to-camera rotation)."""
  k = body.Keypoint
  out = []
  for pairs in (((k.RSHOULDER, k.RELBOW), (k.LSHOULDER, k.LELBOW)), ((k.RELBOW, k.RWRIST),
                                                                     (k.LELBOW, k.LWRIST))):
    best = 0.0
    for a, b in pairs:
      v = (gt[:, b] - gt[:, a]) @ rotation.T
      best = max(best,
                 float(np.max(np.linalg.norm(v[:, :2], axis=-1) / np.linalg.norm(v, axis=-1))))
    out.append(best)
  return tuple(out)


def bones_section(args):
  """fit_sequence on subjects whose segments are not Winter's: fixed vs estimated bones.

  Returns the printed ratios as table rows.
  """
  perf, machine = [], table.machine()
  subjects = f'{args.subjects} scaled-bone clips of {args.bones_len} frames'
  rng = np.random.default_rng(args.seed + 1)
  free = [n for n in body.Bones._fields if n not in bones_lib.FIXED_SEGMENTS]
  print(f'\nScaled-bone subjects: {args.subjects} clips of {args.bones_len} frames (smooth motion, '
        f'one camera at 3-4.5 m each), every segment but the trunk scaled by U(0.8, 1.2) '
        f'(head depth too, which the estimate keeps), noise {NOISE_PX} px, {DROP:.0%} dropped; '
        f'fit_sequence with body.DEFAULT_BONES ("fixed", the baseline of the ratios), with '
        f'estimate_bones=True ("estimated"), with the true bones ("true"), and fit_pose_3d '
        f'(default setting) with the estimated bones fed back:')
  clips, shown = [], []
  for _ in range(args.subjects):
    factors = {n: rng.uniform(0.8, 1.2) for n in free + ['head_depth']}
    truth = body.Bones(
        *(v * factors.get(n, 1.0) for n, v in zip(body.Bones._fields, body.DEFAULT_BONES)))
    motion = smooth_motion(rng, args.bones_len)
    cam = random_cameras(rng, 1)
    cams = jax.tree.map(lambda x: jnp.broadcast_to(x[0], (args.bones_len,) + x.shape[1:]), cam)
    kp, clean, gt = observe(motion, cams, rng, bones=truth)
    clips.append((truth, kp, clean, gt))
    shown.append(arm_shown(gt, np.asarray(cam.R[0], np.float64)))
  header = (f'  {"mode":6s} {"bones":26s} {"2D RMSE px":>10s} {"PA-MPJPE":>9s} {"ms/frame":>9s} '
            f'{"bone err":>9s}   ratios vs fixed (RMSE, PA-MPJPE, time); PA-MPJPE vs true')
  print(header)
  for mode in args.modes:
    variants = [
        ('fixed', lambda kp, truth: fit.fit_sequence(kp, mode=mode)),
        ('estimated', lambda kp, truth: fit.fit_sequence(kp, mode=mode, estimate_bones=True)),
        ('true', lambda kp, truth: fit.fit_sequence(kp, mode=mode, bones=truth)),
    ]
    results, per_clip = {}, {}
    for name, fn in variants:
      block(fn(clips[0][1], clips[0][0]))  # compile
      rmse, pa, secs, errs = [], [], 0.0, []  # per clip
      for truth, kp, clean, gt in clips:
        res, s = timed(lambda kp=kp, truth=truth: fn(kp, truth))
        m = metrics(res, kp, clean, gt, mode)
        rmse.append(m['rmse_med'])
        pa.append(m['pa_mpjpe'])
        secs += s
        if name == 'estimated':
          # Relative to the trunk (the scale the fit fixes), over the segments the mode sees.
          got = np.array([float(v[0]) for v in res.bones]) / float(res.bones.trunk[0])
          want = np.array(truth) / truth.trunk
          seen = [
              body.Bones._fields.index(n)
              for n in free
              if mode == 'full' or (n in ('upper_arm', 'forearm', 'shoulder_half_width',
                                          'head_height')) == (mode == 'upper')
          ]
          errs.append(np.abs(got[seen] / want[seen] - 1).mean())
          again = fit.fit_pose_3d(kp, mode=mode, bones=res.bones)
          results.setdefault('fed back', []).append(metrics(again, kp, clean, gt, mode))
      results[name] = (np.mean(rmse), np.mean(pa), 1e3 * secs / (len(clips) * args.bones_len),
                       np.mean(errs) if errs else np.nan)
      per_clip[name] = np.array(pa)
    base = results['fixed']
    fixed = f'fixed body.DEFAULT_BONES {base[0]:.2f} px, {base[1]:.0f} mm, {base[2]:.2f} ms'
    true_pa = f'true bones {results["true"][1]:.0f} mm'
    for name in ('fixed', 'estimated', 'true'):
      r, p, ms, e = results[name]
      err = f'{e:8.1%}' if np.isfinite(e) else f'{"-":>8s}'
      print(f'  {mode:6s} {name:26s} {r:10.2f} {p:7.0f}mm {ms:9.2f} {err:>9s}   '
            f'{r / base[0]:.2f}x, {p / base[1]:.2f}x, {ms / base[2]:.2f}x; '
            f'{p / results["true"][1]:.2f}x')
      if name == 'fixed':
        continue  # (the baseline)
      figure = f'fit_sequence ({mode}), {name} bones, {subjects}'
      perf.append(
          table.row(f'{figure}: 2D RMSE, PA-MPJPE, time per frame',
                    f'{r:.2f} px, {p:.0f} mm, {ms:.2f} ms', fixed,
                    f'{r / base[0]:.2f}x, {p / base[1]:.2f}x, {ms / base[2]:.2f}x', machine))
      if name == 'estimated':
        perf.append(
            table.row(f'{figure}: PA-MPJPE', f'{p:.0f} mm', true_pa,
                      f'{p / results["true"][1]:.2f}x', machine))
    # The information limit: an arm segment's length is seen only as a lower
    # bound (`bones.REACH_SEGMENTS`), tight only in clips whose motion brings
    # it near the image plane.
    full_view = np.array([min(s) >= SHOWN for s in shown])
    if full_view.any():
      estimated, true = per_clip['estimated'][full_view].mean(), per_clip['true'][full_view].mean()
      ratio = estimated / true
      perf.append(
          table.row(
              f'fit_sequence ({mode}), estimated bones, PA-MPJPE over the {full_view.sum()} of '
              f'{subjects} that show both arm segments at >= {SHOWN:.0%} of their length',
              f'{estimated:.0f} mm', f'true bones {true:.0f} mm', f'{ratio:.2f}x', machine))
      print(f'  {mode:6s} PA-MPJPE estimated / true {ratio:.2f}x over the {full_view.sum()} of '
            f'{len(clips)} clips that show both arm segments at >= {SHOWN:.0%} of their length '
            f'(largest in-plane fraction per clip, upper arm / forearm: '
            f'{", ".join(f"{u:.2f}/{f:.2f}" for u, f in shown)})')
    fed = results['fed back']
    r, p = np.mean([m['rmse_med'] for m in fed]), np.mean([m['pa_mpjpe'] for m in fed])
    print(f'  {mode:6s} {"fit_pose_3d, estimated bones":26s} {r:10.2f} {p:7.0f}mm {"":9s} '
          f'{"":9s}   {r / base[0]:.2f}x, {p / base[1]:.2f}x; {p / results["true"][1]:.2f}x')
    figure = f'fit_pose_3d ({mode}, default setting), the estimated bones fed back, {subjects}'
    perf += [
        table.row(f'{figure}: 2D RMSE, PA-MPJPE', f'{r:.2f} px, {p:.0f} mm',
                  f'fit_sequence, fixed body.DEFAULT_BONES {base[0]:.2f} px, {base[1]:.0f} mm',
                  f'{r / base[0]:.2f}x, {p / base[1]:.2f}x', machine),
        table.row(f'{figure}: PA-MPJPE', f'{p:.0f} mm', f'fit_sequence, {true_pa}',
                  f'{p / results["true"][1]:.2f}x', machine),
    ]
  print('  2D RMSE / PA-MPJPE: mean over clips of the per-clip medians. bone err: mean |relative '
        'error| of the estimated segment / trunk ratios the mode sees (head depth excluded). '
        'Issue 12.5 asks PA-MPJPE estimated / true <= 1.10x.')
  return perf


if __name__ == '__main__':
  main()
