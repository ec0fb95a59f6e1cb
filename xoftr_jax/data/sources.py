"""Random-access sources: the common interface, concatenation, shared builders.

A source is a random-access collection of examples in the batch format (see
`xoftr_jax.data`). `load(index, rng)` builds example `index`; every random
choice (augmentation, homography, MIM masks, image order) comes from `rng`, a
`numpy.random.Generator` that the pipeline seeds from (seed, epoch, position),
so an example does not depend on which worker builds it.
"""
from __future__ import annotations

import abc
import dataclasses
import os
from typing import Callable, Sequence

import cv2

import numpy as np
import tqdm

from xoftr_jax import homography
from xoftr_jax.data import augment as augment_lib
from xoftr_jax.data import batch
from xoftr_jax.data import io

WARP_DEPTH = batch.WARP_DEPTH
WARP_HOMOGRAPHY = batch.WARP_HOMOGRAPHY


@dataclasses.dataclass(frozen=True)
class Signature:
  """What a source's examples hold; only sources with equal signatures batch together."""
  warp_kind: int
  mim: bool = False
  # Static `[H, W]` of both images when padded to a square, else None.
  image_size: tuple[int, int] | None = None


class Source(abc.ABC):
  """A random-access dataset of example pairs."""

  name: str = 'source'

  @abc.abstractmethod
  def __len__(self) -> int:
    ...

  @property
  @abc.abstractmethod
  def signature(self) -> Signature:
    ...

  @property
  def subset_sizes(self) -> tuple[int, ...]:
    """Sizes of the consecutive subsets (scenes) for scene-balanced sampling."""
    return (len(self),)

  @abc.abstractmethod
  def load(self, index: int, rng: np.random.Generator) -> dict:
    """Example `index` as a dict of numpy arrays (and the `pair_id` str)."""

  def _check_index(self, index: int) -> int:
    index = int(index)
    if not 0 <= index < len(self):
      raise IndexError(f'{self.name}: index {index} out of range [0, {len(self)})')
    return index


class ScenePairs(Source):
  """Pairs of posed views within scenes: `pairs` `[N, 3]` (scene, idx0, idx1), `scenes` a list.

  Subclasses fill both in `__init__`; consecutive pairs of a scene form one
  subset for scene-balanced sampling. Depth/pose warps.
  """

  pairs: np.ndarray
  scenes: list
  options: 'ImageOptions'

  def __len__(self) -> int:
    return len(self.pairs)

  @property
  def subset_sizes(self) -> tuple[int, ...]:
    return tuple(np.bincount(self.pairs[:, 0], minlength=len(self.scenes)).tolist())

  @property
  def signature(self) -> Signature:
    return Signature(WARP_DEPTH, image_size=self.options.image_size)


class ConcatSource(Source):
  """Several sources one after the other (their subsets kept apart)."""

  def __init__(self, sources: Sequence[Source]):
    if not sources:
      raise ValueError('ConcatSource needs at least one source')
    signatures = {s.signature for s in sources}
    if len(signatures) > 1:
      listing = ', '.join(f'{s.name}: {s.signature}' for s in sources)
      raise ValueError(f'sources with different example formats cannot share a loader: {listing}')
    for s in sources:
      if not len(s):
        raise ValueError(f'source {s.name!r} is empty')
    self.sources = tuple(sources)
    self.name = '+'.join(s.name for s in sources)
    self._offsets = np.cumsum([0] + [len(s) for s in sources])

  def __len__(self) -> int:
    return int(self._offsets[-1])

  @property
  def signature(self) -> Signature:
    return self.sources[0].signature

  @property
  def subset_sizes(self) -> tuple[int, ...]:
    return tuple(n for s in self.sources for n in s.subset_sizes)

  def load(self, index: int, rng: np.random.Generator) -> dict:
    index = self._check_index(index)
    k = int(np.searchsorted(self._offsets, index, side='right') - 1)
    return self.sources[k].load(index - int(self._offsets[k]), rng)


