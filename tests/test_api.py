"""Python API and CLI: pre-processing, coordinates, bad input, and the CLI against the fixture."""
import copy

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from xoftr_jax import api, cli, config_utils, fine_matching as fm, model as model_lib
from xoftr_testing import weights


@pytest.fixture(scope='module')
def small_matcher():
  """Small config with random weights and a 96-pixel resize: fast to compile."""
  config = config_utils.load_config('xoftr_small')
  config.preprocess.resize = 96
  config.model.match_coarse.max_matches = 64
  return api.Matcher(weights.random_variables(model_lib.build(config)), config)


def textured(h, w, seed=0):
  rng = np.random.default_rng(seed)
  return cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.uint8), (5, 5), 1.5)


def test_load_image_inputs(tmp_path):
  gray = textured(40, 56)
  rgb = np.stack([gray, gray, gray], -1)
  np.testing.assert_allclose(api.load_image(gray), gray / 255.0, atol=1e-7)
  np.testing.assert_allclose(api.load_image(rgb), gray / 255.0, atol=1e-2)
  np.testing.assert_allclose(api.load_image(gray[..., None] / 255.0), gray / 255.0, atol=1e-7)
  cv2.imwrite(str(tmp_path / 'g.png'), gray)
  np.testing.assert_array_equal(api.load_image(tmp_path / 'g.png'), gray / np.float32(255))


def test_thermal_frames_keep_their_depth(tmp_path):
  """14/16-bit radiometric frames: arrays and 16-bit files are mapped min-max, not cut to 8 bits."""
  frame = (np.arange(40 * 56).reshape(40, 56) * 7 + 20000).astype(np.uint16)
  expected = (frame - frame.min()) / np.float32(frame.max() - frame.min())
  np.testing.assert_allclose(api.load_image(frame), expected, atol=1e-6)
  cv2.imwrite(str(tmp_path / 't16.png'), frame)
  from_file = api.load_image(tmp_path / 't16.png')
  np.testing.assert_allclose(from_file, expected, atol=1e-6)
  assert len(np.unique(from_file)) > 256          # more levels than an 8-bit read keeps


@pytest.mark.parametrize('bad, error, match', [
    ('missing.png', FileNotFoundError, 'does not exist'),
    (np.zeros((2, 8, 8, 3)), ValueError, r'\[H, W\]'),
    (np.zeros((8, 8), bool), ValueError, 'uint8, another integer type'),
    (np.zeros((8, 8), complex), ValueError, 'uint8, another integer type'),
    (np.full((8, 8), 2.0), ValueError, r'in \[0, 1\]'),
    (np.full((8, 8), np.nan), ValueError, 'NaN'),
])
def test_bad_images_are_named(tmp_path, monkeypatch, bad, error, match):
  monkeypatch.chdir(tmp_path)
  with pytest.raises(error, match=match):
    api.load_image(bad)


def test_unreadable_image_file(tmp_path):
  (tmp_path / 'broken.jpg').write_text('not an image')
  with pytest.raises(ValueError, match="broken.jpg': not a format this reader takes"):
    api.load_image(tmp_path / 'broken.jpg')


def test_resize_rules():
  img = np.zeros((333, 250), np.float32)
  out, scale = api.resize_for_model(img, 640, 8)
  # Longer side to 640, the other rounded (480.48 -> 480), both floored to a multiple of 8.
  assert out.shape == (640, 480) and out.shape[0] % 8 == 0 and out.shape[1] % 8 == 0
  np.testing.assert_allclose(scale, [250 / 480, 333 / 640])
  with pytest.raises(ValueError, match='not a multiple of 8'):
    api.resize_for_model(img, 0, 8)
  same, s = api.resize_for_model(np.zeros((64, 80), np.float32), 0, 8)
  assert same.shape == (64, 80) and np.all(s == 1)


def test_model_rejects_bad_shapes(small_matcher):
  net, v = small_matcher.net, small_matcher.variables
  good = jnp.zeros((1, 64, 64, 1))
  with pytest.raises(ValueError, match=r'\[B, H, W, 1\]'):
    net.apply(v, jnp.zeros((1, 64, 64)), good)
  with pytest.raises(ValueError, match='not a multiple of 8'):
    net.apply(v, jnp.zeros((1, 60, 64, 1)), good)
  with pytest.raises(ValueError, match='batch sizes differ'):
    net.apply(v, jnp.zeros((2, 64, 64, 1)), good)
  with pytest.raises(ValueError, match='coarse mask'):
    net.apply(v, good, good, jnp.ones((1, 4, 4), bool), jnp.ones((1, 8, 8), bool))


