"""Loss parity with the official training and pretraining steps; padding."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xoftr_jax import losses
from xoftr_jax import supervision

GEOMETRY_KEYS = ('depth0', 'depth1', 'K0', 'K1', 'T_0to1', 'T_1to0')
RTOL = 1e-4


@pytest.fixture(scope='module')
def warp(train_step):
  return supervision.DepthPoseWarp(*(jnp.asarray(train_step[k])
                                     for k in GEOMETRY_KEYS))


def _loss_inputs(train_step, extra_windows=0, extra_matches=0):
  """The official step's loss inputs, optionally with NaN-filled pad slots."""
  def pad(x, extra, fill):
    filler = np.full((extra,) + x.shape[1:], fill, x.dtype)
    return np.concatenate([x, filler])

  num_windows, num_matches = len(train_step['conf_matrix_fine']), len(train_step['m_bids'])
  return {
      'conf_matrix_0_to_1': train_step['conf_matrix_0_to_1'],
      'conf_matrix_1_to_0': train_step['conf_matrix_1_to_0'],
      'conf_matrix_gt': train_step['conf_matrix_gt'].astype(bool),
      'mask0': train_step['mask0'], 'mask1': train_step['mask1'],
      'conf_matrix_fine': pad(train_step['conf_matrix_fine'], extra_windows, np.nan),
      'conf_matrix_f_gt': pad(train_step['conf_matrix_f_gt'], extra_windows, 1.0),
      'window_valid': np.arange(num_windows + extra_windows) < num_windows,
      'mkpts0_f_train': pad(train_step['mkpts0_f_train'], extra_matches, np.nan),
      'mkpts1_f_train': pad(train_step['mkpts1_f_train'], extra_matches, np.nan),
      'm_bids': pad(train_step['m_bids'], extra_matches, 7),
      'match_valid': np.arange(num_matches + extra_matches) < num_matches,
  }


@pytest.fixture(scope='module')
def loss_fn(small_config):
  return jax.jit(lambda data, warp: losses.xoftr_loss(data, warp, small_config))


@pytest.mark.parametrize('extra', [(0, 0), (9, 13)])
def test_training_losses_match_official(train_step, warp, loss_fn, extra):
  out = loss_fn(_loss_inputs(train_step, *extra), warp)
  for key in ('loss_c', 'loss_f', 'loss_sub', 'loss'):
    np.testing.assert_allclose(float(out[key]), float(train_step[key]), rtol=RTOL,
                               err_msg=key)
  assert int(out['num_sub_terms']) == train_step['n_sub_loss_terms']
  num = len(train_step['m_bids'])
  # Same op order as PyTorch (the residual p1^T E p0 cancels, so a different
  # order would show at ~1e-3 relative on the smallest distances).
  np.testing.assert_allclose(np.asarray(out['sub_distance'][:num]),
                             train_step['sym_epi_dist'], rtol=1e-5)
  assert np.all(np.asarray(out['sub_distance'][num:]) == np.inf)


def test_loss_terms_without_optional_inputs(train_step, warp, small_config):
  data = {k: v for k, v in _loss_inputs(train_step).items()
          if k not in ('window_valid', 'match_valid')}
  out = jax.jit(lambda d, w: losses.xoftr_loss(d, w, small_config))(data, warp)
  np.testing.assert_allclose(float(out['loss']), float(train_step['loss']), rtol=RTOL)
  # Without masks the zero-weight GT cells in the padding contribute.
  unmasked = jax.jit(lambda *c: losses.coarse_loss(*c, small_config))(
      data['conf_matrix_0_to_1'], data['conf_matrix_1_to_0'],
      data['conf_matrix_gt'])
  assert float(unmasked) > float(train_step['loss_c'])


def test_loss_gradients_are_finite_and_ignore_padding(train_step, warp, small_config):
  data = _loss_inputs(train_step, extra_windows=5, extra_matches=6)
  wrt = ('conf_matrix_0_to_1', 'conf_matrix_1_to_0', 'conf_matrix_fine',
         'mkpts0_f_train', 'mkpts1_f_train')

  def total(inputs):
    return losses.xoftr_loss({**data, **inputs}, warp, small_config)['loss']

  grads = jax.jit(jax.grad(total))({k: jnp.asarray(data[k]) for k in wrt})
  for key in wrt:
    grad = np.asarray(grads[key])
    assert np.isfinite(grad).all(), key
    assert np.abs(grad).max() > 0, key
  np.testing.assert_array_equal(np.asarray(grads['conf_matrix_fine'])[-5:], 0)
  np.testing.assert_array_equal(np.asarray(grads['mkpts0_f_train'])[-6:], 0)
  # Only matches below the 1e-4 filter move the keypoints.
  moved = np.abs(np.asarray(grads['mkpts0_f_train'])[:-6]).sum(-1) > 0
  assert moved.sum() <= train_step['n_sub_loss_terms']
  np.testing.assert_array_equal(moved[train_step['sym_epi_dist'] >= 1e-4], False)


