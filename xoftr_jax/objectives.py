"""One differentiable training step per objective, with static shapes.

`matching_loss` runs the official `PL_XoFTR._trainval_inference` order:
coarse supervision -> `XoFTR.train_forward` (BatchNorm in training mode) ->
fine supervision on the sampled windows -> `losses.xoftr_loss`.
`pretrain_loss` runs `PL_XoFTR_Pretrain._trainval_inference` (the MAE masks
come with the batch): `XoFTRPretrain` -> targets (`patchify`) ->
`losses.pretrain_loss`. Both return `(loss, (terms, new batch_stats, aux))`
for `jax.value_and_grad(..., has_aux=True)`; `make_matching_step` /
`make_pretrain_step` wrap that in one `jax.jit` returning
`(terms, grads, batch_stats, aux)`. Optimisers are not part of this module.

Batches use the data-pipeline format (`xoftr_jax.data`): images `[B, H, W]`
in [0, 1], coarse masks `[B, H/8, W/8]`, `scale0/1`, and the geometry of
`supervision.warp_from_batch` (depth + pose, or `H_0to1`); pretraining adds
`image*_norm` and `mae_mask*`. Other keys (strings, ids) are ignored.
"""
from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import ml_collections
import optax

from xoftr_jax import losses, mim, supervision
from xoftr_jax import model as model_lib

MATCHING_KEYS = ('image0', 'image1', 'mask0', 'mask1', 'scale0', 'scale1', 'depth0', 'depth1',
                 'K0', 'K1', 'T_0to1', 'T_1to0', 'H_0to1', 'H_1to0')
PRETRAIN_KEYS = ('image0_norm', 'image1_norm', 'mae_mask0', 'mae_mask1', 'mask0', 'mask1')
# Names of the injectable random draws of the coarse sampling.
INJECTABLE = ('pred_indices', 'gt_pad_indices')


def select_arrays(batch, keys) -> dict:
  """The entries of `batch` a step uses, as jnp arrays (drops strings and ids)."""
  return {k: jnp.asarray(batch[k]) for k in keys if k in batch}


def _nhwc(image, name):
  if image.ndim != 3:
    raise ValueError(f'batch[{name!r}] must be [B, H, W] (the data-pipeline format), '
                     f'got shape {tuple(image.shape)}')
  return image[..., None]


def matching_loss(params, batch_stats, batch, rng, net: model_lib.XoFTR,
                  config: ml_collections.ConfigDict, injected: Optional[dict] = None):
  """The XoFTR training loss of one batch.

  Args:
    params, batch_stats: the model variables.
    batch: see the module docstring.
    rng: PRNG key of the coarse sampling draws (unused when `injected` holds
      both `pred_indices` and `gt_pad_indices`).
    net, config: the model and the full config (`config.loss`, `config.model`).
    injected: optional replayed draws (`INJECTABLE`).

  Returns `(loss, (terms, new_batch_stats, aux))`: terms = `losses.xoftr_loss`
  (`loss`, `loss_c`, `loss_f`, `loss_sub`, `sub_distance`, `num_sub_terms`);
  aux = supervision, model outputs and fine GT for checks and logging.
  """
  unknown = sorted(set(injected or {}) - set(INJECTABLE))
  if unknown:
    raise ValueError(f'unknown injected draws {unknown}; expected {INJECTABLE}')
  image0, image1 = _nhwc(batch['image0'], 'image0'), _nhwc(batch['image1'], 'image1')
  warp = supervision.warp_from_batch(batch)
  spv = supervision.compute_supervision_coarse(batch, config, warp)
  out, state = net.apply(
      {'params': params, 'batch_stats': batch_stats}, image0, image1,
      spv['conf_matrix_gt'], spv['spv_num_ids'], mask0=batch.get('mask0'),
      mask1=batch.get('mask1'), scale0=batch.get('scale0'), scale1=batch.get('scale1'),
      rng=rng, **(injected or {}), method=model_lib.XoFTR.train_forward,
      mutable=['batch_stats'])
  coarse = out.coarse
  conf_f_gt = supervision.compute_supervision_fine(batch, config, coarse.b_ids, coarse.i_ids,
                                                   coarse.j_ids, coarse.valid, warp)
  flat = lambda a: a.reshape((-1,) + a.shape[2:])
  m_bids = jnp.broadcast_to(coarse.b_ids[:, None], out.match_valid.shape)
  terms = losses.xoftr_loss({
      'conf_matrix_0_to_1': out.conf_matrix_0_to_1,
      'conf_matrix_1_to_0': out.conf_matrix_1_to_0,
      'conf_matrix_gt': spv['conf_matrix_gt'],
      'mask0': batch.get('mask0'), 'mask1': batch.get('mask1'),
      'conf_matrix_fine': out.fine.conf_matrix, 'conf_matrix_f_gt': conf_f_gt,
      'window_valid': coarse.valid,
      'mkpts0_f_train': flat(out.keypoints0_f), 'mkpts1_f_train': flat(out.keypoints1_f),
      'm_bids': flat(m_bids), 'match_valid': flat(out.match_valid),
  }, warp, config)
  aux = {'supervision': spv, 'output': out, 'conf_matrix_f_gt': conf_f_gt}
  return terms['loss'], (terms, state['batch_stats'], aux)


