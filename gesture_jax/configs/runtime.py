"""The HRI runtime (thesis ch. 3.2.3, 3.5; SPEC 7): nodes, streams, FSM, safety, robot.

    gesture-jax runtime scenario --out runs/scenario          # runtime:scenario
    gesture-jax runtime up --config runtime:camera --out runs/cell \\
        --config.gesture.static_run=checkpoints/demo/static
    gesture-jax runtime up --config runtime:replay --out runs/replay \\
        --config.source.path=recording/ --config.skeleton.path=recording_json/ \\
        --config.gesture.static_run=checkpoints/demo/static

Variants:
  ``scenario`` (default): the synthetic scripted session of ch. 3.5
    (``runtime.scenario.SESSION``), every node on its synthetic backend and
    the gesture node replaying the scene's labels through the 5-frame
    activation (set ``gesture.kind='static'`` and ``gesture.static_run`` to
    classify the rendered frames with a trained CNN instead).
  ``camera``: a webcam (``source.device``), MediaPipe from its own venv
    (``skeleton.python``), the static CNN; the simulated arm.
  ``replay``: an OpenSign ``.bin`` recording (``source.path``) with its
    OpenPose JSON (``skeleton.path``), the static CNN; the simulated arm.

Addresses (``addresses.<stream>``) default to ipc sockets in the run
folder; tcp addresses must be loopback unless ``transport.allow_remote``.
"""

import ml_collections

from gesture_jax.data import opensign_io
from gesture_jax.runtime import fsm, messages, robot, safety, scenario


