"""Stage 3: coarse matching at 1/8 with static shapes.

The official selection is the UNION of the two one-directional nearest-neighbour
sets of the dual softmax (not mutual nearest neighbours), thresholded, with
`border_rm` cells removed on every side (relative to the valid extent when
images are padded). Each row maximum and each column maximum is a candidate, so
at most `L + S` candidates exist per pair; they are found from per-row and
per-column statistics of the similarity (max, argmax, softmax normaliser)
without `nonzero`, and the best `K = max_matches` by confidence are kept in
slots `[B, K]` with a validity mask, sorted in the official `(i, j)` order.

Deviation (documented): when two entries of a row (or column) tie exactly for
the maximum, the official `conf == max` keeps all of them; we keep the first
(`argmax`). Exact float ties do not occur with real features.
"""
import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from xoftr_jax.indexing import cell_to_xy, nonzero_at  # noqa: F401 (cm.cell_to_xy: the cell grid)
from xoftr_jax.layers import dense

INF = 1e9


@flax.struct.dataclass
class AxisStats:
  """Statistics of the similarity along one axis (the softmax axis).

  `max`, `argmax`, and `norm = sum(exp(sim - max))` so that the softmax at
  position `x` is `exp(x - max) / norm`. Shapes `[B, N]`.
  """
  max: jax.Array
  argmax: jax.Array
  norm: jax.Array


@flax.struct.dataclass
class CoarseMatches:
  """K match slots per pair.

  i_ids, j_ids: `[B, K]` flat cell indices (`y * W_c + x` of image0 / image1);
  valid: `[B, K]`; confidence: `[B, K]` = max(conf_0_to_1, conf_1_to_0);
  num_candidates: `[B]` candidates that passed; num_overflow: `[B]` of them
  that did not fit in the K slots (never dropped silently).
  """
  i_ids: jax.Array
  j_ids: jax.Array
  valid: jax.Array
  confidence: jax.Array
  num_candidates: jax.Array
  num_overflow: jax.Array


def axis_stats(sim: jax.Array, axis: int) -> AxisStats:
  """Softmax statistics of `sim [B, L, S]` along `axis` (2: over S, 1: over L)."""
  mx = jnp.max(sim, axis=axis)
  if axis in (-1, sim.ndim - 1):
    arg = jnp.argmax(sim, axis=axis).astype(jnp.int32)
  else:   # the first maximum as a plain min-reduction: ~3x faster than argmax on CPU here
    idx = jax.lax.broadcasted_iota(jnp.int32, sim.shape, axis)
    arg = jnp.min(jnp.where(sim == jnp.expand_dims(mx, axis), idx, sim.shape[axis]), axis=axis)
  norm = jnp.sum(jnp.exp(sim - jnp.expand_dims(mx, axis)), axis=axis)
  return AxisStats(mx, arg, norm)


def masked_similarity(f0: jax.Array, f1: jax.Array, mask0: jax.Array, mask1: jax.Array,
                      temperature: float) -> jax.Array:
  """`f0 [B, L, C] . f1 [B, S, C] / temperature` -> `[B, L, S]`, padding set to `-1e9`."""
  sim = jnp.einsum('nlc,nsc->nls', f0, f1) / temperature
  return jnp.where(mask0[:, :, None] & mask1[:, None, :], sim, -INF)


