"""The session log of the HRI runtime: checked, stored as JSON, drawn as Fig. 3.15 (ch. 3.5).

A log is a plain dict (``t``: seconds since the session start; every list
may be empty):

  * ``version``: ``VERSION``.
  * ``control``: columns of equal length, one entry per logged control
    tick (``CONTROL_COLUMNS``): ``t``; ``speed``, the measured end-effector
    speed, and ``command_speed``, the commanded one after scaling (m/s);
    ``limit``, the velocity limit (m/s); ``scaling`` in [0, 1]; ``distance``
    to the closest body part (m; null / NaN = unknown); ``force``, the
    external force magnitude (N); ``phase``, the FSM phase (``PHASES``).
  * ``detections``: the gesture node's output per frame, ``{t, seq, hand,
    label, score, activated}``.
  * ``activations``: ``{t, label, hand, command}`` (``command`` null when
    the gesture meant nothing in that phase).
  * ``transitions``: the FSM's, ``{t, from, to, event}``.
  * ``faults``: ``{t, source, reason, cleared_t}`` (``cleared_t`` null
    while the fault holds).
  * ``truth`` (optional): the scripted scene's gestures, ``{t, seq, label,
    false_positive}``; ``false_positive`` marks an injected one.

In JSON a NaN is ``null``; ``check_log`` reads a null control value back as
NaN (unknown). Phases come from the transitions, which carry exact times,
and from the control column's phase in a log without transitions
(``phase_spans``).

``plot_timeline`` draws the figure of ch. 3.5 (Fig. 3.15): from top to
bottom, the gesture detections (small markers, one row per label, left and
right hand apart) with the activations (large markers and a thin line
through every panel, named with their command); the end-effector speed, the
commanded speed and the limit; the external force; the closest distance;
the scaling factor. The FSM phases are coloured bands behind every panel,
the faults hatched spans named with their reason.

Example::

    from gesture_jax.runtime import timeline

    log = timeline.check_log(session_log)          # ValueError naming the key
    timeline.write_log('run/session.json', log)    # atomic; NaN -> null
    log = timeline.load_log('run/session.json')    # null -> NaN
    timeline.plot_timeline(log, 'run/timeline.png', title='Op1, Op2')
    timeline.summary(log)['phases']                # ['init', 'teach', 'replay', ...]
"""

from __future__ import annotations

import collections
import json
import math
import numbers
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from gesture_jax import files
from gesture_jax.runtime import fsm

VERSION = 1
PHASES = tuple(phase.value for phase in fsm.Phase)
HANDS = ('left', 'right', 'unknown')  # messages.HANDS; 'unknown' when the node could not tell
CONTROL_NUMBERS = ('speed', 'command_speed', 'limit', 'scaling', 'distance', 'force')
CONTROL_COLUMNS = ('t',) + CONTROL_NUMBERS + ('phase',)
# Optional columns: the robot's own clock (control periods x period, s).
CONTROL_OPTIONAL = ('robot_t',)
# Event lists: (required fields, optional fields with their defaults).
EVENTS = {
    'detections': (('t', 'seq', 'hand', 'label', 'score', 'activated'), {}),
    'activations': (('t', 'label', 'hand'), {'command': None, 'seq': None}),
    'transitions': (('t', 'from', 'to', 'event'), {}),
    # The FSM's actions, as the controller carried them out.
    'actions': (('t', 'action'), {'index': None, 'pose': None, 'reason': None, 'on': None}),
    'faults': (('t', 'source', 'reason'), {'cleared_t': None}),
    'truth': (('t', 'seq', 'label', 'false_positive'),
              {'intended': None, 'lost': False, 'distance_m': None, 'beat': None, 'reflex': False}),
}
OPTIONAL_LISTS = ('truth', 'actions')
# t0: the session start, seconds since the epoch (the times are relative to it).
TOP_LEVEL = ('version', 't0', 'control') + tuple(EVENTS)
OPTIONAL_KEYS = OPTIONAL_LISTS + ('t0',)

