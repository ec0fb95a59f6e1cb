"""Pose, epipolar and homography metrics (the official XoFTR / LoFTR protocols).

A numpy port of the official `src/utils/metrics.py`. Behaviour kept on purpose
(checked against `metrics.npz` from the official code):

* `estimate_pose`: fewer than 5 matches -> None; keypoints normalised by the
  intrinsics; the pixel threshold is divided by mean(fx0, fy0, fx1, fy1);
  `cv2.findEssentialMat` with an identity camera; every 3x3 solution goes
  through `cv2.recoverPose` (distance threshold 1e9) and the one with most
  cheirality inliers wins; the returned inlier mask is the RANSAC mask.
* `relative_pose_error`: t_err = min(angle, 180 - angle) (sign ambiguity of E).
* `symmetric_epipolar_distance` is the *metric* version: squared distance in
  normalised coordinates, no epsilon in the denominators (the loss has 1e-9).
* `error_auc`: a 0 is prepended to the sorted errors, recall is
  linspace(0, 1, n + 1), the curve is integrated (trapezoid) up to the
  threshold, where it is held at the recall of the last error strictly below
  it, and divided by the threshold. Errors equal to a threshold do not count
  (`searchsorted` left), inf errors never count.
  Deliberate difference: the official function ignores its `thresholds`
  argument and always uses (5, 10, 20); ours honours it, so the same function
  serves the homography AUC at (3, 5, 10). With the default thresholds the
  numbers are identical.
* `aggregate_metrics` de-duplicates identifiers keeping the *last* occurrence
  and uses max(R_err, t_err) as the pose error.
"""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

POSE_AUC_THRESHOLDS = (5.0, 10.0, 20.0)
HOMOGRAPHY_AUC_THRESHOLDS = (3.0, 5.0, 10.0)


def _check_points(name: str, pts: np.ndarray) -> np.ndarray:
  pts = np.asarray(pts)
  if pts.ndim != 2 or pts.shape[1] != 2:
    raise ValueError(f'{name} must have shape [N, 2] (x, y), got {pts.shape}')
  return pts


def _normalise(pts: np.ndarray, k: np.ndarray) -> np.ndarray:
  """Pixel (x, y) `[N, 2]` -> normalised camera coordinates `[N, 2]`."""
  return (pts - k[[0, 1], [2, 2]][None]) / k[[0, 1], [0, 1]][None]


def essential_from_pose(t_0to1: np.ndarray) -> np.ndarray:
  """E = [t]x R `[3, 3]` from the relative pose `[4, 4]` (or `[3, 4]`)."""
  t = t_0to1[:3, 3]
  tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]],
                t_0to1.dtype)
  return tx @ t_0to1[:3, :3]


