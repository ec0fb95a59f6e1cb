"""Training objectives: the XoFTR matching loss and the MIM pretraining loss.

Static-shape ports of the official `XoFTRLoss` (`src/losses/xoftr_loss.py`) and
`XoFTRLossPretrain` (`src/losses/xoftr_loss_pretrain.py`). Variable-length
official lists are flat arrays `[M, ...]` with a validity mask `[M]`: invalid
slots contribute nothing (values are replaced before any log or division, so
neither the loss nor its gradient sees NaN from them). Means divide by the
number of selected entries, and are 0 when nothing is selected (the official
code substitutes a dummy entry with weight 0, which gives the same 0).
"""
from __future__ import annotations

import jax.numpy as jnp

# Official hard-coded filter of the sub-pixel loss: only approximately correct
# fine matches (squared symmetric distance < 1e-4) are trained.
SUBPIXEL_DISTANCE_THR = 1e-4
CONF_EPS = 1e-6


def _clamp_conf(p):
  """`torch.clamp(p, 1e-6, 1 - 1e-6)`, with its gradient (1 on the bounds)."""
  lo, hi = CONF_EPS, 1.0 - CONF_EPS
  return jnp.where(p < lo, lo, jnp.where(p > hi, hi, p))


def _focal_pos(p, loss_config):
  return (-loss_config.focal_alpha * (1.0 - p)**loss_config.focal_gamma *
          jnp.log(p))


def _focal_neg(p, loss_config):
  return (-loss_config.focal_alpha * p**loss_config.focal_gamma *
          jnp.log(1.0 - p))


def _masked_mean(values, mask):
  """Mean of `values` where `mask`; 0 where nothing is selected."""
  total = jnp.sum(jnp.where(mask, values, 0.0))
  return total / jnp.maximum(jnp.sum(mask), 1)


def coarse_loss(conf_matrix_0_to_1, conf_matrix_1_to_0, conf_matrix_gt, config,
                mask0=None, mask1=None):
  """Focal loss on both coarse confidence matrices (positives only).

  Args:
    conf_matrix_0_to_1, conf_matrix_1_to_0: `[B, L, S]` dual-softmax halves.
    conf_matrix_gt: `[B, L, S]` bool (or 0/1) coarse ground truth.
    config: full config (`config.loss`).
    mask0, mask1: optional `[B, h, w]` padding masks; a positive weighs
      `mask0[i] * mask1[j]` and still counts in the mean when that is 0.

  Returns `coarse_weight * pos_weight * mean_pos[(FL(c01) + FL(c10)) * w]`.
  """
  loss_config = config.loss
  pos = conf_matrix_gt > 0
  loss = (_focal_pos(_clamp_conf(conf_matrix_0_to_1), loss_config) +
          _focal_pos(_clamp_conf(conf_matrix_1_to_0), loss_config))
  if mask0 is not None:
    n = mask0.shape[0]
    loss = (loss * mask0.reshape(n, -1, 1).astype(loss.dtype) *
            mask1.reshape(n, 1, -1).astype(loss.dtype))
  return (loss_config.coarse_weight * loss_config.pos_weight *
          _masked_mean(loss, pos))


def unmatched_loss(conf_matrix_0_to_1, conf_matrix_1_to_0, conf_matrix_gt, config,
                   mask0=None, mask1=None):
  """Focal negative loss on the best match of every cell that has no correspondence.

  Not in the official recipe (its coarse loss has positives only, so a pair
  without overlap, or a cell outside the overlap, teaches nothing and the
  confidence of such cells means nothing). For each valid cell of image0 whose
  ground-truth row is empty, `FL_neg(max_j conf[i, j])` with `conf = c01 * c10`
  (the matching confidence), and the same for the columns; their mean, times
  `coarse_weight * coarse_unmatched_weight`. Cell 0, which the official ground
  truth never matches (its index doubles as "invalid"), is left out.

  Args: as `coarse_loss`. Returns a scalar (0 when no cell qualifies).
  """
  loss_config = config.loss
  conf = _clamp_conf(conf_matrix_0_to_1 * conf_matrix_1_to_0)
  n, l, s = conf.shape
  valid0 = jnp.ones((n, l), bool) if mask0 is None else mask0.reshape(n, -1).astype(bool)
  valid1 = jnp.ones((n, s), bool) if mask1 is None else mask1.reshape(n, -1).astype(bool)
  rows = valid0 & ~jnp.any(conf_matrix_gt > 0, axis=2) & (jnp.arange(l) > 0)
  cols = valid1 & ~jnp.any(conf_matrix_gt > 0, axis=1) & (jnp.arange(s) > 0)
  conf_rows = jnp.max(jnp.where(valid1[:, None, :], conf, 0.0), axis=2)
  conf_cols = jnp.max(jnp.where(valid0[:, :, None], conf, 0.0), axis=1)
  total = (jnp.sum(jnp.where(rows, _focal_neg(_clamp_conf(conf_rows), loss_config), 0.0)) +
           jnp.sum(jnp.where(cols, _focal_neg(_clamp_conf(conf_cols), loss_config), 0.0)))
  count = jnp.sum(rows) + jnp.sum(cols)
  return (loss_config.coarse_weight * loss_config.coarse_unmatched_weight *
          total / jnp.maximum(count, 1))


