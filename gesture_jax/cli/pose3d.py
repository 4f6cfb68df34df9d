"""`gesture-jax pose3d`: 3D poses from a folder of OpenPose JSON (thesis ch. 5).

    gesture-jax pose3d --keypoints clip_json/ --mode upper --out runs/pose3d

Reads a folder of OpenPose `*_keypoints.json` files in any naming OpenPose writes
(video, webcam or image-folder output; `gesture_jax.pose.openpose`),
estimates the subject's proportions on up to 96 of its frames (unless
--no-estimate-bones), fits the 19-angle body model frame by frame
(`kinematics.fit.fit_sequence`: warm start from the previous frame), and
writes to --out:

  pose3d.json   per frame: frame index, status, angles, 3D joints (metres,
                body frame; null when the frame is not fittable), loss,
                reprojection RMSE and the trunk in pixels, iterations; a
                frame is OK when the RMSE is at most --tolerance (4 %) of the
                trunk;
  pose3d.npz    the same as arrays (angles [T, 19], joints3d [T, 14, 3],
                projected [T, 14, 2], status [T], ...) plus the input keypoints;
  plots/        PNGs like thesis Fig. 5.3: the normalized 2D observation
                (yellow) over the model's projection (green / red), beside a
                3D view of the fitted skeleton.

With several people in the files, one person is followed through the clip
(`openpose.read_sequence`: by default the largest, most confident one;
`--person INDEX` or `--person X,Y` picks another); frames without that person
are missing, never someone else. Points at or below `--body-confidence` /
`--hand-confidence` are missing (`gesture_jax.pose.confidence`).

Frames without a person, without a neck, without hips in `lower` / `full`
mode (`upper` takes its reference from the neck, shoulders and nose when the
hips are missing or weak: sign-language framing), or from unreadable files
get a status (NOT_FITTABLE) instead of stopping the run; the counts are printed at
the end. A thin layer: `add_parser` for `gesture_jax.cli`, `run` does the work.
"""

from __future__ import annotations

import argparse
import json
import os

from gesture_jax import batching, files, plots
from gesture_jax.pose import confidence

DESCRIPTION = """\
Fits the 19-angle kinematic body model (thesis ch. 5) to OpenPose BODY_25
keypoints, frame by frame with a warm start from the previous frame, and
writes pose3d.json, pose3d.npz and Fig. 5.3-style PNGs to --out. Frames that
cannot be fitted (no person, no neck, no hips in lower / full mode, unreadable
file) get the status NOT_FITTABLE; the run goes on.
"""

CHUNK_FRAMES = 32  # frames per jitted call (one compile; the progress bar's step)
# --estimate-bones fits the subject's bones on at most this many frames (evenly
# spread over the frames with the person), then the whole clip with them.
BONE_FRAMES = 96


def _person(text: str):
  """--person: an index ('0') or a pixel ('640,300')."""
  parts = text.split(',')
  try:
    if len(parts) == 1:
      index = int(parts[0])
      if index < 0:
        raise ValueError
      return index
    if len(parts) == 2:
      return (float(parts[0]), float(parts[1]))
  except ValueError:
    pass
  raise argparse.ArgumentTypeError(f'expected an index (e.g. 0) or a pixel X,Y (e.g. 640,300), '
                                   f'got {text!r}')