# The figure: 12 x 12 inches at 100 dpi, 1200 x 1200 pixels.
FIGSIZE_IN = (12.0, 12.0)
DPI = 100
PHASE_COLORS = {
    'init': '#9e9e9e',
    'teach': '#4caf50',
    'replay': '#2196f3',
    'stopped': '#ff9800',
    'monitored_stop': '#f44336',
    'done': '#9c27b0',
    'end': '#212121',
}
PHASE_ALPHA = 0.12
HAND_STYLE = {  # marker, colour, row offset
    'left': ('<', 'tab:blue', 0.15),
    'right': ('>', 'tab:orange', -0.15),
    'unknown': ('.', 'tab:gray', 0.0),
}

# ----------------------------------------------------------------------------
# Checking
# ----------------------------------------------------------------------------


def _fail(where: str, problem: str):
  raise ValueError(f'timeline log: {where} {problem}')


def _is_number(value) -> bool:
  return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _time(where: str, value) -> float:
  if not (_is_number(value) and math.isfinite(value)):
    _fail(where, f'= {value!r} is not a finite time in seconds')
  return float(value)


def _check_control(control) -> dict[str, list]:
  if not isinstance(control, Mapping):
    _fail('control', f'is a {type(control).__name__}, not a mapping of columns')
  missing = [name for name in CONTROL_COLUMNS if name not in control]
  unknown = sorted(set(control) - set(CONTROL_COLUMNS) - set(CONTROL_OPTIONAL))
  if missing:
    _fail('control', f'lacks the columns {missing} (columns: {", ".join(CONTROL_COLUMNS)})')
  if unknown:
    _fail('control', f'has unknown columns {unknown} (columns: {", ".join(CONTROL_COLUMNS)})')
  present = CONTROL_COLUMNS + tuple(n for n in CONTROL_OPTIONAL if n in control)
  for name in present:
    if isinstance(control[name],
                  (str, bytes, Mapping)) or not isinstance(control[name], (Sequence, np.ndarray)):
      _fail(f'control.{name}', f'is a {type(control[name]).__name__}, not a list')
  lengths = {name: len(control[name]) for name in present}
  if len(set(lengths.values())) > 1:
    _fail(
        'control',
        'columns differ in length: ' + ', '.join(f'{name} has {n}' for name, n in lengths.items()))
  out = {'t': [_time(f'control.t[{i}]', v) for i, v in enumerate(control['t'])]}
  for i in range(1, len(out['t'])):
    if out['t'][i] < out['t'][i - 1]:
      _fail(
          f'control.t[{i}]', f'= {out["t"][i]} is before control.t[{i - 1}] = '
          f'{out["t"][i - 1]} (ticks must be in time order)')
  for name in CONTROL_NUMBERS:
    out[name] = [_control_number(name, i, v) for i, v in enumerate(control[name])]
  out['phase'] = [_phase(f'control.phase[{i}]', v) for i, v in enumerate(control['phase'])]
  if 'robot_t' in control:
    out['robot_t'] = [_time(f'control.robot_t[{i}]', v) for i, v in enumerate(control['robot_t'])]
  return out


def _control_number(name: str, index: int, value) -> float:
  """A control value as a float: NaN for null (unknown); in range when known."""
  if value is None:
    return math.nan
  where = f'control.{name}[{index}]'
  if not _is_number(value) or math.isinf(value):
    _fail(where, f'= {value!r} is not a number (null or NaN for unknown)')
  value = float(value)
  if name == 'scaling' and not (math.isnan(value) or 0.0 <= value <= 1.0):
    _fail(where, f'= {value} is not in [0, 1]')
  if name != 'scaling' and value < 0:
    _fail(where, f'= {value} is negative (a speed, distance or force magnitude)')
  return value


def _phase(where: str, value) -> str:
  if value not in PHASES:
    _fail(where, f'= {value!r} is not a phase ({", ".join(PHASES)})')
  return value


