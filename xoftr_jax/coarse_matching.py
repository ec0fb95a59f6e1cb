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
  arg = jnp.argmax(sim, axis=axis).astype(jnp.int32)
  norm = jnp.sum(jnp.exp(sim - jnp.expand_dims(mx, axis)), axis=axis)
  return AxisStats(mx, arg, norm)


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


def cell_to_xy(ids: jax.Array, width: int) -> jax.Array:
  """Flat cell index `[...]` -> (x, y) `[..., 2]` float32."""
  return jnp.stack([ids % width, ids // width], axis=-1).astype(jnp.float32)


class CoarseMatching(nn.Module):
  """`final_proj` + scaled dual-softmax similarity; selection helpers above."""
  d_model: int
  temperature: float

  @nn.compact
  def __call__(self, feat0: jax.Array, feat1: jax.Array, mask0: jax.Array,
               mask1: jax.Array) -> jax.Array:
    """feat0 `[B, L, C]`, feat1 `[B, S, C]`, masks bool `[B, L]`, `[B, S]`
    -> similarity `[B, L, S]` with padding set to `-1e9` (not -inf: fully padded
    rows give a uniform softmax, as in the official code)."""
    proj = nn.Dense(self.d_model, use_bias=True, name='final_proj')
    f0, f1 = proj(feat0), proj(feat1)
    f0, f1 = f0 / f0.shape[-1] ** 0.5, f1 / f1.shape[-1] ** 0.5
    sim = jnp.einsum('nlc,nsc->nls', f0, f1) / self.temperature
    return jnp.where(mask0[:, :, None] & mask1[:, None, :], sim, -INF)
