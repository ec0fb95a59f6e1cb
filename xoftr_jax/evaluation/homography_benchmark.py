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
"""
from __future__ import annotations

import dataclasses
import pathlib
import time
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
class HomographyProtocol:
  num_homographies: int = 5
  seed: int = 0
  ransac_thr: float = 3.0
  auc_thresholds: tuple[float, ...] = metrics.HOMOGRAPHY_AUC_THRESHOLDS
  warped: str = 'infrared'  # The other modality is the query (image0).
  num_test: int = 50
  ranges: homography.HomographyRanges = homography.HomographyRanges()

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
  rng = np.random.default_rng([protocol.seed, pair_index])
  return np.stack([homography.sample_homography(rng, width, height, protocol.ranges)
                   for _ in range(protocol.num_homographies)])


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
  kpts0, kpts1 = matches['keypoints0'], matches['keypoints1']
  h_est, inliers = None, np.zeros(len(kpts0), bool)
  if len(kpts0) >= 4:
    h_est, mask = cv2.findHomography(kpts0.astype(np.float64),
                                     kpts1.astype(np.float64), cv2.RANSAC,
                                     ransac_thr)
    if h_est is not None:
      inliers = mask.ravel() > 0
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
