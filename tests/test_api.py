"""Python API and CLI: pre-processing, coordinates, bad input, and the CLI against the fixture."""
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xoftr_jax import api, cli, config_utils, model as model_lib


@pytest.fixture(scope='module')
def small_matcher():
  """Small config with random weights and a 96-pixel resize: fast to compile."""
  config = config_utils.load_config('xoftr_small')
  config.preprocess.resize = 96
  config.model.match_coarse.max_matches = 64
  variables = model_lib.init_variables(model_lib.build(config), jax.random.PRNGKey(0))
  return api.Matcher(variables, config)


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


@pytest.mark.parametrize('bad, error, match', [
    ('missing.png', FileNotFoundError, 'does not exist'),
    (np.zeros((2, 8, 8, 3)), ValueError, r'\[H, W\]'),
    (np.zeros((8, 8), np.int32), ValueError, 'uint8 or float'),
    (np.full((8, 8), 2.0), ValueError, r'in \[0, 1\]'),
    (np.full((8, 8), np.nan), ValueError, 'NaN'),
])
def test_bad_images_are_named(tmp_path, monkeypatch, bad, error, match):
  monkeypatch.chdir(tmp_path)
  with pytest.raises(error, match=match):
    api.load_image(bad)


def test_unreadable_image_file(tmp_path):
  (tmp_path / 'broken.jpg').write_text('not an image')
  with pytest.raises(ValueError, match='could not be read'):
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


def test_constant_image_gives_finite_output(small_matcher):
  out = small_matcher.match(np.full((80, 96), 0.5, np.float32), textured(80, 96))
  for key in ('keypoints0', 'keypoints1', 'confidence'):
    assert np.all(np.isfinite(out[key]))


def test_keypoints_are_in_original_pixels(small_matcher):
  img0, img1 = textured(150, 200, 1), textured(150, 200, 1)
  config = small_matcher.config
  config.model.match_coarse.thr = 0.0   # random weights: accept every candidate
  res = api.Matcher(small_matcher.variables, config).match(img0, img1)
  assert len(res['confidence']) > 0
  for kp in (res['keypoints0'], res['keypoints1']):
    assert kp.dtype == np.float32 and kp.shape[1] == 2
    assert kp[:, 0].max() < 200 and kp[:, 1].max() < 150 and kp.min() > -2
  # The model saw 96x72 (x 200/96 in x, 150/72 in y): coordinates reach beyond the model's size.
  assert res['keypoints0'][:, 0].max() > 96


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
  out, plot = tmp_path / 'm.npz', tmp_path / 'm.png'
  code = cli.main(['match', *paths, '--weights', str(fixtures_dir / 'xoftr_random.ckpt'),
                   '--resize', '0', '--coarse-threshold', str(float(ref['cfg_coarse_thr'])),
                   '--fine-threshold', str(float(ref['cfg_fine_thr'])),
                   '--max-matches', str(2 * h * w // 64), '--output', str(out), '--plot', str(plot)])
  assert code == 0
  with np.load(out) as m:
    np.testing.assert_allclose(m['keypoints0'], ref['mkpts0_f'], atol=1e-3)
    np.testing.assert_allclose(m['keypoints1'], ref['mkpts1_f'], atol=1e-3)
    np.testing.assert_allclose(m['confidence'], ref['mconf_f'], atol=1e-4)
  pic = cv2.imread(str(plot))
  assert pic is not None and pic.shape[1] > 2 * w
