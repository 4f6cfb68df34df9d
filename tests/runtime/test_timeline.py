"""Tests for gesture_jax.runtime.timeline: checks, JSON round trip, the figure, the summary."""

import json
import math
import os

import matplotlib.colors
import matplotlib.image
import numpy as np
import pytest

from gesture_jax.runtime import timeline

PNG_SHAPE = (1200, 1200)  # timeline.FIGSIZE_IN x timeline.DPI, rows x columns


def control(t, phase, **columns):
  """Control columns of len(t) ticks: speed 0.1, limit 0.2, scaling 1, distance 1.5, force 0."""
  n = len(t)
  out = {
      't': list(t), 'speed': [0.1] * n, 'command_speed': [0.1] * n, 'limit': [0.2] * n,
      'scaling': [1.0] * n, 'distance': [1.5] * n, 'force': [0.0] * n, 'phase': list(phase)
  }
  out.update({name: list(values) for name, values in columns.items()})
  return out


def transition(t, source, target, event='gesture'):
  return {'t': t, 'from': source, 'to': target, 'event': event}


def session():
  """A short session: init 0-1, teach 1-3 (two records), replay 3-4, a contact stop 4-4.5,
  replay 4.5-6, done 6-7."""
  t = [0.0, 1.0, 2.0, 3.0, 4.0, 4.5, 5.0, 6.0, 7.0]
  phase = ['init', 'teach', 'teach', 'replay', 'monitored_stop', 'replay', 'replay', 'done', 'done']
  speed = [0.0, 0.05, 0.1, 0.01, 0.0, 0.05, 0.3, 0.0, 0.0]
  limit = [0.3, 0.3, 0.3, 0.02, 0.02, 0.1, 0.2, None, 0.3]  # 0.3 / 0.2 = 1.5 at t = 5
  distance = [2.5, 2.5, None, 0.9, 0.9, None, 1.8, 2.0, 2.0]
  force = [0.0, 3.0, 2.0, 0.0, 15.0, 0.0, 0.0, 0.0, 0.0]
  detections = [{
      't': 1.0 + 0.05 * i, 'seq': 20 + i, 'hand': 'left' if i % 2 else 'right', 'label': 'L',
      'score': 0.9, 'activated': i == 4
  } for i in range(6)]
  return {
      'version': 1,
      'control': control(t, phase, speed=speed, limit=limit, distance=distance, force=force),
      'detections': detections,
      'activations': [
          {'t': 1.2, 'label': 'L', 'hand': 'left', 'command': 'record'},
          {'t': 2.0, 'label': 'L', 'hand': 'left', 'command': 'record'},
          {'t': 3.0, 'label': 'A', 'hand': 'right', 'command': 'replay'},
          {'t': 6.5, 'label': 'Y', 'hand': 'right'},  # no command in DONE
      ],
      'transitions': [
          transition(1.0, 'init', 'teach', 'initialized'),
          transition(1.2, 'teach', 'teach', 'record'),
          transition(2.0, 'teach', 'teach', 'record'),
          transition(3.0, 'teach', 'replay', 'replay'),
          transition(4.0, 'replay', 'monitored_stop', 'contact'),
          transition(4.5, 'monitored_stop', 'replay', 'contact cleared'),
          transition(6.0, 'replay', 'done', 'waypoints done'),
      ],
      'faults': [{'t': 5.0, 'source': 'skeleton', 'reason': 'timeout', 'cleared_t': 5.5}],
      'truth': [{'t': 2.5, 'seq': 50, 'label': '5', 'false_positive': True}],
  }


def empty():
  return {
      'version': 1, 'control': control([], []), 'detections': [], 'activations': [],
      'transitions': [], 'faults': []
  }


# ----------------------------------------------------------------------------
# check_log
# ----------------------------------------------------------------------------


def test_check_log_fills_the_optional_keys_and_reads_null_as_nan():
  raw = session()
  del raw['truth']
  checked = timeline.check_log(raw)
  assert checked['truth'] == []
  assert checked['activations'][3]['command'] is None
  assert math.isnan(checked['control']['distance'][2]) and checked['control']['distance'][3] == 0.9
  assert math.isnan(checked['control']['limit'][7])
  assert raw['control']['distance'][2] is None and 'truth' not in raw  # the input is untouched
  no_cleared = session()
  del no_cleared['faults'][0]['cleared_t']
  assert timeline.check_log(no_cleared)['faults'][0]['cleared_t'] is None


