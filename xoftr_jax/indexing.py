"""Index helpers shared by the model and the supervision (no model or training code here).

* `nonzero_at(mask, k)`: positions `k` of the row-major `nonzero` list of a
  `[B, L, S]` mask, without `nonzero` (static shapes);
* `cell_to_xy(ids, width)`: flat cell index -> (x, y).
"""
import jax
import jax.numpy as jnp


def nonzero_at(mask: jax.Array, k: jax.Array):
  """`(b, i, j)` of entries `k` `[K]` of `nonzero(mask)` for a bool mask `[B, L, S]`.

  The list is in row-major `(b, i, j)` order (as `torch.nonzero`). `k` is clipped to
  the list; with no True entry every k gives `(0, 0, 0)` (the official fallback
  entry of an empty ground truth). Found by cumulative counts and a search: the
  j of a row is the position of its (rank + 1)-th True.
  """
  n, num_l, num_s = mask.shape
  rows = mask.reshape(n * num_l, num_s)
  row_ends = jnp.cumsum(jnp.sum(rows, -1, dtype=jnp.int32))        # [B*L]
  total = row_ends[-1]
  k = jnp.clip(k, 0, jnp.maximum(total - 1, 0)).astype(jnp.int32)
  row = jnp.searchsorted(row_ends, k, side='right')                # [K]
  row = jnp.minimum(row, n * num_l - 1)
  rank = k - (row_ends[row] - jnp.sum(rows[row], -1, dtype=jnp.int32))
  col_counts = jnp.cumsum(rows[row], -1, dtype=jnp.int32)          # [K, S]
  col = jnp.sum(col_counts <= rank[:, None], -1, dtype=jnp.int32)
  has_any = total > 0
  b_ids = jnp.where(has_any, row // num_l, 0)
  i_ids = jnp.where(has_any, row % num_l, 0)
  j_ids = jnp.where(has_any, col, 0)
  return b_ids, i_ids, j_ids


def cell_to_xy(ids: jax.Array, width: int) -> jax.Array:
  """Flat cell index `[...]` (`y * width + x`) -> (x, y) `[..., 2]` float32."""
  return jnp.stack([ids % width, ids // width], axis=-1).astype(jnp.float32)