def _check_field(where: str, field: str, value):
  if field in ('t', 'cleared_t'):
    return None if value is None and field == 'cleared_t' else _time(where, value)
  if field == 'seq' and not (isinstance(value, numbers.Integral) and not isinstance(value, bool) and
                             value >= 0):
    _fail(where, f'= {value!r} is not a frame number (an integer >= 0)')
  if field == 'hand' and value not in HANDS:
    _fail(where, f'= {value!r} is not a hand ({", ".join(HANDS)})')
  if field in ('label', 'reason', 'source') and not (isinstance(value, str) and value):
    _fail(where, f'= {value!r} is not a non-empty string')
  if field in ('event', 'command') and not (isinstance(value, str) or
                                            (field == 'command' and value is None)):
    _fail(where, f'= {value!r} is not a string' + ' or null' * (field == 'command'))
  if field == 'score' and not (_is_number(value) and 0.0 <= value <= 1.0):
    _fail(where, f'= {value!r} is not a score in [0, 1]')
  if field in ('activated', 'false_positive'):
    if not isinstance(value, (bool, np.bool_)):
      _fail(where, f'= {value!r} is not true or false')
    return bool(value)
  if field in ('from', 'to'):
    _phase(where, value)
  if field == 'seq':
    return int(value)
  return float(value) if field == 'score' else value


def _check_events(name: str, events) -> list[dict]:
  if isinstance(events, (str, bytes, Mapping)) or not isinstance(events, Sequence):
    _fail(name, f'is a {type(events).__name__}, not a list')
  required, optional = EVENTS[name]
  out = []
  for i, event in enumerate(events):
    where = f'{name}[{i}]'
    if not isinstance(event, Mapping):
      _fail(where, f'is a {type(event).__name__}, not a mapping')
    missing = [field for field in required if field not in event]
    unknown = sorted(set(event) - set(required) - set(optional))
    if missing:
      _fail(where, f'lacks {missing} (fields: {", ".join(required + tuple(optional))})')
    if unknown:
      _fail(where,
            f'has unknown fields {unknown} (fields: {", ".join(required + tuple(optional))})')
    # Optional fields left out (or null, where null is their default) take
    # their defaults unchecked.
    out.append(
        {
            **optional, **{
                field: _check_field(f'{where}.{field}', field, value) for field, value in event.items(
                ) if not (value is None and field in optional and optional[field] is None)
            }
        })
    cleared = out[-1].get('cleared_t')
    if cleared is not None and cleared < out[-1]['t']:
      _fail(f'{where}.cleared_t', f'= {cleared} is before the fault began (t = {out[-1]["t"]})')
  return out


def _check_transitions(transitions: list[dict]) -> None:
  """Transitions follow each other: in time order, each from the phase the last one reached."""
  for i in range(1, len(transitions)):
    before, after = transitions[i - 1], transitions[i]
    if after['t'] < before['t']:
      _fail(f'transitions[{i}].t', f'= {after["t"]} is before transitions[{i - 1}].t = '
            f'{before["t"]}')
    if after['from'] != before['to']:
      _fail(
          f'transitions[{i}].from', f'= {after["from"]!r}, but transitions[{i - 1}] went to '
          f'{before["to"]!r} (a transition is missing)')


