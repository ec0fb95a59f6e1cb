"""Supervision parity with the official training step (train_step.npz) and the
homography supervision against a direct numpy computation."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xoftr_jax import homography
from xoftr_jax import supervision
from xoftr_testing.reference import WARP_TOL

GEOMETRY_KEYS = ('mask0', 'mask1', 'scale0', 'scale1', 'depth0', 'depth1',
                 'K0', 'K1', 'T_0to1', 'T_1to0')


@pytest.fixture(scope='module')
def batch(train_step):
  """The data-pipeline batch format: images `[B, H, W]`."""
  out = {k: jnp.asarray(train_step[k]) for k in GEOMETRY_KEYS}
  out['image0'] = jnp.asarray(train_step['image0'][:, 0])
  out['image1'] = jnp.asarray(train_step['image1'][:, 0])
  return out


@pytest.fixture(scope='module')
def coarse(batch, small_config):
  return jax.jit(lambda b: supervision.compute_supervision_coarse(b, small_config))(
      batch)


def test_coarse_supervision_is_identical_to_official(coarse, train_step):
  """The discrete ground truth exactly; the warped grids within WARP_TOL px (their last
  bits depend on the codegen: unoptimised LLVM moves 20% of them by up to 3e-5 px)."""
  np.testing.assert_array_equal(np.asarray(coarse['conf_matrix_gt']),
                                train_step['conf_matrix_gt'].astype(bool))
  for key in ('spv_w_pt0_i', 'spv_pt1_i'):
    np.testing.assert_allclose(np.asarray(coarse[key]), train_step[key], rtol=0, atol=WARP_TOL,
                               err_msg=key)
  assert int(coarse['spv_num_gt']) == len(train_step['spv_b_ids'])
  assert int(coarse['spv_num_ids']) == train_step['randint_calls_high'][1]


def test_gt_match_ids_reproduce_nonzero_and_gt_pads(coarse, train_step):
  ids_fn = jax.jit(supervision.gt_match_ids)
  b, i, j = ids_fn(coarse['conf_matrix_gt'],
                   jnp.arange(len(train_step['spv_b_ids'])))
  np.testing.assert_array_equal(b, train_step['spv_b_ids'])
  np.testing.assert_array_equal(i, train_step['spv_i_ids'])
  np.testing.assert_array_equal(j, train_step['spv_j_ids'])
  # The recorded GT-pad draw (with repeats) gives the fine-stage GT entries.
  b, i, j = ids_fn(coarse['conf_matrix_gt'],
                   jnp.asarray(train_step['gt_pad_indices']))
  pad = train_step['is_gt_pad']
  np.testing.assert_array_equal(b, train_step['b_ids'][pad])
  np.testing.assert_array_equal(i, train_step['i_ids'][pad])
  np.testing.assert_array_equal(j, train_step['j_ids'][pad])


def test_gt_match_ids_random_and_empty():
  rng = np.random.default_rng(3)
  conf = rng.random((3, 20, 30)) < 0.05
  expected = np.stack(np.nonzero(conf))
  ids_fn = jax.jit(supervision.gt_match_ids)
  got = np.stack(ids_fn(jnp.asarray(conf), jnp.arange(expected.shape[1])))
  np.testing.assert_array_equal(got, expected)
  # No positive: the official single fallback entry (0, 0, 0) for every k.
  got = np.stack(ids_fn(jnp.zeros((2, 4, 5), bool), jnp.arange(3)))
  np.testing.assert_array_equal(got, np.zeros((3, 3), int))


def test_fine_supervision_is_identical_to_official(batch, small_config, train_step):
  num = len(train_step['b_ids'])
  extra = 7   # padded slots with arbitrary ids must give all-zero windows
  b_ids = np.concatenate([train_step['b_ids'], np.ones(extra, int)])
  i_ids = np.concatenate([train_step['i_ids'], np.arange(extra) + 100])
  j_ids = np.concatenate([train_step['j_ids'], np.arange(extra) + 100])
  valid = np.arange(num + extra) < num
  fine = jax.jit(lambda b, *ids: supervision.compute_supervision_fine(
      b, small_config, *ids))(batch, b_ids, i_ids, j_ids, valid)
  fine = np.asarray(fine)
  np.testing.assert_array_equal(fine[:num], train_step['conf_matrix_f_gt'])
  assert not fine[num:].any()


def test_depth_and_homography_warps_agree_on_plane_scene(train_step):
  """The fixture scene is a plane: the plane homography must warp like depth."""
  depth_warp = supervision.DepthPoseWarp(
      *(jnp.asarray(train_step[k]) for k in GEOMETRY_KEYS[4:]))
  h = train_step['homography_orig_1from0']
  plane_warp = supervision.HomographyWarp(
      jnp.asarray(h, jnp.float32), jnp.asarray(np.linalg.inv(h), jnp.float32),
      jnp.asarray(train_step['orig_size0_wh'], jnp.float32),
      jnp.asarray(train_step['orig_size1_wh'], jnp.float32))
  rng = np.random.default_rng(0)
  pts = jnp.asarray(rng.integers(2, 180, (2, 400, 2)), jnp.float32)
  w_depth, valid_depth = jax.jit(lambda w, p: w.warp(p))(depth_warp, pts)
  w_plane, valid_plane = jax.jit(lambda w, p: w.warp(p))(plane_warp, pts)
  valid_depth = np.asarray(valid_depth)
  assert valid_depth.mean() > 0.5
  np.testing.assert_allclose(np.asarray(w_depth)[valid_depth],
                             np.asarray(w_plane)[valid_depth], atol=1e-2)
  assert np.asarray(valid_plane)[valid_depth].all()


# ---------------------------------------------------------------- homography


def _synthetic_homography_batch():
  """Pair 0: random homography, scale != 1. Pair 1: a translation that maps the
  corner (0, 0) inside image1, image0 bottom-padded, image1 right-padded."""
  rng = np.random.default_rng(11)
  h_img, w_img, stride = 96, 128, 8
  scale = np.array([[1.25, 1.5], [1.0, 1.0]], np.float32)
  hs = np.stack([
      homography.sample_homography(rng, w_img * 1.25, h_img * 1.5),
      np.array([[1, 0, 10.3], [0, 1, 7.6], [0, 0, 1]])])
  mask0 = np.ones((2, h_img // stride, w_img // stride), bool)
  mask1 = mask0.copy()
  mask0[1, -3:] = False
  mask1[1, :, -4:] = False
  batch = {
      'image0': jnp.zeros((2, h_img, w_img)),
      'image1': jnp.zeros((2, h_img, w_img)),
      'scale0': jnp.asarray(scale), 'scale1': jnp.asarray(scale),
      'mask0': jnp.asarray(mask0), 'mask1': jnp.asarray(mask1),
      'H_0to1': jnp.asarray(hs, jnp.float32),
  }
  return batch, hs, scale, mask0, mask1


def _numpy_homography_gt(hs, scale, mask0, mask1, h_img, w_img, stride):
  """Direct float64 computation; also the distance of any rounding to a tie."""
  n, hc, wc = mask0.shape
  ys, xs = np.meshgrid(np.arange(hc), np.arange(wc), indexing='ij')
  cells = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
  extent = np.array([w_img, h_img]) * scale                       # [B, 2]
  masks = mask0.reshape(n, -1), mask1.reshape(n, -1)   # source validity
  conf = np.zeros((n, hc * wc, hc * wc), bool)
  margin = np.inf
  for b in range(n):
    for direction, h in enumerate((hs[b], np.linalg.inv(hs[b]))):
      pts = cells * stride * scale[b]
      homog = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ h.T
      warped = homog[:, :2] / homog[:, 2:]
      valid = ((homog[:, 2] > 0) & masks[direction][b] &
               (warped > 0).all(1) & (warped < extent[b] - 1).all(1))
      in_cells = warped[valid] / (stride * scale[b])
      margin = min(margin, np.min(np.abs(in_cells - np.floor(in_cells) - 0.5)))
      target = np.round(warped / (stride * scale[b])).astype(int)
      inside = ((target >= 0) & (target < [wc, hc])).all(1)
      index = np.where(valid & inside, target[:, 0] + target[:, 1] * wc, 0)
      index = np.where(masks[1 - direction][b][index], index, 0)   # no target in the padding
      for src in np.nonzero(index)[0]:
        if direction == 0:
          conf[b, src, index[src]] = True
        else:
          conf[b, index[src], src] = True
  return conf, margin


def test_homography_coarse_gt_matches_numpy(small_config):
  batch, hs, scale, mask0, mask1 = _synthetic_homography_batch()
  out = jax.jit(lambda b: supervision.compute_supervision_coarse(b, small_config))(
      batch)
  expected, margin = _numpy_homography_gt(hs, scale, mask0, mask1, 96, 128,
                                          8)
  assert margin > 1e-4   # no float32/float64 rounding tie in this draw
  conf = np.asarray(out['conf_matrix_gt'])
  np.testing.assert_array_equal(conf, expected)
  assert conf[0].sum() > 50 and conf[1].sum() > 50
  assert int(out['spv_num_gt']) == expected.sum()
  for b in range(2):
    assert not conf[b][~mask0[b].ravel()].any() and not conf[b][:, ~mask1[b].ravel()].any()
  # The official trick (padded cells placed at (0, 0)) would give every padded
  # cell of image0 the match of the corner (0, 0); the homography warp drops
  # them, as sources and as targets.
  corner = np.round(homography.apply(hs[1], np.zeros((1, 2)))[0] / 8)
  corner_cell = int(corner[0] + corner[1] * mask1.shape[2])
  padded_rows = ~mask0[1].ravel()
  assert not conf[1][padded_rows, corner_cell].any()
  official = jax.jit(lambda b: supervision.compute_supervision_coarse(
      b, small_config, supervision.warp_from_batch(b, padded_cells_invalid=False)))(
          batch)
  official = np.asarray(official['conf_matrix_gt'])
  assert official[1][padded_rows, corner_cell].all()


def test_homography_fine_gt_of_a_translation(small_config):
  """Translation by one coarse cell: each token matches itself (mutual)."""
  h_img, w_img, stride, win = 64, 64, 8, small_config.model.fine_window_size
  s = np.array([1.5, 1.25], np.float32)
  h = np.array([[1, 0, stride * s[0]], [0, 1, 0], [0, 0, 1]], np.float32)
  batch = {
      'image0': jnp.zeros((1, h_img, w_img)),
      'image1': jnp.zeros((1, h_img, w_img)),
      'scale0': jnp.asarray(s[None]), 'scale1': jnp.asarray(s[None]),
      'H_0to1': jnp.asarray(h[None]),
  }
  wc = w_img // stride
  i_ids = np.array([0, 1 * wc + 2, 3 * wc + 4, 5 * wc + 3])
  j_ids = i_ids + 1
  b_ids = np.zeros_like(i_ids)
  fine_fn = jax.jit(lambda b, *ids: supervision.compute_supervision_fine(
      b, small_config, *ids))
  fine = np.asarray(fine_fn(batch, b_ids, i_ids, j_ids))
  tokens = np.arange(win * win)
  for m, i in enumerate(i_ids):
    # Token k lies inside image0 (not in the zero padding of the unfold).
    fx = 4 * (i % wc) - win // 2 + tokens % win
    fy = 4 * (i // wc) - win // 2 + tokens // win
    real = (fx >= 0) & (fy >= 0) & (tokens != 0)
    assert real.sum() >= 9
    np.testing.assert_array_equal(fine[m], np.diag(real).astype(np.float32))


def test_homography_subpixel_distance():
  h = np.array([[1.1, 0.02, 5.0], [-0.03, 0.95, -3.0], [1e-4, 2e-4, 1.0]])
  extent0, extent1 = np.array([[320.0, 240.0]]), np.array([[200.0, 400.0]])
  warp = supervision.HomographyWarp(
      jnp.asarray(h[None], jnp.float32),
      jnp.asarray(np.linalg.inv(h)[None], jnp.float32),
      jnp.asarray(extent0, jnp.float32), jnp.asarray(extent1, jnp.float32))
  pts0 = np.array([[10.0, 20.0], [150.0, 100.0]])
  pts1 = homography.apply(h, pts0) + np.array([[0.0, 0.0], [3.0, -4.0]])
  dist = np.asarray(jax.jit(lambda w, *a: w.subpixel_distance(*a))(
      warp, jnp.asarray(pts0, jnp.float32), jnp.asarray(pts1, jnp.float32),
      jnp.zeros(2, jnp.int32)))
  back = homography.apply(np.linalg.inv(h), pts1)
  expected = (np.sum((homography.apply(h, pts0) - pts1)**2, 1) / 400.0**2 +
              np.sum((back - pts0)**2, 1) / 320.0**2)
  assert dist[0] < 1e-10
  np.testing.assert_allclose(dist[1], expected[1], rtol=1e-3)


def test_warp_from_batch_names_missing_keys():
  with pytest.raises(KeyError, match='depth1'):
    supervision.warp_from_batch({'depth0': np.zeros((1, 4, 4))})
