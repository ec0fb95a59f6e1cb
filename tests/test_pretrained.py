"""The shipped weights: checksum, default loading, and real matching on the demo pair."""
import shutil

import cv2

import numpy as np
import pytest

from xoftr_jax import api, checkpoint, cli, demo, pretrained
from xoftr_testing.weights import random_variables

# Mean corner error (px, on the 741 x 500 photo) that the shipped weights must reach on the demo
# pair: they reach 1.2 px there (seed 2; 1.5-2.5 px at seeds 0, 1, 3); random weights give no
# usable estimate (docs/model_card.md).
MAX_CORNER_ERROR = 5.0


@pytest.fixture(scope='module')
def shipped():
  return api.Matcher.from_checkpoint()


def test_shipped_file_matches_its_checksum():
  path = pretrained.path()
  assert path.parent == pretrained.WEIGHTS_DIR
  assert pretrained.sha256(path) == pretrained.SHIPPED[pretrained.DEFAULT].sha256
  assert path.stat().st_size < 5 * 2 ** 20     # a few MB at most


def test_corrupt_or_missing_file_is_refused(tmp_path, monkeypatch):
  entry = pretrained.SHIPPED[pretrained.DEFAULT]
  copy = tmp_path / entry.filename
  shutil.copy(pretrained.path(), copy)
  monkeypatch.setattr(pretrained, 'WEIGHTS_DIR', tmp_path)
  data = bytearray(copy.read_bytes())
  data[len(data) // 2] ^= 0xFF
  copy.write_bytes(bytes(data))
  with pytest.raises(ValueError, match='corrupt'):
    api.Matcher.from_checkpoint()
  copy.unlink()
  with pytest.raises(FileNotFoundError, match='reinstall'):
    pretrained.path()
  with pytest.raises(ValueError, match='unknown shipped weights'):
    pretrained.path('nope')


def test_default_loading_uses_the_stored_config(shipped):
  assert pretrained.DEFAULT == 'xoftr_small_general'
  assert tuple(shipped.config.model.resnet.block_dims) == (32, 56, 64)
  assert shipped.config.preprocess.resize == 320
  # The inference settings chosen on the train split (docs/model_card.md), not the official
  # border 2, fine threshold 0.1 and no gate.
  m = shipped.config.model
  assert (m.match_coarse.border_rm, m.fine.thr, m.fine.pair_thr, m.fine.pair_min_matches) == (
      0, 0.2, 0.5, 20)
  assert shipped.config.preprocess.pad_square and shipped.bucket == 0


def test_the_earlier_weights_still_ship():
  """`xoftr_tiny_roadscene` (stage 1) stays loadable by name: configs/xoftr_tiny_general.py
  starts its fine-tuning arms from it."""
  path = pretrained.path('xoftr_tiny_roadscene')
  matcher = api.Matcher.from_checkpoint(path)
  assert tuple(matcher.config.model.resnet.block_dims) == (16, 28, 32)
  assert matcher.config.model.fine.pair_min_matches == 0      # stored before the gate: off


def test_unrelated_and_featureless_pairs_get_no_matches(shipped, data_dir):
  """The per-pair gate: a RoadScene visible image against an unrelated infrared one, and
  against a flat-ish noise image, return nothing; the aligned pair returns matches."""
  from xoftr_jax.evaluation import homography_benchmark as bench
  pairs = bench.RoadScenePairs(data_dir / 'roadscene', 'train', max_pairs=12)
  visible, infrared = pairs.load(0)
  assert len(shipped.match(visible, infrared)['confidence']) > 100
  _, unrelated = pairs.load(bench.unrelated_partner(0, len(pairs.names)))
  assert len(shipped.match(visible, unrelated)['confidence']) == 0
  noise = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 255, visible.shape[:2], np.uint8),
                           (0, 0), 3)
  assert len(shipped.match(visible, noise)['confidence']) == 0


