"""Image reading, resizing, padding and masks, as the official loaders do them.

The official `read_megadepth_gray` / `read_pretrain_gray` / `read_vistir_gray`
all share one recipe, ported here once: read (gray, or colour when an
augmentation needs it), resize the longer side to `resize` (`int(round())`),
floor both sides to a multiple of `df`, `cv2.resize` (INTER_LINEAR), zero pad
bottom-right to a square, divide by 255 in float32.
"""
from __future__ import annotations

import os

import cv2
import numpy as np


def read_image(path: str | os.PathLike, color: bool = False) -> np.ndarray:
  """Reads `path` as uint8 gray `[H, W]` (IMREAD_GRAYSCALE) or RGB `[H, W, 3]`."""
  flag = cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE
  image = cv2.imread(os.fspath(path), flag)
  if image is None:
    raise FileNotFoundError(f'cannot read image {os.fspath(path)!r} (missing or not an image)')
  return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if color else image


def rgb_to_gray(rgb: np.ndarray) -> np.ndarray:
  """uint8 RGB `[H, W, 3]` -> uint8 gray `[H, W]` (cv2 RGB2GRAY)."""
  return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def resized_wh(w: int, h: int, resize: int | None, df: int | None) -> tuple[int, int]:
  """Official `get_resized_wh` then `get_divisible_wh`: (w_new, h_new)."""
  if resize is not None:
    scale = resize / max(h, w)
    w, h = int(round(w * scale)), int(round(h * scale))
  if df is not None:
    w, h = int(w // df * df), int(h // df * df)
  return w, h


def pad_bottom_right(array: np.ndarray, size: int) -> np.ndarray:
  """Zero pads a 2-D `array` `[h, w]` to `[size, size]`, content top-left."""
  if array.ndim != 2:
    raise ValueError(f'pad_bottom_right expects a 2-D array, got shape {array.shape}')
  if size < max(array.shape):
    raise ValueError(f'cannot pad an array of shape {array.shape} to {size}x{size}')
  padded = np.zeros((size, size), array.dtype)
  padded[:array.shape[0], :array.shape[1]] = array
  return padded


def normalize_image(image: np.ndarray) -> np.ndarray:
  """Official `read_pretrain_gray` normalisation of an UNPADDED float32 image.

  `(x - mean) / (std + 1e-6)` with numpy's biased std (ddof 0), float32.
  """
  return (image - image.mean()) / (image.std() + 1e-6)


def prepare_gray(gray: np.ndarray, *, resize: int | None, df: int | None, pad: bool,
                 coarse_stride: int, with_norm: bool = False) -> dict[str, np.ndarray]:
  """Resizes / pads one uint8 gray image `[h, w]` into the batch fields.

  Returns `image` float32 `[H, W]` (u8/255, zero padded), `pixel_mask` bool
  `[H, W]`, `mask` bool `[H/s, W/s]` (`pixel_mask[::s, ::s]`, the official
  nearest 1/8 interpolation), `scale` float32 `[2]` = (w/w_new, h/h_new) and,
  with `with_norm`, `image_norm` float32 `[H, W]` (normalised before padding).
  Without `pad`, `[H, W]` is the resized size and the masks are all True.
  """
  if gray.ndim != 2 or gray.dtype != np.uint8:
    raise ValueError(f'prepare_gray expects uint8 [h, w], got {gray.dtype} {gray.shape}')
  h, w = gray.shape
  w_new, h_new = resized_wh(w, h, resize, df)
  if w_new <= 0 or h_new <= 0:
    raise ValueError(f'image of size {w}x{h} resizes to an empty {w_new}x{h_new}')
  gray = cv2.resize(gray, (w_new, h_new))
  image = gray.astype(np.float32) / 255
  fields = {'scale': np.array([w / w_new, h / h_new], np.float32)}
  pixel_mask = np.ones((h_new, w_new), bool)
  norm = normalize_image(image) if with_norm else None
  if pad:
    size = max(h_new, w_new)
    image, pixel_mask = pad_bottom_right(image, size), pad_bottom_right(pixel_mask, size)
    norm = pad_bottom_right(norm, size) if with_norm else None
  fields.update(image=image, pixel_mask=pixel_mask,
                mask=np.ascontiguousarray(pixel_mask[::coarse_stride, ::coarse_stride]))
  if with_norm:
    fields['image_norm'] = norm
  return fields


def pair_fields(fields0: dict[str, np.ndarray], fields1: dict[str, np.ndarray]) -> dict:
  """Merges two `prepare_gray` results: `image` -> `image0`, `image_norm` -> `image0_norm`."""
  def name(key, i):
    return f'image{i}_norm' if key == 'image_norm' else f'{key}{i}'
  out = {name(k, 0): v for k, v in fields0.items()}
  out.update({name(k, 1): v for k, v in fields1.items()})
  return out
