"""Homography estimation on RoadScene (the XoFTR paper's protocol).

For each aligned visible/infrared pair of the split, `num_homographies`
ground-truth homographies are drawn with `xoftr_jax.homography` (scale
[0.8, 1.2], perspective [-0.15, 0.15], rotation [-15, 15] degrees) from
`np.random.default_rng([seed, pair_index])`, so every method sees the same
transforms. The INFRARED image is warped (onto a canvas of its own size, zeros
outside); the VISIBLE image, unwarped, is the query (image0). The matcher
matches visible -> warped infrared, `cv2.findHomography` (RANSAC, 3 px)
estimates the homography, and the error is the mean distance of the four
image corners mapped by the estimate vs the ground truth (LoFTR's HPatches
protocol). Fewer than 4 matches or no estimate is a failure: infinite error.
Reported: AUC of the corner error at 3 / 5 / 10 px (`metrics.error_auc`, in
percent), mean numbers of matches and RANSAC inliers, seconds per pair (the
matcher call only).

Split (RoadScene README): file names sorted, the last `num_test` (50) pairs
are `test`, the others (171) `train`.

The suite (`PROTOCOLS`, `run_suite`): seven named, seeded protocols on the
same pairs for every method, so that a model tuned to one family of geometry
cannot look good by it alone:

  P1 centred      the family above, exactly its draws (seed 0)
  P2 origin       the same draws with the perspective applied last, in pixel
                  coordinates anchored at the image origin (seed 0: only
                  where P acts differs from P1)
  P3 zoom         the infrared view is a 1.2-1.8x zoomed crop of image0 at
                  any position, rotated up to 12 degrees, no perspective
  P4 identity     the aligned pairs as they are, H = I
  P5 self         each image against itself, both modalities, H = I
  P6 negatives    unrelated pairs (a fixed derangement) and featureless
                  images: matches and RANSAC inliers, no true correspondence
  P7 affine       held out of every training config: anisotropic scale and
                  shear (`AffineRanges`), no perspective

Each sample is scored by the AUC of its corner error at 3 / 5 / 10 / 20 px,
pairs under 10 px, match precision (share of returned matches within 3 px of
the ground-truth position), matches and inliers per pair. docs/evaluation.md
has the exact definitions.
"""
from __future__ import annotations

import dataclasses
import hashlib
import pathlib
import time
from collections.abc import Iterator, Sequence
from typing import Any

import cv2
import numpy as np
import tqdm

from xoftr_jax import homography
from xoftr_jax.evaluation import matchers as matchers_lib
from xoftr_jax.evaluation import metrics
from xoftr_jax.evaluation import plotting

MODALITIES = ('visible', 'infrared')


@dataclasses.dataclass(frozen=True)
class AffineRanges:
  """A family of random affine maps about the image centre c (the held-out P7).

      H = T(c) . R(theta) . K(k) . S(sx, sy) . T(-c),   K(k) = [[1, k], [0, 1]]

  sx and sy are drawn independently and log-uniformly in `scale` (so the
  aspect ratio changes by up to scale[1] / scale[0]), the shear k uniformly in
  `shear`, theta uniformly in `rotation_deg`; in that order. No perspective.
  `homography.HomographyRanges` has one isotropic scale and no shear, so it
  cannot express this family, and no training config draws from it.
  """
  scale: tuple[float, float] = (0.75, 1.33)
  shear: tuple[float, float] = (-0.3, 0.3)
  rotation_deg: tuple[float, float] = (-10.0, 10.0)

  def __post_init__(self):
    for name in ('scale', 'shear', 'rotation_deg'):
      lo, hi = getattr(self, name)
      if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        raise ValueError(f'affine range {name} must be finite with lo <= hi, got {(lo, hi)}')
    if self.scale[0] <= 0:
      raise ValueError(f'affine scale range must be positive, got {self.scale}')