def add_parser(sub) -> None:
  """Adds the `pose3d` subcommand to an argparse subparsers object."""
  p = sub.add_parser('pose3d', help='3D body pose from OpenPose JSON (thesis ch. 5)',
                     description=DESCRIPTION)
  p.add_argument(
      '--keypoints', required=True,
      help='folder of OpenPose *_keypoints.json files (video, webcam or --image_dir output)')
  p.add_argument('--video', default=None, help='which video, if the folder holds several')
  p.add_argument(
      '--person', default=None, type=_person,
      help='whom to follow when several people are in view: an index in OpenPose\'s order '
      '(e.g. 0) or a pixel X,Y near their neck (e.g. 640,300); default: the largest, most '
      'confident person over the first 30 frames')
  p.add_argument(
      '--body-confidence', type=float, default=confidence.DEFAULT_BODY,
      help='body points at or below this confidence are missing (default: '
      'OpenPose\'s --render_threshold)')
  p.add_argument('--hand-confidence', type=float, default=confidence.DEFAULT_HAND,
                 help='hand points at or below this confidence are missing')
  p.add_argument('--out', required=True, help='output folder')
  p.add_argument('--mode', choices=('upper', 'lower', 'full'), default='upper',
                 help='which keypoints and angles to fit (ch. 5.7)')
  p.add_argument('--solver', choices=('lm', 'bfgs'), default='lm')
  p.add_argument('--smoothness', type=float, default=0.0,
                 help='temporal smoothness, pixels per radian (0 = off)')
  p.add_argument('--no-multi-start', dest='multi_start', action='store_false',
                 help='only warm-start from the previous frame (faster, less robust)')
  p.add_argument('--distance', choices=('observed', 'fixed'), default='observed',
                 help="virtual camera distance: from the observed trunk size, or ch. 5.3's fixed")
  p.add_argument('--height-m', type=float, default=1.75, help='subject height for bone lengths')
  p.add_argument(
      '--estimate-bones', action=argparse.BooleanOptionalAction, default=True,
      help='estimate the subject\'s proportions (each segment within +-25 %% of '
      '--height-m\'s, fitted jointly over up to 96 frames) before fitting the clip (default; '
      '--no-estimate-bones: the proportions of --height-m)')
  p.add_argument(
      '--tolerance', type=float, default=None,
      help='a frame is OK when the reprojection RMSE is at most this fraction of the person\'s '
      'trunk in the image (default 0.04)')
  p.add_argument('--focal-px', type=float, default=None,
                 help='focal length of the real camera (default: Kinect V2 colour, 1081.37)')
  p.add_argument('--max-plots', type=int, default=20,
                 help='PNGs for at most this many frames, evenly spaced (0 = none, -1 = all)')
  p.set_defaults(func=run)


def fit_clip(keypoints, *, mode, solver='lm', smoothness=0.0, multi_start=True, distance='observed',
             camera=None, bones=None, tolerance=None, progress=True):
  """`fit_sequence` over a clip in CHUNK_FRAMES pieces, with a progress bar.

  Each chunk starts from the last fitted pose of the one before, so the
  result is a warm-started fit of the whole clip. `tolerance`: the status
  rule's fraction of the trunk (`fit_sequence(tolerance_trunk=...)`).
  Returns a PoseFit of numpy arrays with leading shape [T].
  """
  import jax
  import numpy as np
  from tqdm import tqdm

  from gesture_jax.kinematics import fit

  t = keypoints.shape[0]
  pieces, init = [], None
  with tqdm(total=t, unit='frame', desc=f'pose3d {mode}', disable=not progress) as bar:
    for start in range(0, t, CHUNK_FRAMES):
      chunk = keypoints[start:start + CHUNK_FRAMES]
      n = chunk.shape[0]
      # Pad to a full chunk with empty frames (they come last, so they change
      # nothing before them) to reuse one compiled program.
      res = fit.fit_sequence(batching.pad_to(chunk,
                                             CHUNK_FRAMES), mode=mode, init=init, solver=solver,
                             smoothness=smoothness, multi_start=multi_start, camera=camera,
                             bones=bones, distance=distance, tolerance_trunk=tolerance)
      res = jax.tree.map(lambda a: np.asarray(a)[:n], res)
      fitted = np.nonzero(res.status != fit.NOT_FITTABLE)[0]
      if fitted.size:
        init = res.angles[fitted[-1]]
      pieces.append(res)
      bar.update(n)
  return jax.tree.map(lambda *xs: np.concatenate(xs), *pieces)


def estimate_bones(keypoints, *, mode, camera=None, bones=None, distance='observed'):
  """(`body.Bones` of floats, frames used): the subject's bones from up to BONE_FRAMES
  fittable frames of the clip (`fit_sequence(estimate_bones=True)`); the given bones
  and 0 when no frame is fittable."""
  import numpy as np

  from gesture_jax.kinematics import body, fit, normalize

  hips_optional = fit.MODES[mode].hips_optional
  fittable = np.flatnonzero(
      np.asarray(normalize.observe(keypoints, hips_optional=hips_optional).fittable))
  bones = body.DEFAULT_BONES if bones is None else bones
  if not fittable.size:
    return bones, 0
  pick = fittable[np.unique(np.linspace(0, fittable.size - 1, BONE_FRAMES).round().astype(int))]
  res = fit.fit_sequence(keypoints[pick], mode=mode, camera=camera, bones=bones, distance=distance,
                         estimate_bones=True)
  return body.Bones(*(float(np.ravel(v)[0]) for v in res.bones)), int(pick.size)


