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


class LocalFeatureTransformer(nn.Module):
  """Interleaved self/cross layers. In a cross layer image1 attends to the
  ALREADY UPDATED image0 features, as in the official code."""
  d_model: int
  nhead: int
  layer_names: Sequence[str]
  attention: str = 'linear'

  @nn.compact
  def __call__(self, feat0, feat1, mask0, mask1):
    """feat0 `[B, L, C]`, feat1 `[B, S, C]`, masks float `[B, L]`, `[B, S]`."""
    if self.attention != 'linear':
      raise ValueError(f"only 'linear' coarse attention is supported, got {self.attention!r}")
    if feat0.shape[-1] != self.d_model:
      raise ValueError(f'coarse features have {feat0.shape[-1]} channels, '
                       f'the transformer expects d_model={self.d_model}')
    for n, name in enumerate(self.layer_names):
      layer = LoFTREncoderLayer(self.d_model, self.nhead, name=f'layers_{n}')
      if name == 'self':
        feat0 = layer(feat0, feat0, mask0, mask0)
        feat1 = layer(feat1, feat1, mask1, mask1)
      elif name == 'cross':
        feat0 = layer(feat0, feat1, mask0, mask1)
        feat1 = layer(feat1, feat0, mask1, mask0)
      else:
        raise ValueError(f"unknown coarse layer name {name!r} (expected 'self' or 'cross')")
      if n == 0:
        self.sow('intermediates', 'feat_c0_loftr_layer0', feat0)
    return feat0, feat1