def sample_affine(rng: np.random.Generator, width: int, height: int,
                  ranges: AffineRanges = AffineRanges()) -> np.ndarray:
  """A random `[3, 3]` affine map of `ranges` (image0 pixels -> image1 pixels)."""
  sx, sy = np.exp(rng.uniform(*np.log(ranges.scale), size=2))
  shear = rng.uniform(*ranges.shear)
  theta = np.deg2rad(rng.uniform(*ranges.rotation_deg))
  rot = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0],
                  [0, 0, 1]], np.float64)
  linear = rot @ np.array([[1, shear, 0], [0, 1, 0], [0, 0, 1]], np.float64) @ np.diag([sx, sy, 1.0])
  centre = np.array([[1, 0, width / 2], [0, 1, height / 2], [0, 0, 1]], np.float64)
  return centre @ linear @ np.linalg.inv(centre)


Family = homography.HomographyRanges | AffineRanges


def draw_homographies(family: Family, seed: int, pair_index: int, count: int,
                      width: int, height: int) -> np.ndarray:
  """`[count, 3, 3]` draws of `family` from `np.random.default_rng([seed, pair_index])`."""
  rng = np.random.default_rng([seed, pair_index])
  if isinstance(family, AffineRanges):
    return np.stack([sample_affine(rng, width, height, family) for _ in range(count)])
  return np.stack([homography.sample_homography(rng, width, height, family)
                   for _ in range(count)])


@dataclasses.dataclass(frozen=True)
class HomographyProtocol:
  num_homographies: int = 5
  seed: int = 0
  ransac_thr: float = 3.0
  auc_thresholds: tuple[float, ...] = metrics.HOMOGRAPHY_AUC_THRESHOLDS
  warped: str = 'infrared'  # The other modality is the query (image0).
  num_test: int = 50
  ranges: Family = homography.HomographyRanges()

  def __post_init__(self):
    if self.warped not in MODALITIES:
      raise ValueError(f'warped must be one of {MODALITIES}, got {self.warped!r}')
    if self.num_homographies < 1:
      raise ValueError(f'num_homographies must be >= 1, got {self.num_homographies}')

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)


def roadscene_split(root: str | pathlib.Path, split: str = 'test',
                    num_test: int = 50) -> list[str]:
  """Sorted file names of the RoadScene `split` ('train', 'test' or 'all')."""
  root = pathlib.Path(root)
  names = {m: sorted(p.name for p in (root / m).glob('*') if p.is_file())
           for m in MODALITIES}
  if not names['visible']:
    raise FileNotFoundError(f'no images under {root}/visible (expected RoadScene '
                            'visible/ and infrared/ folders)')
  if names['visible'] != names['infrared']:
    missing = sorted(set(names['visible']) ^ set(names['infrared']))
    raise ValueError(f'visible/ and infrared/ under {root} differ: {missing[:5]}...')
  names = names['visible']
  if len(names) <= num_test:
    raise ValueError(f'{len(names)} pairs under {root}, need more than num_test={num_test}')
  splits = {'train': names[:-num_test], 'test': names[-num_test:], 'all': names}
  if split not in splits:
    raise ValueError(f"split must be 'train', 'test' or 'all', got {split!r}")
  return splits[split]


def read_image(path: pathlib.Path) -> np.ndarray:
  """uint8 RGB `[H, W, 3]` (colour files) or gray `[H, W]` (gray files)."""
  image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
  if image is None:
    raise ValueError(f'could not read image {path}')
  if image.ndim == 3:
    image = cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2RGB)
  return image


def pair_homographies(protocol: HomographyProtocol, pair_index: int,
                      width: int, height: int) -> np.ndarray:
  """The `[num_homographies, 3, 3]` ground truth of pair `pair_index` (seeded)."""
  return draw_homographies(protocol.ranges, protocol.seed, pair_index,
                           protocol.num_homographies, width, height)


@dataclasses.dataclass
class Sample:
  """One matched pair: the query, the warped image, matches and the estimate."""
  corner_error: float
  num_matches: int
  num_inliers: int
  seconds: float
  h_est: np.ndarray | None
  image0: np.ndarray
  image1: np.ndarray
  matches: dict[str, np.ndarray]
  inliers: np.ndarray