def get_config(arg=None):
  arg = arg or 'scenario'
  c = ml_collections.ConfigDict()
  c.run_dir = ''  # set by the command line (--out)
  # Stream -> address ('' = ipc://<run_dir>/sockets/<stream>.ipc, a 0700 folder), e.g.
  # --config.addresses.gesture=tcp://127.0.0.1:5599.
  c.addresses = ml_collections.ConfigDict({s: '' for s in messages.STREAMS})
  c.transport = ml_collections.ConfigDict({
      'recv_timeout': 0.5,
      'send_timeout': 0.1,
      'queue': 4,
      'reconnect': 0.05,
      'allow_remote': False,
      # While several clients share the frame source, it answers each at
      # most this often (a token bucket; ours: 3x a 30 fps camera); after
      # greedy_refusals refused requests it closes that connection.
      'peer_requests_per_s': 100.0,
      'peer_burst': 20,
      'greedy_refusals': 200,
      # Frames between the nodes: through a shared-memory ring in ring_dir
      # ('ring'), in the messages ('inline'), or the ring when possible ('auto').
      'frames': 'auto',
      'ring_slots': 8,
      'ring_dir': '/dev/shm'
  })
  c.source = ml_collections.ConfigDict({
      'kind': 'synthetic',  # synthetic | video | webcam | opensign
      'path': '',
      'device': 0,
      'loop': False,
      'fps': 20.0,  # ch. 3.2.3: the pipeline ran at 20 Hz
      'width': 320,
      'height': 240,
      'focal_px': 336.0
  })
  c.scene = ml_collections.ConfigDict({
      'seed': 0,
      'false_positive_rate': 0.04,
      'flip_rate': 0.03,
      'lost_rate': 0.01,
      'script': [b._asdict() for b in scenario.SESSION],
  })
  c.skeleton = ml_collections.ConfigDict({
      'kind': 'synthetic',  # synthetic | openpose | mediapipe
      'path': '',  # openpose: the folder of JSON frames
      'python': '',  # mediapipe: its venv's python
      'truth_wait_s': 0.1,  # synthetic: how long to wait for a frame's truth
      # At most this many skeletons a second (0: as fast as the backend); ch. 3.2.3:
      # OpenPose gave ~5 fps while the gesture pipeline ran at the camera's ~20.
      'fps': 5.0,
  })
  c.gesture = ml_collections.ConfigDict({
      'kind': 'replay',  # replay (the scene's labels) | static (the CNN of static_run)
      'static_run': '',
      'depth_run': '',
      'focal_px': 336.0,
      'class_names': list(opensign_io.CLASSES),
      # runtime.debounce: the same label again needs the hand relaxed, or this long.
      'rearm_s': 2.0,
      # Each camera frame's hands are cut with the latest skeleton (ch. 3.2.3);
      # one older than this (s, by frame timestamps) is out of date: hands missing.
      'skeleton_max_age_s': 0.5,
      # How long a frame waits for its own skeleton when the skeleton node keeps
      # up with the camera (its last two skeletons were of consecutive frames).
      'skeleton_wait_s': 0.02,
      # Dynamic gestures (runtime.dynamic_stream): a train-dynamic run and the
      # prepared folder its data came from (its manifest gives the settings).
      'dynamic_run': '',
      'dynamic_prepared_dir': '',
      'dynamic_every': 5,  # classify the last 40 rows every 5 frames
      'dynamic_min_prob': 0.6,
      'dynamic_stride': 1,  # 2: a 20 Hz camera for a model trained at 10 Hz
  })
  c.controller = ml_collections.ConfigDict({
      'robot': 'scenario',  # simulated | scenario | <module>:<RobotAdapter class>
      'start': list(scenario.ROBOT_START),
      'gestures': dict(fsm.THESIS_GESTURES),
      'skeleton_timeout_s': 0.5,
      'gesture_timeout_s': 0.5,
      'contact_threshold_n': 8.0,
      'stop_time_s': 0.5,  # a Stop must bring the arm to rest within this
      'max_speed': 0.3,
      'position_gain': 2.0,
      'admittance': 0.01,  # hand guiding: m/s per N (the velocity follows the force, ch. 3.5)
      # Also scale hand guiding by speed and separation monitoring (stricter
      # than ch. 3.5, where the teach velocity "simply follows the force").
      'ssm_in_teach': False,
      'task_admittance': 0.002,  # the force task's regulation, m/s per N of error (ours)
      # The simulated arms' work surface under the waypoints, which the task
      # presses on (ours; z_m far below, e.g. -10, for free space).
      'surface': {'z_m': 0.28, 'stiffness_n_per_m': 3000.0},
      'arrive_tolerance_m': 0.005,
      'duration_s': 180.0,
      'end_linger_s': 0.5,
      'log_window_s': 0.0,  # keep the whole session in session.json (> 0: the last seconds)
      'safety': safety.SafetyConfig()._asdict(),
      'arm': robot.ArmConfig()._asdict(),
      'camera': {
          'width': 320,
          'height': 240,
          'focal_px': 336.0,
          # The robot base in the camera frame (m): the arm to the left of the image centre.
          'base_in_camera': [-0.3, 0.5, 0.9],
          'robot_size_m': 0.15,
      },
  })
  c.supervisor = ml_collections.ConfigDict({
      'restart': True,
      'max_restarts': 3,  # within restart_window_s; then the run stops and exits 1
      'restart_window_s': 60.0,
      'restart_delay_s': 0.2,
      'stop_timeout_s': 10.0,
      'nodes': ['source', 'skeleton', 'gesture', 'controller'],
  })
  if arg == 'scenario':
    pass
  elif arg == 'camera':
    c.skeleton.fps = 0.0  # MediaPipe's own rate
    c.source.kind = 'webcam'
    c.source.width, c.source.height = 640, 480
    c.skeleton.kind = 'mediapipe'
    c.gesture.kind = 'static'
    c.controller.robot = 'simulated'
    c.controller.duration_s = 24 * 3600.0
    c.controller.log_window_s = 600.0
  elif arg == 'replay':
    c.skeleton.fps = 0.0
    c.source.kind = 'opensign'
    c.skeleton.kind = 'openpose'
    c.gesture.kind = 'static'
    c.controller.robot = 'simulated'
    c.controller.duration_s = 24 * 3600.0
    c.controller.log_window_s = 600.0
  else:
    raise ValueError(f'unknown runtime config variant {arg!r}: use scenario, camera or replay')
  return c
