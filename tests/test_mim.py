"""XoFTR_Pretrain: mask upsampling, masking semantics, windows, BatchNorm, weights."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from xoftr_jax import checkpoint, mim, objectives
from xoftr_jax import model as model_lib
from xoftr_jax.configs import xoftr_small

SIZE, PATCH = 64, 32     # 2 x 2 MAE patches, 8 x 8 coarse cells


def test_upsample_patch_mask_repeats_row_major_patches():
  mask = jnp.array([[1.0, 0.0, 0.0, 1.0]])
  up = np.asarray(mim.upsample_patch_mask(mask, 3))
  np.testing.assert_array_equal(up[0], np.kron([[1, 0], [0, 1]], np.ones((3, 3))))
  with pytest.raises(ValueError, match='square grid'):
    mim.upsample_patch_mask(jnp.ones((1, 3)), 2)


@pytest.fixture(scope='module')
def setup(fixtures_dir):
  """A batch of 2 pairs (arrays indexed [image n][pair b]) and the jitted MIM step."""
  config = xoftr_small.get_config()
  config.model.pretrain_patch_size = PATCH     # the weights do not depend on it
  variables = mim.read_weights(fixtures_dir / 'xoftr_small_pretrain_random.ckpt',
                               mim.build(config))
  images = np.random.default_rng(0).standard_normal((2, 2, SIZE, SIZE)).astype(np.float32)
  mae = np.array([[[1, 0, 0, 0], [0, 1, 0, 0]],          # image0 of pair 0, pair 1
                  [[0, 0, 1, 1], [0, 0, 0, 1]]], np.float32)
  pad = np.ones((2, 2, SIZE // 8, SIZE // 8), bool)
  pad[0, 1, :, 6:] = False          # image0 of pair 1: two padded cell columns
  step = objectives.make_pretrain_step(config)

  def run(imgs):
    batch = {'image0_norm': imgs[0], 'image1_norm': imgs[1], 'mae_mask0': mae[0],
             'mae_mask1': mae[1], 'mask0': pad[0], 'mask1': pad[1], 'pair_id': ['a', 'b']}
    return jax.tree.map(np.asarray, step(variables, objectives.select_arrays(
        batch, objectives.PRETRAIN_KEYS)))

  return variables, images, mae, pad, run, run(images)


def test_masked_input_and_reconstruction_windows(setup):
  _, images, mae, pad, _, (_, _, _, aux) = setup
  out = aux['output']
  for n in (0, 1):
    region = np.kron(mae[n].reshape(2, 2, 2), np.ones((PATCH, PATCH)))      # [B, H, W]
    region = region * np.kron(pad[n], np.ones((8, 8)))
    np.testing.assert_array_equal(getattr(out, f'masked_image{n}'), images[n] * (1 - region))
  cells = [np.kron(mae[n].reshape(2, 2, 2), np.ones((4, 4))) * pad[n] for n in (0, 1)]
  in0, in1 = (c.reshape(-1) == 1 for c in cells)
  np.testing.assert_array_equal(out.ids_image0, in0)
  np.testing.assert_array_equal(out.ids_image1, in1)
  np.testing.assert_array_equal(out.valid, in0 | in1)
  np.testing.assert_array_equal(out.b_ids, np.repeat([0, 1], 64))
  np.testing.assert_array_equal(out.i_ids, np.tile(np.arange(64), 2))
  np.testing.assert_array_equal(out.j_ids, out.i_ids)
  assert out.pred0.shape == (128, 25, 4) and np.isfinite(out.pred0).all()
  # The padded masked cells of pair 1 / image0 are no reconstruction target.
  assert not in0[64:].reshape(8, 8)[:, 6:].any()


def test_masked_pixels_do_not_reach_the_model(setup):
  _, images, _, _, run, (terms, _, _, aux) = setup
  out = aux['output']
  changed = images.copy()
  changed[0][0, :PATCH, :PATCH] += 5.0          # the masked patch 0 of pair 0, image0
  terms2, _, _, aux2 = run(changed)
  np.testing.assert_array_equal(out.pred0, aux2['output'].pred0)
  np.testing.assert_array_equal(out.pred1, aux2['output'].pred1)
  # ... but they are reconstruction targets.
  assert float(terms2['loss0']) > float(terms['loss0'])
  changed[0][0, :PATCH, PATCH:] += 5.0          # a visible patch
  _, _, _, aux3 = run(changed)
  assert np.abs(aux3['output'].pred0 - out.pred0).max() > 1e-3


def test_batchnorm_running_statistics_update_pattern(setup):
  variables, _, _, _, _, (_, _, batch_stats, _) = setup
  counts = {'/'.join(k[:-1]): int(v) for k, v in
            traverse_util.flatten_dict(batch_stats).items() if k[-1] == 'num_batches_tracked'}
  assert counts.pop('fine_process/conv_merge_2') == 2      # once per image
  assert set(counts.values()) == {1} and len(counts) == 15   # one backbone batch of 2B
  old = traverse_util.flatten_dict(variables['batch_stats'])
  new = traverse_util.flatten_dict(batch_stats)
  assert all(int(old[k]) == 0 for k in old if k[-1] == 'num_batches_tracked')
  assert all(not np.allclose(new[k], old[k]) for k in new if k[-1] == 'mean')


def test_pretrain_step_gradients_reach_mask_tokens(setup):
  terms, grads = setup[-1][:2]
  assert np.isfinite(float(terms['loss'])) and float(terms['loss']) > 0
  np.testing.assert_allclose(float(terms['loss']), float(terms['loss0'] + terms['loss1']),
                             rtol=1e-6)
  for name in ('mask_token_c', 'mask_token_m', 'mask_token_f'):
    assert np.abs(grads[name]).max() > 0, name
  assert np.abs(grads['out_proj']['bias']).max() > 0
  assert np.isfinite(float(terms['grad_norm'])) and float(terms['grad_norm']) > 0


def test_window_slots_sized_by_the_masks_change_nothing_but_their_number(setup):
  """`masked_patches` (the data's bound) gives each pair 2 x masked_patches patches' slots
  instead of one per cell: the same union windows in the same order, loss and gradients;
  a mask with more masked patches than declared is counted in `windows_dropped`."""
  variables, images, _, pad, _, _ = setup
  config = xoftr_small.get_config()
  config.model.pretrain_patch_size = PATCH
  net = mim.build(config)
  one_each = np.array([[[1, 0, 0, 0], [0, 1, 0, 0]],      # one masked patch per image
                       [[0, 0, 1, 0], [0, 0, 0, 1]]], np.float32)

  def loss_and_grads(masked_patches, mae):
    batch = {'image0_norm': images[0], 'image1_norm': images[1], 'mae_mask0': mae[0],
             'mae_mask1': mae[1], 'mask0': pad[0], 'mask1': pad[1]}
    fn = jax.jit(jax.value_and_grad(lambda p, b: objectives.pretrain_loss(
        p, variables['batch_stats'], b, net, config, masked_patches), has_aux=True))
    (_, (terms, _, aux)), grads = fn(variables['params'], batch)
    return jax.tree.map(np.asarray, (terms, aux['output'], grads)), fn

  (t_all, out_all, g_all), _ = loss_and_grads(None, one_each)
  (t_cut, out_cut, g_cut), fn = loss_and_grads(1, one_each)
  assert out_all.pred0.shape[0] == 128 and out_cut.pred0.shape[0] == 64   # 2 x 2 of 4 patches
  for field in ('b_ids', 'i_ids', 'ids_image0', 'ids_image1'):
    np.testing.assert_array_equal(getattr(out_cut, field)[out_cut.valid],
                                  getattr(out_all, field)[out_all.valid], err_msg=field)
  np.testing.assert_allclose(out_cut.pred0[out_cut.valid], out_all.pred0[out_all.valid],
                             rtol=1e-5, atol=1e-6)
  assert int(t_cut['windows_dropped']) == int(t_all['windows_dropped']) == 0
  for key in ('loss', 'loss0', 'loss1'):
    np.testing.assert_allclose(t_cut[key], t_all[key], rtol=1e-5)
  for a, b in zip(jax.tree.leaves(g_cut), jax.tree.leaves(g_all)):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7)
  # Pair 0 with 3 masked patches in its union (48 cells) against 32 slots: 16 dropped.
  over = one_each.copy()
  over[1, 0, 3] = 1
  batch = {'image0_norm': images[0], 'image1_norm': images[1], 'mae_mask0': over[0],
           'mae_mask1': over[1], 'mask0': pad[0], 'mask1': pad[1]}
  (_, (terms, _, _)), _ = fn(variables['params'], batch)
  assert int(terms['windows_dropped']) == 16


def test_masked_patch_bound_of_the_data_config_is_what_the_masks_mask():
  from xoftr_jax.configs import xoftr_tiny_mim
  from xoftr_jax.data import kaist, pipeline
  train = xoftr_tiny_mim.get_config().data.train
  source = train.sources.roadscene
  rng = np.random.default_rng(0)
  for size in (320, 256, 64):
    num = (size // source.mim_patch_size) ** 2
    counts = {int(kaist.mim_mask(size, source.mim_patch_size, source.mim_mask_ratio,
                                 (0.0, 0.4, 0.0, 0.0), rng).sum()) for _ in range(20)}
    assert counts == {pipeline.mim_masked_patches(train, num)}, size
  # 320 px, 10 x 10 patches of 32 px: 30 masked, so 60 of 100 patches' cells per pair.
  assert pipeline.mim_masked_patches(train, 100) == 30
  train.sources.roadscene.mim_patch_size = 0      # no MIM source: no bound
  assert pipeline.mim_masked_patches(train, 100) == 100


def test_official_pretrain_checkpoint_loads_and_round_trips(fixtures_dir):
  config = xoftr_small.get_config()
  net = mim.build(config)
  path = fixtures_dir / 'xoftr_small_pretrain_random.ckpt'
  state = checkpoint.read_torch_state_dict(path)
  variables = mim.read_weights(path, net)
  flat = traverse_util.flatten_dict(variables)
  assert len(flat) == len([k for k in state if not checkpoint.IGNORED_KEYS.fullmatch(k)])
  for (collection, *keys), value in flat.items():
    key = checkpoint.torch_key(collection, tuple(keys))
    np.testing.assert_array_equal(checkpoint.to_torch_layout(value, state[key].shape),
                                  state[key], err_msg=key)
  assert flat[('params', 'mask_token_m')].shape == (config.model.resnet.block_dims[1],)
  # The matcher refuses it, naming the reason.
  with pytest.raises(checkpoint.CheckpointError, match='XoFTR_Pretrain'):
    checkpoint.read_weights(path, model_lib.variable_shapes(model_lib.build(config)))