def estimate_homography(kpts0: np.ndarray, kpts1: np.ndarray,
                        ransac_thr: float) -> tuple[np.ndarray | None, np.ndarray]:
  """`cv2.findHomography` (RANSAC) -> (estimate or None, inlier mask `[N]`).

  Fewer than 4 matches, or no estimate (degenerate points), gives None and no inliers.
  """
  inliers = np.zeros(len(kpts0), bool)
  if len(kpts0) < 4:
    return None, inliers
  try:
    h_est, mask = cv2.findHomography(np.asarray(kpts0, np.float64),
                                     np.asarray(kpts1, np.float64), cv2.RANSAC, ransac_thr)
  except cv2.error:  # Degenerate input (e.g. all points equal) in some OpenCV versions.
    return None, inliers
  if h_est is None:
    return None, inliers
  return h_est, mask.ravel() > 0


def evaluate_sample(matcher: matchers_lib.Matcher, image0: np.ndarray,
                    source1: np.ndarray, h_gt: np.ndarray,
                    ransac_thr: float = 3.0) -> Sample:
  """Warps `source1` by `h_gt` (image0 pixels -> image1 pixels), matches, scores.

  image0 and source1 must be pixel-aligned (same height and width).
  """
  if image0.shape[:2] != source1.shape[:2]:
    raise ValueError(f'the pair is not aligned: {image0.shape[:2]} vs {source1.shape[:2]}')
  height, width = image0.shape[:2]
  image1, _ = homography.warp_image(source1, h_gt, width, height)
  start = time.perf_counter()
  matches = matcher.match(image0, image1)
  seconds = time.perf_counter() - start
  kpts0 = matches['keypoints0']
  h_est, inliers = estimate_homography(kpts0, matches['keypoints1'], ransac_thr)
  return Sample(corner_error=homography.corner_error(h_est, h_gt, width, height),
                num_matches=len(kpts0), num_inliers=int(inliers.sum()),
                seconds=seconds, h_est=h_est, image0=image0, image1=image1,
                matches=matches, inliers=inliers)


def summarize(samples: list[dict[str, Any]],
              thresholds=metrics.HOMOGRAPHY_AUC_THRESHOLDS) -> dict[str, float]:
  """AUC (percent), mean matches / inliers, failures, seconds per pair."""
  errors = np.array([s['corner_error'] for s in samples], np.float64)
  aucs = metrics.error_auc(errors, thresholds)
  summary = {key: 100.0 * value for key, value in aucs.items()}
  summary.update(
      num_samples=len(samples),
      mean_matches=float(np.mean([s['num_matches'] for s in samples])),
      mean_inliers=float(np.mean([s['num_inliers'] for s in samples])),
      failures=int(np.sum(~np.isfinite(errors))),
      median_corner_error=float(np.median(errors)),
      seconds_per_pair=float(np.mean([s['seconds'] for s in samples])))
  for thr in thresholds:
    summary[f'under@{thr:g}'] = int(np.sum(errors < thr))
  return summary


