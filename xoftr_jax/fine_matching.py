"""Stage 5: fine matching in the 5x5 windows at 1/2 and sub-pixel refinement, and the
final keypoints (window position + refinement, in input pixels times `scale`)."""
import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from xoftr_jax.indexing import cell_to_xy
from xoftr_jax.layers import dense


@flax.struct.dataclass
class FineMatches:
  """One match per window, `[M]` unless noted.

  conf_matrix: `[M, WW, WW]` window dual-softmax product; token0/token1: token
  index of the match in each window (`ky * W + kx`); confidence; keep: the
  window passed the fine threshold (or is the official fallback); fallback: it is
  the official fallback (no window passed); offset0/1
  `[M, 2]`: (x, y) of the match relative to the window's top-left token, in
  1/2-scale pixels, including the sub-pixel refinement (`tanh * 0.5`);
  subpixel_raw `[M, 4]`: the sub-pixel MLP output before `tanh`.
  """
  conf_matrix: jax.Array
  token0: jax.Array
  token1: jax.Array
  confidence: jax.Array
  keep: jax.Array
  fallback: jax.Array
  offset0: jax.Array
  offset1: jax.Array
  subpixel_raw: jax.Array


@flax.struct.dataclass
class FineTrainMatches:
  """Training-mode fine matches: one slot per (window m, image0 token i), `[M, WW]`.

  conf_matrix `[M, WW, WW]` (with the official fallback override); valid:
  row i of window m gives a match; token1: its image1 token (the first tied
  maximum of the row); confidence; subpixel0/1 `[M, WW, 2]`: the sub-pixel
  refinement `tanh * 0.5` (differentiable) of the image0 token i and of
  token1; subpixel_raw `[M, WW, 4]`.
  """
  conf_matrix: jax.Array
  valid: jax.Array
  token1: jax.Array
  confidence: jax.Array
  subpixel0: jax.Array
  subpixel1: jax.Array
  subpixel_raw: jax.Array


def train_matches(conf, feat0, feat1, window_valid, thr: float,
                  subpixel_mlp) -> FineTrainMatches:
  """The official training-mode `get_fine_sub_match` (denser=False), static shapes.

  mask = conf > thr over all windows (if nothing passes: entry (0, 0, 0) of
  the first valid window is forced to 1, in the mask and in conf, as the
  official in-place override; the gradient is unaffected by that override);
  mask &= conf == window max; every ROW i with a True gives one match at its
  first True j. Ties (several entries at the window maximum) therefore give
  several matches per window, as officially. The selection carries no gradient.
  """
  m, ww, _ = conf.shape
  valid = window_valid[:, None, None]
  mask = (conf > thr) & valid
  fallback = ~jnp.any(mask) & jnp.any(window_valid)
  first = jnp.argmax(window_valid)
  forced = (fallback & (jnp.arange(m) == first))[:, None, None] & (
      jnp.arange(ww * ww).reshape(1, ww, ww) == 0)
  mask = mask | forced
  conf = conf + jax.lax.stop_gradient(jnp.where(forced, 1.0 - conf, 0.0))
  mask = mask & (conf == jnp.max(conf, axis=(1, 2), keepdims=True))
  row_valid = jnp.any(mask, axis=2)
  token1 = jnp.argmax(mask, axis=2).astype(jnp.int32)                # [M, WW]
  confidence = jnp.take_along_axis(conf, token1[..., None], axis=2)[..., 0]
  feat1_rows = jnp.take_along_axis(feat1, token1[..., None], axis=1)  # [M, WW, C]
  raw = subpixel_mlp(jnp.concatenate([feat0, feat1_rows], -1))
  sub = jnp.tanh(raw) * 0.5
  return FineTrainMatches(conf, row_valid, token1, jnp.where(row_valid, confidence, 0.0),
                          sub[..., :2], sub[..., 2:], raw)


