import math

import numpy as np

from xoftr_jax.position_encoding import sine_position_encoding


def test_matches_formula_beyond_the_official_256_cell_buffer():
  d, h, w = 16, 300, 7
  pe = sine_position_encoding(d, h, w)
  assert pe.shape == (h, w, d) and pe.dtype == np.float32
  y, x = np.mgrid[1:h + 1, 1:w + 1].astype(np.float64)
  div = np.exp(np.arange(0, d // 2, 2) * (-math.log(10000.0) / (d // 2)))
  for k, dk in enumerate(div):
    np.testing.assert_allclose(pe[..., 4 * k], np.sin(x * dk), atol=2e-5)
    np.testing.assert_allclose(pe[..., 4 * k + 1], np.cos(x * dk), atol=2e-5)
    np.testing.assert_allclose(pe[..., 4 * k + 2], np.sin(y * dk), atol=2e-5)
    np.testing.assert_allclose(pe[..., 4 * k + 3], np.cos(y * dk), atol=2e-5)


def test_prefix_of_a_larger_grid_is_the_smaller_grid():
  big = sine_position_encoding(32, 40, 50)
  np.testing.assert_array_equal(big[:10, :20], sine_position_encoding(32, 10, 20))