def run(matcher: matchers_lib.Matcher, data_root: str | pathlib.Path,
        protocol: HomographyProtocol = HomographyProtocol(), split: str = 'test',
        max_pairs: int | None = None, figures_dir: str | pathlib.Path | None = None,
        num_figures: int = 3) -> dict[str, Any]:
  """Runs the benchmark -> a JSON-ready dict (settings, summary, per-sample rows).

  Match pictures of `num_figures` pairs (spread over the split, first
  homography each) go to `figures_dir` when given.
  """
  data_root = pathlib.Path(data_root)
  names = roadscene_split(data_root, split, protocol.num_test)[:max_pairs]
  query = next(m for m in MODALITIES if m != protocol.warped)
  figure_pairs = set(np.linspace(0, len(names) - 1, min(num_figures, len(names)),
                                 dtype=int).tolist()) if figures_dir else set()
  if figure_pairs:
    pathlib.Path(figures_dir).mkdir(parents=True, exist_ok=True)
  rows = []
  with tqdm.tqdm(total=len(names) * protocol.num_homographies,
                 desc=f'homography {matcher.name}', unit='pair') as progress:
    for pair_index, name in enumerate(names):
      image0 = read_image(data_root / query / name)
      source1 = read_image(data_root / protocol.warped / name)
      height, width = image0.shape[:2]
      for k, h_gt in enumerate(pair_homographies(protocol, pair_index, width, height)):
        sample = evaluate_sample(matcher, image0, source1, h_gt, protocol.ransac_thr)
        rows.append({'pair': name, 'homography': k,
                     'corner_error': sample.corner_error,
                     'num_matches': sample.num_matches,
                     'num_inliers': sample.num_inliers,
                     'seconds': sample.seconds})
        if k == 0 and pair_index in figure_pairs:
          plotting.save_homography_figure(
              pathlib.Path(figures_dir) / f'{pathlib.Path(name).stem}_h{k}.png',
              sample, h_gt, matcher.name, protocol.ransac_thr)
        progress.update()
        progress.set_postfix(auc10=f"{summarize(rows, (10.0,))['auc@10']:.1f}")
  return {
      'benchmark': 'roadscene_homography',
      'method': matcher.name,
      'weights': matcher.settings().get('weights'),
      'settings': matcher.settings(),
      'protocol': protocol.to_dict() | {'split': split, 'query': query,
                                        'num_pairs': len(names)},
      'metrics': summarize(rows, protocol.auc_thresholds),
      'versions': {'opencv': cv2.__version__, 'numpy': np.__version__},
      'samples': rows,
  }


# ---------------------------------------------------------------------------
# The suite: named, seeded protocols on the same pairs for every method.
# ---------------------------------------------------------------------------

KINDS = ('warp', 'identity', 'self', 'negatives')


@dataclasses.dataclass(frozen=True)
class Protocol:
  """One protocol of the suite.

  kind 'warp': `num_homographies` draws of `family` per pair (seeded by
  `[seed, pair_index]`); the infrared image is warped, the visible one is the
  query. 'identity': the aligned pair as it is (H = I). 'self': each image
  against itself, visible then infrared (H = I). 'negatives': unrelated pairs
  and featureless images (no ground truth; `seed` draws the noise images).
  """
  name: str
  kind: str
  description: str
  seed: int = 0
  num_homographies: int = 5
  family: Family | None = None

  def __post_init__(self):
    if self.kind not in KINDS:
      raise ValueError(f'protocol kind must be one of {KINDS}, got {self.kind!r}')
    if (self.kind == 'warp') != (self.family is not None):
      raise ValueError(f'protocol {self.name}: a family is needed by, and only by, kind warp')
    if self.num_homographies < 1:
      raise ValueError(f'num_homographies must be >= 1, got {self.num_homographies}')

  @property
  def has_ground_truth(self) -> bool:
    return self.kind != 'negatives'

  def to_dict(self) -> dict[str, Any]:
    out = dataclasses.asdict(self)
    out['family_type'] = None if self.family is None else type(self.family).__name__
    return out


