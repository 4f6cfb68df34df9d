"""`gesture-jax prepare`: videos + keypoints -> sharded 40-step pose / hand-embedding records.

    gesture-jax prepare synthetic --manual-dir data/dynamic --out prepared/dynamic \\
        --static-run checkpoints/static [--depth-run checkpoints/depth] --workers 2
    gesture-jax prepare isogd --manual-dir /data/IsoGD --pose-dir /data/IsoGD_openpose \\
        --out prepared/isogd --static-run checkpoints/static --depth-run checkpoints/depth
    gesture-jax prepare index --index clips/index.csv --out prepared/clips
    gesture-jax prepare praxis --manual-dir /data/praxis [--praxis-config praxis.json] \\
        --out prepared/praxis --static-run checkpoints/static    # --protocol thesis | subject

``index`` reads anyone's clips from a CSV (``gesture_jax.data.clip_index``:
label, subject, video and / or keypoints, optional depth and split);
keypoints without a video give pose-only records.

A thin layer over ``gesture_jax.data.dynamic_prepare.prepare``: it builds the
video jobs from the data set's list files, picks the depth source (the depth
run's estimators; without one the synthetic ground truth, or for other data
a fixed reference depth) and prints the summary. Re-running the same command
resumes (finished shards are skipped). Keypoints come from OpenPose JSON
(``--pose-dir``), or from MediaPipe run beforehand in its own venv:
``python -m gesture_jax.pose.mediapipe_openpose --videos DIR --out POSE_DIR``.
"""

from __future__ import annotations

import json
import os

DATASETS = ('isogd', 'synthetic', 'praxis', 'index')
PROTOCOLS = ('official', 'thesis', 'subject')
# The protocols of each data set, the first the default.
DATASET_PROTOCOLS = {
    'isogd': ('official', 'thesis'), 'synthetic': ('official', 'thesis'),
    'praxis': ('thesis', 'subject')
}
PRAXIS_KEYPOINTS = 'praxis_keypoints'  # The Praxis samples' OpenPose JSON, inside --out.

DESCRIPTION = """\
Stage 1 of the dynamic-gesture training (thesis ch. 4.4-4.6): per video, the
tracked person's keypoints, skeleton filtering, neck depth, scale
normalization and the 129-d pose vector; with a static run, rotated hand crops
and the frozen CNN's 1024-d left / right embeddings; symmetric pad / trim to 40
steps with a mask. Writes <out>/<split>-NNNNN-of-NNNNN.array_record shards,
manifest.json, stats.json (training split only) and report.json (skipped
lines and videos).
"""


def add_parser(sub) -> None:
  """Adds the ``prepare`` subcommand to an argparse subparsers object."""
  p = sub.add_parser('prepare', help='videos -> 40-step pose + hand-embedding records',
                     description=DESCRIPTION)
  p.add_argument('dataset', choices=DATASETS, metavar='DATASET', help=f'one of {DATASETS}')
  p.add_argument('--manual-dir', default=None,
                 help='data set root (list files, videos); not for index')
  p.add_argument('--index', default=None,
                 help='index: the CSV (label, subject, video / keypoints[, depth, split])')
  p.add_argument('--out', required=True, help='the prepared folder')
  p.add_argument(
      '--pose-dir', default=None, help='root of OpenPose JSON, <pose-dir>/<video stem>/ (default: '
      '<manual-dir>/openpose)')
  p.add_argument('--static-run', default=None, help='static-gesture run (hand embeddings)')
  p.add_argument('--no-cnn', action='store_true', help='pose only, even with --static-run')
  p.add_argument('--depth-run', default=None, help='train-depth run (f_n, f_l, f_r)')
  p.add_argument('--focal-px', type=float, default=None,
                 help='camera focal length in pixels (synthetic: from info.json; IsoGD: 262.5)')
  p.add_argument('--fps', type=float, default=None,
                 help='frame rate for videos whose container holds none (default 10)')
  p.add_argument(
      '--min-detected-frames', type=int, default=1,
      help='skip a video whose person is detected in fewer frames (report.json: '
      'no_person, few_detections)')
  p.add_argument('--workers', type=int, default=1, help='worker processes')
  p.add_argument('--shards', type=int, default=16, help='shards per split')
  p.add_argument(
      '--protocol', choices=PROTOCOLS, default=None,
      help="isogd: 'official' (default, the released splits) or 'thesis' (the author's "
      "re-shuffle; leaks subjects); praxis: 'thesis' (default, ch. 4.6.3's random 501 test "
      "videos and 0.2 validation; leaks) or 'subject' (3:1:1 by subject)")
  p.add_argument(
      '--praxis-config', default=None, metavar='FILE.json',
      help='praxis: the reader config (gesture_jax.data.praxis.PraxisConfig keys; root '
      'defaults to --manual-dir; see datasets/praxis/README.md)')
  p.add_argument('--seed', type=int, default=7,
                 help="the thesis protocol's shuffle (default: the author's np.random.seed(7))")
  p.add_argument(
      '--thesis-exclude', default=None, metavar='FILE',
      help='thesis protocol: a file of videos (one list-file path a line) to leave out '
      "before the shuffle; the author's lists held 3 fewer than the release")
  p.add_argument('--overwrite', action='store_true',
                 help='replace a folder prepared with other settings')
  p.set_defaults(func=run)


