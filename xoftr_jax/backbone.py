"""Stage 1: per-image normalisation and the ResNet feature pyramid (1/8, 1/4, 1/2)."""
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from xoftr_jax.layers import BatchNorm, conv


def normalize_image(image: jax.Array, eps: float = 1e-6) -> jax.Array:
  """`(x - mean) / (std + eps)` per image over H, W, as `XoFTR.forward` does.

  The std is the UNBIASED one (PyTorch's default) and the statistics include any
  zero padding. `image`: `[B, H, W, 1]`.
  """
  mean = jnp.mean(image, axis=(1, 2), keepdims=True)
  std = jnp.std(image, axis=(1, 2), keepdims=True, ddof=1)
  return (image - mean) / (std + eps)


class BasicBlock(nn.Module):
  planes: int
  stride: int

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    y = nn.relu(BatchNorm(name='bn1')(conv(self.planes, 3, 'conv1', self.stride)(x), train))
    y = BatchNorm(name='bn2')(conv(self.planes, 3, 'conv2')(y), train)
    if self.stride != 1:
      x = conv(self.planes, 1, 'downsample_0', self.stride)(x)
      x = BatchNorm(name='downsample_1')(x, train)
    return nn.relu(x + y)


class ResNet82(nn.Module):
  """The official `ResNet_8_2`: NHWC `[B, H, W, 1]` -> (1/8, 1/4, 1/2) maps.

  Returns `feat_c [B, H/8, W/8, D2]` (after the extra 1x1 `layer3_outconv`),
  `feat_m [B, H/4, W/4, D1]`, `feat_f [B, H/2, W/2, D0]` with
  `(D0, D1, D2) = block_dims`.
  """
  initial_dim: int
  block_dims: Sequence[int]

  @nn.compact
  def __call__(self, x: jax.Array, train: bool = False):
    x0 = nn.relu(BatchNorm(name='bn1')(conv(self.initial_dim, 7, 'conv1', 2)(x), train))
    feats = []
    y = x0
    for n, (dim, stride) in enumerate(zip(self.block_dims, (1, 2, 2)), start=1):
      y = BasicBlock(dim, stride, name=f'layer{n}_0')(y, train)
      y = BasicBlock(dim, 1, name=f'layer{n}_1')(y, train)
      feats.append(y)
    x1, x2, x3 = feats
    x3_out = conv(self.block_dims[2], 1, 'layer3_outconv')(x3)
    return x3_out, x2, x1
