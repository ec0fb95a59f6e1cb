"""Any folder of visible images: homography pairs with one pseudo-thermal view.

Every image under `root` (recursively, sorted; `include` filters the relative
paths with an fnmatch pattern) gives one pair: the visible
image and its copy, one of them (chosen at random, as the official
`random_switch`) passed through the pseudo-thermal augmentation, and the copy
(image1) warped by a random homography returned as `H_0to1`. The augmentation
runs before the warp so the black warp border stays black. For users without
depth or poses.
"""
from __future__ import annotations

import fnmatch
import os

import numpy as np

from xoftr_jax.data import augment as augment_lib
from xoftr_jax.data import io
from xoftr_jax.data import pairs
from xoftr_jax.data import sources


def find_images(root: str, include: str | None = None) -> list[str]:
  """Sorted paths of all images under `root` (recursive).

  `include`: an fnmatch pattern on the path relative to `root` (`/`-separated),
  e.g. `'*/*/visible/*'` keeps only the visible images of METU-VisTIR.
  """
  found = sorted(os.path.join(folder, f) for folder, _, files in os.walk(root) for f in files
                 if f.lower().endswith(pairs.IMAGE_EXTENSIONS))
  if include is not None:
    found = [p for p in found
             if fnmatch.fnmatchcase(os.path.relpath(p, root).replace(os.sep, '/'), include)]
  if not found:
    what = f'matching {include!r} ' if include is not None else ''
    raise ValueError(f'no images ({", ".join(pairs.IMAGE_EXTENSIONS)}) {what}under {root!r}')
  return found


class ImageFolder(sources.Source):
  """Single visible images -> (visible, warped pseudo-thermal) pairs or the reverse."""

  name = 'ImageFolder'

  def __init__(self, root: str, augment: str | None = 'pseudo_thermal',
               resize: int | None = 640, df: int | None = 8, pad: bool = True,
               scale_range=(0.8, 1.2), perspective_range=(-0.15, 0.15),
               rotation_range_deg=(-15.0, 15.0), coarse_stride: int = 8, name: str | None = None,
               include: str | None = None, geometry: dict | None = None,
               photometric: bool = False, thermal_invert_prob: float = 0.0,
               negative_prob: float = 0.0, crop_prob: float = 0.0,
               same_scene_share: float = 0.0):
    if augment not in (None, 'pseudo_thermal'):
      raise ValueError(f"ImageFolder augment must be None or 'pseudo_thermal', got {augment!r}")
    self.root = root
    self.name = name or os.path.basename(os.path.normpath(root))
    self.augment = augment
    self.options = sources.ImageOptions(resize, df, pad, coarse_stride)
    self.families = sources.homography_families(geometry, scale_range, perspective_range,
                                                rotation_range_deg)
    self.pair_augment = sources.PairAugment.from_config(
        photometric, thermal_invert_prob, negative_prob, crop_prob, same_scene_share)
    self.paths = find_images(root, include)

  def __len__(self) -> int:
    return len(self.paths)

  @property
  def signature(self) -> sources.Signature:
    return sources.Signature(sources.WARP_HOMOGRAPHY, image_size=self.options.image_size)

  def load(self, index: int, rng: np.random.Generator) -> dict:
    path = self.paths[self._check_index(index)]
    rgb = io.read_image(path, color=True)
    grays = [io.rgb_to_gray(rgb)] * 2
    thermal_side = 1
    if self.augment is not None:
      thermal_side = int(rng.integers(2))
      grays[thermal_side] = augment_lib.pseudo_thermal(rgb, rng)
    example = sources.homography_example(
        *grays, rng, self.families, self.options, self.pair_augment, thermal_side,
        unrelated=lambda: self._unrelated_image(index, rng, thermal=thermal_side == 1
                                                and self.augment is not None))
    name = os.path.relpath(path, self.root)
    example.update(pair_id=sources.make_pair_id(self.name, 'single', name, name),
                   dataset_name=self.name)
    return example

  def _unrelated_image(self, index: int, rng: np.random.Generator,
                       thermal: bool = False) -> np.ndarray:
    """Another image of the folder, in gray, rendered pseudo-thermal if `thermal` (the
    modality of the image1 it replaces; negatives)."""
    if len(self.paths) == 1:
      raise ValueError(f'{self.name}: negatives need a second image')
    other = (index + 1 + int(rng.integers(len(self.paths) - 1))) % len(self.paths)
    if thermal:
      return augment_lib.pseudo_thermal(io.read_image(self.paths[other], color=True), rng)
    return io.read_image(self.paths[other])