class FineSubMatching(nn.Module):
  """The official `FineSubMatching` (denser=False), with static shapes."""
  dim: int
  window: int
  temperature: float
  thr: float

  @nn.compact
  def __call__(self, feat0: jax.Array, feat1: jax.Array, window_valid: jax.Array,
               train: bool = False):
    """feat0, feat1: fine-process outputs `[M, WW, C]`; window_valid `[M]` (padding slots False).

    Inference (`train=False`) returns `FineMatches`; `train=True` the official
    training semantics as `FineTrainMatches` (see `train_matches`).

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
    mlp_0, mlp_2 = dense(2 * self.dim, 'subpixel_mlp_0'), dense(4, 'subpixel_mlp_2')
    subpixel_mlp = lambda pair: mlp_2(nn.relu(mlp_0(pair)))
    if train:
      return train_matches(conf, feat0, feat1, window_valid, self.thr, subpixel_mlp)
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
    raw = subpixel_mlp(pair)
    sub = jnp.tanh(raw) * 0.5
    grid = lambda t: jnp.stack([t % self.window, t // self.window], -1).astype(jnp.float32)
    return FineMatches(conf, token0, token1, best_conf, keep, is_fb,
                       grid(token0) + sub[:, :2], grid(token1) + sub[:, 2:], raw)


def pair_gate(valid, confidence, thr: float, min_matches: int, xp=jnp):
  """valid, confidence `[..., K]` final matches -> `[..., K]`: a pair keeps its matches
  only if at least `min_matches` of them have a confidence over `thr` (0: no gate).
  `xp`: jax.numpy in the model, numpy where the API re-counts after dropping matches.

  Not in the official model: a per-pair decision for pairs that do not overlap
  (docs/model_card.md, "The per-pair gate").
  """
  if not min_matches:
    return valid
  confident = xp.sum(valid & (confidence > thr), axis=-1, keepdims=True)
  return valid & (confident >= min_matches)


# ------------------------------------------------------------------ keypoints
#
# As the official code, the ratios of image0 serve both images:
# `ratios = (fine / coarse, input / fine)` of image0, e.g. (4, 2.0).


def resolution_ratios(image_height: int, coarse_height: int, fine_height: int):
  """`(fine per coarse cell, input pixels per fine pixel)` of image0 (official `hw0_*`)."""
  return fine_height // coarse_height, image_height / fine_height


def keypoints(offset: jax.Array, cell_ids: jax.Array, coarse_width: int, ratios, window: int,
              scale: jax.Array) -> jax.Array:
  """Inference keypoints `[B, K, 2]`: `(offset + xy(cell) * f/c - window // 2) * i/f * scale`.

  offset `[B, K, 2]`: `FineMatches.offset0/1` (window position + refinement, 1/2
  pixels); cell_ids `[B, K]`; scale `[B, 1, 2]` (w, h) factors.
  """
  scale_f_c, scale_i_f = ratios
  return (offset + cell_to_xy(cell_ids, coarse_width) * scale_f_c - window // 2) * scale_i_f * scale


def train_keypoints(tokens: jax.Array, subpixel: jax.Array, cell_ids: jax.Array,
                    coarse_width: int, ratios, window: int, scale: jax.Array) -> jax.Array:
  """The official differentiable `mkpts*_f_train` `[M', WW, 2]`, in its operation order:
  integer window position, + sub-pixel refinement, x (input / fine ratio) x scale[b].

  tokens `[M' or 1, WW]` window token of each match slot; subpixel `[M', WW, 2]`;
  cell_ids `[M']`; scale `[M', 2]` (w, h) of each slot's pair.
  """
  scale_f_c, scale_i_f = ratios
  token_xy = jnp.stack([tokens % window, tokens // window], -1).astype(jnp.float32)
  xy = cell_to_xy(cell_ids, coarse_width)
  return ((token_xy + xy[:, None] * scale_f_c - window // 2) + subpixel) * (
      scale_i_f * scale)[:, None]
