"""Training-mode coarse sampling, training-mode fine matching and the jitted steps.

The parity with the official step is in test_parity_training.py; here: the
sampling rules on synthetic selections (keep-all / draw branches, injected
draws, validity), the dense tie-keeping selection, the per-row fine matches,
and a homography-supervised pair on which a few adam steps of the small model
clearly lower the loss.
"""
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from xoftr_jax import coarse_matching as cm
from xoftr_jax import checkpoint, fine_matching, homography, objectives
from xoftr_jax import model as model_lib
from xoftr_jax.configs import xoftr_small


def _nonzero(mask):
  return np.stack(np.nonzero(np.asarray(mask)), -1)


def _case(seed, n_pred, b=2, l=30, s=20, n_gt=25):
  rng = np.random.default_rng(seed)
  sel = np.zeros(b * l * s, bool)
  sel[rng.choice(sel.size, n_pred, replace=False)] = True
  gt = np.zeros(b * l * s, bool)
  gt[rng.choice(gt.size, n_gt, replace=False)] = True
  conf = rng.random((b, l, s)).astype(np.float32)
  return sel.reshape(b, l, s), gt.reshape(b, l, s), conf


def _sample(sel, gt, conf, num_train, num_slots, pad_min, **kwargs):
  fn = jax.jit(lambda *a, **k: cm.sample_training_matches(
      *a, num_train=num_train, num_slots=num_slots, pad_min=pad_min, **k))
  out = fn(jnp.asarray(sel), jnp.asarray(conf), jnp.asarray(1 - conf), jnp.asarray(gt),
           jnp.int32(max(gt.sum(), 1)), **kwargs)
  return jax.tree.map(np.asarray, out)


def test_slot_counts_are_static_bounds_of_the_official_count():
  assert cm.num_train_slots(2, 576, 400, 0.3, has_mask=False) == int(2 * 576 * 0.3)
  assert cm.num_train_slots(2, 576, 400, 0.3, has_mask=True) == 240
  mask0 = np.ones((2, 24, 24), bool)
  mask1 = mask0.copy()
  mask0[1, 18:] = False          # valid extent 18 x 24
  mask1[1, :, 20:] = False       # valid extent 24 x 20
  expected = int(np.floor(np.float32(24 * 24 + 18 * 24) * np.float32(0.3)))
  got = int(jax.jit(cm.num_train_matches, static_argnums=2)(mask0, mask1, 0.3))
  assert got == expected <= cm.num_train_slots(2, 576, 576, 0.3, has_mask=True)


def test_few_predictions_are_all_kept_then_padded_with_ground_truth():
  sel, gt, conf = _case(0, n_pred=7)
  num_train, num_slots, pad_min = 40, 50, 10
  gt_draw = np.arange(33) % gt.sum()
  out = _sample(sel, gt, conf, num_train, num_slots, pad_min,
                pred_indices=np.zeros(1, np.int32), gt_pad_indices=gt_draw)
  ids = np.stack([out.b_ids, out.i_ids, out.j_ids], -1)
  np.testing.assert_array_equal(ids[:7], _nonzero(sel))            # official nonzero order
  np.testing.assert_array_equal(ids[7:40], _nonzero(gt)[gt_draw])
  np.testing.assert_array_equal(out.valid, np.arange(50) < 40)
  np.testing.assert_array_equal(out.is_gt_pad, (np.arange(50) >= 7) & (np.arange(50) < 40))
  assert (ids[40:] == 0).all() and int(out.num_pred) == 7
  b, i, j = ids[:7].T
  np.testing.assert_allclose(out.confidence[:7], np.maximum(conf, 1 - conf)[b, i, j])
  assert not out.confidence[7:].any()


