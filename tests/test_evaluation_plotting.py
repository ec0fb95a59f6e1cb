"""Match pictures, AUC curves, JSON round trip and markdown tables."""
import json
import math

import numpy as np

from xoftr_jax.evaluation import plotting, report


def test_match_picture_layout_and_colours():
  image0 = np.zeros((40, 60), np.uint8)
  image1 = np.zeros((50, 30, 3), np.uint8)
  kpts0 = np.array([[10.0, 10.0], [10.0, 30.0]])
  kpts1 = np.array([[10.0, 10.0], [10.0, 30.0]])
  canvas = plotting.draw_matches(image0, image1, kpts0, kpts1, np.array([True, False]))
  assert canvas.shape == (50, 60 + 10 + 30, 3) and canvas.dtype == np.uint8
  # Horizontal lines cross the white gap: green (BGR channel 1) for the
  # correct match, red (channel 2) for the wrong one (anti-aliased, so compare
  # the dominant channel).
  assert np.argmax(canvas[10, 65]) == 1 and canvas[10, 65].min() < 100
  assert np.argmax(canvas[30, 65]) == 2 and canvas[30, 65].min() < 100
  np.testing.assert_array_equal(canvas[45, 65], [255, 255, 255])  # Empty gap.


def test_auc_curves_picture(tmp_path):
  errors = {'perfect': np.zeros(10), 'failing': np.full(10, np.inf)}
  image = plotting.draw_auc_curves(errors, (3, 5, 10), unit='px', title='t', size=(400, 300))
  assert image.shape == (300, 400, 3)
  palette = np.array(plotting.PALETTE[:2])
  for colour in palette:  # Both curves are drawn.
    assert np.any(np.all(image == colour, axis=-1))
  plotting.save_auc_curves(tmp_path / 'c.png', errors, (3, 5, 10), unit='px', title='t')
  assert (tmp_path / 'c.png').stat().st_size > 0


def test_results_round_trip_infinity_as_null(tmp_path):
  results = {'method': 'm', 'metrics': {'median': math.inf},
             'samples': [{'corner_error': math.inf}, {'corner_error': 1.5}]}
  path = report.write_results(tmp_path / 'm', results)
  raw = json.loads(path.read_text())
  assert raw['samples'][0]['corner_error'] is None and raw['metrics']['median'] is None
  back = report.read_results(path, ('corner_error',))
  assert [s['corner_error'] for s in back['samples']] == [math.inf, 1.5]
  assert [r['method'] for r in report.collect(tmp_path, ('corner_error',))] == ['m']


def test_markdown_table():
  rows = [{'method': 'a', 'metrics': {'auc@3': 12.345}}, {'method': 'b', 'metrics': {}}]
  table = report.markdown_table(rows, (('method', 'method', 's'), ('AUC@3', 'metrics.auc@3', '.1f')))
  assert table == '| method | AUC@3 |\n|---|---|\n| a | 12.3 |\n| b | - |\n'
