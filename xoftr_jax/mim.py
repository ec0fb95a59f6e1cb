"""XoFTR_Pretrain: the masked-image-modelling (MIM) pretraining model.

The official `XoFTR_Pretrain` (`src/xoftr/xoftr_pretrain.py`) shares the
backbone, coarse transformer and fine process with XoFTR (same parameter
names, so pretrained weights load into the matcher) and adds learned mask
tokens at the three backbone scales and `out_proj`, which decodes each 5x5
fine window into the 10x10 pixels around its coarse cell.

Per image, with `m` = the MAE patch mask (1 = masked) times the padding mask,
both upsampled to each scale by repetition:
* the input (`image*_norm`, already normalised by the data pipeline; this
  model does not normalise) becomes `image * (1 - m)`;
* each backbone output becomes `feat * (1 - m) + token * m`;
* the reconstruction windows are the union of the masked coarse cells of both
  images (`j = i`); `ids_image0/1` say in which image a window is masked.

Static shapes: by default every coarse cell is a window slot (`[B * L]`, flat
`(b, i)` order = the official `nonzero` order) with `valid` = the union; the
fine process works per window, so the extra slots change nothing but cost.
With `masked_patches` (the most patches a mask of the data masks in one image;
the data pipeline's masks mask exactly that many, `data.kaist.mim_mask`), the
union of a pair's two masks covers at most `2 * masked_patches` patches, and
each pair gets only that many cells' slots (its union cells first, in the
official order, then padding): with the official ratio 0.5 and bottom margin
0.4 that is about 60% of the cells, where the fine stage on every cell was most
of the step's time (docs/training.md). Not in the official code (it selects the
union with a dynamic `nonzero`); the valid windows, their order and the loss
are the same. A mask with more masked patches than declared would lose
windows: `num_dropped` counts them, and train.py refuses such a batch before
its step (`training.check_mim_masks`).
"""
from __future__ import annotations

import functools
from typing import Optional

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import ml_collections

from xoftr_jax import checkpoint
from xoftr_jax.model import SharedStages


@flax.struct.dataclass
class PretrainOutput:
  """Reconstruction windows, `M` slots (`B * L`, or `B` times the mask-sized slots per pair).

  pred0/pred1 `[M, WW, s*s]`: `out_proj` of the fine windows; b_ids, i_ids,
  j_ids (= i_ids) `[M]`; valid `[M]`: masked in either image; ids_image0/1
  `[M]`: masked in that image; masked_image0/1 `[B, H, W]`: the model input;
  num_dropped `[]` int32: union cells beyond the slots (0 unless the masks mask
  more than `masked_patches`).
  """
  pred0: jax.Array
  pred1: jax.Array
  b_ids: jax.Array
  i_ids: jax.Array
  j_ids: jax.Array
  valid: jax.Array
  ids_image0: jax.Array
  ids_image1: jax.Array
  masked_image0: jax.Array
  masked_image1: jax.Array
  num_dropped: jax.Array


def window_slots(valid: jax.Array, per_pair: int):
  """The first `per_pair` True cells of each pair, in order.

  valid `[B, L]` bool -> (cell ids `[B, per_pair]` int32 (0 where unused), used
  `[B, per_pair]` bool, number of True cells beyond `per_pair` `[]` int32).
  """
  cells = jax.vmap(lambda v: jnp.nonzero(v, size=per_pair, fill_value=0)[0])(valid)
  count = valid.sum(axis=1)
  used = jnp.arange(per_pair) < count[:, None]
  return cells.astype(jnp.int32), used, jnp.maximum(count - per_pair, 0).sum().astype(jnp.int32)


def upsample_patch_mask(mae_mask: jax.Array, scale: int) -> jax.Array:
  """`[B, p*p]` row-major patch mask -> `[B, p*scale, p*scale]` (square grid, as officially)."""
  p = int(round(mae_mask.shape[1] ** 0.5))
  if p * p != mae_mask.shape[1]:
    raise ValueError(f'MAE masks must cover a square grid of patches, got {mae_mask.shape[1]} '
                     'patches per image')
  grid = mae_mask.reshape(-1, p, p)
  return jnp.repeat(jnp.repeat(grid, scale, axis=1), scale, axis=2)


