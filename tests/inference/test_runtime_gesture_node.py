"""The runtime's gesture node with a trained static CNN gives what the frame predictor gives.

The node (a process of its own) receives frames on the ``images`` stream and
their skeletons on the ``skeleton`` stream, as the skeleton node sends them,
and publishes a Gesture per hand and frame. The reference is
``FramePredictor.step`` run here on the same frames.
"""

import json
import os
import threading
import time

import numpy as np
import pytest

from gesture_jax import config as config_lib
from gesture_jax.data.synthetic import canvas, static_hands
from gesture_jax.inference import frame_predictor
from gesture_jax.runtime import messages, supervisor, transport

from tests.run_fixtures import FOCAL_PX

pytestmark = pytest.mark.slow


def _frames(count):
  frame = static_hands.render_dataset_frame(0, 0, 3, 0, width=160, height=120, focal_px=FOCAL_PX)
  depth = frame['depth'].astype(np.float32) / canvas.MM_PER_M
  depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
  return [(frame['rgb'], depth, frame['pose'])] * count


def test_gesture_node_matches_the_frame_predictor(tmp_path, static_run):
  run_dir = tmp_path / 'run'
  cfg = config_lib.load_config('runtime:scenario')
  cfg.run_dir = str(run_dir)
  cfg.supervisor.nodes = ['gesture']
  cfg.supervisor.restart = False
  cfg.gesture.kind = 'static'
  cfg.gesture.static_run = static_run
  cfg.gesture.focal_px = FOCAL_PX
  cfg.source.kind = 'synthetic'
  cfg.source.width, cfg.source.height, cfg.source.focal_px = 160, 120, FOCAL_PX
  config = cfg.to_dict()
  addrs = transport.addresses({}, run_dir=run_dir)
  frames = _frames(7)  # one sign held: the run of equal labels fires at the 5th frame
  stop = threading.Event()
  thread = threading.Thread(target=supervisor.up, args=(config,), kwargs={'stop': stop})
  with transport.Publisher(addrs['images']) as images, \
       transport.Publisher(addrs['skeleton']) as skeletons, \
       transport.Subscriber(addrs['gesture'], ('gesture',)) as sub:
    thread.start()
    try:
      deadline = time.monotonic() + 120
      while not os.path.exists(run_dir / 'nodes' / 'gesture.json'):  # compiled, serving
        assert time.monotonic() < deadline and thread.is_alive(), 'the gesture node did not start'
        time.sleep(0.1)
      assert images.wait_for_peers(1, 10) and skeletons.wait_for_peers(1, 10)
      assert sub.wait_for_peers(1, 10)
      got = []
      for seq, (rgb, depth, body) in enumerate(frames):
        now = time.time()
        images.send('frame', messages.encode(messages.FrameMessage(seq, now, rgb, depth)))
        skeletons.send('skeleton', messages.encode(messages.SkeletonMessage(seq, now, body)))
        for _ in range(2):
          buf = sub.recv(10.0)
          assert buf is not None, f'no gesture for frame {seq}'
          got.append(messages.decode(buf, 'gesture'))
    finally:
      stop.set()
      thread.join(60)
  predictor = frame_predictor.load_frame_predictor(static_run, focal_px=FOCAL_PX)
  state = predictor.init_state()
  for seq, (rgb, depth, body) in enumerate(frames):
    state, out = predictor.step(state, rgb, body, depth)
    for i, hand in enumerate(('left', 'right')):
      g = got[2 * seq + i]
      assert (g.seq, g.hand) == (seq, hand)
      assert g.label == out.hands.names[i]
      assert g.score == pytest.approx(float(out.hands.score[i]), abs=1e-5)
      assert g.activated == bool(out.fired[i]), (seq, hand)
  fired = [(g.seq, g.hand) for g in got if g.activated]
  assert fired and all(seq == 4 for seq, _ in fired)  # activation at the 5th frame, once
  stats = json.load(open(run_dir / 'nodes' / 'gesture.json'))
  assert stats['frames'] == 7 and stats['unpaired'] == 0
