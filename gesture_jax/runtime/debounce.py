"""Gesture debouncing: one command per deliberate gesture (thesis ch. 3.2.3, 3.5).

The 5-frame activation (``inference.streaming``) fires once per run of equal
labels. A single misclassified frame in the middle of a held sign splits the
run, and the rest of the hold fires the same label again: one L shown for a
second would record two waypoints. Debouncing accepts an activation of the
same label as the previous accepted one on that hand only when the person
re-armed it, by relaxing the hand (an activation of the None label) or by
waiting ``rearm_s`` seconds since the previous one. Another label is always
accepted.

Pure: ``debounce(state, label, t, none_label, rearm_s) -> (state, accepted)``,
one state per hand.

Example::

    state = debounce.init()
    state, ok = debounce.debounce(state, 'L', 3.2)      # True
    state, ok = debounce.debounce(state, 'L', 3.9)      # False: the same hold
    state, ok = debounce.debounce(state, 'None', 4.5)   # True: the hand relaxed
    state, ok = debounce.debounce(state, 'L', 6.0)      # True
"""

from __future__ import annotations

import math
from typing import NamedTuple

REARM_S = 2.0
NONE_LABEL = 'None'


class DebounceState(NamedTuple):
  last: str | None = None  # the last accepted label (not None)
  at: float = -math.inf  # when it was accepted, seconds
  armed: bool = True  # the hand relaxed since


def init() -> DebounceState:
  return DebounceState()


def debounce(state: DebounceState, label: str, t: float, none_label: str = NONE_LABEL,
             rearm_s: float = REARM_S) -> tuple[DebounceState, bool]:
  """Whether an activation of ``label`` at time ``t`` is accepted, and the new state."""
  if label == none_label:
    return state._replace(armed=True), True
  if label != state.last or state.armed or t - state.at >= rearm_s:
    return DebounceState(last=label, at=t, armed=False), True
  return state, False
