"""The plain-PyTorch deformable convolution used by the ALIKED peer.

Runs only where PyTorch is installed (the peers' environment); the project
itself never needs it.
"""
import numpy as np
import pytest

torch = pytest.importorskip('torch')
standin = pytest.importorskip('xoftr_testing.torchvision_standin')


def _naive_deform_conv(x, offset, weight, bias, padding):
  """Direct loop over the definition: bilinear taps, zeros outside."""
  b, c, h, w = x.shape
  out_c, _, kh, kw = weight.shape
  ho, wo = offset.shape[2:]
  out = np.zeros((b, out_c, ho, wo))

  def sample(img, y, x_):
    value = np.zeros(c)
    y0, x0 = int(np.floor(y)), int(np.floor(x_))
    for yy, wy in ((y0, y0 + 1 - y), (y0 + 1, y - y0)):
      for xx, wx in ((x0, x0 + 1 - x_), (x0 + 1, x_ - x0)):
        if 0 <= yy < h and 0 <= xx < w:
          value += wy * wx * img[:, yy, xx]
    return value

  for n in range(b):
    for i in range(ho):
      for j in range(wo):
        acc = np.zeros(out_c)
        for ky in range(kh):
          for kx in range(kw):
            k = ky * kw + kx
            y = i - padding + ky + offset[n, 2 * k, i, j]
            x_ = j - padding + kx + offset[n, 2 * k + 1, i, j]
            acc += weight[:, :, ky, kx] @ sample(x[n], y, x_)
        out[n, :, i, j] = acc + bias
  return out


def test_deform_conv_matches_the_definition():
  rng = np.random.default_rng(0)
  x = rng.normal(size=(1, 3, 6, 7))
  weight = rng.normal(size=(4, 3, 3, 3))
  bias = rng.normal(size=4)
  offset = rng.normal(scale=1.5, size=(1, 18, 6, 7))  # Some taps fall outside.
  got = standin.deform_conv2d(torch.tensor(x), torch.tensor(offset), torch.tensor(weight),
                              torch.tensor(bias), padding=(1, 1))
  np.testing.assert_allclose(got.numpy(), _naive_deform_conv(x, offset, weight, bias, 1),
                             rtol=1e-9, atol=1e-9)


def test_zero_offsets_give_a_plain_convolution():
  x = torch.randn(2, 5, 9, 8, dtype=torch.float64)
  weight = torch.randn(6, 5, 3, 3, dtype=torch.float64)
  offset = torch.zeros(2, 18, 9, 8, dtype=torch.float64)
  np.testing.assert_allclose(standin.deform_conv2d(x, offset, weight, padding=(1, 1)).numpy(),
                             torch.nn.functional.conv2d(x, weight, padding=1).numpy(),
                             rtol=1e-10, atol=1e-10)
