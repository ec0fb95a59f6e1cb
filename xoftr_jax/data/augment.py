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
