"""The runtime's processes: source, skeleton, gesture, controller (thesis ch. 3.2.3, 3.5; SPEC 7).

Each node is its own process, started by the supervisor
(``runtime.supervisor``) as::

    python -m gesture_jax.runtime.nodes <node> --config <run_dir>/runtime.json

and each is a small loop around pure functions, with its I/O at the edges:

  ``source``      reads or renders frames and holds the newest in a
                  ``transport.FrameServer`` (request-reply; stale frames are
                  dropped and counted). Backends: ``runtime.sources`` (video
                  file, webcam, OpenSign ``.bin`` recording) or the
                  synthetic scripted scene (``runtime.scenario``), which also
                  publishes each frame's ground truth on the ``truth`` stream.
  ``skeleton``    asks for the newest frame when it is free, extracts the
                  person's BODY_25 keypoints (``runtime.skeletons``: OpenPose
                  JSON replay, MediaPipe in its own venv; or the synthetic
                  ground truth), measures each joint's depth in the frame's
                  depth map, and publishes a Skeleton per frame (all-zero
                  body when nobody is seen), and passes the frame on (the
                  ``images`` stream) when the gesture node classifies
                  images.
  ``gesture``     labels both hands of every frame, with the static CNN
                  (``inference.FramePredictor.step``: crops, joint depth
                  kept unless confidence > 0.5, 5-frame activation) or by
                  replaying the scene's labels through the same
                  activation; debounces (``runtime.debounce``: one command
                  per deliberate gesture); publishes one Gesture per hand
                  and frame; with ``gesture.dynamic_run``, also the
                  dynamic classifier's windows (``runtime.dynamic_stream``;
                  hand ``unknown``).
  ``controller``  the FSM (``runtime.fsm``), speed and separation monitoring
                  (``runtime.safety``) and the robot adapter
                  (``runtime.robot``) in a ``period_s`` (5 ms) loop;
                  publishes Status; writes the session log.

Fail-safe (SPEC 7). The controller goes to a monitored stop, naming why,
when skeleton or gesture messages stop for longer than their timeouts, and
when the supervisor reports a dead node (a ``halt`` Command); it leaves it
when the messages (or the node) are back. Perception must be live before
INIT ends: the robot does not start a session blind.

Every node writes ``<run_dir>/nodes/<node>.json`` (its counters, rejected
messages by reason, pid) twice a second and when it stops; SIGTERM and
SIGINT stop a node cleanly (sockets closed, files written), and a node
dies with its supervisor (``PR_SET_PDEATHSIG``), so none is left orphaned.

Why one module: the four loops share their context (config, addresses,
stop flag, counters file) and are each a page long; split apart they
would be four modules importing one another's helpers.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import logging
import os
import signal
import sys
import threading
import time
from typing import Any, Callable, Mapping

import numpy as np

from gesture_jax import files
from gesture_jax.runtime import frame_ring, messages, transport

log = logging.getLogger(__name__)

NODES = ('source', 'skeleton', 'gesture', 'controller')
STATS_EVERY_S = 0.5
TRUTH_EVERY_S = 2.0  # the synthetic source rewrites truth.json this often
PR_SET_PDEATHSIG = 1


class Context:
  """What a node loop needs: its config, addresses, stop flag and counters file."""

  def __init__(self, name: str, config: Mapping):
    self.name = name
    self.config = config
    self.run_dir = config['run_dir']
    self.transport = transport.TransportConfig.from_mapping(config.get('transport'))
    self.addresses = transport.addresses(config.get('addresses'), run_dir=self.run_dir,
                                         allow_remote=self.transport.allow_remote)
    self.stop = threading.Event()
    # The node's counters, read at each write (so the last write has the last frame's).
    self.snapshot: Callable[[], Mapping[str, Any]] = dict
    self._written = 0.0
    self.started = time.time()

  def write_stats(self, force: bool = False, **extra) -> None:
    """Writes ``nodes/<name>.json`` (at most every ``STATS_EVERY_S`` unless ``force``)."""
    now = time.monotonic()
    if not force and now - self._written < STATS_EVERY_S:
      return
    self._written = now
    path = os.path.join(self.run_dir, 'nodes', f'{self.name}.json')
    os.makedirs(os.path.dirname(path), exist_ok=True)
    record = {
        'node': self.name, 'pid': os.getpid(), 'started': self.started, 'updated': time.time(),
        **self.snapshot(), **extra
    }
    files.write_json(path, record)


def needs_images(config: Mapping) -> bool:
  """Whether the gesture node classifies images (the static CNN, or a dynamic run)."""
  gesture = config['gesture']
  return gesture['kind'] == 'static' or bool(gesture.get('dynamic_run'))


def _read_json(path: str):
  with open(path, encoding='utf-8') as f:
    return json.load(f)


# ----------------------------------------------------------------------------
# source
# ----------------------------------------------------------------------------


def run_source(ctx: Context) -> int:
  """Frames -> FrameServer (and the truth stream for the synthetic scene)."""
  cfg = ctx.config['source']
  synthetic = cfg['kind'] == 'synthetic'
  fps = float(cfg['fps'])
  with transport.FrameServer(ctx.addresses['frames'], ctx.transport) as server, \
       frame_ring.FrameWriter.for_run(ctx.transport, ctx.run_dir) as writer:
    serving = threading.Thread(target=server.serve, args=(ctx.stop,), daemon=True)
    serving.start()
    if synthetic:
      return _synthetic_source(ctx, server, writer, fps)
    from gesture_jax.runtime import sources  # pylint: disable=import-outside-toplevel
    options = {
        k: v for k, v in cfg.items() if k not in ('kind', 'focal_px') and v not in ('', None)
    }
    with sources.open_source({'kind': cfg['kind'], **options}) as source, \
         _CameraStream(ctx) as camera:
      ctx.snapshot = lambda: {'server': dict(server.stats), 'source': dict(source.stats)}
      # A file plays at its rate (config fps, else the file's); a webcam's
      # read waits for the camera, so it is not paced again.
      pace = None if cfg['kind'] == 'webcam' else (fps if fps > 0 else source.fps or 20.0)
      seq, next_t = 0, time.monotonic()
      while not ctx.stop.is_set():
        # The source converts the frame straight into the ring's next slot.
        if source.read(alloc=writer.alloc) is None:
          log.info('source: end of stream after %d frames', seq)
          break
        buf = writer.publish(seq, time.time())
        server.offer(buf)
        camera.send(buf)
        seq += 1
        ctx.write_stats()
        if pace is not None:
          next_t = _pace(next_t, pace, ctx.stop)
    ctx.write_stats(force=True)
  return 0


class _CameraStream:
  """Every camera frame to the gesture node (the ``images`` stream), when it classifies images.

  The gesture pipeline runs at the camera rate, the skeleton at its own
  (ch. 3.2.3: ~20 fps against ~5 fps), so the gesture node gets every frame
  from the source, not the skeleton node's.
  """

  def __init__(self, ctx: Context):
    self.pub = (transport.Publisher(ctx.addresses['images'], ctx.transport)
                if needs_images(ctx.config) else None)

  def send(self, buf) -> None:
    if self.pub is not None:
      self.pub.send(messages.identify(buf), buf)

  def __enter__(self):
    return self

  def __exit__(self, *exc_info):
    if self.pub is not None:
      self.pub.close()


def _pace(next_t: float, fps: float, stop: threading.Event) -> float:
  """Sleeps until the next frame time; returns the one after (no catching up)."""
  next_t += 1.0 / fps
  delay = next_t - time.monotonic()
  if delay > 0:
    stop.wait(delay)
    return next_t
  return time.monotonic()


def _synthetic_source(ctx: Context, server, writer, fps: float) -> int:
  from gesture_jax.runtime import scenario  # pylint: disable=import-outside-toplevel
  cfg, scene_cfg = ctx.config['source'], ctx.config['scene']
  script = scenario.check_script(scene_cfg['script'])
  scene = scenario.SyntheticScene(scene_cfg['seed'], width=cfg['width'], height=cfg['height'],
                                  focal_px=cfg['focal_px'],
                                  false_positive_rate=scene_cfg['false_positive_rate'],
                                  flip_rate=scene_cfg['flip_rate'],
                                  lost_rate=scene_cfg['lost_rate'])
  truth_path = os.path.join(ctx.run_dir, 'truth.json')
  rows = _read_json(truth_path) if os.path.exists(truth_path) else []
  seq = rows[-1]['seq'] + 1 if rows else 0  # a restarted source goes on numbering
  person, phase = scenario.init_person(script[0].distance_m if script else 2.0), 'init'
  with transport.Publisher(ctx.addresses['truth'], ctx.transport) as truth_pub, \
       transport.Subscriber(ctx.addresses['status'], ('status',), ctx.transport) as status_sub, \
       _CameraStream(ctx) as camera:
    ctx.snapshot = lambda: {
        'server': dict(server.stats), 'status': dict(status_sub.stats), 'phase_seen': phase,
        'beat': person.beat
    }
    next_t = truth_written = time.monotonic()
    try:
      while not ctx.stop.is_set():
        while (buf := status_sub.recv(0.0)) is not None:
          phase = messages.decode(buf, 'status').state or phase
        now = time.time()
        person, act = scenario.person_step(person, now, phase, script)
        rgb, depth, truth = scene.render(seq, act)
        truth_pub.send(
            'skeleton',
            messages.encode(
                messages.SkeletonMessage(seq, now, truth.body, truth.left_hand, truth.right_hand,
                                         track_id=0)))
        truth_pub.send(
            'gesture',
            messages.encode(messages.GestureMessage(seq, now, truth.label, 1.0, False, truth.side)))
        buf = writer.encode(messages.FrameMessage(seq, now, rgb, depth))
        server.offer(buf)
        camera.send(buf)
        rows.append({
            't': now, 'seq': seq, 'label': truth.label, 'intended': truth.intended,
            'false_positive': truth.false_positive, 'lost': truth.lost,
            'distance_m': act.distance_m, 'beat': act.beat, 'reflex': act.reflex
        })
        seq += 1
        if time.monotonic() - truth_written >= TRUTH_EVERY_S:
          files.write_json(truth_path, rows)
          truth_written = time.monotonic()
        ctx.write_stats()
        next_t = _pace(next_t, fps, ctx.stop)
    finally:
      files.write_json(truth_path, rows)
      ctx.write_stats(force=True)
  return 0


# ----------------------------------------------------------------------------
# skeleton
# ----------------------------------------------------------------------------


class _BySeq:
  """The recent messages of some kinds on a stream, by seq (truth, forwarded frames).

  ``decode`` turns a verified buffer into a message with a ``seq``, or None
  (a frame no longer in the source's ring); default ``messages.decode``.
  """

  def __init__(self, sub: transport.Subscriber, kinds: tuple[str, ...], keep: int = 256,
               decode=None):
    self.sub, self.kinds, self.keep = sub, kinds, keep
    self.decode = decode or (lambda buf: messages.decode(buf, messages.identify(buf)))
    self.by_seq: dict[int, Any] = {}
    self.late = 0

  def get(self, seq: int, wait_s: float):
    deadline = time.monotonic() + wait_s
    while seq not in self.by_seq:
      buf = self.sub.recv(max(0.0, deadline - time.monotonic()))
      if buf is None:
        self.late += 1
        return None
      if messages.identify(buf) in self.kinds:  # (the subscriber verified it)
        message = self.decode(buf)
        if message is not None:
          self.by_seq[message.seq] = message
      if len(self.by_seq) > self.keep:
        for old in sorted(self.by_seq)[:len(self.by_seq) - self.keep]:
          del self.by_seq[old]
    return self.by_seq.pop(seq)


def run_skeleton(ctx: Context) -> int:
  """Frame requests -> keypoints + joint depth -> Skeleton (and Frame) messages."""
  from gesture_jax.runtime import skeletons  # pylint: disable=import-outside-toplevel
  cfg = ctx.config['skeleton']
  truth_sub = backend = None
  if cfg['kind'] == 'synthetic':
    truth_sub = transport.Subscriber(ctx.addresses['truth'], ('skeleton', 'gesture'), ctx.transport)
    truth = _BySeq(truth_sub, ('skeleton',))
  else:
    options = {k: v for k, v in cfg.items() if k not in ('kind', 'truth_wait_s', 'fps') and v != ''}
    backend = skeletons.open_backend({'kind': cfg['kind'], **options})
  counts = {'frames': 0, 'no_person': 0}
  # skeleton.fps > 0 caps the extraction rate (the thesis's OpenPose gave ~5 fps).
  fps = float(cfg.get('fps') or 0.0)
  next_t = time.monotonic()
  reader = frame_ring.FrameReader.for_run(ctx.transport, ctx.run_dir)
  try:
    with transport.FrameClient(ctx.addresses['frames'], ctx.transport) as client, \
         transport.Publisher(ctx.addresses['skeleton'], ctx.transport) as pub:
      ctx.snapshot = lambda: {
          'client': dict(client.stats), 'publisher': dict(pub.stats), 'reader': dict(reader.stats),
          **counts
      }
      while not ctx.stop.is_set():
        buf = client.request(ctx.transport.recv_timeout)
        ctx.write_stats()
        if buf is None:
          continue
        # Read-only views of the ring slot, no copy; checked intact after use.
        frame, ref = reader.view(buf, client.message)
        if frame is None:  # its ring slot was rewritten, or no ring (counted by the reader)
          continue
        if truth_sub is not None:
          found = truth.get(frame.seq, float(cfg['truth_wait_s']))
          detection = None if found is None or not np.any(found.body[:, 2] > 0) else found
          counts['late_truth'] = truth.late
        else:
          detection = backend.extract(frame.seq, frame.rgb, frame.depth)
        counts['frames'] += 1
        if detection is None:
          counts['no_person'] += 1
          body = np.zeros((messages.BODY_JOINTS, 3), np.float32)
          left = right = None
          track = -1
        else:
          body, left, right = detection.body, detection.left_hand, detection.right_hand
          track = detection.track_id
        depth = skeletons.joint_depth_at(body, frame.depth)
        if not reader.intact(ref):  # the source rewrote the slot meanwhile (counted)
          continue
        pub.send(
            'skeleton',
            messages.encode(
                messages.SkeletonMessage(frame.seq, frame.timestamp, body, left, right,
                                         None if frame.depth is None else depth, track)))
        if fps > 0:
          next_t = _pace(next_t, fps, ctx.stop)
  finally:
    reader.close()
    if truth_sub is not None:
      truth_sub.close()
    if backend is not None:
      backend.close()
    ctx.write_stats(force=True)
  return 0


# ----------------------------------------------------------------------------
# gesture
# ----------------------------------------------------------------------------


def waits_for_own_skeleton(latest_seq: int | None, previous_seq: int | None,
                           frame_seq: int) -> bool:
  """Whether frame ``frame_seq`` waits (briefly) for its own skeleton; pure.

  It does when the skeleton node keeps up with the camera: its last two
  skeletons were of consecutive frames (or fewer than two came yet) and
  none of this frame's is in. At a lower skeleton rate (ch. 3.2.3: ~5 fps
  against the camera's ~20) a frame never waits: it takes the latest.
  """
  if latest_seq is not None and latest_seq >= frame_seq:
    return False
  return latest_seq is None or previous_seq is None or latest_seq - previous_seq == 1


def skeleton_for_frame(latest: messages.SkeletonMessage | None, seq: int, timestamp: float,
                       max_age_s: float) -> messages.SkeletonMessage:
  """The skeleton a frame's hands are cut with: the latest one, or no one; pure.

  ch. 3.2.3: the hand location is updated at the skeleton's rate while the
  gesture pipeline runs at the camera's, so a frame uses the latest
  skeleton. One older than ``max_age_s`` (by the frames' timestamps; ours)
  is out of date: the frame gets an all-zero body, both hands missing.
  """
  if latest is not None and timestamp - latest.timestamp <= max_age_s:
    return latest
  return messages.SkeletonMessage(seq, timestamp, np.zeros((messages.BODY_JOINTS, 3), np.float32))


class _LatestSkeleton:
  """The skeleton stream's newest message, waiting ``wait_s`` for a frame's own when it may come."""

  def __init__(self, sub: transport.Subscriber, wait_s: float):
    self.sub, self.wait_s = sub, float(wait_s)
    self.latest: messages.SkeletonMessage | None = None
    self.previous_seq: int | None = None

  def for_frame(self, seq: int) -> tuple[messages.SkeletonMessage | None, bool]:
    """Takes what arrived; returns the latest skeleton and whether it is frame ``seq``'s own."""
    latest_seq = None if self.latest is None else self.latest.seq
    deadline = time.monotonic() + (self.wait_s if waits_for_own_skeleton(
        latest_seq, self.previous_seq, seq) else 0.0)
    while True:
      waiting = self.latest is None or self.latest.seq < seq
      buf = self.sub.recv(max(0.0, deadline - time.monotonic()) if waiting else 0.0)
      if buf is None:
        break
      message = messages.decode(buf, 'skeleton')
      self.previous_seq = None if self.latest is None else self.latest.seq
      self.latest = message
    return self.latest, self.latest is not None and self.latest.seq == seq


class _ReplayLabels:
  """The replay classifier: the scene's label for the signing hand, the rules for the rest.

  A hand whose elbow or wrist is not detected is ``missing``; the hand that
  is not signing hangs down (the None rule). The labels then go through the
  same 5-frame activation as the CNN's (``inference.streaming.activation``).
  Without images, the scene's per-frame truth is the gesture node's clock
  (``next_tick``): one step per camera frame.
  """

  def __init__(self, ctx: Context, class_names):
    import jax  # pylint: disable=import-outside-toplevel
    from gesture_jax.inference import frames, streaming  # pylint: disable=import-outside-toplevel
    self.frames, self.class_names = frames, tuple(class_names)
    self.sub = transport.Subscriber(ctx.addresses['truth'], ('gesture', 'skeleton'), ctx.transport)
    self.truth = _BySeq(self.sub, ('gesture',))
    self.wait_s = float(ctx.config['skeleton']['truth_wait_s'])
    self.state = streaming.init_state()
    self.activation = jax.jit(streaming.activation)

  def next_tick(self, timeout: float) -> messages.GestureMessage | None:
    """The next frame's truth (the scene publishes one per camera frame), or None."""
    deadline = time.monotonic() + timeout
    while (buf := self.sub.recv(max(0.0, deadline - time.monotonic()))) is not None:
      if messages.identify(buf) == 'gesture':
        return messages.decode(buf, 'gesture')
    return None

  def step(self, skeleton: messages.SkeletonMessage, tick) -> list[tuple[str, float, bool]]:
    truth = tick if isinstance(tick, messages.GestureMessage) else self.truth.get(
        tick.seq, self.wait_s)
    codes = []
    f = self.frames
    for side, elbow, wrist in zip(f.HANDS, f.ELBOWS, f.WRISTS):
      if skeleton.body[elbow, 2] <= 0 or skeleton.body[wrist, 2] <= 0 or truth is None:
        codes.append(self.frames.MISSING)
      elif truth.hand == side and truth.label in self.class_names:
        codes.append(self.class_names.index(truth.label))
      else:
        codes.append(self.frames.none_label_of(self.class_names))
    label = np.asarray(codes, np.int32)
    count, fired, _ = self.activation(self.state, label)
    self.state = self.state._replace(label=label, count=count)
    names = self.frames.label_names(self.class_names, label)
    return [(str(n), 1.0 if c >= self.frames.NONE else 0.0, bool(f))
            for n, c, f in zip(names, codes, np.asarray(fired))]

  def close(self):
    self.sub.close()


class _CnnLabels:
  """The static CNN (``inference.load_frame_predictor``) in its camera-loop form."""

  def __init__(self, ctx: Context):
    from gesture_jax.inference import frame_predictor  # pylint: disable=import-outside-toplevel
    cfg = ctx.config['gesture']
    self.predictor = frame_predictor.load_frame_predictor(cfg['static_run'], cfg['depth_run'] or
                                                          None, focal_px=cfg['focal_px'])
    # Compile before serving: the first two steps trace (the second with the
    # state the first returned); a compile mid-session would be a silent
    # gesture stream, a fault.
    source = ctx.config['source']
    rgb = np.zeros((source['height'], source['width'], 3), np.uint8)
    body = np.zeros((messages.BODY_JOINTS, 3), np.float32)
    depth = np.ones(rgb.shape[:2], np.float32)
    state = self.predictor.init_state()
    for _ in range(2):
      state, _ = self.predictor.step(state, rgb, body, depth)
    self.state = self.predictor.init_state()

  def step(self, skeleton: messages.SkeletonMessage, frame) -> list[tuple[str, float, bool]]:
    depth = frame.depth if frame.depth is not None or self.predictor.has_estimators else None
    if depth is None and not self.predictor.has_estimators:
      raise ValueError(f'frame {frame.seq} has no depth map and no depth run is configured '
                       '(gesture.depth_run)')
    self.state, out = self.predictor.step(self.state, frame.rgb, skeleton.body, depth)
    return [
        (str(out.hands.names[i]), float(out.hands.score[i]), bool(out.fired[i])) for i in range(2)
    ]

  def close(self):
    pass


class _DynamicLabels:
  """The dynamic classifier of ``gesture.dynamic_run`` on the stream (``runtime.dynamic_stream``).

  The settings the classifier's data was prepared with (filter window,
  reference depth, scale normalization, the static run of the embeddings)
  come from the prepared folder's ``manifest.json``
  (``gesture.dynamic_prepared_dir``). The neck and wrist depths are the
  skeleton's, kept unless a joint's confidence is > 0.5 (ch. 3.2.3). Every
  ``dynamic_stride``-th frame goes in, so that a 20 Hz camera feeds a model
  trained at 10 Hz the frame rate it knows.
  """

  def __init__(self, ctx: Context):
    from gesture_jax.data import dynamic_prepare  # pylint: disable=import-outside-toplevel
    from gesture_jax.inference import dynamic  # pylint: disable=import-outside-toplevel
    from gesture_jax.runtime import dynamic_stream  # pylint: disable=import-outside-toplevel
    cfg = ctx.config['gesture']
    manifest = _read_json(os.path.join(cfg['dynamic_prepared_dir'], 'manifest.json'))
    prepared = manifest['config']
    classifier = dynamic.load_dynamic_classifier(cfg['dynamic_run'])
    embedder = None
    if 'left' in classifier.streams or 'right' in classifier.streams:
      static_run = manifest.get('static_run') or cfg['static_run']
      if not static_run or not os.path.isdir(static_run):
        static_run = cfg['static_run']
      embedder = dynamic_prepare.load_embedder(static_run, mirror_left=prepared['mirror_left'])
    self.stride = int(cfg['dynamic_stride'])
    fps = float(ctx.config['source']['fps']) / self.stride
    make = lambda: dynamic_stream.DynamicStream(
        classifier, embedder, fps=fps, focal_px=float(cfg['focal_px']), filter_window=int(prepared[
            'filter_window']), reference_depth_m=float(prepared['reference_depth_m']),
        scale_normalization=bool(prepared['scale_normalization']), every=int(cfg[
            'dynamic_every']), min_prob=float(cfg['dynamic_min_prob']))
    # Compile before serving (a compile mid-session would silence the stream).
    source = ctx.config['source']
    warm = make()
    rgb = np.zeros((source['height'], source['width'], 3), np.uint8)
    for _ in range(classifier.length + warm.lag + dynamic_stream.CONTEXT):
      warm.push(rgb, np.zeros((dynamic_stream.JOINTS, 3), np.float32), (np.nan,) * 3)
    self.stream = make()
    self.kept = np.full((messages.BODY_JOINTS,), np.nan, np.float32)
    self.frames = 0
    self._init_gates()

  def _init_gates(self):
    from gesture_jax.pose import hands, skeleton  # pylint: disable=import-outside-toplevel
    self.update_depth = hands.update_joint_depth
    self.depth_joints = (skeleton.NECK, skeleton.LWRIST, skeleton.RWRIST)

  def step(self, skeleton: messages.SkeletonMessage, frame):
    """The window's result when one was classified at this frame, else None."""
    if skeleton.joint_depth is not None:
      self.kept = np.asarray(self.update_depth(self.kept, skeleton.joint_depth, skeleton.body[:,
                                                                                              2]))
    self.frames += 1
    if (self.frames - 1) % self.stride:
      return None
    zeros = np.zeros((messages.HAND_JOINTS, 3), np.float32)
    joints = np.concatenate([
        skeleton.body, zeros if skeleton.left_hand is None else skeleton.left_hand,
        zeros if skeleton.right_hand is None else skeleton.right_hand
    ])
    depths = tuple(self.kept[j] for j in self.depth_joints)
    return self.stream.push(frame.rgb, joints, depths)


def run_gesture(ctx: Context) -> int:
  """Camera frames + the latest skeleton -> per-hand labels and activation -> Gesture messages.

  One step per camera frame (the ``images`` stream from the source, or the
  scene's per-frame truth when no image is classified), with the latest
  skeleton (ch. 3.2.3: the gesture pipeline at ~20 fps, the skeleton at
  ~5 fps), so the 5-frame activation takes 5 camera frames: 250 ms at
  20 fps (ch. 3.5).
  """
  from gesture_jax.runtime import debounce  # pylint: disable=import-outside-toplevel
  cfg = ctx.config['gesture']
  images = None
  labeller = _CnnLabels(ctx) if cfg['kind'] == 'static' else _ReplayLabels(ctx, cfg['class_names'])
  dynamic = _DynamicLabels(ctx) if cfg.get('dynamic_run') else None
  reader = frame_ring.FrameReader.for_run(ctx.transport, ctx.run_dir)
  if needs_images(ctx.config):
    images = transport.Subscriber(ctx.addresses['images'], transport.STREAMS['images'],
                                  ctx.transport)

    def next_tick(timeout):
      buf = images.recv(timeout)
      return None if buf is None else reader.decode(buf)  # None: its ring slot was rewritten
  else:
    next_tick = labeller.next_tick
  max_age_s = float(cfg.get('skeleton_max_age_s', 0.5))
  hands_state = {'left': debounce.init(), 'right': debounce.init(), 'unknown': debounce.init()}
  rearm_s = float(cfg['rearm_s'])
  counts = {'frames': 0, 'activated': 0, 'debounced': 0, 'unpaired': 0, 'no_skeleton': 0}
  try:
    with transport.Subscriber(ctx.addresses['skeleton'], ('skeleton',), ctx.transport) as sub, \
         transport.Publisher(ctx.addresses['gesture'], ctx.transport) as pub:
      ctx.snapshot = lambda: {
          'subscriber': dict(sub.stats), 'publisher': dict(pub.stats), **counts,
          **({} if images is None else {'images': dict(images.stats), 'reader': dict(reader.stats)})
      }
      skeletons = _LatestSkeleton(sub, float(cfg.get('skeleton_wait_s', 0.02)))
      while not ctx.stop.is_set():
        tick = next_tick(ctx.transport.recv_timeout)
        ctx.write_stats()
        if tick is None:
          continue
        latest, own = skeletons.for_frame(tick.seq)
        skeleton = skeleton_for_frame(latest, tick.seq, tick.timestamp, max_age_s)
        counts['unpaired'] += int(not own)  # labelled with an earlier frame's skeleton
        counts['no_skeleton'] += int(skeleton is not latest)
        for hand, (label, score, fired) in zip(('left', 'right'), labeller.step(skeleton, tick)):
          if fired:
            hands_state[hand], fired = debounce.debounce(hands_state[hand], label, tick.timestamp,
                                                         rearm_s=rearm_s)
            counts['debounced'] += int(not fired)
          pub.send(
              'gesture',
              messages.encode(
                  messages.GestureMessage(tick.seq, tick.timestamp, label,
                                          min(max(score, 0.0), 1.0), fired, hand)))
          counts['activated'] += int(fired)
        result = None if dynamic is None else dynamic.step(skeleton, tick)
        if result is not None:  # a dynamic gesture (hand 'unknown': both hands' motion)
          fired = result.detected
          if fired:
            hands_state['unknown'], fired = debounce.debounce(hands_state['unknown'], result.label,
                                                              tick.timestamp, rearm_s=rearm_s)
          pub.send(
              'gesture',
              messages.encode(
                  messages.GestureMessage(tick.seq, tick.timestamp, result.label,
                                          min(max(result.prob, 0.0), 1.0), fired, 'unknown')))
          counts['dynamic'] = counts.get('dynamic', 0) + 1
          counts['activated'] += int(fired)
        counts['frames'] += 1
  finally:
    labeller.close()
    reader.close()
    if images is not None:
      images.close()
    ctx.write_stats(force=True)
  return 0


# ----------------------------------------------------------------------------
# controller
# ----------------------------------------------------------------------------


def run_controller(ctx: Context) -> int:
  """The FSM, safety and robot loop (``runtime.controller``)."""
  from gesture_jax.runtime import controller  # pylint: disable=import-outside-toplevel
  return controller.run(ctx)


# ----------------------------------------------------------------------------
# The process entry point
# ----------------------------------------------------------------------------

RUNNERS = {
    'source': run_source,
    'skeleton': run_skeleton,
    'gesture': run_gesture,
    'controller': run_controller,
}


def _die_with_parent() -> None:
  """Linux: SIGTERM this process when its parent (the supervisor) dies."""
  try:
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
  except (OSError, AttributeError):
    pass


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog='python -m gesture_jax.runtime.nodes')
  parser.add_argument('node', choices=NODES)
  parser.add_argument('--config', required=True, help='the run\'s runtime.json')
  args = parser.parse_args(argv)
  _die_with_parent()
  logging.basicConfig(level=logging.INFO, format=f'%(asctime)s {args.node} %(levelname)s '
                      '%(message)s')
  with open(args.config, encoding='utf-8') as f:
    config = json.load(f)
  ctx = Context(args.node, config)

  def stop(signum, frame):
    del frame
    log.info('%s: signal %d, stopping', args.node, signum)
    ctx.stop.set()

  signal.signal(signal.SIGTERM, stop)
  signal.signal(signal.SIGINT, stop)
  if os.getppid() == 1:  # the supervisor died before the prctl took effect
    return 1
  try:
    return RUNNERS[args.node](ctx)
  except Exception:  # pylint: disable=broad-except
    log.exception('%s failed', args.node)
    ctx.write_stats(force=True, error=f'{sys.exc_info()[0].__name__}: {sys.exc_info()[1]}')
    return 1


if __name__ == '__main__':
  sys.exit(main())
