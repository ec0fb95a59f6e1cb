"""Geometric verification of matches: a robust homography or fundamental matrix.

    from xoftr_jax import geometry
    out = matcher.match('visible.jpg', 'thermal.jpg')
    v = geometry.verify(out['keypoints0'], out['keypoints1'], model='homography')
    v['model']          # [3, 3] float64 (image0 pixels -> image1 pixels), or None
    v['inliers']        # [N] bool
    v['num_inliers'], v['num_matches']

OpenCV's USAC_MAGSAC (MAGSAC++) does the estimation, with `threshold` the
maximum reprojection error (homography) or distance to the epipolar line
(fundamental) in pixels. A set of matches that cannot hold a model (fewer than
the minimal set: 4 for a homography, 8 for a fundamental matrix, or no model
found) gives `model=None` and an all-False mask, never an exception, so an
unrelated or featureless pair reads as "0 inliers".
"""
from __future__ import annotations

import cv2
import numpy as np

MODELS = ('homography', 'fundamental')
MIN_MATCHES = {'homography': 4, 'fundamental': 8}


def _points(name: str, points) -> np.ndarray:
  arr = np.asarray(points)
  if arr.ndim != 2 or arr.shape[1] != 2:
    raise ValueError(f'{name} must have shape [N, 2] (x, y), got {arr.shape}')
  if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
    raise ValueError(f'{name} must be real numbers, got dtype {arr.dtype}')
  arr = arr.astype(np.float64)
  if not np.all(np.isfinite(arr)):
    raise ValueError(f'{name} contains NaN or inf')
  return arr


def verify(keypoints0, keypoints1, model: str = 'homography', threshold: float = 3.0,
           confidence: float = 0.999, max_iters: int = 10000) -> dict:
  """Robust model fit of the matches `keypoints0[i] <-> keypoints1[i]`.

  Args:
    keypoints0, keypoints1: `[N, 2]` (x, y) in the pixels of image0 / image1.
    model: 'homography' (x1 ~ H x0) or 'fundamental' (x1^T F x0 = 0).
    threshold: inlier threshold in pixels (> 0).
    confidence: RANSAC confidence, in (0, 1).
    max_iters: maximum number of RANSAC iterations (>= 1).

  Returns:
    dict with `model` (`[3, 3]` float64, or None when no model is found),
    `inliers` (`[N]` bool), `num_inliers` (int) and `num_matches` (N).
  """
  if model not in MODELS:
    raise ValueError(f'model must be one of {MODELS}, got {model!r}')
  k0, k1 = _points('keypoints0', keypoints0), _points('keypoints1', keypoints1)
  if len(k0) != len(k1):
    raise ValueError(f'keypoints0 and keypoints1 must have the same length, '
                     f'got {len(k0)} and {len(k1)}')
  if not (np.isfinite(threshold) and threshold > 0):
    raise ValueError(f'threshold must be a positive number of pixels, got {threshold}')
  if not 0 < confidence < 1:
    raise ValueError(f'confidence must be in (0, 1), got {confidence}')
  if int(max_iters) < 1:
    raise ValueError(f'max_iters must be at least 1, got {max_iters}')
  n = len(k0)
  result = {'model': None, 'inliers': np.zeros(n, bool), 'num_inliers': 0, 'num_matches': n}
  if n < MIN_MATCHES[model]:
    return result
  try:
    if model == 'homography':
      estimate, mask = cv2.findHomography(k0, k1, cv2.USAC_MAGSAC, ransacReprojThreshold=threshold,
                                          maxIters=int(max_iters), confidence=confidence)
    else:
      estimate, mask = cv2.findFundamentalMat(k0, k1, cv2.USAC_MAGSAC, threshold, confidence,
                                              int(max_iters))
  except cv2.error:   # Degenerate sets (all points equal, collinear) on some OpenCV builds.
    return result
  if estimate is None or mask is None or estimate.shape != (3, 3) or not np.all(np.isfinite(estimate)):
    return result
  inliers = mask.ravel().astype(bool)
  result.update(model=estimate.astype(np.float64), inliers=inliers,
                num_inliers=int(inliers.sum()))
  return result
