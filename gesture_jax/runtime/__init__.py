"""The HRI runtime (thesis ch. 3.2.3, 3.4, 3.5; SPEC 7): pure pieces.

  * ``fsm``: the teach-by-demonstration state machine of Fig. 3.13.
  * ``safety``: speed and separation monitoring from the pseudo-3D skeleton.
  * ``robot``: the robot adapter interface and a simulated arm.
  * ``messages``: flatbuffers messages between the nodes, verified on receipt.
  * ``transport``: pynng sockets between the nodes, bounded, loopback by default.
"""