def run(args, overrides=()) -> dict:
  """Runs `gesture-jax pose3d` (see the module docstring); returns the summary."""
  del overrides
  import numpy as np

  from gesture_jax.kinematics import body, camera, fit
  from gesture_jax.pose import openpose

  # Everything a user can get wrong is checked before the (long) fit.
  if not np.isfinite(args.height_m) or args.height_m <= 0:
    raise ValueError(f'--height-m must be a positive height in metres, got {args.height_m}')
  tolerance = fit.DEFAULT_TOLERANCE_TRUNK if args.tolerance is None else args.tolerance
  if not (np.isfinite(tolerance) and tolerance > 0):
    raise ValueError(f'--tolerance must be a positive fraction of the trunk, got {tolerance}')
  if not os.path.isdir(args.keypoints):
    raise FileNotFoundError(f'--keypoints {args.keypoints}: no such folder')
  try:
    thresholds = confidence.from_config(
        {'body': args.body_confidence, 'hand': args.hand_confidence})
  except ValueError as e:
    raise ValueError(f'--body-confidence / --hand-confidence: {e}') from None
  files.check_writable_dir(args.out, '--out')
  seq = openpose.read_sequence(args.keypoints, video=args.video, strict=False, person=args.person,
                               thresholds=thresholds)
  bones = body.bone_lengths(args.height_m)
  cam = None
  if args.focal_px is not None:
    if not np.isfinite(args.focal_px) or args.focal_px <= 0:
      raise ValueError(f'--focal-px must be positive, got {args.focal_px}')
    cam = camera.default_camera(bones, focal=args.focal_px)
  bones_source = 'height'
  if args.estimate_bones:
    bones, used = estimate_bones(seq.pose, mode=args.mode, camera=cam, bones=bones,
                                 distance=args.distance)
    bones_source = f'estimated on {used} frames' if used else 'height (no fittable frame)'
  res = fit_clip(seq.pose, mode=args.mode, solver=args.solver, smoothness=args.smoothness,
                 multi_start=args.multi_start, distance=args.distance, camera=cam, bones=bones,
                 tolerance=tolerance)

  names = [fit.STATUS_NAMES[s] for s in res.status]
  frames = _frame_rows(seq, res, names)
  counts = {name: names.count(name) for name in fit.STATUS_NAMES}
  fit_info = {'bones': bones, 'bones_source': bones_source, 'tolerance': tolerance}
  json_path, npz_path = _write_results(args, seq, res, frames, counts, fit_info)
  plotted, plot_dir = _plot_frames(args, seq, res, names)
  _print_summary(seq, res, counts, tolerance)
  print(f'wrote {json_path}, {npz_path} and {plotted} PNGs to {plot_dir}')
  return {
      'frames': len(frames), 'status_counts': counts, 'bad_files': len(seq.bad_files),
      'person_frames': int(seq.present.sum()), 'track_id': seq.track_id,
      'nonfinite_files': len(seq.nonfinite_files), 'plots': plotted,
      'json': os.path.abspath(json_path), 'npz': os.path.abspath(npz_path)
  }


def _frame_rows(seq, res, names) -> list[dict]:
  """pose3d.json's ``frames``: one row per frame of the clip."""
  import numpy as np

  from gesture_jax.kinematics import fit
  frames = []
  for i, frame_number in enumerate(seq.frame_index):
    ok = res.status[i] != fit.NOT_FITTABLE
    frames.append({
        'frame_index': int(frame_number),
        'status': names[i],
        'person_present': bool(seq.present[i]),
        'people_in_view': int(seq.num_people[i]),
        'angles': [float(v) for v in res.angles[i]] if ok else None,
        'joints3d': np.round(res.joints3d[i], 5).tolist() if ok else None,
        'loss': float(res.loss[i]),
        'reprojection_rmse_px': float(res.reprojection_rmse[i]),
        'trunk_px': float(res.trunk_px[i]),
        'iterations': int(res.iterations[i]),
    })
  return frames


