"""``gesture-jax runtime up``: start the nodes, watch them, stop them (SPEC 7).

``up(config)`` checks the whole config first (addresses, backends, files,
script, FSM, safety and arm settings), writes it to
``<run_dir>/runtime.json``, and starts each node of
``supervisor.nodes`` as its own process (``python -m
gesture_jax.runtime.nodes <node>``, in its own session, its output appended
to ``<run_dir>/logs/<node>.log``). Then it watches them:

  * the controller ending ends the run (exit code 0: the session reached
    END, or was shut down);
  * another node dying is reported to the controller at once (a ``halt``
    Command naming the node and its exit code: the robot goes to a
    monitored stop), and the node is restarted after ``restart_delay_s``,
    at most ``max_restarts`` times within ``restart_window_s`` (then the
    run stops, with the node and the last line of its log in ``failed``,
    and ``gesture-jax runtime`` exits 1); once every restarted node runs its loop
    again (its ``nodes/<node>.json`` names its new pid), a ``resume``
    Command clears that cause (the controller's own message timeouts still
    hold the stop until the messages are back);
  * a source that ends its stream (a video file) ends the run.

Stopping (Ctrl-C, SIGTERM, the end of the run): a ``shutdown`` Command
first (the controller brings the arm to rest and writes its log), then
SIGTERM to every node, then SIGKILL to any still running after
``stop_timeout_s``. Nodes also die with the supervisor (``PR_SET_PDEATHSIG``
in ``nodes``), so no process outlives it. ``<run_dir>/supervisor.json``
records the pids, exit codes and restarts.

Example::

    from gesture_jax import config as config_lib
    from gesture_jax.runtime import supervisor

    cfg = config_lib.load_config('runtime:scenario')
    cfg.run_dir = 'runs/scenario'
    result = supervisor.up(cfg.to_dict())
    result['controller_exit'], result['restarts']     # 0, {'source': 0, ...}
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from typing import Callable, Mapping

from gesture_jax import files
from gesture_jax.runtime import fsm, frame_ring, messages, nodes, robot, safety, scenario, transport

log = logging.getLogger(__name__)

POLL_S = 0.05
# glibc serves allocations above its mmap threshold with fresh mmap'd pages,
# so every 2 MB frame buffer would fault its pages in anew (measured on this
# project's 2-core VM: 1.4 ms per 2 MB copy, 0.1 ms with the heap reused).
# The nodes get fixed thresholds above a 1080p RGB-D frame; a value set in
# the environment already wins.
NODE_ENV = {'MALLOC_MMAP_THRESHOLD_': str(32 << 20), 'MALLOC_TRIM_THRESHOLD_': str(128 << 20)}


def node_environment(base: Mapping[str, str] | None = None) -> dict[str, str]:
  """The environment of a node process: ``base`` (os.environ) plus ``NODE_ENV`` defaults."""
  env = dict(os.environ if base is None else base)
  for key, value in NODE_ENV.items():
    env.setdefault(key, value)
  return env


SOURCE_KINDS = ('synthetic', 'video', 'webcam', 'opensign')
SKELETON_KINDS = ('synthetic', 'openpose', 'mediapipe')
GESTURE_KINDS = ('replay', 'static')


def check_config(config: Mapping) -> dict:
  """Checks a runtime config before anything starts; ValueError naming the key.

  Returns the config as a plain dict with ``run_dir`` absolute.
  """
  config = dict(config)
  if not config.get('run_dir'):
    raise ValueError('runtime config: run_dir is empty (use --out DIR)')
  config['run_dir'] = os.path.abspath(config['run_dir'])
  tc = transport.TransportConfig.from_mapping(config.get('transport'))
  transport.addresses(config.get('addresses'), run_dir=config['run_dir'],
                      allow_remote=tc.allow_remote)
  source, skeleton, gesture = config['source'], config['skeleton'], config['gesture']
  sup = config['supervisor']
  for key, value, kinds in (('source.kind', source['kind'],
                             SOURCE_KINDS), ('skeleton.kind', skeleton['kind'], SKELETON_KINDS),
                            ('gesture.kind', gesture['kind'], GESTURE_KINDS)):
    if value not in kinds:
      raise ValueError(f'runtime config: {key} = {value!r} is not one of {kinds}')
  unknown = sorted(set(sup['nodes']) - set(nodes.NODES))
  if unknown or not sup['nodes']:
    raise ValueError(f'runtime config: supervisor.nodes {sup["nodes"]} must be some of '
                     f'{nodes.NODES}')
  synthetic_needed = source['kind'] == 'synthetic'
  if (skeleton['kind'] == 'synthetic' or gesture['kind'] == 'replay') and not synthetic_needed:
    raise ValueError('runtime config: skeleton.kind = synthetic and gesture.kind = replay need '
                     "the synthetic scene (source.kind = 'synthetic')")
  if source['kind'] in ('video', 'opensign') and not os.path.exists(source['path']):
    raise FileNotFoundError(f'runtime config: source.path {source["path"]!r} does not exist')
  if skeleton['kind'] == 'openpose' and not os.path.isdir(skeleton['path']):
    raise FileNotFoundError(f'runtime config: skeleton.path {skeleton["path"]!r} is not a '
                            'folder of OpenPose JSON')
  if skeleton['kind'] == 'mediapipe' and not os.path.isfile(skeleton['python']):
    raise FileNotFoundError(f'runtime config: skeleton.python {skeleton["python"]!r} is not '
                            "the mediapipe venv's python")
  if gesture['kind'] == 'static':
    for key in ('static_run', 'depth_run'):
      if (gesture[key] or key == 'static_run') and not os.path.isdir(gesture[key]):
        raise FileNotFoundError(f'runtime config: gesture.{key} {gesture[key]!r} is not a run '
                                'folder')
  if gesture.get('dynamic_run'):
    if not os.path.isdir(gesture['dynamic_run']):
      raise FileNotFoundError(f'runtime config: gesture.dynamic_run {gesture["dynamic_run"]!r} '
                              'is not a run folder')
    manifest = os.path.join(gesture['dynamic_prepared_dir'] or '.', 'manifest.json')
    if not os.path.isfile(manifest):
      raise FileNotFoundError(f'runtime config: gesture.dynamic_prepared_dir '
                              f'{gesture["dynamic_prepared_dir"]!r} has no manifest.json (the '
                              'prepared folder the dynamic run was trained on)')
    if not int(gesture['dynamic_stride']) >= 1 or not int(gesture['dynamic_every']) >= 1:
      raise ValueError('runtime config: gesture.dynamic_stride and dynamic_every must be >= 1')
  if synthetic_needed:
    scenario.check_script(config['scene']['script'])
    scenario.SyntheticScene(config['scene']['seed'], width=source['width'], height=source['height'],
                            focal_px=source['focal_px'],
                            false_positive_rate=config['scene']['false_positive_rate'],
                            flip_rate=config['scene']['flip_rate'],
                            lost_rate=config['scene']['lost_rate'])
  cfg = config['controller']
  fsm.make_config(cfg['gestures'])
  safety.check_config(safety.SafetyConfig(**cfg['safety']))
  robot.check_arm_config(robot.ArmConfig(**cfg['arm']))
  for key in ('skeleton_timeout_s', 'gesture_timeout_s', 'contact_threshold_n', 'stop_time_s',
              'max_speed', 'duration_s'):
    if not float(cfg[key]) > 0:
      raise ValueError(f'runtime config: controller.{key} = {cfg[key]!r} must be > 0')
  if cfg['robot'] == 'scenario' and not synthetic_needed:
    raise ValueError("runtime config: controller.robot = 'scenario' needs the synthetic scene")
  return config


class _Node:
  """One node's process and history."""

  def __init__(self, name: str, config_path: str, run_dir: str):
    self.name, self.config_path = name, config_path
    self.log_path = os.path.join(run_dir, 'logs', f'{name}.log')
    self.proc: subprocess.Popen | None = None
    self.pids, self.exits, self.restarts = [], [], 0
    self.restart_times: list[float] = []
    self.down_since: float | None = None

  def start(self) -> None:
    os.makedirs(os.path.dirname(self.log_path), exist_ok=True)
    with open(self.log_path, 'ab') as out:
      self.proc = subprocess.Popen([
          sys.executable, '-m', 'gesture_jax.runtime.nodes', self.name, '--config', self.config_path
      ], stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                                   env=node_environment())
    self.pids.append(self.proc.pid)
    self.down_since = None
    log.info('started %s (pid %d)', self.name, self.proc.pid)

  def poll(self) -> int | None:
    return None if self.proc is None else self.proc.poll()

  def record(self) -> dict:
    return {'pids': self.pids, 'exits': self.exits, 'restarts': self.restarts, 'log': self.log_path}


