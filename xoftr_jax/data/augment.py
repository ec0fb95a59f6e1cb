"""Pseudo-thermal augmentation (the official `RGBThermalAug`), numpy + OpenCV.

Official order on a uint8 RGB image: HueSaturationValue (p 0.9, hue shift
U(-90, 90), saturation and value shifts U(-30, 30)), Blur (p 0.7, box filter
of size 2 or 4), RGB2GRAY, `x = gray / 255 - 0.5`, a randomized cosine
`cos(x * w + phase)` with `phase = pi/2 + z1 * pi/2`, `w = 2pi/3 + |z2| * pi/2`
(z1, z2 standard normal), min-max to [0, 255] and truncation to uint8.

Deliberate difference: the official code draws HSV/blur from Python's
`random` (inside albumentations 0.5.1) and z1, z2 from the global
`np.random`; here every draw comes from one `numpy.random.Generator` passed
in, so a pipeline seeded per example is reproducible whatever the worker
count. With the same z1, z2 the cosine core is bit-exact with the official
one (tested against `augment.npz`).
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from xoftr_jax.data import io


@dataclasses.dataclass(frozen=True)
class PseudoThermalParams:
  """The official `RGBThermalAug` constants."""
  hsv_prob: float = 0.9
  hue_shift: tuple[float, float] = (-90.0, 90.0)
  sat_shift: tuple[float, float] = (-30.0, 30.0)
  val_shift: tuple[float, float] = (-30.0, 30.0)
  blur_prob: float = 0.7
  # albumentations 0.5.1 `Blur(blur_limit=(2, 4))` picks from arange(2, 5, 2).
  blur_sizes: tuple[int, ...] = (2, 4)
  w_0: float = np.pi * 2 / 3
  w_r: float = np.pi / 2
  theta_r: float = np.pi / 2


def shift_hsv(rgb: np.ndarray, hue: float, sat: float, val: float) -> np.ndarray:
  """albumentations 0.5.1 `shift_hsv` on uint8 RGB `[H, W, 3]` (float shifts).

  Look-up tables `mod(i + hue, 180)` and `clip(i + s, 0, 255)`, cast to uint8
  (truncation), applied in OpenCV's 8-bit HSV.
  """
  hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
  lut_in = np.arange(256, dtype=np.int16)
  luts = (np.mod(lut_in + hue, 180), np.clip(lut_in + sat, 0, 255),
          np.clip(lut_in + val, 0, 255))
  channels = [cv2.LUT(hsv[..., c], lut.astype(np.uint8)) for c, lut in enumerate(luts)]
  return cv2.cvtColor(np.stack(channels, axis=-1), cv2.COLOR_HSV2RGB)


def cosine_transform(gray: np.ndarray, z_phase: float, z_freq: float,
                     params: PseudoThermalParams = PseudoThermalParams()) -> np.ndarray:
  """The deterministic core: uint8 gray `[H, W]` -> uint8 pseudo-thermal `[H, W]`.

  `z_phase`, `z_freq` are the two standard-normal draws (official order).
  """
  phase = np.pi / 2 + z_phase * params.theta_r
  w = params.w_0 + np.abs(z_freq) * params.w_r
  image = np.cos((gray / 255 - 0.5) * w + phase)
  lo, hi = image.min(), image.max()
  if hi == lo:
    # A constant image: the official min-max divides by zero (NaN -> uint8 is
    # undefined); return black instead.
    return np.zeros(gray.shape, np.uint8)
  return ((image - lo) / (hi - lo) * 255).astype(np.uint8)


def pseudo_thermal(rgb: np.ndarray, rng: np.random.Generator,
                   params: PseudoThermalParams = PseudoThermalParams()) -> np.ndarray:
  """Full augmentation: uint8 RGB `[H, W, 3]` -> uint8 pseudo-thermal gray `[H, W]`.

  The official returns GRAY2RGB of the result, which its loader turns back to
  gray with RGB2GRAY; both are the identity on equal channels, so the gray
  image is returned directly.
  """
  if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
    raise ValueError(f'pseudo_thermal expects uint8 RGB [H, W, 3], got {rgb.dtype} {rgb.shape}')
  if rng.random() < params.hsv_prob:
    rgb = shift_hsv(rgb, rng.uniform(*params.hue_shift), rng.uniform(*params.sat_shift),
                    rng.uniform(*params.val_shift))
  if rng.random() < params.blur_prob:
    ksize = int(rng.choice(params.blur_sizes))
    rgb = cv2.blur(rgb, (ksize, ksize))
  z_phase, z_freq = rng.standard_normal(2)
  return cosine_transform(io.rgb_to_gray(rgb), z_phase, z_freq, params)


@dataclasses.dataclass(frozen=True)
class PhotometricParams:
  """Random photometric changes of one gray image (not in the official recipe).

  Each change is applied with its probability, in this order: gamma, contrast
  and brightness, Gaussian blur, Gaussian noise. Polarity inversion (white-hot
  <-> black-hot thermal) is drawn separately for the thermal side only
  (`photometric(..., invert_prob=...)`).
  """
  gamma_prob: float = 0.5
  gamma: tuple[float, float] = (0.6, 1.6)            # log-uniform
  contrast_prob: float = 0.5
  contrast: tuple[float, float] = (0.6, 1.4)
  brightness: tuple[float, float] = (-25.0, 25.0)    # grey levels
  blur_prob: float = 0.3
  blur_sigma: tuple[float, float] = (0.4, 1.6)       # pixels
  noise_prob: float = 0.3
  noise_std: tuple[float, float] = (1.0, 8.0)        # grey levels


def photometric(gray: np.ndarray, rng: np.random.Generator,
                params: PhotometricParams = PhotometricParams(),
                invert_prob: float = 0.0) -> np.ndarray:
  """uint8 gray `[H, W]` -> uint8 gray `[H, W]` with random photometric changes."""
  if gray.ndim != 2 or gray.dtype != np.uint8:
    raise ValueError(f'photometric expects uint8 gray [H, W], got {gray.dtype} {gray.shape}')
  x = gray.astype(np.float32)
  if rng.random() < params.gamma_prob:
    gamma = float(np.exp(rng.uniform(*np.log(params.gamma))))
    x = 255.0 * (x / 255.0) ** gamma
  if rng.random() < params.contrast_prob:
    contrast, brightness = rng.uniform(*params.contrast), rng.uniform(*params.brightness)
    x = (x - x.mean()) * contrast + x.mean() + brightness
  if rng.random() < params.blur_prob:
    x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(*params.blur_sigma)))
  if rng.random() < params.noise_prob:
    x = x + rng.normal(0.0, rng.uniform(*params.noise_std), x.shape).astype(np.float32)
  if invert_prob and rng.random() < invert_prob:
    x = 255.0 - x
  return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def featureless_image(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
  """A uint8 `[H, W]` image with nothing to match: constant, white noise or a smooth ramp."""
  kind = int(rng.integers(3))
  if kind == 0:
    return np.full(shape, rng.integers(256), np.uint8)
  if kind == 1:
    return rng.integers(0, 256, shape, dtype=np.uint8)
  h, w = shape
  angle = rng.uniform(0, 2 * np.pi)
  ramp = np.cos(angle) * np.arange(w)[None] / max(w, 1) + np.sin(angle) * np.arange(h)[:, None] / max(h, 1)
  ramp = (ramp - ramp.min()) / max(np.ptp(ramp), 1e-6)
  return (ramp * rng.uniform(40, 255) + rng.uniform(0, 40)).clip(0, 255).astype(np.uint8)
