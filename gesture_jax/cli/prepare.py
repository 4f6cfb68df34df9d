"""`gesture-jax prepare`: videos + keypoints -> sharded 40-step pose / hand-embedding records.

    gesture-jax prepare synthetic --manual-dir data/dynamic --out prepared/dynamic \\
        --static-run checkpoints/static [--depth-run checkpoints/depth] --workers 2
    gesture-jax prepare isogd --manual-dir /data/IsoGD --pose-dir /data/IsoGD_openpose \\
        --out prepared/isogd --static-run checkpoints/static --depth-run checkpoints/depth
    gesture-jax prepare index --index clips/index.csv --out prepared/clips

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
  p.add_argument('--workers', type=int, default=1, help='worker processes')
  p.add_argument('--shards', type=int, default=16, help='shards per split')
  p.add_argument('--protocol', choices=('official', 'thesis'), default='official',
                 help="IsoGD's released splits, or the thesis's re-shuffle (leaks subjects)")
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


def run(args, overrides=()) -> dict:
  from gesture_jax.data import dynamic_prepare as dp
  if args.dataset == 'index':
    return run_index(args)
  if args.manual_dir is None:
    raise ValueError(f'prepare {args.dataset}: needs --manual-dir (the data set root)')
  if args.dataset == 'praxis':
    raise ValueError('prepare praxis: not wired yet (its layout is not public; the reader is '
                     'configurable, see SPEC 2.2); prepare isogd and synthetic work')
  if not os.path.isdir(args.manual_dir):
    raise FileNotFoundError(f'--manual-dir {args.manual_dir}: no such folder')
  synthetic = args.dataset == 'synthetic'
  focal, class_names = args.focal_px, None
  if synthetic:
    info = _synthetic_info(args.manual_dir)
    focal, class_names = focal or float(info['focal_px']), info.get('classes')
  depth_source = ('estimators' if args.depth_run else 'ground_truth' if synthetic else 'reference')
  config = dp.PrepareConfig(focal_px=focal or dp.ISOGD_FOCAL_PX, depth_source=depth_source,
                            fps_fallback=args.fps or dp.ISOGD_FPS)
  jobs, bad_lines = dp.read_jobs(args.manual_dir, args.pose_dir, protocol=args.protocol,
                                 seed=args.seed, exclude=_read_exclude(args.thesis_exclude),
                                 with_ground_truth=synthetic)
  static_run = None if args.no_cnn else args.static_run
  summary = dp.prepare(jobs, args.out, config, static_run=static_run, depth_run=args.depth_run,
                       bad_lines=bad_lines, workers=args.workers, num_shards=args.shards,
                       overwrite=args.overwrite, dataset=args.dataset, class_names=class_names)
  splits = ', '.join(f"{k} {v['num_records']}" for k, v in summary['splits'].items())
  report = summary['report']
  print(f'prepared {splits} videos into {summary["out_dir"]} ({summary["shards_written"]} '
        f'shards written, {summary["shards_skipped"]} already done; depth: {depth_source}; '
        f'embeddings: {"none" if static_run is None else static_run})')
  if report['num_bad_lines'] or report['num_bad_videos']:
    print(f"skipped {report['num_bad_lines']} list lines and {report['num_bad_videos']} videos "
          f"({report['bad_video_reasons']}); see {os.path.join(summary['out_dir'], 'report.json')}")
  return summary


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
                            fps_fallback=args.fps or dp.ISOGD_FPS)
  static_run = None if args.no_cnn else args.static_run
  summary = clip_index.prepare_clips(index, args.out, config, seed=args.seed, fps=args.fps,
                                     static_run=static_run, depth_run=args.depth_run,
                                     workers=args.workers, num_shards=args.shards,
                                     overwrite=args.overwrite)
  splits = ', '.join(f"{k} {v['num_records']}" for k, v in summary['splits'].items())
  report = summary['report']
  print(f'prepared {splits} clips of {len(summary["class_names"])} classes into '
        f'{summary["out_dir"]} (depth: {depth_source}; embeddings: '
        f'{"none, pose only" if static_run is None else static_run})')
  if report['num_bad_lines'] or report['num_bad_videos']:
    print(f"skipped {report['num_bad_lines']} index rows and {report['num_bad_videos']} clips "
          f"({report['bad_video_reasons']}); see {os.path.join(summary['out_dir'], 'report.json')}")
  return summary
