"""Stage 5: fine matching in the 5x5 windows at 1/2 and sub-pixel refinement."""
import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from xoftr_jax.layers import dense


@flax.struct.dataclass
class FineMatches:
  """One match per window, `[M]` unless noted.

  conf_matrix: `[M, WW, WW]` window dual-softmax product; token0/token1: token
  index of the match in each window (`ky * W + kx`); confidence; keep: the
  window passed the fine threshold (or is the official fallback); offset0/1
  `[M, 2]`: (x, y) of the match relative to the window's top-left token, in
  1/2-scale pixels, including the sub-pixel refinement (`tanh * 0.5`);
  subpixel_raw `[M, 4]`: the sub-pixel MLP output before `tanh`.
  """
  conf_matrix: jax.Array
  token0: jax.Array
  token1: jax.Array
  confidence: jax.Array
  keep: jax.Array
  offset0: jax.Array
  offset1: jax.Array
  subpixel_raw: jax.Array


class FineSubMatching(nn.Module):
  """The official `FineSubMatching` (denser=False), with static shapes."""
  dim: int
  window: int
  temperature: float
  thr: float

  @nn.compact
  def __call__(self, feat0: jax.Array, feat1: jax.Array, window_valid: jax.Array) -> FineMatches:
    """feat0, feat1: fine-process outputs `[M, WW, C]`; window_valid `[M]` (padding slots False).

    Selection, as the official code: a window is kept iff its 25x25 maximum
    exceeds `thr`; its match is the maximum (the first one in (i, j) order if
    two tie; the official code would emit one match per tied row). Fallback:
    if NO valid window passes, the first valid window is kept with tokens
    (0, 0) and confidence 1, as the official in-place override does.
    """
    proj = dense(self.dim, 'fine_proj')
    f0, f1 = proj(feat0), proj(feat1)
    f0, f1 = f0 / f0.shape[-1] ** 0.5, f1 / f1.shape[-1] ** 0.5
    sim = jnp.einsum('mlc,msc->mls', f0, f1) / self.temperature
    conf = jax.nn.softmax(sim, axis=1) * jax.nn.softmax(sim, axis=2)
    m, ww, _ = conf.shape

    flat = conf.reshape(m, ww * ww)
    best = jnp.argmax(flat, axis=1).astype(jnp.int32)
    best_conf = jnp.max(flat, axis=1)
    keep = window_valid & (best_conf > self.thr)
    fallback = ~jnp.any(keep) & jnp.any(window_valid)
    first = jnp.argmax(window_valid)
    is_fb = fallback & (jnp.arange(m) == first)
    keep = keep | is_fb
    best = jnp.where(is_fb, 0, best)
    best_conf = jnp.where(is_fb, 1.0, best_conf)
    conf = conf.at[first, 0, 0].set(jnp.where(fallback, 1.0, conf[first, 0, 0]))
    token0, token1 = best // ww, best % ww

    take = jax.vmap(lambda f, t: f[t])
    pair = jnp.concatenate([take(feat0, token0), take(feat1, token1)], -1)
    raw = dense(4, 'subpixel_mlp_2')(nn.relu(dense(2 * self.dim, 'subpixel_mlp_0')(pair)))
    sub = jnp.tanh(raw) * 0.5
    grid = lambda t: jnp.stack([t % self.window, t // self.window], -1).astype(jnp.float32)
    return FineMatches(conf, token0, token1, best_conf, keep,
                       grid(token0) + sub[:, :2], grid(token1) + sub[:, 2:], raw)
