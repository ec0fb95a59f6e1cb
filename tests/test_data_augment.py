"""Pseudo-thermal augmentation: the deterministic core against the official fixture."""
import cv2
import numpy as np
import pytest

from xoftr_jax.data import augment
from xoftr_jax.data import io


@pytest.fixture(scope='module')
def ref(fixtures_dir):
  with np.load(fixtures_dir / 'augment.npz') as f:
    return dict(f)


def test_gray_conversion_matches(ref):
  np.testing.assert_array_equal(io.rgb_to_gray(ref['input_rgb']), ref['input_gray'])


def test_cosine_core_matches_fixture_exactly(ref):
  params = augment.PseudoThermalParams()
  assert params.w_0 == ref['w_0'] and params.w_r == ref['w_r'] and params.theta_r == ref['theta_r']
  for case, (z_phase, z_freq) in enumerate(ref['z']):
    out = augment.cosine_transform(ref['input_gray'], z_phase, z_freq)
    assert out.dtype == np.uint8 and out.shape == ref['input_gray'].shape
    np.testing.assert_array_equal(out, ref['output_gray'][case])
    # The official returns GRAY2RGB of it: three equal channels.
    np.testing.assert_array_equal(cv2.cvtColor(out, cv2.COLOR_GRAY2RGB), ref['output_rgb'][case])


def test_cosine_core_phase_and_frequency(ref):
  params = augment.PseudoThermalParams()
  phase = np.pi / 2 + ref['z'][:, 0] * params.theta_r
  w = params.w_0 + np.abs(ref['z'][:, 1]) * params.w_r
  np.testing.assert_allclose(phase, ref['phase'], rtol=0, atol=1e-15)
  np.testing.assert_allclose(w, ref['w'], rtol=0, atol=1e-15)
  cos = np.cos((ref['input_gray'] / 255 - 0.5) * w[1] + phase[1])
  np.testing.assert_array_equal(cos, ref['case1_cos'])


def test_official_global_draw_order(ref):
  """The official draws z1 (phase) then z2 (frequency) from np.random; with the
  legacy seed-0 stream the core reproduces its seeded output."""
  z_phase, z_freq = np.random.RandomState(0).randn(2)
  params = augment.PseudoThermalParams()
  np.testing.assert_allclose(np.pi / 2 + z_phase * params.theta_r, ref['seed0_phase'][0],
                             atol=1e-15)
  np.testing.assert_allclose(params.w_0 + abs(z_freq) * params.w_r, ref['seed0_w'][0], atol=1e-15)
  out = augment.cosine_transform(ref['input_gray'], z_phase, z_freq)
  np.testing.assert_array_equal(out, ref['seed0_output_rgb'][..., 0])


def test_generator_makes_it_reproducible(ref):
  a = augment.pseudo_thermal(ref['input_rgb'], np.random.default_rng(5))
  b = augment.pseudo_thermal(ref['input_rgb'], np.random.default_rng(5))
  c = augment.pseudo_thermal(ref['input_rgb'], np.random.default_rng(6))
  np.testing.assert_array_equal(a, b)
  assert a.shape == ref['input_gray'].shape and a.dtype == np.uint8
  assert np.mean(a != c) > 0.5
  # Min-max normalised before the uint8 truncation: spans [0, 255].
  assert a.min() == 0 and a.max() == 255


def test_full_augmentation_replays_its_draws(ref):
  """pseudo_thermal = HSV (p 0.9), blur (p 0.7), core, all from one generator."""
  rgb, params = ref['input_rgb'], augment.PseudoThermalParams()
  for seed in range(6):
    rng = np.random.default_rng(seed)
    expected = rgb
    if rng.random() < params.hsv_prob:
      shifts = [rng.uniform(*r) for r in (params.hue_shift, params.sat_shift, params.val_shift)]
      assert -90 <= shifts[0] <= 90 and all(-30 <= s <= 30 for s in shifts[1:])
      expected = augment.shift_hsv(expected, *shifts)
    if rng.random() < params.blur_prob:
      k = int(rng.choice(params.blur_sizes))
      assert k in (2, 4)
      expected = cv2.blur(expected, (k, k))
    expected = augment.cosine_transform(io.rgb_to_gray(expected), *rng.standard_normal(2))
    np.testing.assert_array_equal(augment.pseudo_thermal(rgb, np.random.default_rng(seed)),
                                  expected)


def test_shift_hsv_lookup_tables():
  """Hue wraps mod 180, saturation / value clip to [0, 255], then uint8 truncation."""
  rgb = np.random.default_rng(0).integers(0, 256, (8, 9, 3), dtype=np.uint8)
  hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV).astype(np.float64)
  shifted_hsv = np.stack([np.mod(hsv[..., 0] + 100.7, 180), np.clip(hsv[..., 1] - 20.5, 0, 255),
                          np.clip(hsv[..., 2] + 40.9, 0, 255)], -1).astype(np.uint8)
  np.testing.assert_array_equal(augment.shift_hsv(rgb, 100.7, -20.5, 40.9),
                                cv2.cvtColor(shifted_hsv, cv2.COLOR_HSV2RGB))
  # One hand-checked value: hue 170 + 100.7 = 270.7 -> mod 180 -> 90.
  pixel = cv2.cvtColor(np.array([[[170, 200, 200]]], np.uint8), cv2.COLOR_HSV2RGB)
  hue = cv2.cvtColor(augment.shift_hsv(pixel, 100.7, 0, 0), cv2.COLOR_RGB2HSV)[0, 0, 0]
  assert hue in (89, 90, 91)   # +-1 from the HSV <-> RGB round trip


def test_bad_input_is_named():
  with pytest.raises(ValueError, match='uint8 RGB'):
    augment.pseudo_thermal(np.zeros((4, 4), np.uint8), np.random.default_rng(0))
  assert not augment.cosine_transform(np.full((3, 3), 7, np.uint8), 0.1, 0.2).any()