def check_log(log: Mapping) -> dict:
  """Checks a session log (see the module docstring) and returns a normalized copy.

  Args:
    log: the log, as the scenario wrote it or as JSON read it.

  Returns:
    A new dict: control columns as lists of float (NaN for null; ``phase``
    of str), event records as dicts with their optional fields filled
    (``command``, ``cleared_t``: None) and ``truth`` as [] when missing.

  Raises:
    ValueError: naming the key (and index) and the problem: an unsupported
      version, missing or unknown keys, control columns of different
      lengths, unknown phases, times that are not finite, control ticks out
      of order, a value of the wrong type or range, a transition that does
      not start where the last one ended.
  """
  if not isinstance(log, Mapping):
    raise ValueError(f'timeline log: the log is a {type(log).__name__}, not a mapping')
  if 'version' not in log:
    _fail('version', 'is missing')
  if log['version'] != VERSION or isinstance(log['version'], bool):
    _fail('version', f'= {log["version"]!r} is not supported (expected {VERSION})')
  missing = [key for key in TOP_LEVEL if key not in log and key not in OPTIONAL_KEYS]
  unknown = sorted(set(log) - set(TOP_LEVEL), key=str)
  if missing:
    _fail('', f'lacks the keys {missing} (keys: {", ".join(TOP_LEVEL)})')
  if unknown:
    _fail('', f'has unknown keys {unknown} (keys: {", ".join(TOP_LEVEL)})')
  out = {'version': VERSION, 'control': _check_control(log['control'])}
  if 't0' in log:
    out['t0'] = _time('t0', log['t0'])
  for name in EVENTS:
    out[name] = _check_events(name, log.get(name, []))
  _check_transitions(out['transitions'])
  return out


# ----------------------------------------------------------------------------
# JSON
# ----------------------------------------------------------------------------


def _nan_to_null(value):
  if isinstance(value, float) and math.isnan(value):
    return None
  if isinstance(value, dict):
    return {k: _nan_to_null(v) for k, v in value.items()}
  if isinstance(value, list):
    return [_nan_to_null(v) for v in value]
  return value


def write_log(path: str | os.PathLike, log: Mapping) -> None:
  """Checks ``log`` and writes it as JSON (NaN as null), atomically (temporary file + rename).

  Raises:
    ValueError: ``check_log``'s; nothing is written then.
  """
  text = json.dumps(_nan_to_null(check_log(log)), allow_nan=False, separators=(',', ':'))
  with files.atomic_write(path, 'w') as f:
    f.write(text)


def load_log(path: str | os.PathLike) -> dict:
  """Reads a JSON log and returns ``check_log``'s copy of it (null control values as NaN).

  Raises:
    ValueError: not JSON, or ``check_log``'s error, naming the file.
  """
  path = os.fspath(path)
  with open(path) as f:
    try:
      raw = json.load(f)
    except json.JSONDecodeError as e:
      raise ValueError(f'{path}: not JSON ({e})') from None
  try:
    return check_log(raw)
  except ValueError as e:
    raise ValueError(f'{path}: {e}') from None


# ----------------------------------------------------------------------------
# Figures of a checked log
# ----------------------------------------------------------------------------


def end_time(log: Mapping) -> float:
  """The latest time in a checked log (0 for an empty one): the session's end."""
  times = [0.0, *log['control']['t']]
  for name in EVENTS:
    times += [event['t'] for event in log[name]]
  times += [fault['cleared_t'] for fault in log['faults'] if fault['cleared_t'] is not None]
  return max(times)


def phase_spans(log: Mapping) -> list[tuple[float, float, str]]:
  """``(start, end, phase)`` of a checked log, in order; equal neighbours merged.

  From the transitions when there are any (the first phase from 0 to the
  first transition), else from the control column's phase (each run from
  its first tick). The last span ends at ``end_time``. A phase left at the
  instant it was entered gives a span of zero length: it was visited.
  """
  end = end_time(log)
  transitions = log['transitions']
  if transitions:
    starts = [(0.0, transitions[0]['from'])] + [(tr['t'], tr['to']) for tr in transitions]
  else:
    starts = list(zip(log['control']['t'], log['control']['phase']))
  spans = []
  for i, (start, phase) in enumerate(starts):
    stop = starts[i + 1][0] if i + 1 < len(starts) else end
    if spans and spans[-1][2] == phase:
      spans[-1] = (spans[-1][0], stop, phase)
    else:
      spans.append((start, stop, phase))
  return spans