@dataclasses.dataclass(frozen=True)
class ImageOptions:
  """How both images of a pair are resized / padded (the official loader knobs)."""
  resize: int | None = 640
  df: int | None = 8
  pad: bool = True
  coarse_stride: int = 8

  def __post_init__(self):
    if self.pad and self.resize is None:
      raise ValueError('pad=True needs a resize (the square size would vary per image)')

  @property
  def image_size(self) -> tuple[int, int] | None:
    """The static padded `[H, W]`, or None without padding."""
    if not self.pad:
      return None
    side = io.resized_wh(self.resize, self.resize, self.resize, self.df)[0]
    return (side, side)

  def prepare(self, gray: np.ndarray, with_norm: bool = False) -> dict[str, np.ndarray]:
    return io.prepare_gray(gray, resize=self.resize, df=self.df, pad=self.pad,
                           coarse_stride=self.coarse_stride, with_norm=with_norm)


def read_scene_list(list_path: str) -> list[str]:
  """Scene names from an official list file: the first word of each line."""
  with open(list_path) as f:
    names = [line.split()[0] for line in f if line.strip()]
  if not names:
    raise ValueError(f'scene list {list_path} is empty')
  return names


def load_scene_infos(npz_root: str, list_path: str | None, scenes: Sequence[str] | None,
                     keys: Sequence[str], desc: str) -> list[tuple[str, dict]]:
  """(scene id, {key: array}) of every listed scene_info npz (`.npz` appended if absent).

  The scenes come from exactly one of `list_path` (an official list file) or
  `scenes` (names).
  """
  if (list_path is None) == (scenes is None):
    raise ValueError(f'{desc}: give exactly one of list_path / scenes')
  names = read_scene_list(list_path) if scenes is None else list(scenes)
  infos = []
  for name in tqdm.tqdm(names, desc=desc, disable=len(names) < 20):
    npz_name = name if name.endswith('.npz') else f'{name}.npz'
    path = os.path.join(npz_root, npz_name)
    with np.load(path, allow_pickle=True) as npz:
      missing = set(keys) - set(npz.files)
      if missing:
        raise KeyError(f'{path}: missing scene_info keys {sorted(missing)}')
      infos.append((os.path.splitext(npz_name)[0], {k: npz[k] for k in keys}))
  return infos


def make_pair_id(dataset: str, scene: str, name0: str, name1: str) -> str:
  """`dataset/scene/name0|name1`: a readable, unique pair identifier."""
  return f'{dataset}/{scene}/{name0}|{name1}'


def homography_ranges(scale=(0.8, 1.2), perspective=(-0.15, 0.15),
                      rotation_deg=(-15.0, 15.0)) -> homography.HomographyRanges:
  """`HomographyRanges` from config tuples (the paper's ranges by default)."""
  return homography.HomographyRanges(scale=tuple(scale), perspective=tuple(perspective),
                                     rotation_deg=tuple(rotation_deg))


def homography_families(geometry: dict | None, scale=(0.8, 1.2), perspective=(-0.15, 0.15),
                        rotation_deg=(-15.0, 15.0)) -> tuple[tuple[float, homography.HomographyRanges], ...]:
  """The weighted homography families of a source config.

  `geometry`: None (one family, the paper's, from the three ranges) or
  `{name: {weight, <HomographyRanges fields>}}`, e.g.
  `{'identity': {'weight': 1, 'scale': (1, 1), 'perspective': (0, 0), 'rotation_deg': (0, 0)}}`.
  """
  if not geometry:
    return ((1.0, homography_ranges(scale, perspective, rotation_deg)),)
  fields = {f.name for f in dataclasses.fields(homography.HomographyRanges)}
  families = []
  for name in sorted(geometry):
    options = dict(geometry[name])
    weight = options.pop('weight', None)
    if weight is None:
      raise ValueError(f'geometry family {name!r} has no weight')
    unknown = sorted(set(options) - fields)
    if unknown:
      raise ValueError(f'geometry family {name!r}: unknown options {unknown}; '
                       f'accepted: weight, {", ".join(sorted(fields))}')
    options = {k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in options.items()}
    families.append((float(weight), homography.HomographyRanges(**options)))
  return tuple(families)