@pytest.mark.parametrize('image, why', [
    (np.full((80, 96), 0.5, np.float32), 'constant or textureless'),
    (np.full((80, 96), 0.5, np.float32) + textured(80, 96) / 255 * 0.02, 'constant or textureless'),
    (np.tile(np.linspace(0, 1, 96, dtype=np.float32), (80, 1)), 'constant or textureless'),  # a ramp
    (textured(8, 10), r'upsampled 9\.6x'),
])
def test_degenerate_images_give_a_warning_and_no_matches(small_matcher, image, why):
  """The per-image normalisation would turn these into confident matches: none are fabricated."""
  compiled = small_matcher.compiled_shapes
  with pytest.warns(api.DegenerateImageWarning, match=why):
    out = small_matcher.match(textured(80, 96), image)
  assert out['keypoints0'].shape == (0, 2) and out['keypoints1'].shape == (0, 2)
  assert out['confidence'].shape == (0,) and out['num_overflow'] == 0
  assert small_matcher.compiled_shapes == compiled      # the model did not run


def test_real_images_are_not_degenerate(data_dir):
  """Every RoadScene / METU image of ../shared/data at 320 px passes the texture checks."""
  paths = sorted(data_dir.rglob('*.jpg'))[::8] + sorted(data_dir.rglob('*.png'))[::8]
  assert paths
  for path in paths:
    gray = api.load_image(path)
    resized, _ = api.resize_for_model(gray, 320, 8)
    assert api.degenerate(gray, resized) is None, path


def test_slots_are_clamped_to_the_candidates(small_matcher):
  """At most one candidate per row and per column of the coarse similarity: L + S."""
  assert small_matcher.slots((72, 96), (72, 96)) == 64          # max_matches
  config = config_utils.apply_overrides(small_matcher.config,
                                        {'model.match_coarse.max_matches': 65536})
  big = api.Matcher(small_matcher.variables, config)
  assert big.slots((72, 96), (64, 64)) == 9 * 12 + 8 * 8


def test_dense_paths_that_would_not_fit_are_refused(small_matcher):
  dense = config_utils.apply_overrides(small_matcher.config, {'model.match_coarse.row_chunk': 0})
  with pytest.raises(ValueError, match='model.match_coarse.row_chunk=0'):
    api.Matcher(small_matcher.variables, dense).check_memory((4096, 4096), (4096, 4096), 64)
  api.Matcher(small_matcher.variables, dense).check_memory((640, 480), (640, 480), 64)
  wide = config_utils.apply_overrides(small_matcher.config, {
      'model.fine_chunk': 0, 'model.match_coarse.max_matches': 65536})
  with pytest.raises(ValueError, match='model.fine_chunk=0'):
    api.Matcher(small_matcher.variables, wide).check_memory((4096, 4096), (4096, 4096), 65536)


def test_bad_configs_and_sizes_are_named(small_matcher):
  config = config_utils.load_config('xoftr_small')
  config.model.match_coarse.thr = float('nan')
  with pytest.raises(ValueError, match="'model.match_coarse.thr'"):
    api.Matcher(small_matcher.variables, config)
  with pytest.raises(ValueError, match='over 4096 pixels'):
    api.resize_for_model(np.zeros((4104, 64), np.float32), 0, 8)
  with pytest.raises(ValueError, match='empty'):
    api.load_image(np.zeros((0, 5), np.uint8))
  with pytest.raises(ValueError, match="'preprocess.resize'"):
    api.Matcher.from_checkpoint(overrides={'preprocess.resize': 12000})


def test_inside_is_the_pixel_area():
  kp = np.array([[-0.5, 0], [-0.6, 0], [9.5, 4.5], [9.6, 0], [0, 4.6], [3, 3]], np.float32)
  np.testing.assert_array_equal(api.inside(kp, (5, 10)), [True, False, True, False, False, True])


def test_keypoints_are_in_original_pixels(small_matcher):
  img0, img1 = textured(150, 200, 1), textured(150, 200, 1)
  config = small_matcher.config
  config.model.match_coarse.thr = 0.0   # random weights: accept every candidate
  res = api.Matcher(small_matcher.variables, config).match(img0, img1)
  assert len(res['confidence']) > 0
  for kp in (res['keypoints0'], res['keypoints1']):
    assert kp.dtype == np.float32 and kp.shape[1] == 2
    # Inside the image's pixel area: matches with a keypoint outside are dropped.
    assert kp[:, 0].max() <= 199.5 and kp[:, 1].max() <= 149.5 and kp.min() >= -0.5
  # The model saw 96x72 (x 200/96 in x, 150/72 in y): coordinates reach beyond the model's size.
  assert res['keypoints0'][:, 0].max() > 96