def test_check_log_takes_numpy_columns_and_scalars():
  raw = session()
  raw['control'] = {k: np.asarray(v) for k, v in control([0.0, 0.5], ['init', 'teach']).items()}
  raw['detections'][0].update(seq=np.int64(3), activated=np.bool_(True), score=np.float32(0.5))
  checked = timeline.check_log(raw)
  assert checked['control']['t'] == [0.0, 0.5] and checked['control']['phase'] == ['init', 'teach']
  assert type(checked['detections'][0]['seq']) is int
  assert checked['detections'][0]['activated'] is True
  json.dumps(checked)  # plain Python values


def _set(path, value):

  def mutate(log):
    *parents, last = path
    target = log
    for key in parents:
      target = target[key]
    if value is KeyError:
      del target[last]
    else:
      target[last] = value

  return mutate


@pytest.mark.parametrize('mutate, message', [
    (_set(['version'], 2), 'version = 2 is not supported'),
    (_set(['version'], KeyError), 'version is missing'),
    (_set(['faults'], KeyError), "lacks the keys ['faults']"),
    (_set(['fault'], []), "unknown keys ['fault']"),
    (_set(['control', 'force'], KeyError), "control lacks the columns ['force']"),
    (_set(['control', 'speed'], [0.1, 0.2]), 'columns differ in length: t has 9, speed has 2'),
    (_set(['control', 'phase', 1], 'teching'), "control.phase[1] = 'teching' is not a phase"),
    (_set(['control', 't', 0], math.nan), 'control.t[0] = nan is not a finite time'),
    (_set(['control', 't', 3], 1.5), 'control.t[3] = 1.5 is before control.t[2] = 2.0'),
    (_set(['control', 'scaling', 2], 1.5), 'control.scaling[2] = 1.5 is not in [0, 1]'),
    (_set(['control', 'speed', 2], '0.1'), "control.speed[2] = '0.1' is not a number"),
    (_set(['control', 'force', 2], -1.0), 'control.force[2] = -1.0 is negative'),
    (_set(['detections', 2, 'label'], KeyError), "detections[2] lacks ['label']"),
    (_set(['detections', 0, 'hand'], 'middle'), "detections[0].hand = 'middle' is not a hand"),
    (_set(['detections', 1, 'score'], 1.2), 'detections[1].score = 1.2 is not a score'),
    (_set(['detections', 1, 'seq'], -1), 'detections[1].seq = -1 is not a frame number'),
    (_set(['activations', 0, 't'], math.inf), 'activations[0].t = inf is not a finite time'),
    (_set(['transitions', 0, 'to'], 'flying'), "transitions[0].to = 'flying' is not a phase"),
    (_set(['transitions', 2, 'from'],
          'replay'), "transitions[2].from = 'replay', but transitions[1] went to 'teach'"),
    (_set(['transitions', 1, 't'], 0.5), 'transitions[1].t = 0.5 is before transitions[0].t = 1.0'),
    (_set(['faults', 0, 'cleared_t'], 4.0), 'faults[0].cleared_t = 4.0 is before the fault began'),
    (_set(['truth', 0, 'false_positive'], 'yes'), "truth[0].false_positive = 'yes' is not true"),
    (_set(['truth', 0, 'colour'], 'red'), "truth[0] has unknown fields ['colour']"),
])
def test_check_log_names_the_problem(mutate, message):
  log = session()
  mutate(log)
  with pytest.raises(ValueError, match='timeline log: ') as error:
    timeline.check_log(log)
  assert message in str(error.value)


def test_check_log_rejects_what_is_not_a_log():
  with pytest.raises(ValueError, match='not a mapping'):
    timeline.check_log([])
  log = session()
  log['detections'] = 'L'
  with pytest.raises(ValueError, match='detections is a str, not a list'):
    timeline.check_log(log)


# ----------------------------------------------------------------------------
# JSON
# ----------------------------------------------------------------------------


def test_write_and_load_round_trip_nan_through_null(tmp_path):
  path = tmp_path / 'session.json'
  log = timeline.check_log(session())
  timeline.write_log(path, log)
  assert os.listdir(tmp_path) == ['session.json']  # no temporary file left
  raw = json.loads(path.read_text())
  assert raw['control']['distance'][2] is None and raw['control']['limit'][7] is None
  assert 'NaN' not in path.read_text()
  loaded = timeline.load_log(path)
  for name, column in log['control'].items():
    np.testing.assert_array_equal(loaded['control'][name], column, err_msg=name)  # NaN == NaN
  assert {k: v for k, v in loaded.items() if k != 'control'} == \
      {k: v for k, v in log.items() if k != 'control'}


def test_write_log_checks_first_and_writes_nothing_on_error(tmp_path):
  bad = session()
  bad['control']['phase'][0] = 'nowhere'
  with pytest.raises(ValueError, match=r'control.phase\[0\]'):
    timeline.write_log(tmp_path / 'bad.json', bad)
  assert os.listdir(tmp_path) == []


