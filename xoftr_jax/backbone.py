"""Stage 1: per-image normalisation and the ResNet feature pyramid (1/8, 1/4, 1/2)."""
from typing import Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from xoftr_jax.layers import BatchNorm, conv


def normalize_image(image: jax.Array, eps: float = 1e-6,
                    mask: Optional[jax.Array] = None) -> jax.Array:
  """`(x - mean) / (std + eps)` per image over H, W, as `XoFTR.forward` does.

  The std is the UNBIASED one (PyTorch's default) and the statistics include any
  zero padding. `image`: `[B, H, W, 1]`. With `mask` (`[B, H, W, 1]` bool, the
  valid pixels) the statistics are those of the valid pixels only and the
  rest is set to 0: the result inside equals that of the cropped image.
  """
  if mask is None:
    mean = jnp.mean(image, axis=(1, 2), keepdims=True)
    std = jnp.std(image, axis=(1, 2), keepdims=True, ddof=1)
    return (image - mean) / (std + eps)
  m = mask.astype(image.dtype)
  n = jnp.sum(m, axis=(1, 2), keepdims=True)
  mean = jnp.sum(image * m, axis=(1, 2), keepdims=True) / n
  var = jnp.sum(jnp.square((image - mean) * m), axis=(1, 2), keepdims=True) / (n - 1)
  return jnp.where(mask, (image - mean) / (jnp.sqrt(var) + eps), 0.0)


def _masked(x: jax.Array, mask: Optional[jax.Array]) -> jax.Array:
  """Zeroes `x [B, h, w, C]` outside `mask` (`[B, H, W, 1]`, subsampled to h x w)."""
  if mask is None:
    return x
  step = mask.shape[1] // x.shape[1]
  return x * mask[:, ::step, ::step]


class BasicBlock(nn.Module):
  planes: int
  stride: int

  @nn.compact
  def __call__(self, x: jax.Array, train: bool, mask: Optional[jax.Array] = None) -> jax.Array:
    y = nn.relu(BatchNorm(name='bn1')(conv(self.planes, 3, 'conv1', self.stride)(x), train))
    y = BatchNorm(name='bn2')(conv(self.planes, 3, 'conv2')(_masked(y, mask)), train)
    if self.stride != 1:
      x = conv(self.planes, 1, 'downsample_0', self.stride)(x)
      x = BatchNorm(name='downsample_1')(x, train)
    return _masked(nn.relu(x + y), mask)


class ResNet82(nn.Module):
  """The official `ResNet_8_2`: NHWC `[B, H, W, 1]` -> (1/8, 1/4, 1/2) maps.

  Returns `feat_c [B, H/8, W/8, D2]` (after the extra 1x1 `layer3_outconv`),
  `feat_m [B, H/4, W/4, D1]`, `feat_f [B, H/2, W/2, D0]` with
  `(D0, D1, D2) = block_dims`.

  `mask` (`[B, H, W, 1]` bool, a top-left valid region whose sides are
  multiples of 8) zeroes every map outside it before each convolution, so the
  padding acts as the convolutions' zero padding: inside, the maps equal those
  of the cropped image (used for size bucketing).
  """
  initial_dim: int
  block_dims: Sequence[int]

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False, mask: Optional[jax.Array] = None):
    x0 = nn.relu(BatchNorm(name='bn1')(conv(self.initial_dim, 7, 'conv1', 2)(x), train))
    feats = []
    y = _masked(x0, mask)
    for n, (dim, stride) in enumerate(zip(self.block_dims, (1, 2, 2)), start=1):
      y = BasicBlock(dim, stride, name=f'layer{n}_0')(y, train, mask)
      y = BasicBlock(dim, 1, name=f'layer{n}_1')(y, train, mask)
      feats.append(y)
    x1, x2, x3 = feats
    x3_out = conv(self.block_dims[2], 1, 'layer3_outconv')(x3)
    return x3_out, x2, x1
