"""`gesture-jax generate static | dynamic`: synthetic data in the real on-disk formats.

    gesture-jax generate static --out data/static --subjects 10 --frames-per-class 24
    gesture-jax generate dynamic --out data/dynamic --subjects 10 --classes 12

``static`` writes OpenSign-format RGB-D ``.bin`` frames with OpenPose JSON
(``gesture_jax.data.synthetic.static_hands``); ``dynamic`` writes the ChaLearn
IsoGD layout (``gesture_jax.data.synthetic.upper_body``). Arguments are
checked before anything is written; ``--overwrite`` replaces a set the
generator wrote before (never a folder it did not write).
"""

from __future__ import annotations

import os


def add_parser(sub) -> None:
  """Adds `generate static` and `generate dynamic` to an argparse subparsers object."""
  p = sub.add_parser('generate', help='write synthetic data sets in the real on-disk formats',
                     description='Writes synthetic data in the formats of the real data sets.')
  kinds = p.add_subparsers(dest='kind', required=True, metavar='KIND')
  s = kinds.add_parser(
      'static', help='OpenSign-format RGB-D .bin frames + OpenPose JSON',
      description='Synthetic static hand gestures (10 OpenSign classes) as '
      '<out>/<subject>/<label>/*.bin with OpenPose keypoint JSON per frame.')
  s.add_argument('--out', required=True)
  s.add_argument('--subjects', type=int, default=10)
  s.add_argument('--frames-per-class', type=int, default=24)
  s.add_argument('--seed', type=int, default=0)
  s.add_argument('--width', type=int, default=320)
  s.add_argument('--height', type=int, default=240)
  s.add_argument('--focal-px', type=float, default=336.0)
  _add_common(s)
  s.set_defaults(func=run_static)
  d = kinds.add_parser(
      'dynamic', help='IsoGD-style RGB + depth .avi, OpenPose JSON, 3D ground truth',
      description='Synthetic upper-body dynamic gestures in the ChaLearn IsoGD '
      'layout: <out>/{train,valid,test}/NNN/{M,K}_xxxxx.avi, *_list.txt, '
      'openpose/ JSON per frame and ground_truth/ .npz (3D joints, neck and '
      'wrist depths, hand boxes).')
  d.add_argument('--out', required=True)
  d.add_argument('--subjects', type=int, default=10, help='synthetic subjects (split 3:1:1)')
  d.add_argument('--classes', type=int, default=12, help='gesture classes (at most 15)')
  d.add_argument('--videos-per-class', type=int, default=2, help='videos per subject and class')
  d.add_argument('--seed', type=int, default=0)
  _add_common(d)
  d.set_defaults(func=run_dynamic)


def _add_common(parser) -> None:
  """The options both generators take."""
  parser.add_argument('--num-workers', type=int, default=min(2,
                                                             os.cpu_count() or 1),
                      help='rendering processes')
  parser.add_argument('--overwrite', action='store_true',
                      help='replace a set this generator wrote before')


def run_static(args, overrides=()) -> dict:
  from gesture_jax.data.synthetic import static_hands
  summary = static_hands.generate_static_dataset(args.out, subjects=args.subjects,
                                                 frames_per_class=args.frames_per_class,
                                                 seed=args.seed, width=args.width,
                                                 height=args.height, focal_px=args.focal_px,
                                                 num_workers=args.num_workers,
                                                 overwrite=args.overwrite)
  print(f'wrote synthetic static data to {os.path.abspath(args.out)}')
  return summary


def run_dynamic(args, overrides=()) -> dict:
  from gesture_jax.data.synthetic import upper_body
  summary = upper_body.generate_dynamic_dataset(args.out, subjects=args.subjects,
                                                classes=args.classes,
                                                videos_per_class=args.videos_per_class,
                                                seed=args.seed, num_workers=args.num_workers,
                                                overwrite=args.overwrite, progress=True)
  print(f"wrote {summary['num_videos']} synthetic gesture videos "
        f"({summary['num_frames']} frames) to {os.path.abspath(args.out)}")
  return summary
