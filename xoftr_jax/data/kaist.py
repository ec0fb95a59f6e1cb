"""KAIST multispectral visible/LWIR frame pairs for MIM pretraining.

The official `PretrainDataset`: every folder under `root` that holds both a
`visible/` and an `lwir/` sub-folder (KAIST: `setXX/VYYY/{visible,lwir}/*.jpg`)
is one video; its sorted frames are split by position, the first 90% for
'train' and the last 10% for 'val', and every `frame_gap`-th frame gives one
pair (visible frame i, LWIR frame i; KAIST is pixel-aligned, so `H_0to1` is
the identity). Images are read gray, resized (longer side 640), zero padded
to a square, and normalised as `read_pretrain_gray` does. MIM masks follow
`_gen_random_mask` (patch 64, ratio 0.5, margins [0, 0.4, 0, 0]: the margin
patches are never masked, so masking happens in the top region).

Deliberate differences: the official code swaps the pair order at random when
it builds the list (unseeded) and again per item in training, and shuffles
the list with Python's `random`; here the list is sorted and deterministic,
the pair order is swapped with probability 0.5 from the example's generator
(in every split), and the pipeline shuffles. The masks are drawn per example
from the same generator instead of torch's global / validation generator, so a
validation loader with a fixed seed gives the same masks every time.
"""
from __future__ import annotations

import glob
import os

import numpy as np

from xoftr_jax.data import io
from xoftr_jax.data import sources

_SPLIT_RANGES = {'train': (0.0, 0.9), 'val': (0.9, 1.0)}


def masked_patch_count(num_patches: int, mask_ratio: float,
                       margins: tuple[float, float, float, float]) -> int:
  """How many of `num_patches` patches `mim_mask` masks: always exactly this many."""
  keep = int(num_patches * (1 - mask_ratio * (1 - sum(margins))))
  return num_patches - min(max(keep, 0), num_patches)


def mim_mask(size: int, patch_size: int, mask_ratio: float,
             margins: tuple[float, float, float, float],
             rng: np.random.Generator) -> np.ndarray:
  """Random MAE patch mask `[L]` float32 (1 = masked), L = (size // patch)^2, row-major.

  `margins` (up, bottom, left, right) are fractions of the patch rows / cols
  that are never masked; `int(L * (1 - ratio * (1 - sum(margins))))` patches
  are kept, as the official `_gen_random_mask`.
  """
  side = size // patch_size
  if side == 0:
    raise ValueError(f'image size {size} is smaller than the MIM patch size {patch_size}')
  num = side * side
  len_keep = num - masked_patch_count(num, mask_ratio, margins)
  up, bottom, left, right = (int(m * side) for m in margins)
  noise = rng.random((side, side))
  noise[:up] = 0
  noise[side - bottom:side] = 0  # `side - 0:side` is empty, unlike `-0:`.
  noise[:, :left] = 0
  noise[:, side - right:side] = 0
  order = np.argsort(noise.ravel(), kind='stable')
  mask = np.ones(num, np.float32)
  mask[order[:len_keep]] = 0
  return mask


def find_videos(root: str) -> list[tuple[str, list[str], list[str]]]:
  """(folder, sorted visible frames, sorted LWIR frames) of every KAIST video under `root`."""
  videos = []
  for folder, subfolders, _ in os.walk(root):
    subfolders.sort()  # Deterministic walk order.
    if 'visible' in subfolders and 'lwir' in subfolders:
      visible = sorted(glob.glob(os.path.join(folder, 'visible', '*.jpg')))
      lwir = sorted(glob.glob(os.path.join(folder, 'lwir', '*.jpg')))
      if len(visible) != len(lwir):
        raise ValueError(f'{folder}: {len(visible)} visible vs {len(lwir)} lwir frames')
      videos.append((folder, visible, lwir))
  if not videos:
    raise ValueError(f'no KAIST video (a folder with visible/ and lwir/) under {root!r}')
  return videos


class KaistPretrain(sources.Source):
  """KAIST visible/LWIR pairs with MIM masks (the pretraining format)."""

  name = 'KAIST'

  def __init__(self, root: str, split: str = 'train', frame_gap: int = 2,
               resize: int = 640, df: int | None = 8, patch_size: int = 64,
               mask_ratio: float = 0.5, margins: tuple[float, ...] = (0.0, 0.4, 0.0, 0.0),
               coarse_stride: int = 8):
    if split not in _SPLIT_RANGES:
      raise ValueError(f'KAIST split must be one of {sorted(_SPLIT_RANGES)}, got {split!r}')
    if len(margins) != 4:
      raise ValueError(f'margins must be (up, bottom, left, right), got {margins}')
    self.root = root
    # Padding is required: the official asserts it and the MIM masks assume squares.
    self.options = sources.ImageOptions(resize, df, True, coarse_stride)
    self.patch_size, self.mask_ratio, self.margins = patch_size, mask_ratio, tuple(margins)
    start, end = _SPLIT_RANGES[split]
    self.pairs = []
    for _, visible, lwir in find_videos(root):
      n = len(visible)
      for i in range(int(start * n), int(end * n), frame_gap):
        self.pairs.append((visible[i], lwir[i]))
    if not self.pairs:
      raise ValueError(f'KAIST {split}: no frame pairs under {root!r}')

  def __len__(self) -> int:
    return len(self.pairs)

  @property
  def signature(self) -> sources.Signature:
    return sources.Signature(sources.WARP_HOMOGRAPHY, mim=True,
                             image_size=self.options.image_size)

  def load(self, index: int, rng: np.random.Generator) -> dict:
    paths = self.pairs[self._check_index(index)]
    if rng.random() < 0.5:
      paths = paths[::-1]
    example = io.pair_fields(*(self.options.prepare(io.read_image(p), with_norm=True)
                               for p in paths))
    size = example['image0'].shape[0]
    for side in (0, 1):
      example[f'mae_mask{side}'] = mim_mask(size, self.patch_size, self.mask_ratio,
                                            self.margins, rng)
    video = os.path.relpath(os.path.dirname(os.path.dirname(paths[0])), self.root)
    names = [os.path.join(os.path.basename(os.path.dirname(p)), os.path.basename(p))
             for p in paths]
    example.update(H_0to1=np.eye(3, dtype=np.float32), warp_kind=np.int32(sources.WARP_HOMOGRAPHY),
                   pair_id=sources.make_pair_id(self.name, video, *names), dataset_name=self.name)
    return example