PROTOCOLS = (
    Protocol('P1_centred', 'warp',
             "the paper's family, centred (today's benchmark, unchanged draws): scale [0.8, 1.2], "
             'perspective [-0.15, 0.15] in centred coordinates, rotation [-15, 15] deg',
             seed=0, family=homography.HomographyRanges()),
    Protocol('P2_origin', 'warp',
             "P1's draws (same seed) with the perspective applied last, in pixel coordinates "
             'anchored at the image origin',
             seed=0, family=homography.HomographyRanges(perspective_at='origin')),
    Protocol('P3_zoom', 'warp',
             'narrow field of view: the infrared view is a 1.2-1.8x zoomed crop of image0 '
             'centred anywhere in [0.3, 0.7] of its width and height, rotated up to 12 deg, '
             'no perspective',
             seed=3, family=homography.HomographyRanges(
                 scale=(1.2, 1.8), perspective=(0.0, 0.0), rotation_deg=(-12.0, 12.0),
                 anchor0=(0.3, 0.7), anchor1=(0.5, 0.5))),
    Protocol('P4_identity', 'identity', 'the aligned pairs as they are, H = I'),
    Protocol('P5_self', 'self', 'each image against itself, visible and infrared, H = I'),
    Protocol('P6_negatives', 'negatives',
             'unrelated pairs (visible i vs the infrared image of pair (i + n // 2) mod n) and '
             'featureless images (constant 0 / 255 / 128, two gaussian noises, 1x1 vs 7x7): '
             'matches and RANSAC inliers, no true correspondence', seed=6),
    Protocol('P7_affine', 'warp',
             'held out of training: anisotropic scale (sx, sy log-uniform in [0.75, 1.33]) and '
             'shear [-0.3, 0.3], rotation [-10, 10] deg, about the centre, no perspective',
             seed=7, family=AffineRanges()),
)
PROTOCOL_NAMES = tuple(p.name for p in PROTOCOLS)


@dataclasses.dataclass(frozen=True)
class Suite:
  """The protocols and the scoring shared by all of them (pixels of the images as given)."""
  protocols: tuple[Protocol, ...] = PROTOCOLS
  ransac_thr: float = 3.0
  auc_thresholds: tuple[float, ...] = (3.0, 5.0, 10.0, 20.0)
  correct_thr: float = 3.0  # A match is correct within this distance of H_gt(keypoint0).
  under_thr: float = 10.0   # "pairs under 10 px" (corner error).
  featureless_size: tuple[int, int] = (320, 480)  # (H, W) of the featureless images.

  def select(self, names: Sequence[str] | None) -> 'Suite':
    """The suite restricted to the protocols `names` (None: all), in suite order."""
    if names is None:
      return self
    known = [p.name for p in self.protocols]
    unknown = sorted(set(names) - set(known))
    if unknown:
      raise ValueError(f'unknown protocols {unknown}; known: {known}')
    return dataclasses.replace(self, protocols=tuple(p for p in self.protocols if p.name in names))

  def with_num_homographies(self, count: int | None) -> 'Suite':
    """Every warp protocol with `count` homographies per pair (None: their own).

    The draws are sequential, so a smaller count keeps the first draws of the full one.
    """
    if count is None:
      return self
    return dataclasses.replace(self, protocols=tuple(
        dataclasses.replace(p, num_homographies=count) if p.kind == 'warp' else p
        for p in self.protocols))

  def to_dict(self) -> dict[str, Any]:
    return {'protocols': [p.to_dict() for p in self.protocols],
            'ransac_thr': self.ransac_thr, 'auc_thresholds': list(self.auc_thresholds),
            'correct_thr': self.correct_thr, 'under_thr': self.under_thr,
            'featureless_size': list(self.featureless_size)}


class RoadScenePairs:
  """The aligned pairs of a RoadScene split, read on demand.

  `names` (sorted file names), `load(i)` -> (visible, infrared) uint8 images.
  """

  def __init__(self, root: str | pathlib.Path, split: str = 'test', num_test: int = 50,
               max_pairs: int | None = None):
    self.root = pathlib.Path(root)
    self.split = split
    self.names = roadscene_split(self.root, split, num_test)[:max_pairs]

  def load(self, index: int) -> tuple[np.ndarray, np.ndarray]:
    name = self.names[index]
    return read_image(self.root / 'visible' / name), read_image(self.root / 'infrared' / name)


class ArrayPairs:
  """Aligned pairs already in memory (synthetic data, tests): names and image lists."""

  def __init__(self, names: Sequence[str], visible: Sequence[np.ndarray],
               infrared: Sequence[np.ndarray], split: str = 'arrays'):
    if not len(names) == len(visible) == len(infrared):
      raise ValueError('names, visible and infrared differ in length')
    for name, a, b in zip(names, visible, infrared):
      if a.shape[:2] != b.shape[:2]:
        raise ValueError(f'pair {name} is not aligned: {a.shape[:2]} vs {b.shape[:2]}')
    self.names, self.split = list(names), split
    self._images = list(zip(visible, infrared))

  def load(self, index: int) -> tuple[np.ndarray, np.ndarray]:
    return self._images[index]