def _write_results(args, seq, res, frames, counts, fit_info) -> tuple[str, str]:
  """Writes pose3d.json and pose3d.npz to --out; returns their paths."""
  import numpy as np

  from gesture_jax.kinematics import body
  person_rule = ('largest_confident'
                 if args.person is None else 'index' if isinstance(args.person, int) else 'point')
  document = {
      'video': seq.video,
      'mode': args.mode,
      'solver': args.solver,
      'angle_names': list(body.ANGLE_NAMES),
      'keypoint_names': list(body.KEYPOINT_NAMES),
      'units': {
          'angles': 'radians',
          'joints3d': 'metres, body frame: x forward, y left, z up, origin at the hip centre',
          'reprojection_rmse_px': 'input pixels', 'trunk_px': 'input pixels'
      },
      'tolerance': {
          'trunk_fraction': fit_info['tolerance'],
          'rule': 'OK: reprojection_rmse_px <= trunk_fraction x trunk_px (the person\'s trunk, '
                  'neck to hip centre, in the image)'
      },
      'status_counts': counts,
      'person': {
          'rule': person_rule, 'track_id': seq.track_id, 'handed_over_to': list(seq.handed_over_to),
          'frames_present': int(seq.present.sum()),
          'max_people_in_view': int(seq.num_people.max(initial=0))
      },
      'bones_m': {
          name: round(float(v), 5) for name, v in zip(body.Bones._fields, fit_info['bones'])
      },
      'bones_source': fit_info['bones_source'],
      'confidence_thresholds': {'body': args.body_confidence, 'hand': args.hand_confidence},
      'bad_files': list(seq.bad_files),
      'nonfinite_files': list(seq.nonfinite_files),
      'frames': frames,
  }
  json_path = os.path.join(args.out, 'pose3d.json')
  with files.atomic_write(json_path) as f:
    json.dump(document, f, indent=1, allow_nan=False)
  npz_path = os.path.join(args.out, 'pose3d.npz')
  with files.atomic_write(npz_path, 'wb') as f:
    np.savez(f, angles=res.angles, joints3d=res.joints3d, projected=res.projected,
             status=res.status, loss=res.loss, iterations=res.iterations,
             reprojection_rmse=res.reprojection_rmse, trunk_px=res.trunk_px,
             frame_index=seq.frame_index, keypoints=seq.pose,
             angle_names=np.array(body.ANGLE_NAMES), keypoint_names=np.array(body.KEYPOINT_NAMES))
  return json_path, npz_path


def _plot_frames(args, seq, res, names) -> tuple[int, str]:
  """Fig. 5.3-style PNGs of up to --max-plots fitted frames, evenly spaced: (count, folder)."""
  import numpy as np

  from gesture_jax.kinematics import fit
  fitted = np.nonzero(res.status != fit.NOT_FITTABLE)[0]
  if args.max_plots < 0 or args.max_plots >= fitted.size:
    chosen = fitted
  elif args.max_plots == 0:
    chosen = fitted[:0]
  else:
    chosen = fitted[np.unique(np.linspace(0, fitted.size - 1, args.max_plots).round().astype(int))]
  plot_dir = os.path.join(args.out, 'plots')
  if chosen.size:
    os.makedirs(plot_dir, exist_ok=True)
  for i in chosen:
    number = int(seq.frame_index[i])
    plots.save_pose3d_frame_png(os.path.join(plot_dir, f'frame_{number:012d}.png'), res, i, number,
                                args.mode, names[i])
  return int(chosen.size), plot_dir


def _print_summary(seq, res, counts, tolerance) -> None:
  import numpy as np

  from gesture_jax.kinematics import fit
  fitted = res.status != fit.NOT_FITTABLE
  rmse = ''
  if fitted.any():
    px, trunk = res.reprojection_rmse[fitted], res.trunk_px[fitted]
    rmse = (f'; median reprojection RMSE {np.median(px):.2f} px, {100 * np.median(px / trunk):.1f} '
            f'% of the trunk (OK: <= {100 * tolerance:g} %)')
  print(f'pose3d: {len(res.status)} frames: {counts["OK"]} OK, {counts["NOT_CONVERGED"]} not '
        f'converged, {counts["NOT_FITTABLE"]} not fittable ({len(seq.bad_files)} unreadable '
        f'files){rmse}')
  if int(seq.num_people.max(initial=0)) > 1:
    print(f'pose3d: followed one person (track {seq.track_id}) through '
          f'{int(seq.present.sum())} of {len(res.status)} frames; up to '
          f'{int(seq.num_people.max())} people in view')
