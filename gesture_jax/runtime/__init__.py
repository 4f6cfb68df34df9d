"""The HRI runtime (thesis ch. 3.2.3, 3.4, 3.5; SPEC 7).

Pure pieces:
  * ``fsm``: the teach-by-demonstration state machine of Fig. 3.13.
  * ``safety``: speed and separation monitoring from the pseudo-3D skeleton.
  * ``robot``: the robot adapter interface and a simulated arm.
  * ``debounce``: one command per deliberate gesture.
  * ``dynamic_stream``: the dynamic classifier's features frame by frame.
  * ``messages``: flatbuffers messages between the nodes, verified on receipt.
  * ``scenario``: the scripted session of ch. 3.5 (person, scene, operator, checks).
  * ``timeline``: the session log and its Fig. 3.15 plot.

Processes and their edges:
  * ``transport``: pynng sockets between the nodes, bounded, loopback by default.
  * ``sources``, ``skeletons``: frame sources and skeleton backends.
  * ``nodes``: the source, skeleton, gesture and controller processes.
  * ``controller``: the controller node's 5 ms loop.
  * ``supervisor``: ``gesture-jax runtime up``: start, watch, restart, stop.
"""
