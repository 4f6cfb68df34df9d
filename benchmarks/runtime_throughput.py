"""Runtime throughput: 640x480 RGB-D frames source -> skeleton over ipc and tcp; the gesture node's frames/s.

    PYTHONPATH=. python benchmarks/runtime_throughput.py --quick            # smoke run, ~25 s
    PYTHONPATH=. python benchmarks/runtime_throughput.py                    # ~60 s on 2 cores
    PYTHONPATH=. python benchmarks/runtime_throughput.py --json table.json  # also write the table

Three processes, as the runtime's nodes (ch. 3.2.3):

  * the frame source (a spawned process) encodes 640 x 480 RGB uint8 +
    float32 depth frames (``messages.FrameMessage``, stamped with
    ``time.time()``, which every process reads alike, just before
    encoding) and offers them to a ``transport.FrameServer``: as fast as it
    can (the max-rate run), or at the thesis's 20 fps (ch. 3.5);
  * the skeleton side (this process) asks for the newest frame
    (``transport.FrameClient.request``, which verifies it), decodes it
    (``messages.decode``), and, as the replay backend, reads the frame's
    pre-written OpenPose JSON (``pose.openpose.read_frame``), samples the
    joint depths and publishes a ``messages.SkeletonMessage`` carrying the
    frame's stamp (``transport.Publisher``);
  * a subscriber (a spawned process) decodes the skeletons and records when
    each arrived.

Frames travel two ways (``transport.frames``, ``runtime.frame_ring``):
inline, in Frame messages through the socket, and through the source's
shared-memory ring, where the source writes each frame once into a slot in
``/dev/shm`` and the socket carries a ~150-byte FrameRef; the skeleton side
reads it as views of the slot (``FrameReader.view``, checked intact after
the backend, as the skeleton node does). Two ring modes: the source copies
its frame into the slot (``FrameWriter.encode``), or, as the source node
does with a video, a webcam or an OpenSign recording, the frame is
converted straight into the slot (``FrameWriter.alloc``, then ``publish``;
the benchmark's stand-in for that conversion, a copy every mode's capture
makes, precedes the stamp, as the inline and copied-in modes' stamps precede
their encode). The runtime's default, 'auto', is the ring on one host.

Each run goes over ipc and over tcp on 127.0.0.1 and stops after
``--frames`` frames or ``--seconds`` seconds. It reports the frames/s
delivered, the stale frames dropped (replaced in the source's one-frame slot
before anyone asked), the latency p50 / p99 from the stamp to the decoded
frame on the skeleton side and to the decoded skeleton at the subscriber, and
the runtime overhead per frame: encode + offer (source) + transport and
verification + decode (skeleton side), medians. In the max-rate run a frame
is usually waiting when the skeleton side asks, so the request's time is the
transport and verification (plus, on a loaded machine, the source's serving
thread waiting for the interpreter lock while its capture loop encodes). At
20 fps the skeleton side is already waiting when a frame is offered, so the
age of the decoded frame is the whole overhead, end to end; that is the
figure the goal is checked against.

The gesture node: the demo's SmallCNN (``configs/static_synthetic.py``,
random init: the timing does not depend on the weights) in the frame
predictor (``inference.frame_predictor``), ``predictor.step`` on 640 x 480
frames with depth and a BODY_25 skeleton with both arms raised (both hands
cropped and classified), after warm-up.

Baselines, all measured or fixed in this run: the thesis's 20 fps pipeline
(frames/s), its 50 ms frame budget (overhead and latency), pynng's own
req/rep of the frame's bytes (the floor of inline frames), and a plain
NumPy copy of the same frame (encode + decode, and ring write + read,
alone). Goals: runtime
overhead <= 1 ms per frame, >= 200 frames/s transport on loopback. Prints
numbers, never fails on them; the three processes share the machine's
cores, so quote the core count and load printed with them.
"""

from __future__ import annotations

import argparse
import functools
import math
import multiprocessing
import os
import socket
import statistics
import tempfile
import threading
import time

import numpy as np

import table