def summary(log: Mapping) -> dict[str, Any]:
  """A few figures of a session for a report.

  Args:
    log: a log (checked here).

  Returns:
    ``duration_s`` (``end_time``); ``phases``, the phases visited in order
    (repeats collapsed); ``time_in_phase_s`` per phase visited;
    ``monitored_stop_s``; ``activations`` per label; ``commands`` per
    command (null: ``None``); ``detections`` and ``faults``, counts;
    ``max_speed_over_limit``, the largest measured speed / velocity limit
    over the ticks where both are known and the limit is positive (NaN if
    none; above 1 means the limit was broken); ``false_positives``,
    injected ones in the truth.
  """
  log = check_log(log)
  spans = phase_spans(log)
  time_in_phase = collections.Counter()
  for start, stop, phase in spans:
    time_in_phase[phase] += stop - start
  speed = np.asarray(log['control']['speed'], np.float64)
  limit = np.asarray(log['control']['limit'], np.float64)
  known = np.isfinite(speed) & np.isfinite(limit) & (limit > 0)
  ratio = float(np.max(speed[known] / limit[known])) if known.any() else math.nan
  return {
      'duration_s':
          end_time(log),
      'phases': [phase for _, _, phase in spans],
      'time_in_phase_s':
          dict(time_in_phase),
      'monitored_stop_s':
          time_in_phase['monitored_stop'],
      'activations':
          dict(sorted(collections.Counter(a['label'] for a in log['activations']).items())),
      'commands':
          dict(collections.Counter(a['command'] for a in log['activations'])),
      'detections':
          len(log['detections']),
      'faults':
          len(log['faults']),
      'max_speed_over_limit':
          ratio,
      'false_positives':
          sum(truth['false_positive'] for truth in log['truth']),
  }


# ----------------------------------------------------------------------------
# The figure (Fig. 3.15)
# ----------------------------------------------------------------------------


def gesture_rows(log: Mapping) -> list[str]:
  """The labels of the top panel's rows, sorted: every label detected, activated or scripted."""
  labels = {e['label'] for name in ('detections', 'activations', 'truth') for e in log[name]}
  return sorted(labels)


def _draw_gestures(ax, log: Mapping) -> None:
  rows = {label: i for i, label in enumerate(gesture_rows(log))}
  for hand, (marker, color, offset) in HAND_STYLE.items():
    events = [d for d in log['detections'] if d['hand'] == hand]
    if events:
      ax.scatter([d['t'] for d in events], [rows[d['label']] + offset for d in events], s=9,
                 marker=marker, color=color, linewidths=0, label=f'{hand} hand, per frame')
  fps = [e for e in log['truth'] if e['false_positive']]
  if fps:
    ax.scatter([e['t'] for e in fps], [rows[e['label']] for e in fps], s=90, marker='x',
               color='crimson', linewidths=1.5, label='injected false positive', zorder=4)
  acts = log['activations']
  if acts:
    ax.scatter([a['t'] for a in acts], [rows[a['label']] for a in acts], s=160, marker='*',
               color='gold', edgecolors='black', linewidths=0.8, label='activation', zorder=5)
  for act in acts:
    ax.text(act['t'], 1.01, act['command'] or 'no command', rotation=60, fontsize=7,
            transform=ax.get_xaxis_transform(), ha='left', va='bottom')
  ax.set_yticks(range(len(rows)), list(rows))
  ax.set_ylim(-0.6, max(len(rows), 1) - 0.4)
  ax.set_ylabel('gesture')
  if ax.get_legend_handles_labels()[0]:
    ax.legend(loc='upper left', fontsize=7, ncol=4, framealpha=0.8)


