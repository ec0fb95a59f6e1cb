"""Aligned visible/thermal image pairs + random homography (the RoadScene layout).

Layout:

    <root>/<folders[0]>/<name>.<ext>   e.g. visible/FLIR_00001.jpg
    <root>/<folders[1]>/<name>.<ext>   e.g. infrared/FLIR_00001.jpg (pixel-aligned)

Pairs are matched by file stem. The split is fixed: with `split_file`, a text
file of `<stem> <split>` lines; without one, the sorted stems, the last
`num_test` of them being 'test' (the RoadScene protocol: 171 train, 50 test).
Image0 is the `folders[0]` image (or, with `random_swap`, either modality at
random); image1 is the other modality warped by a random homography in the
paper's ranges, returned as `H_0to1` (original pixels of image0 -> image1).
With `homographies_per_pair` k, each pair appears k times with independent
homographies (the paper's benchmark uses 5).

With `mim_patch_size > 0` the source serves MIM pretraining instead (like the
KAIST source, but respecting this split): the pair stays aligned (`H_0to1` is
the identity), images are square padded and normalised as `read_pretrain_gray`,
and each image gets a random MAE patch mask (`kaist.mim_mask`).

With `pseudo_thermal=True` the second modality is not read: the pair is the
`folders[0]` image (RGB) in gray and its pseudo-thermal rendering
(`augment.pseudo_thermal`), rendered before the warp like `ImageFolder`. This
turns the visible side of a split into extra cross-modal training pairs while
respecting the split (e.g. the visible side of RoadScene train, never test).
"""
from __future__ import annotations

import os

import numpy as np

from xoftr_jax.data import augment as augment_lib
from xoftr_jax.data import io
from xoftr_jax.data import kaist
from xoftr_jax.data import sources

IMAGE_EXTENSIONS = ('.jpg', '.jpeg', '.png', '.bmp', '.tif', '.tiff')


def list_images(folder: str) -> dict[str, str]:
  """{stem: path} of the images directly in `folder`."""
  if not os.path.isdir(folder):
    raise FileNotFoundError(f'image folder {folder!r} does not exist')
  return {os.path.splitext(f)[0]: os.path.join(folder, f) for f in sorted(os.listdir(folder))
          if f.lower().endswith(IMAGE_EXTENSIONS)}


def read_split_file(path: str) -> dict[str, str]:
  """{stem: split} from `<stem> <split>` lines (blank lines and `#` comments skipped)."""
  splits = {}
  with open(path) as f:
    for number, line in enumerate(f, 1):
      words = line.split('#')[0].split()
      if not words:
        continue
      if len(words) != 2:
        raise ValueError(f'{path}:{number}: expected "<name> <split>", got {line.strip()!r}')
      splits[words[0]] = words[1]
  return splits