def streaming_axis_stats(f0: jax.Array, f1: jax.Array, mask0: jax.Array, mask1: jax.Array,
                         temperature: float, chunk: int) -> tuple[AxisStats, AxisStats]:
  """`(axis_stats(sim, 2), axis_stats(sim, 1))` without holding the `[B, L, S]` matrix.

  A pass over blocks of `chunk` rows of `sim = masked_similarity(...)`: each
  block gives its rows' statistics and merges its column statistics into a
  running (max, argmax, normaliser) as an online softmax does
  (`norm = norm * exp(old_max - new_max) + ...`). Earlier blocks win ties, as
  in the dense `argmax`. The results equal the dense ones up to float
  rounding (a block product may round differently from the full product, and
  the normalisers are summed in another order). Memory: one `[B, chunk, S]`
  block at a time.
  """
  b, l, c = f0.shape
  num = -(-l // chunk)
  pad = num * chunk - l
  blocks = lambda a: jnp.moveaxis(jnp.pad(a, ((0, 0), (0, pad)) + ((0, 0),) * (a.ndim - 2))
                                  .reshape((b, num, chunk) + a.shape[2:]), 1, 0)
  real = (jnp.arange(num * chunk) < l).reshape(num, 1, chunk, 1)
  starts = jnp.arange(num, dtype=jnp.int32) * chunk

  def block(cols, xs):
    f0_blk, mask0_blk, real_blk, start = xs
    sim = masked_similarity(f0_blk, f1, mask0_blk, mask1, temperature)
    rows = axis_stats(sim, 2)
    # Padding rows (beyond L) take no part in the column statistics.
    blk = axis_stats(jnp.where(real_blk, sim, -jnp.inf), 1)
    new_max = jnp.maximum(cols.max, blk.max)
    merged = AxisStats(new_max, jnp.where(blk.max > cols.max, blk.argmax + start, cols.argmax),
                       cols.norm * jnp.exp(cols.max - new_max) + blk.norm * jnp.exp(blk.max - new_max))
    return merged, rows

  s = f1.shape[1]
  init = AxisStats(jnp.full((b, s), -jnp.inf, f1.dtype), jnp.zeros((b, s), jnp.int32),
                   jnp.zeros((b, s), f1.dtype))
  cols, rows = jax.lax.scan(block, init, (blocks(f0), blocks(mask0), real, starts))
  rows = jax.tree.map(lambda a: jnp.moveaxis(a, 0, 1).reshape(b, num * chunk)[:, :l], rows)
  return rows, cols


def valid_extent(mask: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Valid height and width `[B]` of coarse masks `[B, H, W]` (official semantics)."""
  m = mask.astype(jnp.int32)
  return m.sum(axis=1).max(axis=-1), m.sum(axis=2).max(axis=-1)


def _inside_border(ids, width, extent_h, extent_w, border):
  x, y = ids % width, ids // width
  return ((x >= border) & (x < extent_w[:, None] - border) &
          (y >= border) & (y < extent_h[:, None] - border))


def select_candidates(rows: AxisStats, cols: AxisStats, thr: float, border_rm: int,
                      width0: int, width1: int, extent0, extent1):
  """All passing candidates of the union selection, `[B, L + S]` each.

  rows: stats over S (`conf_0_to_1` row maxima, `[B, L]`); cols: stats over L
  (`conf_1_to_0` column maxima, `[B, S]`). extent0/1: (valid h, valid w) `[B]`.
  Returns (i_ids, j_ids, valid, confidence); a pair that is both a row and a
  column maximum appears once.
  """
  b, l = rows.max.shape
  s = cols.max.shape[1]
  take = jax.vmap(lambda a, idx: a[idx])
  # Row candidates (i, argmax_j).
  row_i = jnp.broadcast_to(jnp.arange(l, dtype=jnp.int32), (b, l))
  row_j = rows.argmax
  row_c01 = 1.0 / rows.norm
  row_c10 = jnp.exp(rows.max - take(cols.max, row_j)) / take(cols.norm, row_j)
  row_pass = row_c01 > thr
  # Column candidates (argmax_i, j).
  col_j = jnp.broadcast_to(jnp.arange(s, dtype=jnp.int32), (b, s))
  col_i = cols.argmax
  col_c10 = 1.0 / cols.norm
  col_c01 = jnp.exp(cols.max - take(rows.max, col_i)) / take(rows.norm, col_i)
  col_pass = col_c10 > thr
  duplicate = take(row_pass, col_i) & (take(row_j, col_i) == col_j)
  col_pass = col_pass & ~duplicate

  i_ids = jnp.concatenate([row_i, col_i], axis=1)
  j_ids = jnp.concatenate([row_j, col_j], axis=1)
  valid = jnp.concatenate([row_pass, col_pass], axis=1)
  valid &= _inside_border(i_ids, width0, *extent0, border_rm)
  valid &= _inside_border(j_ids, width1, *extent1, border_rm)
  conf = jnp.maximum(jnp.concatenate([row_c01, col_c01], axis=1),
                     jnp.concatenate([row_c10, col_c10], axis=1))
  return i_ids, j_ids, valid, conf


def keep_top_k(i_ids, j_ids, valid, conf, k: int) -> CoarseMatches:
  """Best `k` candidates by confidence, sorted by (i, j); invalid slots last."""
  n = i_ids.shape[1]
  score = jnp.where(valid, conf, -1.0)
  if k < n:
    _, idx = jax.lax.top_k(score, k)
  else:
    idx = jnp.broadcast_to(jnp.arange(n), (i_ids.shape[0], n))
  take = jax.vmap(lambda a, ix: a[ix])
  i_k, j_k, v_k, c_k = (take(a, idx) for a in (i_ids, j_ids, valid, conf))
  if k > n:
    pad = ((0, 0), (0, k - n))
    i_k, j_k, c_k = (jnp.pad(a, pad) for a in (i_k, j_k, c_k))
    v_k = jnp.pad(v_k, pad, constant_values=False)
  invalid = (~v_k).astype(jnp.int32)
  _, i_k, j_k, v_k, c_k = jax.lax.sort(
      (invalid, i_k, j_k, v_k, c_k), dimension=1, num_keys=3)
  i_k = jnp.where(v_k, i_k, 0)
  j_k = jnp.where(v_k, j_k, 0)
  num = valid.sum(axis=1).astype(jnp.int32)
  return CoarseMatches(i_k, j_k, v_k, jnp.where(v_k, c_k, 0.0), num,
                       jnp.maximum(num - k, 0))


class CoarseMatching(nn.Module):
  """`final_proj` + scaled dual-softmax similarity; selection helpers above."""
  d_model: int
  temperature: float

  @nn.compact
  def __call__(self, feat0: jax.Array, feat1: jax.Array, mask0: jax.Array,
               mask1: jax.Array, row_chunk: int = 0):
    """feat0 `[B, L, C]`, feat1 `[B, S, C]`, masks bool `[B, L]`, `[B, S]`
    -> similarity `[B, L, S]` with padding set to `-1e9` (not -inf: fully padded
    rows give a uniform softmax, as in the official code).

    With `row_chunk > 0` returns instead its `(rows, cols)` `AxisStats`,
    computed by `streaming_axis_stats` in blocks of `row_chunk` rows.
    """
    proj = dense(self.d_model, 'final_proj', use_bias=True)
    f0, f1 = proj(feat0), proj(feat1)
    f0, f1 = f0 / f0.shape[-1] ** 0.5, f1 / f1.shape[-1] ** 0.5
    if row_chunk:
      return streaming_axis_stats(f0, f1, mask0, mask1, self.temperature, row_chunk)
    return masked_similarity(f0, f1, mask0, mask1, self.temperature)


# ------------------------------------------------------------------ training
#
# The official training path (`get_coarse_match_training`) selects with the
# dense masks (ties included), then feeds the fine stage `num_matches_train`
# windows: a random subset of the predictions padded with ground-truth matches.
# Here the number of fine slots is static (`num_train_slots`, an upper bound
# computed from the shapes); the official count `num_train_matches` is computed
# in-graph and the slots beyond it are marked invalid.


@flax.struct.dataclass
class TrainingMatches:
  """The fine-stage windows of a training step, `[M']` slots (M' static).

  b_ids, i_ids, j_ids: pair and cells; valid: slot in use (the first
  `num_train` slots, in the official order: sampled predictions, then GT pads);
  is_gt_pad: the slot is a ground-truth pad (official `gt_mask`); confidence:
  max(conf_0_to_1, conf_1_to_0) of a prediction, 0 for pads and unused slots;
  num_pred: predicted matches before sampling; num_train: the official
  `num_matches_train` (scalars).
  """
  b_ids: jax.Array
  i_ids: jax.Array
  j_ids: jax.Array
  valid: jax.Array
  is_gt_pad: jax.Array
  confidence: jax.Array
  num_pred: jax.Array
  num_train: jax.Array


def training_selection(conf_0_to_1, conf_1_to_0, thr: float, border_rm: int, width0: int,
                       width1: int, extent0, extent1) -> jax.Array:
  """The official dense training selection `[B, L, S]` bool.

  `(c01 > thr & c01 == row max) | (c10 > thr & c10 == column max)`, border
  cells removed (relative to the valid extents `(h, w)` `[B]`). Unlike
  `select_candidates` every tied maximum is kept, as officially.
  """
  rows = (conf_0_to_1 > thr) & (conf_0_to_1 == conf_0_to_1.max(axis=2, keepdims=True))
  cols = (conf_1_to_0 > thr) & (conf_1_to_0 == conf_1_to_0.max(axis=1, keepdims=True))
  b, l, s = conf_0_to_1.shape
  cells0 = jnp.broadcast_to(jnp.arange(l), (b, l))
  cells1 = jnp.broadcast_to(jnp.arange(s), (b, s))
  inside0 = _inside_border(cells0, width0, *extent0, border_rm)
  inside1 = _inside_border(cells1, width1, *extent1, border_rm)
  return (rows | cols) & inside0[:, :, None] & inside1[:, None, :]


def _times_percent(num, percent: float):
  """`int(num * percent)` with the float32 product of the official tensor code."""
  return jnp.floor(jnp.asarray(num, jnp.float32) * jnp.float32(percent)).astype(jnp.int32)


def num_train_slots(batch: int, l: int, s: int, percent: float, has_mask: bool) -> int:
  """Static number of fine slots: the official count for unpadded inputs.

  Without masks the official `num_candidates_max = B * max(L, S)`; with masks
  it is `sum_b min(h0 w0, h1 w1)` of the valid extents, at most `B * min(L, S)`.
  """
  bound = batch * (min(l, s) if has_mask else max(l, s))
  if has_mask:   # the official product is a float32 tensor
    return int(np.floor(np.float32(bound) * np.float32(percent)))
  return int(bound * percent)


def num_train_matches(mask0, mask1, percent: float):
  """The official `num_matches_train` (int32 scalar) for coarse masks `[B, h, w]`."""
  h0, w0 = valid_extent(mask0)
  h1, w1 = valid_extent(mask1)
  return _times_percent(jnp.sum(jnp.minimum(h0 * w0, h1 * w1)), percent)


def _fill_draws(draws, num_slots: int, name: str):
  draws = jnp.asarray(draws, jnp.int32).reshape(-1)
  if draws.shape[0] > num_slots:
    raise ValueError(f'{name} has {draws.shape[0]} entries, more than the {num_slots} fine slots')
  return jnp.zeros(num_slots, jnp.int32).at[:draws.shape[0]].set(draws)


def sample_training_matches(selection, conf_0_to_1, conf_1_to_0, conf_matrix_gt, spv_num_ids,
                            num_train, num_slots: int, pad_min: int, rng=None,
                            pred_indices=None, gt_pad_indices=None) -> TrainingMatches:
  """The official prediction sampling and GT padding with static shapes.

  Predictions are the entries of `selection` `[B, L, S]` in the official
  `nonzero` (b, i, j) order, GT pads those of `conf_matrix_gt`. With
  `n_pred <= num_train - pad_min` all predictions are kept, else
  `num_train - pad_min` are drawn with replacement; then
  `max(num_train - n_pred, pad_min)` GT entries are drawn with replacement
  from `spv_num_ids` (the official list length). `pred_indices` /
  `gt_pad_indices` (1-D, at most `num_slots` long) replace the two draws, e.g.
  the official ones recorded in a fixture; otherwise `rng` draws them.

  Deviation: the official code asserts `pad_min < num_train`; here a smaller
  `num_train` (heavily padded batches) gives `pad_min` GT pads and no prediction.
  """
  if num_slots <= pad_min:
    raise ValueError(f'{num_slots} fine slots (train_coarse_percent x the candidate count) must '
                     f'exceed train_pad_num_gt_min={pad_min}; use larger images or a smaller '
                     'train_pad_num_gt_min')
  if (pred_indices is None or gt_pad_indices is None) and rng is None:
    raise ValueError('give rng, or both pred_indices and gt_pad_indices')
  n_pred = jnp.sum(selection, dtype=jnp.int32)
  keep_all = n_pred <= num_train - pad_min
  n_keep = jnp.where(keep_all, n_pred, jnp.maximum(num_train - pad_min, 0))
  n_gt = jnp.maximum(num_train - n_pred, pad_min)
  slot = jnp.arange(num_slots, dtype=jnp.int32)
  if pred_indices is None:
    rng_pred, rng_gt = jax.random.split(rng)
    pred_draw = jax.random.randint(rng_pred, (num_slots,), 0, jnp.maximum(n_pred, 1))
    gt_draw = jax.random.randint(rng_gt, (num_slots,), 0, spv_num_ids)
  else:
    pred_draw = _fill_draws(pred_indices, num_slots, 'pred_indices')
    gt_draw = _fill_draws(gt_pad_indices, num_slots, 'gt_pad_indices')
  pred_k = jnp.where(keep_all, slot, pred_draw)
  gt_k = gt_draw[jnp.clip(slot - n_keep, 0, num_slots - 1)]
  is_pred = slot < n_keep
  valid = slot < jnp.minimum(n_keep + n_gt, num_slots)
  is_gt = valid & ~is_pred
  pred_ids = nonzero_at(selection, pred_k)
  gt_ids = nonzero_at(conf_matrix_gt, gt_k)
  b_ids, i_ids, j_ids = (jnp.where(is_pred, p, jnp.where(is_gt, g, 0)).astype(jnp.int32)
                         for p, g in zip(pred_ids, gt_ids))
  conf = jnp.maximum(conf_0_to_1[b_ids, i_ids, j_ids], conf_1_to_0[b_ids, i_ids, j_ids])
  return TrainingMatches(b_ids, i_ids, j_ids, valid, is_gt, jnp.where(is_pred, conf, 0.0),
                         n_pred, jnp.asarray(num_train, jnp.int32))