def test_many_predictions_are_drawn_with_replacement():
  sel, gt, conf = _case(1, n_pred=100)
  num_train, num_slots, pad_min = 40, 48, 10      # 30 predictions + 10 pads
  pred_draw = np.random.default_rng(5).integers(0, 100, 30)
  gt_draw = np.random.default_rng(6).integers(0, gt.sum(), 10)
  out = _sample(sel, gt, conf, num_train, num_slots, pad_min,
                pred_indices=pred_draw, gt_pad_indices=gt_draw)
  ids = np.stack([out.b_ids, out.i_ids, out.j_ids], -1)
  np.testing.assert_array_equal(ids[:30], _nonzero(sel)[pred_draw])
  np.testing.assert_array_equal(ids[30:40], _nonzero(gt)[gt_draw])
  assert out.valid.sum() == 40 and out.is_gt_pad.sum() == 10
  # Random draws: predictions come from the selection, pads from the GT.
  a = _sample(sel, gt, conf, num_train, num_slots, pad_min, rng=jax.random.PRNGKey(0))
  b = _sample(sel, gt, conf, num_train, num_slots, pad_min, rng=jax.random.PRNGKey(1))
  for out in (a, b):
    pred, pad = out.valid & ~out.is_gt_pad, out.is_gt_pad
    assert pred.sum() == 30 and pad.sum() == 10
    assert sel[out.b_ids[pred], out.i_ids[pred], out.j_ids[pred]].all()
    assert gt[out.b_ids[pad], out.i_ids[pad], out.j_ids[pad]].all()
  assert not np.array_equal(a.i_ids, b.i_ids)
  with pytest.raises(ValueError, match='train_pad_num_gt_min'):
    _sample(sel, gt, conf, 10, 10, pad_min, rng=jax.random.PRNGKey(0))
  with pytest.raises(ValueError, match='more than the 48 fine slots'):
    _sample(sel, gt, conf, num_train, num_slots, pad_min, pred_indices=np.zeros(49, int),
            gt_pad_indices=gt_draw)


def test_training_selection_keeps_ties_and_removes_borders():
  conf01 = np.full((1, 16, 16), 0.01, np.float32)
  conf10 = np.full((1, 16, 16), 0.01, np.float32)
  conf01[0, 5, [6, 9]] = 0.45          # a tied row maximum: both kept
  conf10[0, 10, 3] = 0.9               # a column maximum
  conf01[0, 0, 5] = 0.9                # cell 0 of image0 is in the border
  ext = (jnp.array([4]), jnp.array([4]))
  sel = np.asarray(cm.training_selection(conf01, conf10, 0.3, 1, 4, 4, ext, ext))
  np.testing.assert_array_equal(_nonzero(sel), [[0, 5, 6], [0, 5, 9]])
  # With border 0 the column maximum (10, 3) and the corner row are kept too.
  sel = np.asarray(cm.training_selection(conf01, conf10, 0.3, 0, 4, 4, ext, ext))
  assert {tuple(p) for p in _nonzero(sel)} == {(0, 5, 6), (0, 5, 9), (0, 10, 3), (0, 0, 5)}


def test_fine_training_matches_one_per_tied_row_and_fallback():
  ww = 4
  conf = np.full((3, ww, ww), 0.01, np.float32)
  conf[0, 1, 2] = conf[0, 3, 0] = 0.6    # two rows at the window maximum
  conf[1, 2, 2] = 0.05                   # below thr: no match
  conf[2, 0, 1] = 0.9                    # an invalid (padding) window
  feat = jnp.asarray(np.random.default_rng(0).standard_normal((3, ww, 8)), jnp.float32)
  mlp = lambda pair: pair[..., jnp.array([0, 1, 8, 9])]   # sub0 <- feat0[i], sub1 <- feat1[j]
  valid = jnp.array([True, True, False])
  matches = jax.jit(lambda c, f, v: fine_matching.train_matches(c, f, f, v, 0.1, mlp))
  out = matches(jnp.asarray(conf), feat, valid)
  np.testing.assert_array_equal(np.asarray(out.valid), [[0, 1, 0, 1], [0] * 4, [0] * 4])
  np.testing.assert_array_equal(np.asarray(out.token1)[0, [1, 3]], [2, 0])
  np.testing.assert_allclose(np.asarray(out.confidence)[0, [1, 3]], 0.6)
  np.testing.assert_allclose(np.asarray(out.subpixel1)[0, 1], np.tanh(feat[0, 2, :2]) * 0.5,
                             rtol=1e-6)
  np.testing.assert_allclose(np.asarray(out.subpixel0)[0, 3], np.tanh(feat[0, 3, :2]) * 0.5,
                             rtol=1e-6)
  # Nothing above thr anywhere: entry (0, 0, 0) of the first valid window is
  # forced to 1 (value only; the gradient passes as if unchanged).
  low = jnp.asarray(np.full((2, ww, ww), 0.01, np.float32))
  second = jnp.array([False, True])
  grad = jax.jit(jax.grad(lambda c: jnp.sum(matches(c, feat[:2], second).conf_matrix * 2.0)))(low)
  out = matches(low, feat[:2], second)
  assert np.asarray(out.valid).sum() == 1 and bool(out.valid[1, 0])
  assert float(out.conf_matrix[1, 0, 0]) == 1.0 and float(out.confidence[1, 0]) == 1.0
  np.testing.assert_array_equal(np.asarray(grad), 2.0)