def test_square_padding_feeds_the_model_as_training_does(shipped):
  """`pad_square`: the API's matches equal the model on a square-padded input with masks."""
  from xoftr_jax.data import io
  visible, thermal, _ = demo.example_pair(demo.read_photo(), seed=0)
  got = shipped.match(visible, thermal)
  # Square padding and coarse masks as train.py builds them (io.pad_bottom_right), on the API's resize.
  images, masks, scales = [], [], []
  for gray in (visible, thermal):
    x, scale, _ = shipped.prepare(gray)
    size = max(x.shape[1:3])
    assert size < max(gray.shape)                                         # resized, then padded
    images.append(io.pad_bottom_right(x[0, ..., 0], size)[None, ..., None])
    masks.append(io.pad_bottom_right(np.ones(x.shape[1:3], bool), size)[None, ::8, ::8])
    scales.append(scale)
  out = shipped.net.apply(shipped.variables, *images, *masks, *scales)
  # The API drops matches with a keypoint outside its image (they come from the padding).
  valid = (np.asarray(out.valid[0]) & api.inside(np.asarray(out.keypoints0[0]), visible.shape) &
           api.inside(np.asarray(out.keypoints1[0]), thermal.shape))
  assert valid.sum() == len(got['keypoints0']) > 100
  np.testing.assert_allclose(got['keypoints0'], np.asarray(out.keypoints0[0])[valid], atol=1e-3)
  np.testing.assert_allclose(got['keypoints1'], np.asarray(out.keypoints1[0])[valid], atol=1e-3)


def test_overrides_apply_to_the_stored_config_and_the_file_is_parsed_once(shipped, monkeypatch):
  reads = []   # checkpoint.load calls; pretrained.path() also hashes the file, on purpose
  load = checkpoint.load
  monkeypatch.setattr(checkpoint, 'load',
                      lambda path, *args: reads.append(path) or load(path, *args))
  matcher = api.Matcher.from_checkpoint(overrides={'preprocess.resize': 256,
                                                   'model.match_coarse.thr': 0.5})
  assert len(reads) == 1
  assert matcher.config.preprocess.resize == 256 and matcher.config.model.match_coarse.thr == 0.5
  assert tuple(matcher.config.model.resnet.block_dims) == (32, 56, 64)
  assert shipped.config.preprocess.resize == 320   # the stored config itself is untouched
  with pytest.raises(ValueError, match='unknown config key'):
    api.Matcher.from_checkpoint(overrides={'preprocess.size': 256})


def test_example_pair_is_deterministic_and_cross_modal():
  rgb = demo.read_photo()
  a, b = demo.example_pair(rgb, seed=3), demo.example_pair(rgb, seed=3)
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x, y)
  visible, thermal, h = a
  assert visible.shape == thermal.shape == rgb.shape[:2] and h.shape == (3, 3)
  assert np.abs(visible.astype(float) - thermal).mean() > 2      # not the same image
  with pytest.raises(ValueError, match='uint8 RGB'):
    demo.example_pair(visible)


def test_shipped_weights_recover_the_demo_homography(shipped):
  sample = demo.run(shipped)
  assert sample.num_inliers >= 50, sample.num_inliers
  assert sample.corner_error < MAX_CORNER_ERROR, sample.corner_error


def test_random_weights_do_not(shipped):
  random = api.Matcher(random_variables(shipped.net), shipped.config)   # drawn on the host: no compiled init
  sample = demo.run(random)
  assert not sample.corner_error < 5 * MAX_CORNER_ERROR, sample.corner_error


def test_cli_defaults_to_the_shipped_weights(tmp_path, capsys):
  plot = tmp_path / 'demo.png'
  assert cli.main(['demo', '--plot', str(plot)]) == 0
  out = capsys.readouterr().out
  assert 'homography mean corner error' in out and plot.stat().st_size > 10_000
  error = float(out.split('corner error ')[1].split(' px')[0])
  assert error < MAX_CORNER_ERROR, out
  assert cli.main(['demo', '--image', str(tmp_path / 'missing.jpg')]) == 2
  assert 'does not exist' in capsys.readouterr().err
