"""`gesture-jax runtime`: run the HRI runtime's processes (SPEC 7).

    gesture-jax runtime scenario --out runs/scenario
    gesture-jax runtime up --config runtime:replay --out runs/replay \\
        --config.source.path=rec/ --config.skeleton.path=rec_json/ \\
        --config.gesture.static_run=checkpoints/demo/static

``scenario`` plays the scripted session of ch. 3.5 through every process
(``runtime.scenario``) and writes, in ``--out``: ``session.json`` (the log:
control periods, detections, activations, FSM transitions and actions,
faults, the scene's truth), ``timeline.png`` (Fig. 3.15's panels) and
``scenario.json`` (the acceptance checks). It exits 1 if a check fails.
``up`` runs any config until the session ends or Ctrl-C.
"""

from __future__ import annotations

DESCRIPTION = """\
Starts the runtime's nodes (source, skeleton, gesture, controller) as separate
processes linked by nng, watches and restarts them, and stops them all on
Ctrl-C. `scenario` runs the synthetic scripted session and checks it.
"""


def add_parser(sub) -> None:
  p = sub.add_parser('runtime', help='run the HRI runtime (nodes, FSM, safety, robot)',
                     description=DESCRIPTION)
  actions = p.add_subparsers(dest='action', required=True, metavar='ACTION')
  for name, help_text in (('up', 'start the nodes of a runtime config'),
                          ('scenario', 'play the scripted session of ch. 3.5 and check it')):
    a = actions.add_parser(name, help=help_text)
    a.add_argument('--config', default='runtime:scenario',
                   help='runtime config (default: %(default)s)')
    a.add_argument('--out', required=True, metavar='DIR', help='run folder')
    a.set_defaults(func=run)


def check_extra() -> None:
  """The runtime extra (pynng, flatbuffers) is installed; else a one-line user error."""
  import importlib.util
  missing = [m for m in ('pynng', 'flatbuffers') if importlib.util.find_spec(m) is None]
  if missing:
    raise ValueError(f'the runtime needs {" and ".join(missing)}: install the runtime extra, '
                     "pip install 'gesture-jax[runtime]' (from a checkout: pip install "
                     "'.[runtime]')")


def run(args, overrides=()) -> dict:
  import os
  import sys

  from gesture_jax import config as config_lib
  check_extra()
  from gesture_jax.runtime import supervisor

  cfg = config_lib.load_config(args.config, overrides)
  cfg.run_dir = os.path.abspath(args.out)
  result = supervisor.up(cfg.to_dict())
  print(f"runtime: stopped by {result['stopped_by']}; controller exit "
        f"{result['controller_exit']}; restarts {result['restarts']}")
  failed = result.get('failed')
  if failed:
    print(
        f"gesture-jax runtime: error: the {failed['node']} node died {len(failed['exits'])} "
        f"times; the robot was stopped; last: {failed['last_error'] or '(empty log)'} "
        f"(see {failed['log']})", file=sys.stderr)
    raise SystemExit(1)
  if result['controller_exit'] not in (0, None):
    print(
        f"gesture-jax runtime: error: the controller exited with {result['controller_exit']} "
        f"(see {os.path.join(cfg.run_dir, 'logs', 'controller.log')})", file=sys.stderr)
    raise SystemExit(1)
  if args.action == 'scenario':
    report = finish_scenario(cfg.to_dict())
    failed = [name for name, (ok, _) in report['checks'].items() if not ok]
    for name, (ok, detail) in report['checks'].items():
      print(f"  {'ok  ' if ok else 'FAIL'} {name}: {detail}")
    print(f"wrote {report['log']}, {report['timeline']}")
    if failed:
      raise SystemExit(1)
    return report
  return result


def finish_scenario(config) -> dict:
  """Merges the scene's truth into the session log, plots it and checks it."""
  import os

  from gesture_jax import files
  from gesture_jax.runtime import robot, scenario, timeline

  run_dir = config['run_dir']
  log_path = os.path.join(run_dir, 'session.json')
  log = timeline.load_log(log_path)
  truth_path = os.path.join(run_dir, 'truth.json')
  if os.path.exists(truth_path):
    import json
    with open(truth_path, encoding='utf-8') as f:
      rows = json.load(f)
    log['truth'] = [dict(row, t=row['t'] - log['t0']) for row in rows]
  timeline.write_log(log_path, log)
  png = timeline.plot_timeline(log, os.path.join(run_dir, 'timeline.png'),
                               title='gesture-jax runtime scenario')
  checks = scenario.check_session(log, stop_time_s=config['controller']['stop_time_s'],
                                  arm=robot.ArmConfig(**config['controller']['arm']),
                                  ssm_in_teach=bool(config['controller'].get('ssm_in_teach')))
  report = {'log': log_path, 'timeline': png, 'checks': checks, 'summary': timeline.summary(log)}
  files.write_json(os.path.join(run_dir, 'scenario.json'), report)
  return report