# ------------------------------------------------------- homography supervision


def _homography_pair(size=64, seed=3):
  rng = np.random.default_rng(seed)
  tex = cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), 1.5)
  tex = (tex - tex.min()) / (tex.max() - tex.min())
  c, s = np.cos(0.08), np.sin(0.08)
  h = np.array([[1.05 * c, -s, 4.0], [s, 1.05 * c, -3.0], [2e-4, -1e-4, 1.0]])
  warped, _ = homography.warp_image(tex, h, size, size)
  batch = {'image0': tex[None], 'image1': warped[None].astype(np.float32),
           'scale0': np.ones((1, 2), np.float32), 'scale1': np.ones((1, 2), np.float32),
           'H_0to1': h[None].astype(np.float32), 'pair_id': np.array(['synthetic'])}
  return objectives.select_arrays(batch, objectives.MATCHING_KEYS), h


@pytest.fixture(scope='module')
def fit(fixtures_dir):
  """25 adam steps of the small model (official random weights) on one pair."""
  config = xoftr_small.get_config()
  config.model.match_coarse.train_pad_num_gt_min = 8   # 64 x 64: 19 fine slots
  batch, h = _homography_pair()
  net = model_lib.build(config)
  variables = checkpoint.read_weights(fixtures_dir / 'xoftr_small_random.ckpt',
                                      model_lib.variable_shapes(net))
  step = objectives.make_matching_step(config)
  tx = optax.adam(1e-3)
  opt_state = tx.init(variables['params'])

  @jax.jit
  def update(params, grads, opt_state):
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state

  history, first = [], None
  for k in range(25):
    terms, grads, batch_stats, aux = step(variables, batch, jax.random.PRNGKey(k))
    first = first or (terms, grads, aux)
    history.append({key: float(terms[key]) for key in ('loss', 'loss_c', 'loss_f', 'loss_sub')})
    params, opt_state = update(variables['params'], grads, opt_state)
    variables = {'params': params, 'batch_stats': batch_stats}
  return history, first, batch, h, config


def test_homography_step_is_finite_with_ground_truth(fit):
  history, (terms, grads, aux), batch, h, config = fit
  spv, out = aux['supervision'], aux['output']
  assert int(spv['spv_num_gt']) > 30
  assert all(np.isfinite(v) for v in history[0].values())
  assert np.isfinite(float(terms['grad_norm'])) and float(terms['grad_norm']) > 0
  assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))
  # The sampled windows: predictions first, then GT pads, all official slots used.
  co = jax.tree.map(np.asarray, out.coarse)
  assert co.valid.sum() == co.num_train == cm.num_train_slots(1, 64, 64, 0.3, False) == 19
  pad = co.is_gt_pad
  assert np.asarray(spv['conf_matrix_gt'])[co.b_ids[pad], co.i_ids[pad], co.j_ids[pad]].all()
  # GT-pad windows get fine ground truth from the homography.
  assert float(np.asarray(aux['conf_matrix_f_gt'])[pad].sum()) > 0


def test_a_few_adam_steps_fit_the_pair(fit):
  history = fit[0]
  start = np.mean([h['loss'] for h in history[:3]])
  end = np.mean([h['loss'] for h in history[-3:]])
  assert end < 0.7 * start, [round(h['loss'], 3) for h in history]
  assert np.mean([h['loss_c'] for h in history[-3:]]) < np.mean(
      [h['loss_c'] for h in history[:3]])


def test_step_input_errors():
  config = xoftr_small.get_config()
  net = model_lib.build(config)
  batch, _ = _homography_pair()
  with pytest.raises(ValueError, match='unknown injected draws'):
    objectives.matching_loss(None, None, batch, None, net, config, {'pred_idx': 0})
  bad = dict(batch, image0=batch['image0'][:, None])
  with pytest.raises(ValueError, match=r'\[B, H, W\]'):
    objectives.matching_loss(None, None, bad, None, net, config)