THESIS_FPS = 20.0  # ch. 3.5: hand-gesture detection at 20 Hz
FRAME_BUDGET_MS = 1000.0 / THESIS_FPS
GOAL_OVERHEAD_MS = 1.0
GOAL_FPS = 200.0
WIDTH, HEIGHT = 640, 480
# The synthetic camera's 336 px at 320 x 240 (data/synthetic/render_static.py), at 640 x 480.
FOCAL_PX = 672.0
PERSON_DEPTH_M = 1.5
WARMUP_FRAMES = 3  # received before the timed window starts
RESULT_TIMEOUT_S = 30.0
# How frames travel, in the table's words.
FRAMES_MODES = {
    'inline': 'inline frames',
    'ring': 'ring frames (copied in)',
    'capture': 'ring frames (captured into the slot)',
}


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  p.add_argument('--frames', type=int, default=300, help='frames per transport run (at most)')
  p.add_argument('--seconds', type=float, default=6.0, help='seconds per transport run (at most)')
  p.add_argument('--steps', type=int, default=40, help='timed gesture-node steps')
  p.add_argument('--quick', action='store_true', help='30 frames, 1.5 s, 5 steps (smoke run)')
  p.add_argument('--json', default='', help='also write the table (and details) here')
  p.add_argument('--default-malloc', action='store_true',
                 help="glibc's default malloc thresholds (not the nodes' NODE_ENV)")
  args = p.parse_args(argv)
  if args.quick:
    args.frames, args.seconds, args.steps = 30, 1.5, 5
  return args


def free_port() -> int:
  with socket.socket() as s:
    s.bind(('127.0.0.1', 0))
    return s.getsockname()[1]


def median_ms(seconds) -> float:
  return 1e3 * statistics.median(seconds) if seconds else float('nan')


def percentiles_ms(seconds) -> tuple[float, float]:
  if not len(seconds):
    return float('nan'), float('nan')
  p50, p99 = np.percentile(np.asarray(seconds) * 1e3, (50, 99))
  return float(p50), float(p99)


# ----------------------------------------------------------------------------
# The scene: frames and a skeleton with both arms raised
# ----------------------------------------------------------------------------