def last_log_line(path: str, tail_bytes: int = 4096) -> str:
  """The last non-empty line of a node's log (its traceback's error), or ''."""
  try:
    with open(path, 'rb') as f:
      f.seek(max(0, os.path.getsize(path) - tail_bytes))
      lines = f.read().decode('utf-8', 'replace').splitlines()
  except OSError:
    return ''
  return next((line.strip() for line in reversed(lines) if line.strip()), '')


def _send(pub: transport.Publisher, seq: int, kind: str, reason: str) -> None:
  pub.send('command', messages.encode(messages.CommandMessage(seq, time.time(), kind, reason)))


def up(config: Mapping, *, stop: threading.Event | None = None,
       on_tick: Callable[[dict], None] | None = None) -> dict:
  """Runs the nodes until the controller ends, ``stop`` is set, or Ctrl-C.

  Args:
    config: a runtime config (``configs/runtime.py``), as a mapping.
    stop: set it to stop the run (from another thread).
    on_tick: called every poll with ``{node: pid or None}`` (tests use it to
      inject faults).

  Returns:
    ``{'controller_exit', 'restarts', 'nodes', 'run_dir', 'stopped_by'}``,
    also written to ``<run_dir>/supervisor.json``.
  """
  config = check_config(config)
  run_dir = config['run_dir']
  os.makedirs(run_dir, exist_ok=True)
  config_path = os.path.join(run_dir, 'runtime.json')
  files.write_json(config_path, config)
  tc = transport.TransportConfig.from_mapping(config['transport'])
  addrs = transport.addresses(config['addresses'], run_dir=run_dir, allow_remote=tc.allow_remote)
  sup = config['supervisor']
  ring_key = frame_ring.run_key(run_dir)
  for path in frame_ring.remove_rings(tc.ring_dir, ring_key):  # a killed run's frames
    log.info('removed %s, a frame ring left by an earlier run', path)
  stop = stop or threading.Event()
  procs = {name: _Node(name, config_path, run_dir) for name in sup['nodes']}
  result = {'run_dir': run_dir, 'controller_exit': None, 'stopped_by': None}
  # SIGTERM and Ctrl-C set `stop`: the loop then shuts down in order (a
  # KeyboardInterrupt could land inside a socket or process call instead).
  interrupted = threading.Event()
  main = threading.current_thread() is threading.main_thread()
  previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
  if main:
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: (interrupted.set(), stop.set()))
  seq = 0
  try:
    with transport.Publisher(addrs['command'], tc) as commands:
      for node in procs.values():
        node.start()
      down: dict[str, str] = {}
      while not stop.is_set():
        now = time.monotonic()
        for name, node in procs.items():
          if node.proc is None:  # waiting to be restarted
            if now - node.down_since >= float(sup['restart_delay_s']):
              node.restarts += 1
              node.restart_times.append(now)
              node.start()
            continue
          rc = node.poll()
          if rc is None:
            # A restarted node is back once its loop runs (its counters file
            # names its new pid); when no node is down any more, resume.
            if name in down and _serving(run_dir, name, node.proc.pid):
              down.pop(name)
              log.info('%s is serving again (pid %d)', name, node.proc.pid)
              if not down:
                _send(commands, seq, 'resume', f'{name} restarted')
                seq += 1
            continue
          node.exits.append(rc)
          if name == 'source':  # a killed source leaves its frame ring
            frame_ring.remove_rings(tc.ring_dir, ring_key, node.proc.pid)
          node.proc = None
          if name == 'controller':
            result['controller_exit'], result['stopped_by'] = rc, 'controller'
            stop.set()
            break
          if name == 'source' and rc == 0 and config['source']['kind'] != 'synthetic':
            result['stopped_by'] = 'end of stream'
            stop.set()
            break
          down[name] = f'{name} died (exit code {rc})'
          log.warning('%s', down[name])
          _send(commands, seq, 'halt', '; '.join(down.values()))
          seq += 1
          window = float(sup.get('restart_window_s', 60.0))
          recent = [t for t in node.restart_times if now - t <= window]
          if not sup['restart'] or len(recent) >= int(sup['max_restarts']):
            result['stopped_by'] = f'{name} died {len(node.exits)} times'
            result['failed'] = {
                'node': name, 'exits': list(node.exits), 'last_error': last_log_line(node.log_path),
                'log': node.log_path
            }
            log.error('%s died %d times (%d restarts within %g s); last: %s; see %s', name,
                      len(node.exits), len(recent), window, result['failed']['last_error'],
                      node.log_path)
            stop.set()
            break
          node.down_since = now
        if on_tick is not None:
          on_tick({n: (p.proc.pid if p.proc is not None else None) for n, p in procs.items()})
        stop.wait(POLL_S)
      if interrupted.is_set():
        result['stopped_by'] = 'interrupted'
      if result['stopped_by'] is None:
        result['stopped_by'] = 'stop requested'
      _send(commands, seq, 'shutdown', result['stopped_by'])
      _stop_all(procs, float(sup['stop_timeout_s']))
  except KeyboardInterrupt:
    result['stopped_by'] = 'interrupted'
    raise
  finally:
    _stop_all(procs, float(sup['stop_timeout_s']))  # (a no-op when the nodes are stopped)
    if main:
      for sig, handler in previous.items():
        signal.signal(sig, handler)
    controller = procs.get('controller')
    if controller is not None and result['controller_exit'] is None and controller.exits:
      result['controller_exit'] = controller.exits[-1]
    result['restarts'] = {name: node.restarts for name, node in procs.items()}
    result['nodes'] = {name: node.record() for name, node in procs.items()}
    frame_ring.remove_rings(tc.ring_dir, ring_key)
    files.write_json(os.path.join(run_dir, 'supervisor.json'), result)
  if interrupted.is_set():
    raise KeyboardInterrupt('interrupted')  # the command line's Ctrl-C message and status
  return result


def _serving(run_dir: str, name: str, pid: int) -> bool:
  """Whether ``nodes/<name>.json`` was written by process ``pid`` (its loop is running)."""
  try:
    with open(os.path.join(run_dir, 'nodes', f'{name}.json'), encoding='utf-8') as f:
      return json.load(f).get('pid') == pid
  except (OSError, ValueError):
    return False


def _stop_all(procs: Mapping[str, _Node], timeout: float) -> None:
  """SIGTERM every running node (the controller first), SIGKILL what is left after ``timeout``."""
  order = sorted(procs.values(), key=lambda n: n.name != 'controller')
  running = [n for n in order if n.proc is not None and n.proc.poll() is None]
  for node in running:
    node.proc.send_signal(signal.SIGTERM)
  deadline = time.monotonic() + timeout
  for node in running:
    try:
      node.proc.wait(max(0.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
      log.warning('%s did not stop in %.1f s; killing it', node.name, timeout)
      node.proc.kill()
      node.proc.wait()
  for node in order:
    if node.proc is not None and node.proc.poll() is not None:
      node.exits.append(node.proc.returncode)
      node.proc = None