# A negative pair is encoded as a translation by this many image sizes: no
# point of either image lands in the other, so the supervision has no positive.
NO_OVERLAP_SHIFT = 4.0


@dataclasses.dataclass(frozen=True)
class PairAugment:
  """Random changes of a homography pair beyond the official recipe (all off by default).

  `photometric`: per-image changes (`augment.PhotometricParams`) before the
  warp, independently on both sides; `thermal_invert_prob`: white-hot <->
  black-hot on the thermal side; `negative_prob`: share of pairs with no
  correspondence: image1 is replaced by an unrelated image (`unrelated_share` of
  them: another pair's, of image1's modality) or a featureless one, warped by a
  homography of the family as a positive's image1 is (`H_0to1` maps image0
  `NO_OVERLAP_SHIFT` sizes away). `crop_prob`: share of pairs, drawn apart from
  `negative_prob` so that neither tells the other, shown as two crops of one size
  at native resolution (`crop_pair`): overlapping crops of the aligned images for a
  positive, related only by a translation; for a negative, `same_scene_share` of
  them two disjoint crops of the same aligned pair (the hard negative of one
  scene), the others a crop of the unrelated or featureless image1.
  """
  photometric: augment_lib.PhotometricParams | None = None
  thermal_invert_prob: float = 0.0
  negative_prob: float = 0.0
  unrelated_share: float = 0.6
  crop_prob: float = 0.0
  same_scene_share: float = 0.0

  def __post_init__(self):
    for name in ('thermal_invert_prob', 'negative_prob', 'unrelated_share', 'crop_prob',
                 'same_scene_share'):
      value = getattr(self, name)
      if not 0.0 <= value <= 1.0:
        raise ValueError(f'{name} must be in [0, 1], got {value}')

  @classmethod
  def from_config(cls, photometric: bool = False, thermal_invert_prob: float = 0.0,
                  negative_prob: float = 0.0, crop_prob: float = 0.0,
                  same_scene_share: float = 0.0) -> 'PairAugment':
    return cls(augment_lib.PhotometricParams() if photometric else None,
               float(thermal_invert_prob), float(negative_prob),
               crop_prob=float(crop_prob), same_scene_share=float(same_scene_share))

  @property
  def enabled(self) -> bool:
    return bool(self.photometric or self.thermal_invert_prob or self.negative_prob
                or self.crop_prob)


# A crop pair (`crop_pair`): two crops of `CROP_LENGTH` of the image along x or y (the
# whole image along the other); overlapping by at least `CROP_OVERLAP` of their length,
# or, for a same-scene negative, apart by at least `CROP_GAP` of the image.
CROP_LENGTH = (0.35, 0.48)
CROP_OVERLAP = 0.4
CROP_GAP = 0.04