def _synthetic_info(manual_dir: str) -> dict:
  path = os.path.join(manual_dir, 'info.json')
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{path}: not found (is {manual_dir} the output of '
                            '`gesture-jax generate dynamic`?)')
  with open(path) as f:
    return json.load(f)


def _read_exclude(path: str | None) -> list[str]:
  """The video paths of a --thesis-exclude file (blank lines and # comments ignored)."""
  if path is None:
    return []
  if not os.path.isfile(path):
    raise FileNotFoundError(f'--thesis-exclude {path}: no such file')
  with open(path, encoding='utf-8') as f:
    lines = [line.split('#', 1)[0].split() for line in f]
  return [parts[0] for parts in lines if parts]


def _praxis_jobs(args, protocol: str):
  """(jobs, bad samples, gesture names) of ``prepare praxis`` (``data.praxis_prepare``)."""
  from gesture_jax.data import praxis, praxis_prepare
  values = {}
  if args.praxis_config:
    if not os.path.isfile(args.praxis_config):
      raise FileNotFoundError(f'--praxis-config {args.praxis_config}: no such file')
    with open(args.praxis_config, encoding='utf-8') as f:
      try:
        values = json.load(f)
      except json.JSONDecodeError as e:
        raise ValueError(f'--praxis-config {args.praxis_config}: not JSON ({e})') from None
    if not isinstance(values, dict):
      raise ValueError(f'--praxis-config {args.praxis_config}: expected a JSON object of '
                       'PraxisConfig keys')
  config = praxis.make_config({'root': args.manual_dir, **values})
  keypoints = os.path.join(args.out, PRAXIS_KEYPOINTS)
  found = praxis_prepare.praxis_jobs(config, keypoints, protocol=protocol, seed=args.seed,
                                     pose_dir=args.pose_dir)
  return found.jobs, found.bad, list(found.gestures)


def run(args, overrides=()) -> dict:
  from gesture_jax.data import dynamic_prepare as dp
  if args.dataset == 'index':
    return run_index(args)
  if args.manual_dir is None:
    raise ValueError(f'prepare {args.dataset}: needs --manual-dir (the data set root)')
  if not os.path.isdir(args.manual_dir):
    raise FileNotFoundError(f'--manual-dir {args.manual_dir}: no such folder')
  protocols = DATASET_PROTOCOLS[args.dataset]
  protocol = args.protocol or protocols[0]
  if protocol not in protocols:
    raise ValueError(f'prepare {args.dataset}: --protocol must be one of {protocols}, got '
                     f'{protocol!r}')
  synthetic = args.dataset == 'synthetic'
  focal, class_names, fps = args.focal_px, None, args.fps or dp.ISOGD_FPS
  if synthetic:
    info = _synthetic_info(args.manual_dir)
    focal, class_names = focal or float(info['focal_px']), info.get('classes')
  if args.dataset == 'praxis':
    from gesture_jax.data import praxis_prepare
    jobs, bad_lines, class_names = _praxis_jobs(args, protocol)
    focal, fps = focal or praxis_prepare.FOCAL_PX, args.fps or praxis_prepare.FPS
  else:
    jobs, bad_lines = dp.read_jobs(args.manual_dir, args.pose_dir, protocol=protocol,
                                   seed=args.seed, exclude=_read_exclude(args.thesis_exclude),
                                   with_ground_truth=synthetic)
  depth_source = ('estimators' if args.depth_run else 'ground_truth' if synthetic else 'reference')
  config = dp.PrepareConfig(focal_px=focal or dp.ISOGD_FOCAL_PX, depth_source=depth_source,
                            fps_fallback=fps, min_detected_frames=args.min_detected_frames)
  static_run = None if args.no_cnn else args.static_run
  summary = dp.prepare(jobs, args.out, config, static_run=static_run, depth_run=args.depth_run,
                       bad_lines=bad_lines, workers=args.workers, num_shards=args.shards,
                       overwrite=args.overwrite, dataset=args.dataset, class_names=class_names,
                       protocol=protocol)
  check_not_empty(summary, {k: len(v) for k, v in jobs.items()}, f'prepare {args.dataset}', 'videos')
  print(f'prepared {_split_counts(summary)} videos into {summary["out_dir"]} '
        f'({summary["shards_written"]} shards written, {summary["shards_skipped"]} already done; '
        f'depth: {depth_source}; embeddings: {"none" if static_run is None else static_run})')
  _print_skipped(summary, 'list lines', 'videos')
  return summary