def fine_loss(conf_matrix_fine, conf_matrix_f_gt, config, window_valid=None):
  """Focal loss on the fine windows `[M, WW, WW]` (positives and negatives).

  `window_valid` `[M]` marks the real windows. Returns
  `fine_weight * (pos_weight * mean_pos FL + neg_weight * mean_neg FL_neg)`.
  """
  loss_config = config.loss
  valid = (jnp.ones(conf_matrix_fine.shape[0], bool) if window_valid is None
           else window_valid)[:, None, None]
  pos = (conf_matrix_f_gt > 0) & valid
  neg = (conf_matrix_f_gt == 0) & valid
  p = _clamp_conf(jnp.where(valid, conf_matrix_fine, 0.5))
  loss = (loss_config.pos_weight * _masked_mean(_focal_pos(p, loss_config), pos)
          + loss_config.neg_weight *
          _masked_mean(_focal_neg(p, loss_config), neg))
  return loss_config.fine_weight * loss


def subpixel_distance(warp, mkpts0, mkpts1, m_bids, match_valid=None):
  """Squared symmetric distance `[F]` of fine matches under the GT warp.

  Epipolar distance for a `DepthPoseWarp`, normalised transfer error for a
  `HomographyWarp` (see `supervision`). Keypoints `[F, 2]` are original-
  resolution pixels; invalid slots are evaluated at a dummy point and get
  +inf, so no filter ever selects them.
  """
  if match_valid is None:
    return warp.subpixel_distance(mkpts0, mkpts1, m_bids)
  keep = match_valid[:, None]
  dist = warp.subpixel_distance(jnp.where(keep, mkpts0, 0.0),
                                jnp.where(keep, mkpts1, 0.0),
                                jnp.where(match_valid, m_bids, 0))
  return jnp.where(match_valid, dist, jnp.inf)


def _subpixel_terms(distance, match_valid):
  """The matches the sub-pixel loss trains on: valid and `d < 1e-4`."""
  selected = distance < SUBPIXEL_DISTANCE_THR
  return selected if match_valid is None else selected & match_valid


def subpixel_loss(distance, config, match_valid=None):
  """`sub_weight * mean(d[d < 1e-4])` over valid matches (0 if none)."""
  return config.loss.sub_weight * _masked_mean(
      distance, _subpixel_terms(distance, match_valid))


def xoftr_loss(data, warp, config):
  """The full training loss (`XoFTRLoss.forward`), each term separately.

  Args:
    data: dict with `conf_matrix_0_to_1`, `conf_matrix_1_to_0`,
      `conf_matrix_gt` `[B, L, S]`; optional `mask0`, `mask1`;
      `conf_matrix_fine`, `conf_matrix_f_gt` `[M, WW, WW]` with optional
      `window_valid` `[M]`; `mkpts0_f_train`, `mkpts1_f_train` `[F, 2]`,
      `m_bids` `[F]` with optional `match_valid` `[F]`.
    warp: the supervision warp (`supervision.warp_from_batch`).
    config: full config (`config.loss`).

  Returns dict: `loss` (total), `loss_c`, `loss_f`, `loss_sub`,
  `loss_c_unmatched` (each already weighted; the last is 0 unless
  `config.loss.coarse_unmatched_weight` > 0, see `unmatched_loss`),
  `sub_distance` `[F]` and `num_sub_terms` (entries below the filter).
  """
  match_valid = data.get('match_valid')
  loss_c = coarse_loss(data['conf_matrix_0_to_1'], data['conf_matrix_1_to_0'],
                       data['conf_matrix_gt'], config, data.get('mask0'),
                       data.get('mask1'))
  loss_f = fine_loss(data['conf_matrix_fine'], data['conf_matrix_f_gt'], config,
                     data.get('window_valid'))
  distance = subpixel_distance(warp, data['mkpts0_f_train'],
                               data['mkpts1_f_train'], data['m_bids'],
                               match_valid)
  loss_sub = subpixel_loss(distance, config, match_valid)
  if config.loss.get('coarse_unmatched_weight', 0.0) > 0:
    loss_u = unmatched_loss(data['conf_matrix_0_to_1'], data['conf_matrix_1_to_0'],
                            data['conf_matrix_gt'], config, data.get('mask0'), data.get('mask1'))
  else:
    loss_u = jnp.zeros((), loss_c.dtype)
  return {
      'loss': loss_c + loss_f + loss_sub + loss_u,
      'loss_c_unmatched': loss_u,
      'loss_c': loss_c,
      'loss_f': loss_f,
      'loss_sub': loss_sub,
      'sub_distance': distance,
      'num_sub_terms': jnp.sum(_subpixel_terms(distance, match_valid),
                               dtype=jnp.int32),
  }