@dataclasses.dataclass
class Case:
  """One input of a protocol: two images and, except for P6, the ground truth."""
  key: str                  # unique within its protocol, e.g. 'FLIR_00006.jpg/h0'
  image0: np.ndarray
  image1: np.ndarray
  h_gt: np.ndarray | None   # image0 pixels -> image1 pixels; None: no true correspondence
  pair_index: int | None    # into the pair source; None for featureless images
  index: int = 0            # which case of its pair (homography or modality)
  group: str = ''           # P6: 'unrelated' or 'featureless'


def unrelated_partner(index: int, num_pairs: int) -> int:
  """The fixed derangement of P6: pair i is shown with pair (i + n // 2) mod n (n >= 2)."""
  if num_pairs < 2:
    raise ValueError(f'unrelated pairs need at least 2 pairs, got {num_pairs}')
  return (index + num_pairs // 2) % num_pairs


def featureless_images(seed: int, size: tuple[int, int]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
  """P6's featureless pairs, gray uint8: name -> (image0, image1).

  Constant 0, 255 and 128 (each against itself), gaussian noise (mean 128,
  std 40, clipped) against another draw of it, and a 1x1 against a 7x7 image
  of uniform noise; drawn from `default_rng([seed, k])`.
  """
  h, w = size
  noise = [np.clip(np.random.default_rng([seed, k]).normal(128.0, 40.0, (h, w)), 0, 255)
           .round().astype(np.uint8) for k in (0, 1)]
  tiny = np.random.default_rng([seed, 2])
  images = {f'constant_{v}': (np.full((h, w), v, np.uint8),) * 2 for v in (0, 255, 128)}
  images['noise'] = tuple(noise)
  images['tiny_1x1_vs_7x7'] = (tiny.integers(0, 256, (1, 1), dtype=np.uint8),
                               tiny.integers(0, 256, (7, 7), dtype=np.uint8))
  return images


def num_cases(protocol: Protocol, num_pairs: int) -> int:
  """How many cases `protocol_cases` yields for `num_pairs` pairs."""
  if protocol.kind == 'warp':
    return num_pairs * protocol.num_homographies
  if protocol.kind == 'identity':
    return num_pairs
  if protocol.kind == 'self':
    return 2 * num_pairs
  return (num_pairs if num_pairs >= 2 else 0) + len(featureless_images(protocol.seed, (1, 1)))


def protocol_cases(protocol: Protocol, pairs, suite: Suite = Suite()) -> Iterator[Case]:
  """The cases of `protocol` on `pairs` (`RoadScenePairs` or `ArrayPairs`), in a fixed order."""
  names = pairs.names
  eye = np.eye(3)
  if protocol.kind == 'negatives':
    if len(names) >= 2:
      for i, name in enumerate(names):
        j = unrelated_partner(i, len(names))
        yield Case(f'unrelated/{name}|{names[j]}', pairs.load(i)[0], pairs.load(j)[1], None, i,
                   group='unrelated')
    for key, (image0, image1) in featureless_images(protocol.seed, suite.featureless_size).items():
      yield Case(f'featureless/{key}', image0, image1, None, None, group='featureless')
    return
  for i, name in enumerate(names):
    visible, infrared = pairs.load(i)
    if visible.shape[:2] != infrared.shape[:2]:
      raise ValueError(f'pair {name} is not aligned: {visible.shape[:2]} vs {infrared.shape[:2]}')
    height, width = visible.shape[:2]
    if protocol.kind == 'warp':
      for k, h_gt in enumerate(draw_homographies(protocol.family, protocol.seed, i,
                                                 protocol.num_homographies, width, height)):
        warped, _ = homography.warp_image(infrared, h_gt, width, height)
        yield Case(f'{name}/h{k}', visible, warped, h_gt, i, k)
    elif protocol.kind == 'identity':
      yield Case(name, visible, infrared, eye, i)
    else:
      yield Case(f'{name}/visible', visible, visible, eye, i, 0)
      yield Case(f'{name}/infrared', infrared, infrared, eye, i, 1)


def correct_matches(h_gt: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray,
                    thr: float) -> np.ndarray:
  """`[N]` bool: keypoint1 within `thr` px of H_gt(keypoint0)."""
  if not len(kpts0):
    return np.zeros(0, bool)
  return np.linalg.norm(homography.apply(h_gt, kpts0) - kpts1, axis=1) < thr


def score_case(case: Case, matches: dict[str, np.ndarray],
               suite: Suite = Suite()) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
  """One case's row (matches, inliers; corner error and precision with a ground truth),
  the correct-match mask `[N]` and the RANSAC inlier mask `[N]`.

  Precision: share of the matches within `suite.correct_thr` px of the true
  position, 0 for a pair without matches (as the official `epidist_prec`).
  """
  kpts0, kpts1 = matches['keypoints0'], matches['keypoints1']
  h_est, inliers = estimate_homography(kpts0, kpts1, suite.ransac_thr)
  row = {'key': case.key, 'num_matches': int(len(kpts0)), 'num_inliers': int(inliers.sum())}
  if case.h_gt is None:
    return row, np.zeros(len(kpts0), bool), inliers
  correct = correct_matches(case.h_gt, kpts0, kpts1, suite.correct_thr)
  height, width = case.image0.shape[:2]
  row.update(corner_error=homography.corner_error(h_est, case.h_gt, width, height),
             num_correct=int(correct.sum()),
             precision=float(correct.mean()) if len(correct) else 0.0)
  return row, correct, inliers


def _empty_matches() -> dict[str, np.ndarray]:
  return matchers_lib.make_result(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))


def match_case(matcher: matchers_lib.Matcher,
               case: Case) -> tuple[dict[str, np.ndarray], float, str | None]:
  """(matches, seconds of the matcher call, refusal message or None).

  Only a featureless case may be refused (a ValueError, RuntimeError or
  cv2.error, e.g. an image too small for the model or for ORB's pyramid): it
  then counts as no matches. Anywhere else an error is a bug and propagates.
  """
  start = time.perf_counter()
  try:
    matches = matcher.match(case.image0, case.image1)
  except (ValueError, RuntimeError, cv2.error) as e:
    if case.group != 'featureless':
      raise
    return _empty_matches(), time.perf_counter() - start, f'{type(e).__name__}: {e}'
  return matches, time.perf_counter() - start, None


def summarize_protocol(protocol: Protocol, rows: Sequence[dict[str, Any]],
                       suite: Suite = Suite()) -> dict[str, Any]:
  """A protocol's metrics: AUC (percent) etc. with a ground truth, counts per group for P6."""
  if not rows:
    return {'num_samples': 0}
  if not protocol.has_ground_truth:
    out = {}
    for group in ('unrelated', 'featureless'):
      part = [r for r in rows if r['group'] == group]
      if not part:
        continue
      matches = np.array([r['num_matches'] for r in part])
      inliers = np.array([r['num_inliers'] for r in part])
      out[group] = {'num_samples': len(part), 'mean_matches': float(matches.mean()),
                    'mean_inliers': float(inliers.mean()), 'max_matches': int(matches.max()),
                    'max_inliers': int(inliers.max()),
                    'refused': int(sum(r['refused'] is not None for r in part))}
    out['num_samples'] = len(rows)
    out['seconds_per_pair'] = float(np.mean([r['seconds'] for r in rows]))
    return out
  errors = np.array([r['corner_error'] for r in rows], np.float64)
  out = {key: 100.0 * value for key, value in metrics.error_auc(errors, suite.auc_thresholds).items()}
  out.update(
      num_samples=len(rows),
      **{f'under@{suite.under_thr:g}': int(np.sum(errors < suite.under_thr))},
      precision=float(np.mean([r['precision'] for r in rows])),
      mean_matches=float(np.mean([r['num_matches'] for r in rows])),
      mean_inliers=float(np.mean([r['num_inliers'] for r in rows])),
      failures=int(np.sum(~np.isfinite(errors))),
      median_corner_error=float(np.median(errors)),
      seconds_per_pair=float(np.mean([r['seconds'] for r in rows])))
  return out


def case_fingerprint(case: Case) -> bytes:
  """Bytes that identify a case: its key, both images and the ground truth."""
  digest = hashlib.blake2b(digest_size=16)
  digest.update(case.key.encode())
  for image in (case.image0, case.image1):
    digest.update(str(image.shape).encode())
    digest.update(np.ascontiguousarray(image).tobytes())
  if case.h_gt is not None:
    digest.update(np.asarray(case.h_gt, np.float64).round(9).tobytes())
  return digest.digest()


def _figure_name(key: str) -> str:
  stem = key.replace('/', '_').replace('|', '_vs_')
  return ''.join(c if c.isalnum() or c in '._-' else '_' for c in stem) + '.png'


def run_suite(matcher: matchers_lib.Matcher, pairs, suite: Suite = Suite(),
              figures_dir: str | pathlib.Path | None = None, num_figures: int = 2,
              progress: bool = True) -> dict[str, Any]:
  """Runs every protocol of `suite` on `pairs` -> a JSON-ready dict.

  Per protocol: its definition, a digest of its cases (names, images, ground
  truth: equal digests mean the same inputs), its metrics and one row per
  case. Match pictures (green within `suite.correct_thr` px of the truth, red
  otherwise) of `num_figures` pairs spread over the split (their first case),
  and of the noise pair of P6, go to `figures_dir/<protocol>/` when given.
  """
  num_pairs = len(pairs.names)
  figure_pairs = (set(np.linspace(0, num_pairs - 1, min(num_figures, num_pairs), dtype=int).tolist())
                  if figures_dir is not None and num_pairs and num_figures > 0 else set())
  total = sum(num_cases(p, num_pairs) for p in suite.protocols)
  protocols = {}
  with tqdm.tqdm(total=total, desc=f'suite {matcher.name}', unit='pair',
                 disable=not progress) as bar:
    for protocol in suite.protocols:
      bar.set_postfix(protocol=protocol.name)
      rows, digest = [], hashlib.blake2b(digest_size=16)
      for case in protocol_cases(protocol, pairs, suite):
        digest.update(case_fingerprint(case))
        matches, seconds, refused = match_case(matcher, case)
        row, correct, inliers = score_case(case, matches, suite)
        row.update(pair=case.pair_index, group=case.group, seconds=seconds, refused=refused)
        rows.append(row)
        wanted = ((case.pair_index in figure_pairs and case.index == 0
                   and case.group != 'featureless')
                  or (figure_pairs and case.key == 'featureless/noise'))
        if wanted:
          folder = pathlib.Path(figures_dir) / protocol.name
          folder.mkdir(parents=True, exist_ok=True)
          plotting.save_case_figure(folder / _figure_name(case.key), case, matches, correct,
                                    inliers, row, matcher.name, protocol.name, suite.correct_thr)
        bar.update()
      protocols[protocol.name] = {'definition': protocol.to_dict(), 'digest': digest.hexdigest(),
                                  'metrics': summarize_protocol(protocol, rows, suite),
                                  'samples': rows}
  settings = matcher.settings()
  return {
      'benchmark': 'roadscene_homography_suite',
      'method': matcher.name,
      'weights': settings.get('weights'),
      'settings': settings,
      'data': {'split': pairs.split, 'num_pairs': num_pairs, 'names': list(pairs.names),
               'query': 'visible', 'warped': 'infrared'},
      'suite': suite.to_dict(),
      'protocols': protocols,
      'seconds_per_pair': float(np.mean([r['seconds'] for p in protocols.values()
                                         for r in p['samples']] or [0.0])),
      'versions': {'opencv': cv2.__version__, 'numpy': np.__version__},
  }