def crop_pair(rng: np.random.Generator, w: int, h: int,
              disjoint: bool) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
  """Two crops `(x0, y0, x1, y1)` (pixels, end exclusive) of one size of a `w` x `h` image,
  along a random axis: overlapping (`CROP_OVERLAP`), or disjoint with a gap, in random order.
  """
  axis = int(rng.integers(2))
  size = (w, h)[axis]
  length = max(1, int(round(rng.uniform(*CROP_LENGTH) * size)))
  if disjoint:
    gap = max(2, int(round(CROP_GAP * size)))
    length = min(length, (size - gap) // 2)     # rounding may overshoot by a pixel
    if length < 1:
      raise ValueError(f'a {w} x {h} image is too small for two disjoint crops')
    first = int(rng.integers(0, size - 2 * length - gap + 1))
    second = int(rng.integers(first + length + gap, size - length + 1))
    starts = (first, second) if rng.random() < 0.5 else (second, first)
  else:
    first = int(rng.integers(0, size - length + 1))
    reach = int((1.0 - CROP_OVERLAP) * length)
    starts = (first, int(rng.integers(max(0, first - reach),
                                      min(size - length, first + reach) + 1)))

  def box(start):
    return (start, 0, start + length, h) if axis == 0 else (0, start, w, start + length)

  return box(starts[0]), box(starts[1])


def _crop(image: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
  x0, y0, x1, y1 = box
  return np.ascontiguousarray(image[y0:y1, x0:x1])


def homography_example(gray0: np.ndarray, gray1: np.ndarray, rng: np.random.Generator,
                       families, options: ImageOptions,
                       pair_augment: PairAugment = PairAugment(), thermal_side: int = 1,
                       unrelated: Callable[[], np.ndarray] | None = None) -> dict:
  """Warps `gray1` (aligned with `gray0`) by a random homography into image1, or
  crops both (`PairAugment.crop_prob`: then image0 and image1 are crops, `H_0to1` a
  translation, and a negative's crops may be disjoint).

  `families`: a `HomographyRanges` or `homography_families(...)`. `H_0to1`
  maps original-resolution (x, y) of image0 to original-resolution (x, y) of
  image1. The black border that the warp leaves in image1 is not masked:
  `mask1` marks padding only, as the model expects (bottom-right rectangles),
  and no ground-truth correspondence lands there. `pair_augment` (see there)
  draws nothing when it is all off, so the official recipe's examples are
  unchanged; `thermal_side` is the image (0 or 1) that polarity inversion may
  hit; `unrelated()` returns an image of another pair for negatives.
  """
  if gray0.shape != gray1.shape:
    raise ValueError(f'aligned images differ in size: {gray0.shape} vs {gray1.shape}')
  if isinstance(families, homography.HomographyRanges):
    families = ((1.0, families),)
  h, w = gray1.shape
  negative = pair_augment.negative_prob and rng.random() < pair_augment.negative_prob
  cropped = pair_augment.crop_prob and rng.random() < pair_augment.crop_prob
  if cropped and not options.pad:
    raise ValueError('crop_prob needs pad=True: crops change the aspect ratio')
  if pair_augment.photometric is not None:
    grays = [augment_lib.photometric(
        g, rng, pair_augment.photometric,
        pair_augment.thermal_invert_prob if side == thermal_side else 0.0)
             for side, g in enumerate((gray0, gray1))]
    gray0, gray1 = grays
  elif pair_augment.thermal_invert_prob and rng.random() < pair_augment.thermal_invert_prob:
    gray0, gray1 = (255 - gray0, gray1) if thermal_side == 0 else (gray0, 255 - gray1)
  same_scene = (cropped and negative and pair_augment.same_scene_share
                and rng.random() < pair_augment.same_scene_share)
  if cropped:
    box0, box1 = crop_pair(rng, w, h, disjoint=bool(same_scene))
  if negative and not same_scene:
    if unrelated is not None and rng.random() < pair_augment.unrelated_share:
      gray1 = cv2.resize(unrelated(), (w, h))
    else:
      gray1 = augment_lib.featureless_image(rng, (h, w))
  if cropped:
    # Crop coordinates: image0 -> the aligned original (+ box0's corner) -> image1 (- box1's).
    gray0, image1 = _crop(gray0, box0), _crop(gray1, box1)
    h_0to1 = np.array([[1, 0, box0[0] - box1[0]], [0, 1, box0[1] - box1[1]], [0, 0, 1]],
                      np.float64)
  elif negative:   # warped like a positive's image1, so a black border is no cue either
    image1, _ = homography.warp_image(gray1, homography.sample_mixture(rng, w, h, families)[0],
                                      w, h)
  else:
    h_0to1, _ = homography.sample_mixture(rng, w, h, families)
    image1, _ = homography.warp_image(gray1, h_0to1, w, h)
  if negative and not same_scene:
    shift = NO_OVERLAP_SHIFT * max(w, h)
    h_0to1 = np.array([[1, 0, shift], [0, 1, shift], [0, 0, 1]], np.float64)
  example = io.pair_fields(options.prepare(gray0), options.prepare(image1))
  example.update(H_0to1=h_0to1.astype(np.float32), warp_kind=np.int32(WARP_HOMOGRAPHY))
  return example