def relative_pose_error(t_0to1: np.ndarray, r: np.ndarray, t: np.ndarray,
                        ignore_gt_t_thr: float = 0.0) -> tuple[float, float]:
  """(t_err, R_err) in degrees of the estimate (R `[3, 3]`, t `[3]`) vs the GT `[4, 4]`."""
  t_gt = t_0to1[:3, 3]
  norms = np.linalg.norm(t) * np.linalg.norm(t_gt)
  t_err = np.rad2deg(np.arccos(np.clip(np.dot(t, t_gt) / norms, -1.0, 1.0)))
  t_err = min(t_err, 180.0 - t_err)
  if np.linalg.norm(t_gt) < ignore_gt_t_thr:  # Pure rotation: t is undefined.
    t_err = 0.0
  cos = np.clip((np.trace(r.T @ t_0to1[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
  r_err = np.rad2deg(np.abs(np.arccos(cos)))
  return float(t_err), float(r_err)


def symmetric_epipolar_distance(pts0: np.ndarray, pts1: np.ndarray,
                                e: np.ndarray, k0: np.ndarray,
                                k1: np.ndarray) -> np.ndarray:
  """Squared symmetric epipolar distance `[N]` (normalised coordinates, no eps).

  pts0, pts1: `[N, 2]` pixel (x, y); e: `[3, 3]`; k0, k1: `[3, 3]`.
  Computed in float64 whatever the input dtype.
  """
  pts0 = _check_points('pts0', pts0).astype(np.float64)
  pts1 = _check_points('pts1', pts1).astype(np.float64)
  if len(pts0) != len(pts1):
    raise ValueError(f'pts0 and pts1 differ in length: {len(pts0)} vs {len(pts1)}')
  e, k0, k1 = (np.asarray(a, np.float64) for a in (e, k0, k1))
  ones = np.ones((len(pts0), 1))
  p0 = np.concatenate([_normalise(pts0, k0), ones], axis=1)
  p1 = np.concatenate([_normalise(pts1, k1), ones], axis=1)
  ep0 = p0 @ e.T  # [N, 3]
  p1ep0 = np.sum(p1 * ep0, axis=-1)  # [N]
  etp1 = p1 @ e  # [N, 3]
  with np.errstate(divide='ignore', invalid='ignore'):
    return p1ep0**2 * (1.0 / (ep0[:, 0]**2 + ep0[:, 1]**2) +
                       1.0 / (etp1[:, 0]**2 + etp1[:, 1]**2))


def batched_epipolar_errors(pts0: np.ndarray, pts1: np.ndarray,
                            batch_ids: np.ndarray, t_0to1: np.ndarray,
                            k0: np.ndarray, k1: np.ndarray) -> np.ndarray:
  """Epipolar errors of a batch of match lists, `[M]` grouped by batch index.

  pts0, pts1: `[M, 2]`; batch_ids: `[M]`; t_0to1: `[B, 4, 4]`; k0, k1:
  `[B, 3, 3]`. Like the official `compute_symmetrical_epipolar_errors`, the
  output is the concatenation over b = 0..B-1 of the errors of the matches
  with batch id b (so it is in input order only when ids are sorted).
  """
  batch_ids = np.asarray(batch_ids)
  return np.concatenate([
      symmetric_epipolar_distance(pts0[batch_ids == b], pts1[batch_ids == b],
                                  essential_from_pose(t_0to1[b]), k0[b], k1[b])
      for b in range(len(t_0to1))
  ])


def estimate_pose(kpts0: np.ndarray, kpts1: np.ndarray, k0: np.ndarray,
                  k1: np.ndarray, thresh: float, conf: float = 0.99999):
  """Relative pose by RANSAC on the essential matrix.

  kpts0, kpts1: `[N, 2]` pixel (x, y) in the images whose intrinsics are k0, k1.
  Returns (R `[3, 3]`, t `[3]` unit, inliers `[N]` bool) or None (fewer than 5
  matches or no solution).
  """
  kpts0 = _check_points('kpts0', kpts0)
  kpts1 = _check_points('kpts1', kpts1)
  if len(kpts0) < 5:
    return None
  n0 = _normalise(kpts0.astype(np.float64), np.asarray(k0, np.float64))
  n1 = _normalise(kpts1.astype(np.float64), np.asarray(k1, np.float64))
  ransac_thr = thresh / np.mean([k0[0, 0], k0[1, 1], k1[0, 0], k1[1, 1]])
  e, mask = cv2.findEssentialMat(n0, n1, np.eye(3), threshold=ransac_thr,
                                 prob=conf, method=cv2.RANSAC)
  if e is None:
    return None
  best_num_inliers, best = 0, None
  for e_k in np.split(e, len(e) // 3):
    num_inliers, r, t, _ = cv2.recoverPose(e_k, n0, n1, np.eye(3), 1e9,
                                           mask=mask)
    if num_inliers > best_num_inliers:
      best_num_inliers = num_inliers
      best = (r, t[:, 0], mask.ravel() > 0)
  return best


def error_auc(errors: Sequence[float],
              thresholds: Sequence[float] = POSE_AUC_THRESHOLDS) -> dict[str, float]:
  """Area under the recall-vs-error curve up to each threshold, in [0, 1].

  errors: `[N]` (inf = failure). Returns {'auc@<thr>': value} with thresholds
  formatted like the official keys ('auc@5', 'auc@10', ...).
  """
  errors = [0.0] + sorted(float(e) for e in errors)
  recall = list(np.linspace(0, 1, len(errors)))
  aucs = {}
  for thr in thresholds:
    last_index = int(np.searchsorted(errors, thr))
    y = recall[:last_index] + [recall[last_index - 1]]
    x = errors[:last_index] + [thr]
    aucs[f'auc@{thr:g}'] = float(np.trapezoid(y, x) / thr)
  return aucs


def epidist_prec(errors: Sequence[np.ndarray],
                 thresholds: Sequence[float]) -> list[float]:
  """Mean over pairs of the fraction of matches with epipolar error < thr.

  errors: one `[M_i]` array per pair; a pair without matches has precision 0.
  """
  precisions = []
  for thr in thresholds:
    per_pair = [np.mean(np.asarray(e) < thr) if len(e) else 0.0 for e in errors]
    precisions.append(float(np.mean(per_pair)) if per_pair else 0.0)
  return precisions


def aggregate_metrics(identifiers: Sequence[str], r_errs: Sequence[float],
                      t_errs: Sequence[float], epi_errs: Sequence[np.ndarray],
                      epi_err_thr: float = 5e-4,
                      thresholds: Sequence[float] = POSE_AUC_THRESHOLDS) -> dict[str, float]:
  """Pose AUC and matching precision over a data set, one entry per identifier.

  Duplicated identifiers keep their last occurrence (official behaviour).
  Returns {'auc@5', 'auc@10', 'auc@20', 'prec@5e-04'} (fractions).
  """
  if not len(identifiers) == len(r_errs) == len(t_errs) == len(epi_errs):
    raise ValueError('identifiers, r_errs, t_errs and epi_errs differ in length: '
                     f'{len(identifiers)}, {len(r_errs)}, {len(t_errs)}, {len(epi_errs)}')
  last = {iden: i for i, iden in enumerate(identifiers)}
  keep = list(last.values())
  pose_errors = np.maximum(np.asarray(r_errs, np.float64),
                           np.asarray(t_errs, np.float64))[keep]
  result = error_auc(pose_errors, thresholds)
  (prec,) = epidist_prec([epi_errs[i] for i in keep], [epi_err_thr])
  result[f'prec@{epi_err_thr:.0e}'] = prec
  return result