def _draw_curves(axes, log: Mapping) -> None:
  control = {k: np.asarray(v, np.float64) for k, v in log['control'].items() if k != 'phase'}
  t = control['t']
  speed_ax, force_ax, distance_ax, scaling_ax = axes
  speed_ax.plot(t, control['speed'], color='tab:blue', linewidth=1, label='measured speed')
  speed_ax.plot(t, control['command_speed'], color='tab:cyan', linewidth=1, linestyle='--',
                label='commanded speed')
  speed_ax.plot(t, control['limit'], color='tab:red', linewidth=1.2, label='velocity limit')
  speed_ax.set_ylabel('speed (m/s)')
  speed_ax.legend(loc='upper right', fontsize=7)
  force_ax.plot(t, control['force'], color='tab:brown', linewidth=1)
  force_ax.set_ylabel('external force (N)')
  # Unknown distances are NaN: matplotlib leaves gaps there.
  distance_ax.plot(t, control['distance'], color='tab:green', linewidth=1)
  distance_ax.set_ylabel('closest body part (m)')
  scaling_ax.plot(t, control['scaling'], color='black', linewidth=1)
  scaling_ax.set_ylim(-0.05, 1.05)
  scaling_ax.set_ylabel('scaling factor')
  scaling_ax.set_xlabel('time (s)')


def _draw_phases_and_faults(axes, log: Mapping, end: float) -> list:
  """Phase bands and fault spans on every panel; returns the legend handles."""
  from matplotlib.patches import Patch
  handles = {}
  for start, stop, phase in phase_spans(log):
    for ax in axes:
      ax.axvspan(start, stop, color=PHASE_COLORS[phase], alpha=PHASE_ALPHA, linewidth=0, zorder=0)
    handles.setdefault(phase, Patch(color=PHASE_COLORS[phase], alpha=PHASE_ALPHA, label=phase))
  for fault in log['faults']:
    stop = end if fault['cleared_t'] is None else fault['cleared_t']
    for ax in axes:
      ax.axvspan(fault['t'], stop, facecolor='none', edgecolor='tab:red', hatch='//', linewidth=0,
                 alpha=0.5, zorder=1)
    axes[1].text(fault['t'], 0.97, f'{fault["source"]}: {fault["reason"]}', fontsize=7,
                 color='tab:red', transform=axes[1].get_xaxis_transform(), va='top')
    handles.setdefault('fault',
                       Patch(facecolor='none', edgecolor='tab:red', hatch='//', label='fault'))
  for act in log['activations']:
    for ax in axes:
      ax.axvline(act['t'], color='black', linewidth=0.5, alpha=0.6, zorder=2)
  return list(handles.values())


def plot_timeline(log: Mapping, path: str | os.PathLike, *, title: str | None = None) -> str:
  """Draws a session log as one PNG of five panels over a shared time axis (Fig. 3.15).

  Args:
    log: a log (checked here).
    path: the PNG to write (atomically).
    title: the figure's title; default 'Session timeline' and the duration.

  Returns:
    ``path`` as a string. The image is ``FIGSIZE_IN`` x ``DPI`` pixels
    (1200 x 1200), whatever the data, an empty log included.
  """
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure
  log = check_log(log)
  end = end_time(log)
  fig = Figure(figsize=FIGSIZE_IN, dpi=DPI)
  FigureCanvasAgg(fig)
  axes = fig.subplots(5, 1, sharex=True, gridspec_kw={'height_ratios': (1.6, 1, 1, 1, 0.8)})
  _draw_gestures(axes[0], log)
  _draw_curves(axes[1:], log)
  handles = _draw_phases_and_faults(axes, log, end)
  for ax in axes:
    ax.grid(alpha=0.3)
  axes[-1].set_xlim(0.0, end if end > 0 else 1.0)
  if handles:
    fig.legend(handles=handles, loc='lower center', ncol=len(handles), fontsize=8,
               bbox_to_anchor=(0.5, 0.0))
  fig.suptitle(title or f'Session timeline ({end:.1f} s)')
  fig.subplots_adjust(left=0.08, right=0.98, top=0.90, bottom=0.08, hspace=0.12)
  path = os.fspath(path)
  with files.atomic_path(path) as tmp:
    fig.savefig(tmp, format='png')
  return path
