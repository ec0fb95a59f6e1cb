"""Small building blocks shared by the stages, with PyTorch numerics.

PyTorch and Flax differ in a few defaults that matter for parity: LayerNorm
epsilon (1e-5 vs 1e-6) and its variance formula, and BatchNorm's running
variance (PyTorch updates it with the *unbiased* batch variance and uses a
momentum of 0.1 on the new value). The modules here follow PyTorch.
"""
import contextlib
import contextvars
from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

# Operand dtypes of the matmuls and convolutions being traced (None: as given,
# float32); set by `precision_policy`.
_MATMUL_DTYPE = contextvars.ContextVar('xoftr_matmul_dtype', default=None)
_CONV_DTYPE = contextvars.ContextVar('xoftr_conv_dtype', default=None)


def _dtype(name: Optional[str]):
  if name in (None, 'float32'):
    return None
  if name != 'bfloat16':
    raise ValueError(f"compute dtypes are 'float32' or 'bfloat16', got {name!r}")
  return jnp.bfloat16


@contextlib.contextmanager
def precision_policy(matmul_dtype: Optional[str] = None, conv_dtype: Optional[str] = None):
  """While tracing inside it, `dense` (matmul_dtype) and `conv` (conv_dtype)
  layers cast their operands to 'bfloat16' and return float32 (float32
  accumulation). Everything else stays float32: softmaxes, normalisations,
  sums, and the attention / similarity products (batched contractions, a small
  share of the FLOPs, and on CPU XLA's batched-dot kernel has no bfloat16).
  None / 'float32': plain float32.
  """
  tokens = _MATMUL_DTYPE.set(_dtype(matmul_dtype)), _CONV_DTYPE.set(_dtype(conv_dtype))
  try:
    yield
  finally:
    _MATMUL_DTYPE.reset(tokens[0])
    _CONV_DTYPE.reset(tokens[1])


def _cast(var, *operands):
  dtype = var.get()
  return operands if dtype is None else tuple(o.astype(dtype) for o in operands)


def mixed_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None,
                      **kwargs):
  """`lax.dot_general` under `precision_policy` (the `nn.Dense` hook)."""
  if _MATMUL_DTYPE.get() is not None:
    lhs, rhs = _cast(_MATMUL_DTYPE, lhs, rhs)
    preferred_element_type = jnp.float32
  return jax.lax.dot_general(lhs, rhs, dimension_numbers, precision=precision,
                             preferred_element_type=preferred_element_type, **kwargs)


def mixed_conv_general_dilated(lhs, rhs, *args, **kwargs):
  """`lax.conv_general_dilated` under `precision_policy` (the `nn.Conv` hook)."""
  if _CONV_DTYPE.get() is not None:
    lhs, rhs = _cast(_CONV_DTYPE, lhs, rhs)
    kwargs['preferred_element_type'] = jnp.float32
  return jax.lax.conv_general_dilated(lhs, rhs, *args, **kwargs)


def layer_norm(name: str) -> nn.LayerNorm:
  """`torch.nn.LayerNorm` numerics: eps 1e-5, two-pass variance."""
  return nn.LayerNorm(epsilon=1e-5, use_fast_variance=False, name=name)


def dense(features: int, name: str, use_bias: bool = False) -> nn.Dense:
  return nn.Dense(features, use_bias=use_bias, name=name, dot_general=mixed_dot_general)


def conv(features: int, kernel: int, name: str, stride: int = 1,
         groups: int = 1) -> nn.Conv:
  """Bias-free NHWC convolution with PyTorch's symmetric `kernel // 2` padding."""
  pad = kernel // 2
  return nn.Conv(features, (kernel, kernel), strides=(stride, stride),
                 padding=((pad, pad), (pad, pad)), feature_group_count=groups,
                 use_bias=False, name=name, conv_general_dilated=mixed_conv_general_dilated)


class BatchNorm(nn.Module):
  """`torch.nn.BatchNorm2d` over the channel (last) axis of NHWC inputs.

  Training mode normalises with the biased batch variance and updates the
  running statistics as PyTorch does: `r = (1 - momentum) r + momentum s`, with
  the unbiased variance for `s`. With `axis_name`, batch statistics are
  averaged over that mapped/sharded axis (SyncBN).
  """
  momentum: float = 0.1
  epsilon: float = 1e-5
  axis_name: Optional[str] = None

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    c = x.shape[-1]
    scale = self.param('scale', nn.initializers.ones, (c,))
    bias = self.param('bias', nn.initializers.zeros, (c,))
    mean_ra = self.variable('batch_stats', 'mean', jnp.zeros, (c,))
    var_ra = self.variable('batch_stats', 'var', jnp.ones, (c,))
    count = self.variable('batch_stats', 'num_batches_tracked',
                          lambda: jnp.zeros((), jnp.int32))
    if not train:
      mean, var = mean_ra.value, var_ra.value
    else:
      axes = tuple(range(x.ndim - 1))
      n = 1
      for a in axes:
        n *= x.shape[a]
      mean = jnp.mean(x, axes)
      if self.axis_name is not None:
        mean = jax.lax.pmean(mean, self.axis_name)
        n = n * jax.lax.psum(1, self.axis_name)
      # Two-pass variance around the (global) mean, as PyTorch computes it.
      var = jnp.mean(jnp.square(x - mean), axes)
      if self.axis_name is not None:
        var = jax.lax.pmean(var, self.axis_name)
      if not self.is_initializing():
        m = self.momentum
        mean_ra.value = (1 - m) * mean_ra.value + m * mean
        var_ra.value = (1 - m) * var_ra.value + m * var * (n / max(n - 1, 1))
        count.value = count.value + 1
    inv = jax.lax.rsqrt(var + self.epsilon)
    return (x - mean) * (inv * scale) + bias


class Mlp(nn.Module):
  """Linear -> activation -> Linear, both with bias (the window-attention MLP)."""
  hidden: int
  out: int

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    x = dense(self.hidden, 'fc1', use_bias=True)(x)
    x = nn.gelu(x, approximate=False)
    return dense(self.out, 'fc2', use_bias=True)(x)