def _masked_region(mae_mask, patch_scale: int, mask, mask_scale: int, shape):
  """Float `[B, h, w]` = upsampled MAE mask x upsampled padding mask at one scale."""
  region = upsample_patch_mask(mae_mask, patch_scale).astype(jnp.float32)
  if region.shape[1:] != tuple(shape):
    raise ValueError(f'MAE mask grid upsampled x{patch_scale} is {region.shape[1:]}, the map '
                     f'is {tuple(shape)}: images must be square, a multiple of pretrain_patch_size')
  if mask is not None:
    pad = jnp.repeat(jnp.repeat(mask, mask_scale, axis=1), mask_scale, axis=2)
    region = region * pad.astype(jnp.float32)
  return region


class XoFTRPretrain(SharedStages):
  """XoFTR_Pretrain; `config` is the `config.model` node (uses `pretrain_patch_size`).

  The backbone, coarse transformer (with its position encoding, `transform`) and
  fine process are XoFTR's (`model.SharedStages`); this adds the mask tokens and
  `out_proj`.
  """

  def setup(self):
    super().setup()
    c = self.config
    d0, d1, d2 = c.resnet.block_dims
    init = nn.initializers.normal(0.02)
    self.mask_token_f = self.param('mask_token_f', init, (d0,))
    self.mask_token_m = self.param('mask_token_m', init, (d1,))
    self.mask_token_c = self.param('mask_token_c', init, (d2,))
    sub = c.resolution[1]
    self.out_proj = nn.Dense(sub * sub, use_bias=True, name='out_proj')

  def __call__(self, image0: jax.Array, image1: jax.Array, mae_mask0: jax.Array,
               mae_mask1: jax.Array, mask0: Optional[jax.Array] = None,
               mask1: Optional[jax.Array] = None, train: bool = True,
               masked_patches: Optional[int] = None) -> PretrainOutput:
    """image0/1 `[B, H, W, 1]` normalised images (`image*_norm`); mae_mask0/1
    `[B, P]` (1 = masked); mask0/1 optional coarse padding masks `[B, H/8, W/8]`.
    `masked_patches`: the most masked patches of one mask (static; None: no bound,
    a slot per cell; module docstring). With `train`, apply with
    `mutable=['batch_stats']`."""
    c = self.config
    stride_c = c.resolution[0]
    patch = c.pretrain_patch_size
    for name, img in (('image0', image0), ('image1', image1)):
      if img.ndim != 4 or img.shape[-1] != 1:
        raise ValueError(f'{name} must be [B, H, W, 1] (gray, NHWC), got shape {tuple(img.shape)}')
    if (mask0 is None) != (mask1 is None):
      raise ValueError('give both mask0 and mask1 or neither')
    if image0.shape[1:3] != image1.shape[1:3]:
      raise ValueError('the MIM windows pair cell i of image0 with cell i of image1 (square '
                       f'masks), so the images must have one size, got {image0.shape[1:3]} '
                       f'and {image1.shape[1:3]}')
    with jax.default_matmul_precision(c.matmul_precision):
      images = []
      for img, mae, mask in ((image0, mae_mask0, mask0), (image1, mae_mask1, mask1)):
        region = _masked_region(mae, patch, mask, stride_c, img.shape[1:3])
        images.append(img * (1.0 - region[..., None]))
      # One backbone batch of 2B (same sizes), as officially.
      b = image0.shape[0]
      feats = self.backbone(jnp.concatenate(images, axis=0), train)
      feats0, feats1 = tuple(f[:b] for f in feats), tuple(f[b:] for f in feats)

      tokens = (self.mask_token_c, self.mask_token_m, self.mask_token_f)
      masked, regions_c = [], []
      for feats, mae, mask in ((feats0, mae_mask0, mask0), (feats1, mae_mask1, mask1)):
        out = []
        for feat, token in zip(feats, tokens):
          stride = image0.shape[1] // feat.shape[1]
          region = _masked_region(mae, patch // stride, mask, stride_c // stride,
                                  feat.shape[1:3])[..., None]
          out.append(feat * (1.0 - region) + token * region)
          if stride == stride_c:      # the coarse cells to reconstruct
            regions_c.append(region[..., 0])
        masked.append(tuple(out))
      (fc0, fm0, ff0), (fc1, fm1, ff1) = masked

      ones = lambda f: jnp.ones(f.shape[:3], bool)
      m0 = (ones(fc0) if mask0 is None else mask0.astype(bool)).reshape(b, -1)
      m1 = (ones(fc1) if mask1 is None else mask1.astype(bool)).reshape(b, -1)
      t0, t1 = self.transform(fc0, fc1, m0, m1)

      in0, in1 = (r.reshape(b, -1) == 1 for r in regions_c)
      num_cells = in0.shape[1]
      num_patches = mae_mask0.shape[1]
      per_pair = num_cells
      if masked_patches is not None:
        per_pair = min(num_patches, 2 * masked_patches) * (num_cells // num_patches)
      if 0 < per_pair < num_cells:     # (no masked patch: no valid window either way)
        cells, used, num_dropped = window_slots(in0 | in1, per_pair)
        in0, in1 = (jnp.take_along_axis(r, cells, axis=1) & used for r in (in0, in1))
      else:
        cells = jnp.broadcast_to(jnp.arange(num_cells, dtype=jnp.int32), (b, num_cells))
        num_dropped = jnp.zeros((), jnp.int32)
      b_ids = jnp.repeat(jnp.arange(b, dtype=jnp.int32), per_pair)
      i_ids = cells.reshape(-1)
      in0, in1 = in0.reshape(-1), in1.reshape(-1)
      maps = lambda t, fc: t.reshape(fc.shape)
      win0, win1 = self.fine_process(
          (maps(t0, fc0), fc0, fm0, ff0), (maps(t1, fc1), fc1, fm1, ff1),
          b_ids, i_ids, i_ids, (fc0.shape[2], fc1.shape[2]), train=train)
      pred0, pred1 = self.out_proj(win0), self.out_proj(win1)
    return PretrainOutput(pred0=pred0, pred1=pred1, b_ids=b_ids, i_ids=i_ids, j_ids=i_ids,
                          valid=in0 | in1, ids_image0=in0, ids_image1=in1,
                          masked_image0=images[0][..., 0], masked_image1=images[1][..., 0],
                          num_dropped=num_dropped)


def build(config: ml_collections.ConfigDict) -> XoFTRPretrain:
  """The pretraining model for a full config (`configs/*.py`) or its `model` node."""
  model_cfg = config.model if 'model' in config else config
  return XoFTRPretrain(ml_collections.FrozenConfigDict(model_cfg))


def _init(net: XoFTRPretrain, rng: jax.Array) -> dict:
  size = net.config.pretrain_patch_size       # parameter shapes do not depend on it
  img = jnp.zeros((1, size, size, 1), jnp.float32)
  mae = jnp.ones((1, 1), jnp.float32)
  return net.init(rng, img, img, mae, mae, train=False)


def variable_shapes(net: XoFTRPretrain) -> dict:
  """Shapes/dtypes of the variables (`jax.ShapeDtypeStruct` tree), no compute."""
  return jax.eval_shape(functools.partial(_init, net), jax.random.PRNGKey(0))


def init_variables(net: XoFTRPretrain, rng: jax.Array) -> dict:
  """Freshly initialised variables (`params`, `batch_stats`), jit-compiled."""
  return jax.jit(_init, static_argnums=0)(net, rng)


def read_weights(path, net: XoFTRPretrain) -> dict:
  """Variables from an official XoFTR_Pretrain checkpoint (or a project `.npz`)."""
  return checkpoint.read_weights(path, variable_shapes(net))