def test_pair_gate_counts_confident_matches_per_pair():
  valid = jnp.array([[True, True, True, False], [True, True, False, False]])
  conf = jnp.array([[0.9, 0.6, 0.2, 0.95], [0.9, 0.5, 0.0, 0.0]])
  gated = fm.pair_gate(valid, conf, 0.5, 2)
  # Pair 0: two valid matches over 0.5 (the invalid 0.95 is not counted): kept whole, 0.2
  # included; pair 1: one over 0.5 (0.5 itself is not over it): none.
  np.testing.assert_array_equal(gated, [[True, True, True, False], [False] * 4])
  np.testing.assert_array_equal(fm.pair_gate(valid, conf, 0.5, 0), valid)


def test_matcher_applies_the_pair_gate(small_matcher):
  """The configured gate in the compiled model, per pair of a batch: a pair with exactly
  `pair_min_matches` confident matches keeps all of its matches, one with fewer has none;
  the official fallback match (no window passed the fine threshold) is not a confident one."""
  pairs = [(textured(150, 200, seed), textured(150, 200, seed)) for seed in (3, 4)]
  config = copy.deepcopy(small_matcher.config)
  config.model.match_coarse.thr = 0.0
  plain = api.Matcher(small_matcher.variables, config).match_batch(pairs, batch_size=2)
  thr = float(np.median(plain[0]['confidence']))
  confident = [int(np.sum(p['confidence'] > thr)) for p in plain]
  assert confident[0] != confident[1] and min(confident) > 0
  config.model.fine.pair_thr, config.model.fine.pair_min_matches = thr, max(confident)
  gated = api.Matcher(small_matcher.variables, config).match_batch(pairs, batch_size=2)
  for p, g, count in zip(plain, gated, confident):
    if count == max(confident):
      np.testing.assert_array_equal(g['keypoints0'], p['keypoints0'])
    else:
      assert len(g['confidence']) == 0
  config.model.fine.thr = 1.0          # nothing passes: the official fallback, one match
  config.model.fine.pair_min_matches = 0
  assert len(api.Matcher(small_matcher.variables, config).match(*pairs[0])['confidence']) == 1
  config.model.fine.pair_min_matches = 1
  assert len(api.Matcher(small_matcher.variables, config).match(*pairs[0])['confidence']) == 0
  with pytest.raises(ValueError, match='model.fine.pair_min_matches'):
    config_utils.apply_overrides(config, {'model.fine.pair_min_matches': -1})
  assert config_utils.on_defaults({'model': {'fine': {'thr': 0.2}}}).model.fine.pair_min_matches == 0


def test_cli_bad_weights_say_where_weights_come_from(tmp_path, capsys):
  assert cli.main(['match', 'a.png', 'b.png', '--weights', str(tmp_path / 'none.ckpt')]) == 2
  err = capsys.readouterr().err
  assert 'does not exist' in err and 'OnderT/XoFTR' in err


def test_cli_missing_image_is_an_error(fixtures_dir, capsys, tmp_path):
  code = cli.main(['match', str(tmp_path / 'nope.png'), str(tmp_path / 'nope.png'),
                   '--weights', str(fixtures_dir / 'xoftr_small_random.ckpt'), '--config', 'xoftr_small'])
  assert code == 2 and 'does not exist' in capsys.readouterr().err


def test_cli_reproduces_the_fixture_matches_at_native_size(fixtures_dir, tmp_path):
  with np.load(fixtures_dir / 'infer_same_size.npz') as z:
    ref = {k: z[k] for k in ('image0_u8', 'image1_u8', 'mkpts0_f', 'mkpts1_f', 'mconf_f',
                             'cfg_coarse_thr', 'cfg_fine_thr')}
  paths = []
  for n in (0, 1):
    paths.append(str(tmp_path / f'im{n}.png'))
    cv2.imwrite(paths[-1], ref[f'image{n}_u8'])
  h, w = ref['image0_u8'].shape
  out, plot = tmp_path / 'm', tmp_path / 'm.png'    # --output writes exactly its path
  code = cli.main(['match', *paths, '--weights', str(fixtures_dir / 'xoftr_random.ckpt'),
                   '--resize', '0', '--coarse-threshold', str(float(ref['cfg_coarse_thr'])),
                   '--fine-threshold', str(float(ref['cfg_fine_thr'])),
                   '--max-matches', str(2 * h * w // 64), '--output', str(out), '--plot', str(plot)])
  assert code == 0 and out.is_file() and not (tmp_path / 'm.npz').exists()
  with np.load(out) as m:
    np.testing.assert_allclose(m['keypoints0'], ref['mkpts0_f'], atol=1e-3)
    np.testing.assert_allclose(m['keypoints1'], ref['mkpts1_f'], atol=1e-3)
    np.testing.assert_allclose(m['confidence'], ref['mconf_f'], atol=1e-4)
  pic = cv2.imread(str(plot))
  assert pic is not None and pic.shape[1] > 2 * w
