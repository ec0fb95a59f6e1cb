"""tools/benchmark_conv.py: every formulation it times computes the same convolution."""
import jax.numpy as jnp
import numpy as np
import pytest


@pytest.mark.parametrize('name', ['taps_out', 'rows_out'])
def test_shifted_dot_formulations_equal_the_convolution(load_tool, name):
  tool = load_tool('benchmark_conv')
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.standard_normal((1, 6, 7, 4)), jnp.float32)
  w = jnp.asarray(rng.standard_normal((3, 3, 4, 5)), jnp.float32)
  want = tool.conv(x, w, jnp.float32)
  got = getattr(tool, name)(x, w)
  assert got.shape == want.shape == (1, 6, 7, 5)
  np.testing.assert_allclose(got, want, rtol=0, atol=0.01 * float(jnp.abs(want).max()))
  # A wrong tap order would be far off: transposing the kernel's spatial axes breaks it.
  assert float(jnp.abs(getattr(tool, name)(x, w.transpose(1, 0, 2, 3)) - want).max()) > 0.2