def pretrain_loss(params, batch_stats, batch, net: mim.XoFTRPretrain,
                  config: ml_collections.ConfigDict, masked_patches: int | None = None):
  """The MIM loss of one batch: `(loss, (terms, new_batch_stats, aux))`.

  terms = `losses.pretrain_loss` (`loss`, `loss0`, `loss1`) and `windows_dropped`
  (`PretrainOutput.num_dropped`); aux = the model outputs and the targets.
  `masked_patches`: the masks' bound on masked patches per image, which sizes the
  window slots (`mim.XoFTRPretrain`; None: a slot per cell).
  """
  out, state = net.apply(
      {'params': params, 'batch_stats': batch_stats},
      _nhwc(batch['image0_norm'], 'image0_norm'), _nhwc(batch['image1_norm'], 'image1_norm'),
      batch['mae_mask0'], batch['mae_mask1'], batch.get('mask0'), batch.get('mask1'),
      train=True, masked_patches=masked_patches, mutable=['batch_stats'])
  target0 = losses.patchify(batch['image0_norm'], config)
  target1 = losses.patchify(batch['image1_norm'], config)
  terms = losses.pretrain_loss(out.pred0, out.pred1, target0, target1, out.b_ids, out.i_ids,
                               out.j_ids, out.ids_image0, out.ids_image1, out.valid)
  terms['windows_dropped'] = out.num_dropped
  aux = {'output': out, 'target0': target0, 'target1': target1}
  return terms['loss'], (terms, state['batch_stats'], aux)


def make_matching_step(config: ml_collections.ConfigDict):
  """Jitted `step(variables, batch, rng, injected=None) -> (terms, grads, batch_stats, aux)`.

  `terms` adds `grad_norm` (global L2 norm of the gradients) to the loss terms.
  Recompiles per batch shape (and per injected draw lengths).
  """
  net = model_lib.build(config)
  grad_fn = jax.value_and_grad(matching_loss, has_aux=True)

  @jax.jit
  def step(variables, batch, rng, injected=None):
    (_, (terms, batch_stats, aux)), grads = grad_fn(
        variables['params'], variables['batch_stats'], batch, rng, net, config, injected)
    return {**terms, 'grad_norm': optax.tree.norm(grads)}, grads, batch_stats, aux
  return step


def make_pretrain_step(config: ml_collections.ConfigDict):
  """Jitted `step(variables, batch) -> (terms, grads, batch_stats, aux)` of the MIM loss."""
  net = mim.build(config)
  grad_fn = jax.value_and_grad(pretrain_loss, has_aux=True)

  @jax.jit
  def step(variables, batch):
    (_, (terms, batch_stats, aux)), grads = grad_fn(
        variables['params'], variables['batch_stats'], batch, net, config)
    return {**terms, 'grad_norm': optax.tree.norm(grads)}, grads, batch_stats, aux
  return step