class AlignedPairs(sources.Source):
  """Pixel-aligned two-modality pairs; image1 is warped by a random homography."""

  name = 'AlignedPairs'

  def __init__(self, root: str, folders: tuple[str, str] = ('visible', 'infrared'),
               split: str = 'train', split_file: str | None = None, num_test: int = 50,
               homographies_per_pair: int = 1, random_swap: bool = False,
               resize: int | None = 640, df: int | None = 8, pad: bool = True,
               scale_range=(0.8, 1.2), perspective_range=(-0.15, 0.15),
               rotation_range_deg=(-15.0, 15.0), coarse_stride: int = 8, name: str | None = None,
               mim_patch_size: int = 0, mim_mask_ratio: float = 0.5,
               mim_margins: tuple[float, ...] = (0.0, 0.4, 0.0, 0.0),
               pseudo_thermal: bool = False, geometry: dict | None = None,
               photometric: bool = False, thermal_invert_prob: float = 0.0,
               negative_prob: float = 0.0, crop_prob: float = 0.0,
               same_scene_share: float = 0.0):
    if len(folders) != 2:
      raise ValueError(f'folders must name two modalities, got {folders}')
    if homographies_per_pair < 1:
      raise ValueError(f'homographies_per_pair must be >= 1, got {homographies_per_pair}')
    self.name = name or os.path.basename(os.path.normpath(root))
    self.options = sources.ImageOptions(resize, df, pad, coarse_stride)
    self.families = sources.homography_families(geometry, scale_range, perspective_range,
                                                rotation_range_deg)
    self.pair_augment = sources.PairAugment.from_config(
        photometric, thermal_invert_prob, negative_prob, crop_prob, same_scene_share)
    self.homographies_per_pair = homographies_per_pair
    self.random_swap = random_swap
    self.mim = (mim_patch_size, mim_mask_ratio, tuple(mim_margins)) if mim_patch_size else None
    if self.mim and not pad:
      raise ValueError('MIM masks need square padded images: set pad=True')
    if self.mim and self.pair_augment.enabled:
      raise ValueError('photometric / thermal_invert_prob / negative_prob / crop_prob are for matching, not MIM')
    if self.mim and pseudo_thermal:
      raise ValueError('pseudo_thermal pairs are for matching, not MIM: set one of them')
    self.pseudo_thermal = pseudo_thermal
    images = [list_images(os.path.join(root, folder)) for folder in folders]
    unpaired = sorted(set(images[0]) ^ set(images[1]))
    if unpaired:
      raise ValueError(f'{root}: images without a partner in {folders}: {unpaired[:5]}')
    stems = sorted(images[0])
    if split_file is not None:
      splits = read_split_file(split_file)
      unknown = sorted(set(stems) - set(splits))
      if unknown:
        raise ValueError(f'{split_file} gives no split for {len(unknown)} pairs, '
                         f'e.g. {unknown[:3]}')
      stems = [s for s in stems if splits[s] == split]
    elif split in ('train', 'test'):
      if not 0 <= num_test < len(stems):
        raise ValueError(f'num_test={num_test} leaves no training pair of {len(stems)}')
      cut = len(stems) - num_test
      stems = stems[:cut] if split == 'train' else stems[cut:]
    else:
      raise ValueError(f"without a split_file the split must be 'train' or 'test', got {split!r}")
    if not stems:
      raise ValueError(f'{root}: no pairs in split {split!r}')
    self.pairs = [(s, images[0][s], images[1][s]) for s in stems]

  def __len__(self) -> int:
    return len(self.pairs) * self.homographies_per_pair

  @property
  def signature(self) -> sources.Signature:
    return sources.Signature(sources.WARP_HOMOGRAPHY, mim=self.mim is not None,
                             image_size=self.options.image_size)

  def load(self, index: int, rng: np.random.Generator) -> dict:
    pair, repeat = divmod(self._check_index(index), self.homographies_per_pair)
    stem, *paths = self.pairs[pair]
    if self.pseudo_thermal:
      rgb = io.read_image(paths[0], color=True)
      paths = [paths[0], paths[0] + '#pseudo_thermal']
      grays = [io.rgb_to_gray(rgb), augment_lib.pseudo_thermal(rgb, rng)]
    else:
      grays = [io.read_image(p) for p in paths]
    thermal_side = 1
    if self.random_swap and rng.random() < 0.5:
      paths, grays, thermal_side = paths[::-1], grays[::-1], 0
    if grays[0].shape != grays[1].shape:
      raise ValueError(f'aligned pair {stem} differs in size: {paths[0]} {grays[0].shape} vs '
                       f'{paths[1]} {grays[1].shape}')
    if self.mim:
      example = io.pair_fields(*(self.options.prepare(g, with_norm=True) for g in grays))
      size = example['image0'].shape[0]
      for side in (0, 1):
        example[f'mae_mask{side}'] = kaist.mim_mask(size, *self.mim, rng)
      example.update(H_0to1=np.eye(3, dtype=np.float32),
                     warp_kind=np.int32(sources.WARP_HOMOGRAPHY))
    else:
      example = sources.homography_example(
          *grays, rng, self.families, self.options, self.pair_augment, thermal_side,
          unrelated=lambda: self._unrelated_image(pair, thermal_side == 1, rng))
    names = [os.path.join(os.path.basename(os.path.dirname(p)), os.path.basename(p))
             for p in paths]
    example.update(pair_id=sources.make_pair_id(self.name, f'h{repeat}', *names),
                   dataset_name=self.name)
    return example

  def _unrelated_image(self, pair: int, thermal: bool, rng: np.random.Generator) -> np.ndarray:
    """An image of a random pair other than `pair`, of the modality of the image1 it
    replaces (negatives): its thermal image (pseudo-thermal for `pseudo_thermal` sources) if
    `thermal`, else its visible one."""
    if len(self.pairs) == 1:
      raise ValueError(f'{self.name}: negatives need a second pair in the split')
    other = (pair + 1 + int(rng.integers(len(self.pairs) - 1))) % len(self.pairs)
    if self.pseudo_thermal and thermal:
      return augment_lib.pseudo_thermal(io.read_image(self.pairs[other][1], color=True), rng)
    return io.read_image(self.pairs[other][1 + int(thermal and not self.pseudo_thermal)])
