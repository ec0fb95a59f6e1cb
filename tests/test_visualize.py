"""Match pictures: RGB output, inlier colours, top-N, the legend band, nothing drawn outside."""
import cv2
import numpy as np
import pytest

from xoftr_jax import visualize

GRAY = 128


def _images(h0=60, w0=80, h1=60, w1=80):
  return np.full((h0, w0), GRAY, np.uint8), np.full((h1, w1), GRAY, np.uint8)


def _rows(ys, x=(10.0, 70.0)):
  """Horizontal matches: image0 (x0, y) -> image1 (x1, y), one per row in `ys`."""
  ys = np.asarray(ys, float)
  return np.c_[np.full(len(ys), x[0]), ys], np.c_[np.full(len(ys), x[1]), ys]


def _gap(canvas, top, w0=80):
  """The gap columns' middle, where only lines can colour a pixel."""
  return canvas[top:, w0 + visualize.GAP // 2]


def _top(canvas, h=60):
  return canvas.shape[0] - h


def test_inliers_green_outliers_red_in_rgb():
  a, b = _images()
  k0, k1 = _rows([10, 30, 50])
  inliers = np.array([True, False, True])
  canvas = visualize.draw_matches(a, b, k0, k1, np.ones(3), inliers=inliers, show_outliers=True)
  gap = _gap(canvas, _top(canvas))
  for y, channel in ((10, 1), (30, 0), (50, 1)):   # RGB: green = 1, red = 0
    assert np.argmax(gap[y]) == channel and gap[y].min() < 150, (y, gap[y])
  # Inliers only by default: the outlier's row stays white.
  canvas = visualize.draw_matches(a, b, k0, k1, np.ones(3), inliers=inliers)
  gap = _gap(canvas, _top(canvas))
  np.testing.assert_array_equal(gap[30], [255, 255, 255])
  assert np.argmax(gap[10]) == 1


def test_save_matches_writes_bgr(tmp_path):
  a, b = _images()
  k0, k1 = _rows([20])
  path = tmp_path / 'm.png'
  visualize.save_matches(path, a, b, k0, k1, np.ones(1), inliers=np.array([False]),
                         show_outliers=True)
  written = cv2.imread(str(path))   # BGR
  rgb = visualize.draw_matches(a, b, k0, k1, np.ones(1), inliers=np.array([False]),
                               show_outliers=True)
  np.testing.assert_array_equal(written[..., ::-1], rgb)
  assert np.argmax(_gap(written, _top(written))[20]) == 2   # red is BGR channel 2


def test_top_n_draws_the_most_confident():
  a, b = _images()
  ys = np.arange(2, 58, 2)
  k0, k1 = _rows(ys)
  conf = np.linspace(0, 1, len(ys))   # the last rows are the most confident
  canvas = visualize.draw_matches(a, b, k0, k1, conf, top_n=5)
  gap = _gap(canvas, _top(canvas))
  drawn = [y for y in ys if not np.array_equal(gap[y], [255, 255, 255])]
  assert drawn == list(ys[-5:])
  canvas = visualize.draw_matches(a, b, k0, k1, conf, top_n=None)
  gap = _gap(canvas, _top(canvas))
  assert all(not np.array_equal(gap[y], [255, 255, 255]) for y in ys)


def test_legend_band_lies_outside_the_images():
  """Matches on the top edge leave the band as it is; keypoints outside an image are not drawn."""
  a, b = _images()
  k0 = np.array([[10.0, 0.0], [40.0, -0.5], [30.0, -8.0], [20.0, 5.0]])
  k1 = np.array([[70.0, 0.0], [5.0, -0.5], [50.0, 10.0], [60.0, -20.0]])
  conf = np.array([0.9, 0.8, 0.7, 0.6])
  drawn = visualize.draw_matches(a, b, k0, k1, conf, text=['title'], legend=False)
  empty = visualize.draw_matches(a, b, k0[:0], k1[:0], conf[:0], text=['title'], legend=False)
  top = _top(drawn)
  assert top > 0 and drawn.shape == empty.shape
  np.testing.assert_array_equal(drawn[:top], empty[:top])        # the band: no line, no dot
  assert np.any(drawn[top:] != empty[top:])                      # the edge matches are drawn
  # Matches 2 and 3 have a keypoint above its image: drawing them changes nothing.
  inside = visualize.draw_matches(a, b, k0[:2], k1[:2], conf[:2], text=['title'], legend=False)
  np.testing.assert_array_equal(drawn, inside)
  # The legend (counts, confidence scale) adds rows to the band, above the images.
  legend = visualize.draw_matches(a, b, k0, k1, conf, text=['title'])
  assert _top(legend) == top + 2 * visualize.LINE_HEIGHT
  np.testing.assert_array_equal(legend[_top(legend):], drawn[top:])
  assert np.all(legend[_top(legend) - 2:_top(legend)] == visualize._BAND)   # its bottom edge


def test_legend_shows_the_confidence_scale():
  a, b = _images(w0=300, w1=300)
  k0, k1 = _rows([10, 20], x=(10.0, 200.0))
  canvas = visualize.draw_matches(a, b, k0, k1, np.array([0.2, 0.9]))
  band = canvas[:_top(canvas)]
  bar = visualize._turbo(np.linspace(0, 1, visualize._BAR_WIDTH))
  rows = [row for row in band if any(np.array_equal(row[i:i + len(bar)], bar)
                                     for i in range(band.shape[1] - len(bar) + 1))]
  assert len(rows) >= 8   # the colour bar, blue (low) to red (high)
  # Lines take the scale's colours: the most confident is the bar's red end.
  gap = _gap(canvas, _top(canvas), w0=300)
  assert np.argmax(gap[20]) == 0 and np.argmax(gap[10]) == 2


def test_nothing_drawn_outside_the_images():
  """A line that would cross the white area under a shorter image1 is clipped there."""
  a = np.full((60, 80), GRAY, np.uint8)
  b = np.full((20, 40), GRAY, np.uint8)
  k0 = np.array([[70.0, 55.0], [75.0, 50.0]])
  k1 = np.array([[35.0, 5.0], [30.0, 15.0]])
  canvas = visualize.draw_matches(a, b, k0, k1, np.array([0.5, 1.0]), legend=False)
  assert canvas.shape == (60, 80 + visualize.GAP + 40, 3)
  np.testing.assert_array_equal(canvas[20:, 80 + visualize.GAP:], 255)   # under image1
  assert np.any(canvas[:, 80:80 + visualize.GAP] != 255)                 # the gap is crossed
  # The same picture without the clipping would have coloured that area.
  layer = np.full_like(canvas, 255)
  cv2.line(layer, (70, 55), (80 + visualize.GAP + 35, 5), (0, 0, 0), 1)
  assert np.any(layer[20:, 80 + visualize.GAP:] != 255)


def test_gray_float_and_16bit_images_and_no_matches():
  a = np.linspace(0, 1, 60 * 80, dtype=np.float32).reshape(60, 80)
  b = (np.arange(60 * 80, dtype=np.uint16).reshape(60, 80) * 13)
  canvas = visualize.draw_matches(a, b, np.zeros((0, 2)), np.zeros((0, 2)))
  top = _top(canvas)
  assert canvas.dtype == np.uint8 and canvas.shape == (top + 60, 170, 3)
  assert canvas[top, 0].tolist() == [0, 0, 0] and canvas[-1, 79].tolist() == [255, 255, 255]
  assert canvas[top:, 90:].min() == 0 and canvas[top:, 90:].max() == 255   # stretched


def test_bad_arguments():
  a, b = _images()
  with pytest.raises(ValueError, match='keypoints0 and keypoints1'):
    visualize.draw_matches(a, b, np.zeros((3, 2)), np.zeros((2, 2)))
  with pytest.raises(ValueError, match='inliers'):
    visualize.draw_matches(a, b, np.zeros((3, 2)), np.zeros((3, 2)), inliers=np.ones(2, bool))
  with pytest.raises(ValueError, match='order'):
    visualize.draw_matches(a, b, np.zeros((0, 2)), np.zeros((0, 2)), order='hsv')


def test_mim_picture_places_each_window_at_its_cell():
  """Rows of pred are placed by their cell ids, so a packed slot order (the MIM model's
  mask-sized slots) draws the same picture as one row per cell."""
  rng = np.random.default_rng(0)
  h = w = 32                                   # 4 x 4 coarse cells, windows of 5 x 5 tokens of 2 x 2
  masked, target = rng.standard_normal((2, h, w)).astype(np.float32)
  pred = rng.standard_normal((16, 25, 4)).astype(np.float32)
  shown = np.zeros(16, bool)
  shown[[1, 6, 11]] = True
  per_cell = visualize.mim_picture(masked, target, pred, np.arange(16), shown)
  packed = visualize.mim_picture(masked, target, np.concatenate([pred[shown], pred[:2]]),
                                 np.array([1, 6, 11, 0, 0]), np.array([1, 1, 1, 0, 0], bool))
  np.testing.assert_array_equal(packed, per_cell)
  nothing = visualize.mim_picture(masked, target, pred, np.arange(16), np.zeros(16, bool))
  assert (nothing != per_cell).any()           # the shown windows are drawn
