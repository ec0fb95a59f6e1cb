"""Stage 2: the LoFTR coarse transformer (linear attention, self/cross layers, masks)."""
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from xoftr_jax.layers import dense, layer_norm


def linear_attention(q: jax.Array, k: jax.Array, v: jax.Array, q_mask: jax.Array,
                     kv_mask: jax.Array, eps: float = 1e-6) -> jax.Array:
  """Linear attention ("Transformers are RNNs") with the official masking.

  q: `[B, L, H, D]`, k, v: `[B, S, H, D]`, q_mask `[B, L]`, kv_mask `[B, S]`
  -> `[B, L, H, D]`. Feature map `elu + 1`; masks zero Q, K and V; V is
  divided by S and the result multiplied back (the official fp16 guard).

  Speed-up (same maths): the per-head products are done as full `C x C`
  (C = H D) products with the off-diagonal head blocks zeroed, i.e. plain
  matrix products on the `[B, L, C]` layout instead of batched per-head ones
  that need transposed copies (on CPU about 1.8x faster in all, for 8x the
  FLOPs of these small products: +1.3 GFLOP per layer and image at 512x640).
  """
  b, l, h, d = q.shape
  s, c = k.shape[1], h * d
  q = ((jax.nn.elu(q) + 1) * q_mask[:, :, None, None]).reshape(b, l, c)
  k = ((jax.nn.elu(k) + 1) * kv_mask[:, :, None, None]).reshape(b, s, c)
  v = (v * kv_mask[:, :, None, None]).reshape(b, s, c) / s
  head = jnp.arange(c) // d
  kv = jnp.where(head[:, None] == head[None, :], jnp.einsum('nsc,nse->nce', k, v), 0.0)
  k_sum = jnp.where(head[:, None] == jnp.arange(h)[None, :], k.sum(axis=1)[:, :, None], 0.0)
  z = 1 / (jnp.einsum('nlc,nch->nlh', q, k_sum) + eps)                 # [B, L, H]
  return jnp.einsum('nlc,nce->nle', q, kv).reshape(b, l, h, d) * z[..., None] * s


class LoFTREncoderLayer(nn.Module):
  d_model: int
  nhead: int

  @nn.compact
  def __call__(self, x, source, x_mask, source_mask):
    """x `[B, L, C]`, source `[B, S, C]`, masks `[B, L]`, `[B, S]` -> `[B, L, C]`."""
    b, c, h = x.shape[0], self.d_model, self.nhead
    q = dense(c, 'q_proj')(x).reshape(b, -1, h, c // h)
    k = dense(c, 'k_proj')(source).reshape(b, -1, h, c // h)
    v = dense(c, 'v_proj')(source).reshape(b, -1, h, c // h)
    msg = linear_attention(q, k, v, x_mask, source_mask).reshape(b, -1, c)
    msg = layer_norm('norm1')(dense(c, 'merge')(msg))
    msg = dense(2 * c, 'mlp_0')(jnp.concatenate([x, msg], axis=-1))
    msg = dense(c, 'mlp_2')(nn.relu(msg))
    return x + layer_norm('norm2')(msg)


def _period(names: Sequence[str]) -> int:
  """Length of the shortest unit that `names` repeats (`('self', 'cross') * 4` -> 2)."""
  n = len(names)
  return next(p for p in range(1, n + 1) if n % p == 0 and tuple(names) == tuple(names[:p]) * (n // p))


class LocalFeatureTransformer(nn.Module):
  """Interleaved self/cross layers. In a cross layer image1 attends to the
  ALREADY UPDATED image0 features, as in the official code.

  Speed-up (same maths, same operations): the layers run as a `lax.scan` over
  the repeats of their unit (`('self', 'cross') * 4`: 4 iterations of one
  self and one cross layer, the layers' parameters stacked), so the compiled
  program holds one unit instead of every layer (the training step compiles
  several times faster). A self layer takes both images as one batch when
  they have the same shape (one product of twice the rows instead of two).
  Parameters keep the per-layer names `layers_{n}` (checkpoints unchanged);
  initialisation creates them with the plain loop.
  """
  d_model: int
  nhead: int
  layer_names: Sequence[str]
  attention: str = 'linear'

  def _layer(self, name, params, feat0, feat1, mask0, mask1):
    """One layer `name` ('self' / 'cross') on both images with parameters `params`
    (None: the bound submodule, creating them)."""
    layer = LoFTREncoderLayer(self.d_model, self.nhead, parent=None)
    apply = lambda *a: layer.apply({'params': params}, *a)
    if name == 'self':
      if feat0.shape == feat1.shape and mask0.shape == mask1.shape:
        b = feat0.shape[0]
        both, masks = jnp.concatenate([feat0, feat1]), jnp.concatenate([mask0, mask1])
        out = apply(both, both, masks, masks)
        return out[:b], out[b:]
      return apply(feat0, feat0, mask0, mask0), apply(feat1, feat1, mask1, mask1)
    if name == 'cross':
      feat0 = apply(feat0, feat1, mask0, mask1)
      return feat0, apply(feat1, feat0, mask1, mask0)
    raise ValueError(f"unknown coarse layer name {name!r} (expected 'self' or 'cross')")

  @nn.compact
  def __call__(self, feat0, feat1, mask0, mask1):
    """feat0 `[B, L, C]`, feat1 `[B, S, C]`, masks float `[B, L]`, `[B, S]`."""
    if self.attention != 'linear':
      raise ValueError(f"only 'linear' coarse attention is supported, got {self.attention!r}")
    if feat0.shape[-1] != self.d_model:
      raise ValueError(f'coarse features have {feat0.shape[-1]} channels, '
                       f'the transformer expects d_model={self.d_model}')
    names = tuple(self.layer_names)
    if self.is_initializing():   # creates layers_{n}'s parameters
      x = feat0
      for n, name in enumerate(names):
        layer = LoFTREncoderLayer(self.d_model, self.nhead, name=f'layers_{n}')
        if name not in ('self', 'cross'):
          raise ValueError(f"unknown coarse layer name {name!r} (expected 'self' or 'cross')")
        x = layer(x, x, mask0, mask0)
      return feat0, feat1
    period = _period(names)
    params = self.variables['params']
    # [repeats, ...] parameters of each position in the unit.
    stacked = [jax.tree.map(lambda *a: jnp.stack(a),
                            *(params[f'layers_{n}'] for n in range(pos, len(names), period)))
               for pos in range(period)]

    def unit(carry, unit_params):
      f0, f1 = carry
      first = None
      for name, p in zip(names[:period], unit_params):
        f0, f1 = self._layer(name, p, f0, f1, mask0, mask1)
        first = f0 if first is None else first
      return (f0, f1), first

    (feat0, feat1), firsts = jax.lax.scan(unit, (feat0, feat1), stacked)
    self.sow('intermediates', 'feat_c0_loftr_layer0', firsts[0])
    return feat0, feat1