def test_empty_selections_give_zero_losses(small_config):
  conf = jnp.full((1, 4, 4), 0.25)
  no_gt = jnp.zeros((1, 4, 4), bool)
  assert float(losses.coarse_loss(conf, conf, no_gt, small_config)) == 0.0
  window = jnp.full((2, 9, 9), 0.5)
  assert float(losses.fine_loss(window, jnp.zeros((2, 9, 9)), small_config,
                                jnp.zeros(2, bool))) == 0.0
  dist = jnp.array([1e-5, 1.0])
  only_far = jnp.array([False, True])
  assert float(losses.subpixel_loss(dist, small_config, only_far)) == 0.0
  np.testing.assert_allclose(float(losses.subpixel_loss(dist, small_config)),
                             small_config.loss.sub_weight * 1e-5, rtol=1e-6)


def test_homography_subpixel_loss_is_finite_and_selects_close_matches(small_config):
  h = jnp.asarray(np.array([[[1.05, 0.01, 4.0], [0.0, 0.97, -2.0],
                             [1e-4, 0.0, 1.0]]]), jnp.float32)
  extent = jnp.array([[640.0, 480.0]])
  warp = supervision.HomographyWarp(h, jnp.linalg.inv(h), extent, extent)
  pts0 = jnp.array([[100.0, 50.0], [300.0, 200.0], [0.0, 0.0]])
  mapped, _ = warp.warp(pts0[None])
  pts1 = mapped[0] + jnp.array([[0.5, 0.0], [30.0, 0.0], [0.0, 0.0]])
  valid = jnp.array([True, True, False])

  def loss(pts1):
    dist = losses.subpixel_distance(warp, pts0, pts1, jnp.zeros(3, int), valid)
    return losses.subpixel_loss(dist, small_config, valid), dist

  (value, dist), grad = jax.jit(jax.value_and_grad(loss, has_aux=True))(pts1)
  dist = np.asarray(dist)
  assert dist[0] < losses.SUBPIXEL_DISTANCE_THR < dist[1]
  np.testing.assert_allclose(float(value), small_config.loss.sub_weight * dist[0],
                             rtol=1e-6)
  grad = np.asarray(grad)
  assert np.isfinite(grad).all() and np.abs(grad[0]).max() > 0
  np.testing.assert_array_equal(grad[1:], 0)


# --------------------------------------------------------------- pretraining


@pytest.fixture(scope='module')
def pretrain(fixtures_dir):
  return dict(np.load(fixtures_dir / 'pretrain_step.npz'))


def test_patchify_is_identical_to_official_target(pretrain, small_config):
  fn = jax.jit(lambda image: losses.patchify(image, small_config))
  for i in '01':
    np.testing.assert_array_equal(
        np.asarray(fn(pretrain[f'image{i}_norm'][:, 0])),
        pretrain[f'target{i}'])
  with pytest.raises(ValueError, match='B, H, W'):
    losses.patchify(jnp.zeros((1, 1, 16, 16)), small_config)


@pytest.mark.parametrize('extra', [0, 11])
def test_pretrain_loss_matches_official(pretrain, extra):
  num = len(pretrain['b_ids'])

  def pad(x, fill):
    return np.concatenate([x, np.full((extra,) + x.shape[1:], fill, x.dtype)])

  args = [pad(pretrain['pred0'], np.nan), pad(pretrain['pred1'], np.nan),
          pretrain['target0'], pretrain['target1']]
  args += [pad(pretrain[k], 3) for k in ('b_ids', 'i_ids', 'j_ids')]
  args += [pad(pretrain[k], True) for k in ('ids_image0', 'ids_image1')]
  valid = np.arange(num + extra) < num
  out = jax.jit(losses.pretrain_loss)(*args, valid)
  for key in ('loss', 'loss0', 'loss1'):
    np.testing.assert_allclose(float(out[key]), float(pretrain[key]),
                               rtol=RTOL, err_msg=key)
  grads = jax.jit(jax.grad(lambda p0, p1: losses.pretrain_loss(
      p0, p1, *args[2:], valid)['loss'], argnums=(0, 1)))(*args[:2])
  for grad, ids in zip(grads, ('ids_image0', 'ids_image1')):
    grad = np.asarray(grad)
    assert np.isfinite(grad).all()
    np.testing.assert_array_equal(grad[num:], 0)
    # Windows not masked in this image do not enter its term.
    np.testing.assert_array_equal(grad[:num][~pretrain[ids]], 0)
    assert np.abs(grad[:num][pretrain[ids]]).max() > 0
