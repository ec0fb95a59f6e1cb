"""Stage 4: the fine process (medium 1/4 and fine 1/2 window attention).

For every coarse match (window) it merges the coarse features before and after
the transformer (`conv_merge`), crops a 3x3 window at 1/4 and a 5x5 window at
1/2 (zero padded, centred on the coarse cell), and runs window self attention
(with the coarse token / the medium tokens as extra context) and bidirectional
cross attention between the two images' windows. Windows are independent, so
the stage works on a flat list of M windows given by (b, i, j) ids.

Speed-ups (documented deviations in operation order, not in maths): the 1x1
`out_conv_m` / `out_conv_f` are applied to the gathered window tokens instead
of the full maps (they are bias-free and linear, and zero padding stays zero);
the window self-attentions compute only the window tokens' outputs (the official
module also computes the context tokens', which are dropped); the attentions
work head-first.
"""
import flax.linen as nn
import jax
import jax.numpy as jnp

from xoftr_jax.layers import BatchNorm, Mlp, conv, dense, layer_norm


def window_grid(size: int) -> jax.Array:
  """Token coordinates of a `size x size` window, `[size*size, 2]` (row, col)
  normalised to [-1, 1] as `(g - size//2) / (size//2)`; token = row*size + col."""
  g = jnp.arange(size, dtype=jnp.float32)
  rows, cols = jnp.meshgrid(g, g, indexing='ij')
  grid = jnp.stack([rows.reshape(-1), cols.reshape(-1)], axis=-1)
  return (grid - size // 2) / (size // 2)


def crop_windows(feat: jax.Array, b_ids, cell_ids, coarse_width: int, size: int,
                 stride: int) -> jax.Array:
  """`F.unfold`-style windows at selected coarse cells.

  feat `[B, H, W, C]`; b_ids, cell_ids `[M]` -> `[M, size*size, C]`, the window
  of `size` x `size` pixels with stride `stride` around (stride*x, stride*y),
  zero padded by size//2, token index `ky * size + kx`.
  """
  h, w = feat.shape[1:3]
  x, y = cell_ids % coarse_width, cell_ids // coarse_width
  k = jnp.arange(size) - size // 2
  rows = (y * stride)[:, None] + k          # [M, size], may fall outside the map
  cols = (x * stride)[:, None] + k
  # Clipped gather + zeroing instead of a zero-padded copy of the whole map.
  inside = (((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < w))[:, None, :])
  win = feat[b_ids[:, None, None], jnp.clip(rows, 0, h - 1)[:, :, None],
             jnp.clip(cols, 0, w - 1)[:, None, :]]
  win = jnp.where(inside[..., None], win, 0.0)
  return win.reshape(win.shape[0], size * size, feat.shape[-1])


class SwinPosEmbMLP(nn.Module):
  """Absolute positional bias of window tokens: MLP(2 -> 512 -> C) of the grid."""
  dim: int

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    size = int(round(x.shape[1] ** 0.5))
    pos = nn.relu(dense(512, 'pos_mlp_0', use_bias=True)(window_grid(size)))
    return x + dense(self.dim, 'pos_mlp_2')(pos)


# The window attentions work head-first, `[M, heads, N, d]`: XLA:CPU's batched products
# (YNNPACK) then read and write contiguous `[N, d]` blocks. With the heads inside (`[M, N,
# heads, d]`, the official layout) the value product's strided output took ~4x as long, and the
# window attentions were most of the fine stage's time (docs/performance.md).
def _heads(t: jax.Array, h: int) -> jax.Array:
  """`[M, N, h*d]` -> `[M, h, N, d]`."""
  return jnp.swapaxes(t.reshape(*t.shape[:2], h, t.shape[-1] // h), 1, 2)


def _merge_heads(t: jax.Array) -> jax.Array:
  """`[M, h, N, d]` -> `[M, N, h*d]`."""
  t = jnp.swapaxes(t, 1, 2)
  return t.reshape(*t.shape[:2], -1)


class VanillaAttention(nn.Module):
  dim: int
  num_heads: int

  @nn.compact
  def __call__(self, x: jax.Array, num_queries: int | None = None) -> jax.Array:
    """Self attention over tokens `[M, N, C]` -> `[M, num_queries, C]`: the first
    `num_queries` tokens (default all) attend to all N; kv_proj's output is (K | V)."""
    h, d = self.num_heads, self.dim // self.num_heads
    kv = dense(2 * self.dim, 'kv_proj')(x)
    q = _heads(dense(self.dim, 'q_proj')(x[:, :num_queries]), h)
    k, v = _heads(kv[..., :self.dim], h), _heads(kv[..., self.dim:], h)
    attn = jax.nn.softmax(jnp.einsum('mhld,mhsd->mhls', q, k) * d ** -0.5, axis=-1)
    return dense(self.dim, 'merge', use_bias=True)(_merge_heads(
        jnp.einsum('mhls,mhsd->mhld', attn, v)))


class CrossBidirectionalAttention(nn.Module):
  """One shared qk projection; attn01 = softmax(qk0 qk1^T), attn10 = its transpose's softmax.

  The official module also holds an unused `temperature` parameter; it is not
  created here (the checkpoint loader knows to skip it).
  """
  dim: int
  num_heads: int

  @nn.compact
  def __call__(self, x0, x1):
    """x0 `[M, L, C]`, x1 `[M, S, C]` -> messages of the same shapes."""
    h, d = self.num_heads, self.dim // self.num_heads
    qk_proj, v_proj = dense(self.dim, 'qk_proj'), dense(self.dim, 'v_proj')
    qk0, qk1 = _heads(qk_proj(x0), h), _heads(qk_proj(x1), h)
    v0, v1 = _heads(v_proj(x0), h), _heads(v_proj(x1), h)
    s = (d ** -0.5) ** 0.5
    sim = jnp.einsum('mhld,mhsd->mhls', qk0 * s, qk1 * s)
    attn01 = jax.nn.softmax(sim, axis=-1)
    attn10 = jax.nn.softmax(jnp.swapaxes(sim, -1, -2), axis=-1)
    m0 = _merge_heads(jnp.einsum('mhls,mhsd->mhld', attn01, v1))
    m1 = _merge_heads(jnp.einsum('mhsl,mhld->mhsd', attn10, v0))
    merge = dense(self.dim, 'merge')
    return merge(m0), merge(m1)


class WindowSelfAttention(nn.Module):
  dim: int
  num_heads: int
  mlp_coef: int
  use_pre_pos_embed: bool

  @nn.compact
  def __call__(self, x: jax.Array, x_pre: jax.Array) -> jax.Array:
    """x `[M, ww, C]` attends jointly with context x_pre `[M, n, C]`; returns new x.

    Speed-up (not in maths): the official module updates all ww + n tokens and
    returns the context part too, which every caller drops; here only the ww
    window tokens are queries and go through the MLP (the context still gives keys
    and values). Every step is per token, so the window tokens' values are the same:
    1/4 fewer rows in the 5 x 5 windows' attention and MLP (25 of 34 tokens)."""
    ww = x.shape[1]
    gamma = self.param('gamma', nn.initializers.ones, (self.dim,))
    x = SwinPosEmbMLP(self.dim, name='pos_embed')(x)
    if self.use_pre_pos_embed:
      x_pre = SwinPosEmbMLP(self.dim, name='pos_embed_pre')(x_pre)
    t = jnp.concatenate([x, x_pre], axis=1)
    attn = VanillaAttention(self.dim, self.num_heads, name='attn')(layer_norm('norm2')(t), ww)
    mlp = Mlp(self.dim * self.mlp_coef, self.dim, name='mlp')
    return x + gamma * layer_norm('norm1')(mlp(jnp.concatenate([x, attn], axis=-1)))


class WindowCrossAttention(nn.Module):
  dim: int
  num_heads: int
  mlp_coef: int

  @nn.compact
  def __call__(self, x0, x1):
    gamma = self.param('gamma', nn.initializers.ones, (self.dim,))
    norm1, norm2 = layer_norm('norm1'), layer_norm('norm2')
    mlp = Mlp(self.dim * self.mlp_coef, self.dim, name='mlp')
    m0, m1 = CrossBidirectionalAttention(self.dim, self.num_heads, name='cross_attn')(
        norm1(x0), norm1(x1))
    x0 = x0 + gamma * norm2(mlp(jnp.concatenate([x0, m0], axis=-1)))
    x1 = x1 + gamma * norm2(mlp(jnp.concatenate([x1, m1], axis=-1)))
    return x0, x1


class FineProcess(nn.Module):
  """The official `FineProcess`; dims from `block_dims` (D0 fine, D1 medium, D2 coarse)."""
  block_dims: tuple
  fine_window: int
  medium_window: int
  nhead_fine: int
  nhead_medium: int
  mlp_coef: int

  @nn.compact
  def __call__(self, feats0, feats1, b_ids, i_ids, j_ids, coarse_widths, train=False):
    """Windows for M coarse matches.

    feats0/feats1: (feat_c after transformer `[B, Hc, Wc, D2]`, feat_c before
    PE (same), feat_m `[B, Hm, Wm, D1]`, feat_f `[B, Hf, Wf, D0]`) of each image;
    b_ids, i_ids, j_ids `[M]`; coarse_widths: (Wc0, Wc1).
    Returns fine window features `[M, Wf^2, D0]` for image0 and image1.
    """
    d0, d1, _ = self.block_dims
    wf, wm = self.fine_window, self.medium_window
    out_conv_m, out_conv_f = dense(d1, 'out_conv_m'), dense(d0, 'out_conv_f')
    # conv_merge on cat([after transformer, before PE]) -> [B, Hc, Wc, D1]; one
    # call per image like the official code (in training its BatchNorm sees
    # the two images as two batches and updates its running stats twice).
    merge_1x1 = conv(d1, 1, 'conv_merge_0')
    merge_dw = conv(d1, 3, 'conv_merge_1', groups=d1)
    merge_bn = BatchNorm(name='conv_merge_2')

    def windows(feats, cell_ids, width):
      feat_c, feat_c_pre, feat_m, feat_f = feats
      merged = merge_bn(merge_dw(merge_1x1(jnp.concatenate([feat_c, feat_c_pre], -1))), train)
      c_tok = merged.reshape(merged.shape[0], -1, d1)[b_ids, cell_ids][:, None]
      stride_m = feat_m.shape[1] // feat_c.shape[1]
      stride_f = feat_f.shape[1] // feat_c.shape[1]
      m_win = out_conv_m(crop_windows(feat_m, b_ids, cell_ids, width, wm, stride_m))
      f_win = out_conv_f(crop_windows(feat_f, b_ids, cell_ids, width, wf, stride_f))
      return c_tok, m_win, f_win

    c0, m0, f0 = windows(feats0, i_ids, coarse_widths[0])
    c1, m1, f1 = windows(feats1, j_ids, coarse_widths[1])
    for name, value in (('win_c0', c0), ('win_c1', c1), ('win_m0_unfold', m0),
                        ('win_m1_unfold', m1), ('win_f0_unfold', f0), ('win_f1_unfold', f1)):
      self.sow('intermediates', name, value)

    num = b_ids.shape[0]
    both = lambda a, b: jnp.concatenate([a, b], axis=0)
    halves = lambda t: (t[:num], t[num:])

    m0, m1 = halves(WindowSelfAttention(d1, self.nhead_medium, self.mlp_coef, False,
                                        name='self_attn_m')(both(m0, m1), both(c0, c1)))
    self.sow('intermediates', 'win_m0_self', m0)
    self.sow('intermediates', 'win_m1_self', m1)
    m0, m1 = WindowCrossAttention(d1, self.nhead_medium, self.mlp_coef, name='cross_attn_m')(m0, m1)
    self.sow('intermediates', 'win_m0_cross', m0)
    self.sow('intermediates', 'win_m1_cross', m1)
    m0, m1 = halves(dense(d0, 'down_proj_m_f')(both(m0, m1)))
    self.sow('intermediates', 'win_m0_down', m0)
    self.sow('intermediates', 'win_m1_down', m1)
    f0, f1 = halves(WindowSelfAttention(d0, self.nhead_fine, self.mlp_coef, True,
                                        name='self_attn_f')(both(f0, f1), both(m0, m1)))
    self.sow('intermediates', 'win_f0_self', f0)
    self.sow('intermediates', 'win_f1_self', f1)
    f0, f1 = WindowCrossAttention(d0, self.nhead_fine, self.mlp_coef, name='cross_attn_f')(f0, f1)
    return f0, f1