def test_load_log_names_the_file(tmp_path):
  path = tmp_path / 'broken.json'
  path.write_text('{"version": 1, ')
  with pytest.raises(ValueError, match='broken.json: not JSON'):
    timeline.load_log(path)
  path.write_text(json.dumps({**empty(), 'version': 3}))
  with pytest.raises(ValueError, match='broken.json: timeline log: version = 3'):
    timeline.load_log(path)


# ----------------------------------------------------------------------------
# The figure
# ----------------------------------------------------------------------------


def _png(log, path, **kwargs):
  out = timeline.plot_timeline(log, path, **kwargs)
  assert out == str(path) and os.path.getsize(path) > 0
  image = matplotlib.image.imread(path)
  assert image.shape[:2] == PNG_SHAPE
  return image[..., :3]


def test_plot_timeline_draws_an_empty_session(tmp_path):
  image = _png(empty(), tmp_path / 'empty.png')
  assert image.min() < 0.5  # axes and text are drawn
  assert os.listdir(tmp_path) == ['empty.png']


def test_plot_timeline_shows_the_activations(tmp_path):
  with_activations = _png(session(), tmp_path / 'with.png', title='test')
  log = session()
  log['activations'] = []
  without = _png(log, tmp_path / 'without.png', title='test')
  changed = np.any(np.abs(with_activations - without) > 0.1, axis=-1)
  assert changed.sum() > 500  # the markers, the lines through five panels, the labels


def _band_pixels(image, phase):
  """Pixels of the phase's band colour over the white axes background."""
  color = np.asarray(matplotlib.colors.to_rgb(timeline.PHASE_COLORS[phase]))
  blended = timeline.PHASE_ALPHA * color + (1 - timeline.PHASE_ALPHA)
  return np.all(np.abs(image - blended) < 2.5 / 255, axis=-1).sum()


def test_plot_timeline_colours_the_phases(tmp_path):
  t = np.linspace(0.0, 10.0, 11)
  stopped = empty()
  stopped['control'] = control(t, ['monitored_stop'] * 11)
  teach = empty()
  teach['control'] = control(t, ['teach'] * 11)
  stopped_image = _png(stopped, tmp_path / 'stopped.png')
  teach_image = _png(teach, tmp_path / 'teach.png')
  area = PNG_SHAPE[0] * PNG_SHAPE[1]
  assert _band_pixels(stopped_image, 'monitored_stop') > 0.3 * area  # behind all five panels
  assert _band_pixels(teach_image, 'monitored_stop') == 0
  assert _band_pixels(teach_image, 'teach') > 0.3 * area


# ----------------------------------------------------------------------------
# Phases and the summary
# ----------------------------------------------------------------------------


def test_phase_spans_from_the_transitions():
  spans = timeline.phase_spans(timeline.check_log(session()))
  assert spans == [(0.0, 1.0, 'init'), (1.0, 3.0, 'teach'), (3.0, 4.0, 'replay'),
                   (4.0, 4.5, 'monitored_stop'), (4.5, 6.0, 'replay'), (6.0, 7.0, 'done')]


def test_phase_spans_from_the_control_column_without_transitions():
  log = empty()
  log['control'] = control([0.5, 1.0, 2.0, 3.0, 4.0], ['init', 'init', 'teach', 'teach', 'end'])
  assert timeline.phase_spans(timeline.check_log(log)) == [(0.5, 2.0, 'init'), (2.0, 4.0, 'teach'),
                                                           (4.0, 4.0, 'end')]


def test_summary_hand_worked():
  figures = timeline.summary(session())
  assert figures['duration_s'] == 7.0
  assert figures['phases'] == ['init', 'teach', 'replay', 'monitored_stop', 'replay', 'done']
  assert figures['monitored_stop_s'] == pytest.approx(0.5)
  assert figures['time_in_phase_s'] == pytest.approx(
      {'init': 1.0, 'teach': 2.0, 'replay': 2.5, 'monitored_stop': 0.5, 'done': 1.0})
  assert figures['activations'] == {'A': 1, 'L': 2, 'Y': 1}
  assert figures['commands'] == {'record': 2, 'replay': 1, None: 1}
  assert figures['max_speed_over_limit'] == pytest.approx(1.5)  # 0.3 m/s at a 0.2 m/s limit
  assert (figures['detections'], figures['faults'], figures['false_positives']) == (6, 1, 1)


def test_summary_of_a_session_that_ended_at_once():
  figures = timeline.summary(empty())
  assert figures['duration_s'] == 0.0 and figures['phases'] == []
  assert figures['monitored_stop_s'] == 0.0 and figures['activations'] == {}
  assert math.isnan(figures['max_speed_over_limit'])
