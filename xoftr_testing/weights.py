"""Random model variables for tests, drawn on the host: no compiled `net.init`.

`model.init_variables` jit-compiles `net.init`, i.e. the whole forward pass,
only to produce random numbers; a test that needs some weights, not Flax's exact
draw, gets the same tree (shapes from `jax.eval_shape`) filled with numpy.
"""
import jax
import numpy as np

from xoftr_jax import model as model_lib

_ONES = ('scale', 'gamma', 'var')
_ZEROS = ('bias', 'mean', 'num_batches_tracked')


def random_variables(net: model_lib.XoFTR, seed: int = 0) -> dict:
  """Variables shaped as `model.init_variables(net, ...)`, as Flax's defaults draw them:
  kernels lecun-normal (std 1/sqrt(fan_in), fan_in = all but the last axis), biases and
  running means 0, scales and running variances 1, any other leaf N(0, 0.02)."""
  rng = np.random.default_rng(seed)

  def draw(path, leaf):
    name = path[-1].key
    if name in _ONES:
      return np.ones(leaf.shape, leaf.dtype)
    if name in _ZEROS:
      return np.zeros(leaf.shape, leaf.dtype)
    std = 1 / np.sqrt(np.prod(leaf.shape[:-1])) if name == 'kernel' else 0.02
    return (std * rng.standard_normal(leaf.shape)).astype(leaf.dtype)

  return jax.tree_util.tree_map_with_path(draw, model_lib.variable_shapes(net))