def _split_counts(summary: dict) -> str:
  return ', '.join(f"{k} {v['num_records']}" for k, v in summary['splits'].items())


def _print_skipped(summary: dict, lines: str, items: str) -> None:
  report = summary['report']
  if report['num_bad_lines'] or report['num_bad_videos']:
    print(f"skipped {report['num_bad_lines']} {lines} and {report['num_bad_videos']} {items} "
          f"({report['bad_video_reasons']}); see {os.path.join(summary['out_dir'], 'report.json')}")


def check_not_empty(summary: dict, jobs: dict, what: str, items: str) -> None:
  """Raises when every sample was skipped or a split that had samples ended empty.

  The folder stays as written (its report.json names every skipped sample);
  the command exits non-zero with the reasons' counts.
  """
  records = {k: v['num_records'] for k, v in summary['splits'].items()}
  empty = [k for k, n in jobs.items() if n and not records.get(k)]
  if not empty:
    return
  reasons = summary['report']['bad_video_reasons']
  counted = ', '.join(f'{r} {n}' for r, n in reasons.items()) or 'none skipped'
  where = os.path.join(summary['out_dir'], 'report.json')
  if not any(records.values()):
    raise ValueError(f'{what}: all {sum(jobs.values())} {items} were skipped ({counted}); '
                     f'{where} names each')
  raise ValueError(f'{what}: split {", ".join(empty)} ended empty: its '
                   f'{sum(jobs[k] for k in empty)} {items} were skipped ({counted}); {where} '
                   'names each')


def run_index(args) -> dict:
  """``prepare index``: the CSV's clips (``data.clip_index``); pose only without --static-run."""
  from gesture_jax.data import clip_index
  from gesture_jax.data import dynamic_prepare as dp
  if not args.index:
    raise ValueError('prepare index: needs --index FILE.csv (columns label, subject, video and / '
                     'or keypoints, optional depth and split)')
  index = clip_index.read_index(args.index, args.pose_dir)
  depth_source = 'estimators' if args.depth_run else 'reference'
  config = dp.PrepareConfig(focal_px=args.focal_px or dp.ISOGD_FOCAL_PX, depth_source=depth_source,
                            fps_fallback=args.fps or dp.ISOGD_FPS,
                            min_detected_frames=args.min_detected_frames)
  static_run = None if args.no_cnn else args.static_run
  summary = clip_index.prepare_clips(index, args.out, config, seed=args.seed, fps=args.fps,
                                     static_run=static_run, depth_run=args.depth_run,
                                     workers=args.workers, num_shards=args.shards,
                                     overwrite=args.overwrite)
  check_not_empty(summary, summary['num_jobs'], 'prepare index', 'clips')
  print(f'prepared {_split_counts(summary)} clips of {len(summary["class_names"])} classes into '
        f'{summary["out_dir"]} (depth: {depth_source}; embeddings: '
        f'{"none, pose only" if static_run is None else static_run})')
  _print_skipped(summary, 'index rows', 'clips')
  return summary