def patchify(image, config):
  """Reconstruction targets: overlapping pixel windows of every coarse cell.

  The official `patchify` (`F.unfold(image, k, stride, padding)` with
  `k = fine_window_size * resolution[1]` (10), stride `resolution[0]` (8),
  padding `k // 2 - 1` for even k (4), zero padded), rearranged
  `'n (c h p w q) l -> n l (h w) (p q c)'`: token `(h, w)` of the window of
  cell (x, y) holds pixels `(8y - 4 + 2h + p, 8x - 4 + 2w + q)`, `p * 2 + q`.

  Args:
    image: `[B, H, W]` normalised gray image (`image*_norm`).
    config: full config (`config.model.resolution`, `fine_window_size`).

  Returns `[B, L, W_f**2, s**2]`, `L = h_c * w_c` row-major cells.
  """
  if image.ndim != 3:
    raise ValueError(f'patchify expects a [B, H, W] gray image, got shape '
                     f'{image.shape}')
  stride, sub = config.model.resolution[0], config.model.resolution[1]
  win = config.model.fine_window_size
  size = win * sub
  pad = size // 2 - 1 if size % 2 == 0 else size // 2
  n, h, w = image.shape
  num_y = (h + 2 * pad - size) // stride + 1
  num_x = (w + 2 * pad - size) // stride + 1
  padded = jnp.pad(image, ((0, 0), (pad, pad), (pad, pad)))
  rows = stride * jnp.arange(num_y)[:, None] + jnp.arange(size)    # [Ly, k]
  cols = stride * jnp.arange(num_x)[:, None] + jnp.arange(size)    # [Lx, k]
  windows = padded[:, rows[:, None, :, None], cols[None, :, None, :]]
  windows = windows.reshape(n, num_y, num_x, win, sub, win, sub)
  windows = windows.transpose(0, 1, 2, 3, 5, 4, 6)                 # h w p q
  return windows.reshape(n, num_y * num_x, win * win, sub * sub)


def pretrain_loss(pred0, pred1, target0, target1, b_ids, i_ids, j_ids,
                  ids_image0, ids_image1, valid=None):
  """MIM reconstruction loss (`XoFTRLossPretrain`).

  Args:
    pred0, pred1: `[M, WW, s**2]` decoder outputs per reconstruction window.
    target0, target1: `[B, L, WW, s**2]` from `patchify`.
    b_ids, i_ids, j_ids: `[M]` windows (pair, cell of image0 / image1).
    ids_image0, ids_image1: `[M]` bool, the window is masked in that image.
    valid: optional `[M]` bool for padded slots.

  Returns dict `loss = loss0 + loss1`, each the MSE over all pixels of the
  windows masked in that image. (The official mean of an empty selection is
  NaN; here it is 0.)
  """
  if valid is not None:
    ids_image0, ids_image1 = ids_image0 & valid, ids_image1 & valid
    b_ids, i_ids, j_ids = (jnp.where(valid, ids, 0)
                           for ids in (b_ids, i_ids, j_ids))

  def mse(pred, target, cell_ids, selected):
    target = jnp.asarray(target)[b_ids, cell_ids]
    err = (jnp.where(selected[:, None, None], pred, 0.0) - target)**2
    count = jnp.maximum(jnp.sum(selected), 1) * err[0].size
    return jnp.sum(jnp.where(selected[:, None, None], err, 0.0)) / count

  loss0 = mse(pred0, target0, i_ids, ids_image0)
  loss1 = mse(pred1, target1, j_ids, ids_image1)
  return {'loss': loss0 + loss1, 'loss0': loss0, 'loss1': loss1}