def make_frames(count: int = 4, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
  """``count`` (rgb uint8 [480, 640, 3], depth float32 [480, 640] m): a person at 1.5 m, wall at 3 m."""
  rng = np.random.default_rng(seed)
  frames = []
  for _ in range(count):
    rgb = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    depth = np.full((HEIGHT, WIDTH), 3.0, np.float32)
    depth[40:460, 180:460] = PERSON_DEPTH_M
    depth += rng.normal(0, 0.005, depth.shape).astype(np.float32)  # Kinect-like noise
    frames.append((rgb, depth))
  return frames


def raised_arms_pose(jitter: float = 0.0, seed: int = 0) -> np.ndarray:
  """BODY_25 [25, 3] (x, y, confidence) facing the camera, both forearms up."""
  from gesture_jax.pose import skeleton as sk
  kp = np.zeros((sk.NUM_BODY_25, 3), np.float32)
  joints = {
      sk.NOSE: (320, 150), sk.NECK: (320, 200), sk.RSHOULDER: (265, 205), sk.RELBOW: (235, 160),
      sk.RWRIST: (230, 100), sk.LSHOULDER: (375, 205), sk.LELBOW: (405, 160), sk.LWRIST: (410, 100),
      sk.MIDHIP: (320, 360), sk.RHIP: (295, 360), sk.LHIP: (345, 360), sk.REYE: (310, 140), sk.LEYE:
          (330, 140), sk.REAR: (300, 145), sk.LEAR: (340, 145)
  }
  for joint, xy in joints.items():
    kp[joint] = (*xy, 0.9)
  kp[:, :2] += np.random.default_rng(seed).normal(0, jitter, (sk.NUM_BODY_25, 2))
  kp[kp[:, 2] == 0] = 0
  return kp


def hand_points(wrist_xy, seed: int = 0) -> np.ndarray:
  """An open hand [21, 3] above the wrist (the OpenPose hand layout)."""
  rng = np.random.default_rng(seed)
  points = np.zeros((21, 3), np.float32)
  points[:, 0] = wrist_xy[0] + rng.uniform(-18, 18, 21)
  points[:, 1] = wrist_xy[1] - rng.uniform(0, 45, 21)
  points[:, 2] = 0.8
  return points


def write_openpose_frames(directory: str, count: int) -> list[str]:
  """``count`` OpenPose JSON frames (one person, both hands); returns their paths."""
  from gesture_jax.pose import openpose
  from gesture_jax.pose import skeleton as sk
  paths = []
  for i in range(count):
    pose = raised_arms_pose(jitter=1.0, seed=i)
    path = os.path.join(directory, openpose.frame_filename('bench', i))
    openpose.write_frame(path, pose, hand_points(pose[sk.LWRIST], 2 * i),
                         hand_points(pose[sk.RWRIST], 2 * i + 1))
    paths.append(path)
  return paths


def joint_depth(depth: np.ndarray, pose: np.ndarray) -> np.ndarray:
  """The depth map at each detected joint's pixel (NaN for undetected joints) [25]."""
  x = np.clip(np.round(pose[:, 0]).astype(int), 0, depth.shape[1] - 1)
  y = np.clip(np.round(pose[:, 1]).astype(int), 0, depth.shape[0] - 1)
  return np.where(pose[:, 2] > 0, depth[y, x], np.nan).astype(np.float32)


# ----------------------------------------------------------------------------
# The source and the subscriber (spawned processes)
# ----------------------------------------------------------------------------


def source_main(address: str, fps: float, frames_mode: str, ring_key: str, listening, stop,
                results) -> None:
  """Offers frames until ``stop``: encoded at ``fps``, or as fast as taken (fps 0).

  At 20 fps each frame is encoded when it is offered, stamped just before
  (``frame_ring.FrameWriter``: a Frame message, or written into the ring and
  a FrameRef message). At max rate the source measures what the transport
  carries: whenever the slot was emptied it offers a pre-encoded Frame
  message (one of four) inline, or writes the frame into the ring (that
  write is the ring's transport), and sleeps 0.2 ms between looks, so that
  its loop does not hold the interpreter lock that the serving thread needs
  (a camera's capture loop waits for the camera the same way). Those frames
  carry old stamps: no latency there.
  """
  from gesture_jax.runtime import frame_ring, messages, transport
  frames = make_frames()
  encode_s, offer_s = [], []
  prepared = [
      bytes(messages.encode(messages.FrameMessage(i, 0.0, *f))) for i, f in enumerate(frames)
  ]
  with transport.FrameServer(address) as server, \
       frame_ring.FrameWriter('inline' if frames_mode == 'inline' else 'ring',
                              run_key=ring_key) as writer:
    listening.set()
    server.wait_for_peers(1, timeout=RESULT_TIMEOUT_S)
    serving = threading.Thread(target=server.serve, args=(stop,), daemon=True)
    serving.start()
    seq, tick = 0, time.monotonic()
    while not stop.is_set():
      if not fps:
        if server.held_bytes:
          time.sleep(0.0002)
          continue
        start = time.perf_counter()
        if frames_mode == 'inline':
          buf = prepared[seq % len(prepared)]
        else:
          buf = writer.encode(messages.FrameMessage(seq, 0.0, *frames[seq % len(frames)]))
        server.offer(buf)
        offer_s.append(time.perf_counter() - start)
        seq += 1
        continue
      tick += 1.0 / fps
      time.sleep(max(0.0, tick - time.monotonic()))
      rgb, depth = frames[seq % len(frames)]
      if frames_mode == 'capture':
        # The camera's frame is converted straight into the slot (the source
        # node's read(alloc=writer.alloc)); this copy stands for that
        # conversion, which every mode does, so it is the capture's, not
        # the runtime's, and the stamp follows it, as the others' precedes
        # their encode.
        slot_rgb, slot_depth = writer.alloc(HEIGHT, WIDTH, True)
        np.copyto(slot_rgb, rgb)
        np.copyto(slot_depth, depth)
        start = time.perf_counter()
        buf = writer.publish(seq, time.time())
      else:
        start = time.perf_counter()
        buf = writer.encode(messages.FrameMessage(seq, time.time(), rgb, depth))
      encoded = time.perf_counter()
      server.offer(buf)
      encode_s.append(encoded - start)
      offer_s.append(time.perf_counter() - encoded)
      seq += 1
    serving.join()
    results.put({
        'stats': dict(server.stats), 'encode_ms': median_ms(encode_s) if encode_s else math.nan,
        'offer_ms': median_ms(offer_s), 'frame_bytes': len(prepared[0]), 'message_bytes': len(buf)
    })


def raw_server_main(address: str, payload_bytes: int, listening, stop) -> None:
  """The baseline: pynng's own rep0 answering every request with the same bytes."""
  import pynng
  payload = bytes(payload_bytes)
  with pynng.Rep0(listen=address, recv_timeout=100) as rep:
    listening.set()
    while not stop.is_set():
      try:
        rep.recv_msg()
      except pynng.Timeout:
        continue
      rep.send(payload)


def subscriber_main(address: str, ready, stop, results) -> None:
  """Receives skeletons until ``stop``; reports each one's age when decoded, by seq."""
  from gesture_jax.runtime import messages, transport
  ages = {}
  with transport.Subscriber(address, kinds=('skeleton',)) as sub:
    sub.wait_for_peers(1, timeout=RESULT_TIMEOUT_S)
    ready.set()
    while True:
      buf = sub.recv(timeout=0.1)
      if buf is None:
        if stop.is_set():
          break
        continue
      skeleton = messages.decode(buf, 'skeleton')
      ages[skeleton.seq] = time.time() - skeleton.timestamp
    results.put({'ages': ages, 'stats': dict(sub.stats)})


# ----------------------------------------------------------------------------
# The skeleton side (this process)
# ----------------------------------------------------------------------------


def stream_addresses(scheme: str, run_dir: str) -> tuple[str, str]:
  if scheme == 'ipc':
    return f'ipc://{run_dir}/frames.ipc', f'ipc://{run_dir}/skeleton.ipc'
  return f'tcp://127.0.0.1:{free_port()}', f'tcp://127.0.0.1:{free_port()}'


def skeleton_loop(client, reader, pub, json_paths: list[str], frames_wanted: int,
                  seconds: float) -> dict:
  """Requests, decodes and publishes frames: ``frames_wanted`` after warm-up, or ``seconds``.

  ``reader`` (``frame_ring.FrameReader``) decodes a Frame message, or gives
  a FrameRef's frame as views of its ring slot, checked intact after the
  backend, as the skeleton node does.
  """
  from gesture_jax.pose import openpose
  from gesture_jax.runtime import messages
  pieces = {'request': [], 'decode': [], 'backend': []}
  ages, seqs, received = [], [], 0
  window_start = deadline = None
  while received < WARMUP_FRAMES + frames_wanted:
    start = time.perf_counter()
    buf = client.request(timeout=1.0)
    requested = time.perf_counter()
    if buf is None:
      if deadline is not None and requested > deadline:
        break
      continue
    frame, ref = reader.view(buf, client.message)
    decoded = time.perf_counter()
    if frame is None:  # its slot was rewritten (counted by the reader)
      continue
    age = time.time() - frame.timestamp
    # The replay backend: the frame's OpenPose output, its joint depths, one skeleton.
    pose, left, right = openpose.read_frame(json_paths[frame.seq % len(json_paths)])
    skeleton = messages.SkeletonMessage(frame.seq, frame.timestamp, pose, left, right,
                                        joint_depth(frame.depth, pose))
    if not reader.intact(ref):  # the source rewrote the slot meanwhile (counted)
      continue
    pub.send('skeleton', messages.encode(skeleton))
    published = time.perf_counter()
    received += 1
    if received == WARMUP_FRAMES:
      window_start, deadline = published, published + seconds
    elif received > WARMUP_FRAMES:
      pieces['request'].append(requested - start)
      pieces['decode'].append(decoded - requested)
      pieces['backend'].append(published - decoded)
      ages.append(age)
      seqs.append(frame.seq)
      if published > deadline:
        break
  window = time.perf_counter() - window_start if window_start is not None else float('nan')
  return {'pieces': pieces, 'ages': ages, 'seqs': seqs, 'window': window}


def wait_started(events, children, scheme: str) -> None:
  """Waits for the children's ready events; RuntimeError if one exits or the wait times out."""
  deadline = time.monotonic() + RESULT_TIMEOUT_S
  while not all(event.is_set() for event in events):
    dead = [child.name for child in children if child.exitcode is not None]
    if dead or time.monotonic() > deadline:
      raise RuntimeError(f'{scheme}: the source or the subscriber did not start '
                         f'({"exited: " + ", ".join(dead) if dead else "timed out"})')
    time.sleep(0.05)


def transport_run(scheme: str, frames_mode: str, fps: float, json_paths: list[str], args) -> dict:
  """One run source -> skeleton -> subscriber; returns its figures."""
  from gesture_jax.runtime import frame_ring, transport
  ctx = multiprocessing.get_context('spawn')
  frames_wanted = args.frames if not fps else min(args.frames, int(args.seconds * fps))
  with tempfile.TemporaryDirectory(prefix='gjrt', dir='/tmp') as run_dir:
    frames_address, skeleton_address = stream_addresses(scheme, run_dir)
    listening, sub_ready, stop = ctx.Event(), ctx.Event(), ctx.Event()
    source_results, sub_results = ctx.Queue(), ctx.Queue()
    ring_key = frame_ring.run_key(run_dir)
    children = (ctx.Process(
        target=source_main,
        args=(frames_address, fps, frames_mode, ring_key, listening, stop, source_results)),
                ctx.Process(target=subscriber_main,
                            args=(skeleton_address, sub_ready, stop, sub_results)))
    try:
      with transport.Publisher(skeleton_address) as pub:
        for child in children:
          child.start()
        wait_started((listening, sub_ready), children, scheme)
        pub.wait_for_peers(1, timeout=RESULT_TIMEOUT_S)
        with transport.FrameClient(frames_address) as client, \
             frame_ring.FrameReader(run_key=ring_key) as reader:
          client.wait_for_peers(1, timeout=RESULT_TIMEOUT_S)
          loop = skeleton_loop(client, reader, pub, json_paths, frames_wanted, args.seconds)
          client_stats = dict(client.stats)
          reader_stats = dict(reader.stats)
        stop.set()
        source_out = source_results.get(timeout=RESULT_TIMEOUT_S)
        sub_out = sub_results.get(timeout=RESULT_TIMEOUT_S)
    finally:
      stop.set()
      for child in children:
        child.join(RESULT_TIMEOUT_S)
        if child.is_alive():
          child.terminate()
  seqs, pieces = loop['seqs'], loop['pieces']
  skeleton_ages = [sub_out['ages'][s] for s in seqs if s in sub_out['ages']]
  return {
      'scheme': scheme,
      'frames_mode': frames_mode,
      'fps_target': fps or None,
      'frames': len(seqs),
      'window_s': loop['window'],
      'fps': len(seqs) / loop['window'] if loop['window'] > 0 else float('nan'),
      'stale': source_out['stats']['stale'],
      'offered': source_out['stats']['offered'],
      'frame_bytes': source_out['frame_bytes'],
      'message_bytes': source_out['message_bytes'],
      'reader_stats': reader_stats,
      'encode_ms': source_out['encode_ms'],
      'offer_ms': source_out['offer_ms'],
      'request_ms': median_ms(pieces['request']),
      'decode_ms': median_ms(pieces['decode']),
      'backend_ms': median_ms(pieces['backend']),
      'frame_latency_ms': percentiles_ms(loop['ages']),
      'skeleton_latency_ms': percentiles_ms(skeleton_ages),
      'skeletons_received': len(skeleton_ages),
      'client_stats': client_stats,
      'subscriber_stats': sub_out['stats'],
  }


def raw_run(scheme: str, payload_bytes: int, args) -> dict:
  """pynng req0/rep0 of ``payload_bytes`` bytes, nothing else: the library's own floor."""
  import pynng
  ctx = multiprocessing.get_context('spawn')
  with tempfile.TemporaryDirectory(prefix='gjraw', dir='/tmp') as run_dir:
    address = stream_addresses(scheme, run_dir)[0]
    listening, stop = ctx.Event(), ctx.Event()
    child = ctx.Process(target=raw_server_main, args=(address, payload_bytes, listening, stop))
    child.start()
    try:
      wait_started((listening,), (child,), scheme)
      with pynng.Req0(dial=address, recv_timeout=5000) as req:
        times = []
        deadline = time.perf_counter() + args.seconds
        while len(times) < WARMUP_FRAMES + args.frames and time.perf_counter() < deadline:
          start = time.perf_counter()
          req.send(b'x')
          req.recv_msg().bytes  # pylint: disable=expression-not-assigned
          times.append(time.perf_counter() - start)
    finally:
      stop.set()
      child.join(RESULT_TIMEOUT_S)
  times = times[WARMUP_FRAMES:]
  return {'scheme': scheme, 'request_ms': median_ms(times), 'fps': len(times) / sum(times)}


def codec_vs_copy(repeats: int) -> dict:
  """Medians (ms) in this process of one frame's encode and decode, inline and through the ring.

  Inline: a Frame message (decode: views of the buffer, no copy). Ring:
  written into a slot and a FrameRef encoded; decoded, the frame copied out.
  Against a plain NumPy copy of the same arrays.
  """
  from gesture_jax.runtime import frame_ring, messages
  rgb, depth = make_frames(1)[0]
  times = {'encode': [], 'decode': [], 'copy': [], 'ring_write': [], 'ring_read': []}
  buf = bytes(messages.encode(messages.FrameMessage(0, 0.0, rgb, depth)))
  with frame_ring.FrameWriter('ring', run_key=f'bench{os.getpid()}') as writer, \
       frame_ring.FrameReader(run_key=f'bench{os.getpid()}') as reader:
    for i in range(repeats + 2):
      start = time.perf_counter()
      ref = writer.encode(messages.FrameMessage(i, 0.0, rgb, depth))
      written = time.perf_counter()
      reader.decode(ref)
      if i >= 2:
        times['ring_write'].append(written - start)
        times['ring_read'].append(time.perf_counter() - written)
  for i in range(repeats + 2):
    start = time.perf_counter()
    messages.encode(messages.FrameMessage(i, time.time(), rgb, depth))
    encoded = time.perf_counter()
    messages.decode(buf, 'frame')
    decoded = time.perf_counter()
    rgb.copy(), depth.copy()
    copied = time.perf_counter()
    if i >= 2:
      times['encode'].append(encoded - start)
      times['decode'].append(decoded - encoded)
      times['copy'].append(copied - decoded)
  return {name: median_ms(values) for name, values in times.items()}


# ----------------------------------------------------------------------------
# The gesture node
# ----------------------------------------------------------------------------


def gesture_node(steps: int) -> dict:
  """``FramePredictor.step`` with the demo's SmallCNN (random init) on 640 x 480 frames."""
  import jax
  import jax.numpy as jnp

  from gesture_jax.configs import static_synthetic
  from gesture_jax.inference import frame_predictor
  from gesture_jax.inference import static as static_lib
  from gesture_jax.models import classifier

  config = static_synthetic.get_config('quick')
  class_names = ('A', 'F', 'D', 'L', '7', '5', '2', 'W', 'Y', 'None')
  size = 64  # crop64
  model = classifier.build_classifier(config.model, len(class_names))
  variables = jax.jit(model.init)(jax.random.key(0), jnp.zeros((1, size, size, 3), jnp.float32))
  clf = static_lib.StaticClassifier(
      class_names=class_names, input_size=size, variables=variables,
      jitted=jax.jit(functools.partial(static_lib.classify, model, size)))
  predictor = frame_predictor.make_frame_predictor(clf, None, FOCAL_PX)
  frames = make_frames(2, seed=1)
  pose = raised_arms_pose()
  state = predictor.init_state()
  start = time.perf_counter()
  state, out = predictor.step(state, frames[0][0], pose, frames[0][1])
  first = time.perf_counter() - start
  for i in range(2):
    state, out = predictor.step(state, frames[i % 2][0], pose, frames[i % 2][1])
  # Both hands cropped and classified (the None rule and missing arms give zero probs).
  both_hands = bool(np.all(out.hands.side > 0) and np.all(out.hands.probs.sum(-1) > 0))
  times = []
  for i in range(steps):
    start = time.perf_counter()
    state, out = predictor.step(state, frames[i % 2][0], pose, frames[i % 2][1])
    times.append(time.perf_counter() - start)
  step_ms = median_ms(times)
  return {
      'first_call_s': first, 'step_ms': step_ms, 'fps': 1e3 / step_ms,
      'dtype': jnp.dtype(model.dtype).name, 'both_hands_cropped': both_hands,
      'backend': jax.default_backend()
  }


# ----------------------------------------------------------------------------
# The table
# ----------------------------------------------------------------------------


def table_rows(runs: list[dict], raws: dict, codec: dict, node: dict, machine: str) -> list[dict]:
  row = functools.partial(table.row, machine=machine)
  budget = f'{FRAME_BUDGET_MS:.0f} ms frame budget (20 fps)'
  rows = []
  for run in runs:
    paced = bool(run['fps_target'])
    inline = run['frames_mode'] == 'inline'
    rate = ('20 fps source' if paced else 'max rate (pre-encoded frames)'
            if inline else 'max rate (frames written into the ring)')
    mode = f"{run['scheme']} + {FRAMES_MODES[run['frames_mode']]}, {rate}"
    raw = raws[run['scheme']]
    rows.append(
        row(f'{mode}: frames/s delivered', f"{run['fps']:.1f}", 'thesis 20 fps',
            f"{run['fps'] / THESIS_FPS:.2f}x"))
    if not paced:
      rows.append(
          row(f'{mode}: frames/s delivered', f"{run['fps']:.1f}",
              f"raw pynng req/rep of the same bytes {raw['fps']:.1f}",
              f"{run['fps'] / raw['fps']:.2f}"))
      rows.append(
          row(f'{mode}: request (transport + verify), median ms', f"{run['request_ms']:.2f}",
              f"raw pynng request {raw['request_ms']:.2f} ms",
              f"{run['request_ms'] / raw['request_ms']:.2f}x"))
    rows.append(
        row(f'{mode}: stale frames dropped', f"{run['stale']}", f"{run['offered']} offered",
            f"{run['stale'] / max(run['offered'], 1):.2f}"))
    rows.append(
        row(f'{mode}: skeletons received by the subscriber', f"{run['skeletons_received']}",
            f"{run['frames']} published",
            f"{run['skeletons_received'] / max(run['frames'], 1):.2f}"))
    if not paced:
      rows.append(
          row(f'{mode}: replay backend step (read JSON + encode + publish, ms)',
              f"{run['backend_ms']:.2f}", budget, f"{run['backend_ms'] / FRAME_BUDGET_MS:.3f}"))
      continue
    for name, key in (('frame latency, stamp -> skeleton side', 'frame_latency_ms'),
                      ('skeleton latency, stamp -> subscriber', 'skeleton_latency_ms')):
      p50, p99 = run[key]
      rows.append(
          row(f'{mode}: {name}, p50 / p99 (ms)', f'{p50:.2f} / {p99:.2f}', budget,
              f'{p50 / FRAME_BUDGET_MS:.3f} / {p99 / FRAME_BUDGET_MS:.3f}'))
    # The skeleton side waits for each frame: the stamp -> decoded age is the whole
    # overhead; transport + verification is what encode, offer and decode leave of it.
    overhead = run['frame_latency_ms'][0]
    transport_ms = overhead - run['encode_ms'] - run['offer_ms'] - run['decode_ms']
    run['overhead_ms'] = overhead
    rows.append(
        row(
            f"{mode}: runtime overhead per frame (ms): encode {run['encode_ms']:.2f} + offer "
            f"{run['offer_ms']:.2f} + transport + verify {transport_ms:.2f} + decode "
            f"{run['decode_ms']:.2f}", f'{overhead:.2f}', budget,
            f'{overhead / FRAME_BUDGET_MS:.3f}'))
    rows.append(
        row(f'{mode}: runtime overhead per frame (ms)', f'{overhead:.2f}',
            f"raw pynng request of the same bytes {raw['request_ms']:.2f} ms",
            f"{overhead / raw['request_ms']:.2f}x"))
    rows.append(
        row(f'{mode}: replay backend step (read JSON + encode + publish, ms)',
            f"{run['backend_ms']:.2f}", budget, f"{run['backend_ms'] / FRAME_BUDGET_MS:.3f}"))
  bytes_mb = runs[0]['frame_bytes'] / 1e6 if runs else float('nan')
  rows.append(
      row(f'encode + decode of one {bytes_mb:.2f} MB frame (ms), this process alone',
          f"{codec['encode'] + codec['decode']:.3f}",
          f"NumPy copy of the same arrays {codec['copy']:.3f} ms",
          f"{(codec['encode'] + codec['decode']) / codec['copy']:.2f}x"))
  ring_ms = codec['ring_write'] + codec['ring_read']
  rows.append(
      row(
          f"ring write {codec['ring_write']:.3f} + read (copy out) {codec['ring_read']:.3f} of "
          f'one {bytes_mb:.2f} MB frame (ms), this process alone', f'{ring_ms:.3f}',
          f"NumPy copy of the same arrays {codec['copy']:.3f} ms",
          f"{ring_ms / codec['copy']:.2f}x"))
  rows.append(
      row(
          f"gesture node: SmallCNN ({node['dtype']}, random init) predictor.step, 640x480, "
          f"{node['step_ms']:.1f} ms/frame, frames/s", f"{node['fps']:.1f}", 'thesis 20 fps',
          f"{node['fps'] / THESIS_FPS:.2f}x"))
  return rows


def goal_lines(runs: list[dict], raws: dict) -> list[str]:
  """Frames/s of the max-rate run, overhead of the 20 fps run (nothing waits there).

  The captured-into-the-slot mode has no max-rate run of its own: at max
  rate the ring run already writes each frame into its slot.
  """
  lines = []
  for scheme, frames_mode in dict.fromkeys((run['scheme'], run['frames_mode']) for run in runs):
    same = [r for r in runs if (r['scheme'], r['frames_mode']) == (scheme, frames_mode)]
    paced = next(r for r in same if r['fps_target'])
    fast_mode = 'ring' if frames_mode == 'capture' else frames_mode
    fast = next(r for r in runs
                if (r['scheme'], r['frames_mode']) == (scheme, fast_mode) and not r['fps_target'])
    fps_ok = 'met' if fast['fps'] >= GOAL_FPS else 'not met'
    overhead_ok = 'met' if paced['overhead_ms'] <= GOAL_OVERHEAD_MS else 'not met'
    lines.append(f'goals, {scheme} + {FRAMES_MODES[frames_mode]}: >= {GOAL_FPS:.0f} frames/s '
                 f'transport: {fast["fps"]:.1f} ({fps_ok}); overhead <= {GOAL_OVERHEAD_MS:.0f} ms '
                 f'per frame at 20 fps: {paced["overhead_ms"]:.2f} ms ({overhead_ok}; pynng alone '
                 f'moves the frame in {raws[scheme]["request_ms"]:.2f} ms)')
  return lines


NODE_ENV_KEYS = ('MALLOC_MMAP_THRESHOLD_', 'MALLOC_TRIM_THRESHOLD_')


def main(argv=None):
  args = parse_args(argv)
  if not args.default_malloc and any(k not in os.environ for k in NODE_ENV_KEYS):
    # Run as the nodes run (runtime.supervisor.node_environment): glibc's
    # thresholds are read at process start, so start again with them.
    import sys
    from gesture_jax.runtime import supervisor
    os.execve(sys.executable, [sys.executable] + sys.argv, supervisor.node_environment())
  print(
      f'CPU: {table.cpu()}, load average {os.getloadavg()[0]:.1f}; {args.frames} frames or '
      f'{args.seconds} s per run, {WIDTH}x{HEIGHT} RGB uint8 + float32 depth; malloc '
      f"{'glibc defaults' if args.default_malloc else 'as the nodes (supervisor.NODE_ENV)'}",
      flush=True)
  runs = []
  with tempfile.TemporaryDirectory(prefix='gjop') as json_dir:
    json_paths = write_openpose_frames(json_dir, args.frames)
    for frames_mode in FRAMES_MODES:
      for scheme in ('ipc', 'tcp'):
        for fps in (0.0, THESIS_FPS):
          if frames_mode == 'capture' and not fps:
            continue  # (the max-rate ring run writes every frame into its slot already)
          run = transport_run(scheme, frames_mode, fps, json_paths, args)
          print(
              f"  {scheme} + {FRAMES_MODES[frames_mode]}, {'20 fps' if fps else 'max rate'}: "
              f"{run['frames']} frames in {run['window_s']:.1f} s; reader {run['reader_stats']}",
              flush=True)
          runs.append(run)
  raws = {}
  for scheme in ('ipc', 'tcp'):
    raws[scheme] = raw_run(scheme, runs[0]['frame_bytes'], args)
    print(f"  {scheme}, raw pynng: {raws[scheme]['request_ms']:.2f} ms per request", flush=True)
  codec = codec_vs_copy(10 if args.quick else 50)
  node = gesture_node(args.steps)
  print(f"  gesture node: first call (compile) {node['first_call_s']:.1f} s", flush=True)
  rows = table_rows(runs, raws, codec, node, table.machine())
  print()
  print(table.markdown(rows))
  print()
  for line in goal_lines(runs, raws):
    print(line)
  print(f'load average at the end: {os.getloadavg()[0]:.1f} (the source, the skeleton side and '
        f'the subscriber share {os.cpu_count()} cores)')
  if args.json:
    details = {
        'runs': runs, 'raw_pynng': raws, 'codec_ms': codec, 'gesture_node': node,
        'args': vars(args), 'malloc': {k: os.environ.get(k) for k in NODE_ENV_KEYS}
    }
    table.write_json(args.json, rows, details)


if __name__ == '__main__':
  main()
