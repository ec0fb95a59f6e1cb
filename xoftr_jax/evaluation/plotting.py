"""Benchmark pictures with OpenCV: match pictures and cumulative-error (AUC) curves.

Match pictures follow the paper's figures: green = correct match (epipolar
error < 5e-4 for pose, reprojection error under the ground-truth homography
< 3 px for homography), red = wrong. OpenCV only (no
matplotlib), so the benchmarks need no plotting dependency.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from xoftr_jax import homography, visualize
from xoftr_jax.evaluation import metrics

GREEN, RED = (40, 200, 40), (40, 40, 230)  # BGR.
# Distinct BGR colours for the curves (tab10-like).
PALETTE = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214),
           (189, 103, 148), (75, 86, 140), (194, 119, 227), (127, 127, 127),
           (34, 189, 188), (207, 190, 23)]


def draw_matches(image0: np.ndarray, image1: np.ndarray, kpts0: np.ndarray,
                 kpts1: np.ndarray, correct: np.ndarray,
                 text: Sequence[str] = (), max_lines: int = 400) -> np.ndarray:
  """`visualize.draw_matches` with green (correct) / red (wrong) lines, correct on top.

  kpts0, kpts1: `[N, 2]` (x, y) in the given images; correct: `[N]` bool;
  `text` goes on a dark band above the images.
  """
  correct = np.asarray(correct, bool)
  colours = np.where(correct[:, None], np.array(GREEN), np.array(RED))
  return visualize.draw_matches(image0, image1, kpts0, kpts1, confidence=correct.astype(float),
                                colours=colours, text=list(text), max_lines=max_lines,
                                alpha=1.0, legend=False, order='bgr')


def save_homography_figure(path, sample, h_gt: np.ndarray, method: str,
                           thr: float) -> None:
  """Picture of a `homography_benchmark.Sample`: all matches, green = within `thr` px."""
  kpts0, kpts1 = sample.matches['keypoints0'], sample.matches['keypoints1']
  if len(kpts0):
    correct = np.linalg.norm(homography.apply(h_gt, kpts0) - kpts1, axis=1) < thr
  else:
    correct = np.zeros(0, bool)
  text = [method, f'matches {sample.num_matches}  inliers {sample.num_inliers}  '
          f'correct {int(correct.sum())}', f'corner error {sample.corner_error:.2f} px']
  picture = draw_matches(sample.image0, sample.image1, kpts0, kpts1, correct, text)
  visualize.write_picture(path, picture)


def save_case_figure(path, case, matches: Mapping[str, np.ndarray], correct: np.ndarray,
                     inliers: np.ndarray, row: Mapping, method: str, protocol: str,
                     thr: float) -> None:
  """Picture of one suite case (`homography_benchmark.Case`): all matches, green = within
  `thr` px of the ground truth, red otherwise (all red where there is no ground truth)."""
  kpts0, kpts1 = matches['keypoints0'], matches['keypoints1']
  text = [f'{method}  {protocol}  {case.key}',
          f'matches {len(kpts0)}  inliers {int(np.sum(inliers))}  '
          f'correct {int(np.sum(correct))} (< {thr:g} px)']
  if case.h_gt is None:
    text.append('no true correspondence: every match is wrong')
  else:
    text.append(f'corner error {row["corner_error"]:.2f} px')
  visualize.write_picture(path, draw_matches(case.image0, case.image1, kpts0, kpts1, correct, text))


def save_pose_figure(path, image0: np.ndarray, image1: np.ndarray,
                     kpts0: np.ndarray, kpts1: np.ndarray, epi_errs: np.ndarray,
                     inliers: np.ndarray, thr: float, text: Sequence[str]) -> None:
  """Pose picture as in the paper: RANSAC inliers only, green = epipolar error < thr."""
  inliers = np.asarray(inliers, bool)
  correct = np.asarray(epi_errs)[inliers] < thr
  lines = list(text) + [f'inliers {int(inliers.sum())}/{len(inliers)}  '
                        f'correct {int(correct.sum())} (epi < {thr:.0e})']
  picture = draw_matches(image0, image1, kpts0[inliers], kpts1[inliers], correct, lines)
  visualize.write_picture(path, picture)


def draw_auc_curves(errors: Mapping[str, np.ndarray], thresholds: Sequence[float],
                    unit: str, title: str, size=(720, 480)) -> np.ndarray:
  """Cumulative error curves (fraction of samples with error <= x), BGR image.

  errors: method -> `[N]` errors (inf = failure). The x axis runs from 0 to
  the largest threshold, which are marked; the legend gives the AUCs.
  """
  width, height = size
  left, right, top, bottom = 60, 20, 40, 50
  canvas = np.full((height, width, 3), 255, np.uint8)
  x_max = float(max(thresholds))
  plot_w, plot_h = width - left - right, height - top - bottom

  def to_px(x, y):
    return (int(round(left + x / x_max * plot_w)), int(round(top + (1 - y) * plot_h)))

  for tick in np.linspace(0, 1, 6):  # Horizontal grid + y labels.
    cv2.line(canvas, to_px(0, tick), to_px(x_max, tick), (225, 225, 225), 1)
    cv2.putText(canvas, f'{tick:.1f}', (8, to_px(0, tick)[1] + 4),
                cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
  for thr in thresholds:  # Threshold markers + x labels.
    cv2.line(canvas, to_px(thr, 0), to_px(thr, 1), (200, 200, 200), 1)
    cv2.putText(canvas, f'{thr:g}', (to_px(thr, 0)[0] - 6, to_px(0, 0)[1] + 18),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
  cv2.rectangle(canvas, to_px(0, 1), to_px(x_max, 0), (0, 0, 0), 1)
  cv2.putText(canvas, f'error ({unit})', (left + plot_w // 2 - 40, height - 10),
              cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
  cv2.putText(canvas, title, (left, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0),
              1, cv2.LINE_AA)
  header = 'AUC@' + '/'.join(f'{t:g}' for t in thresholds) + ' (%)'
  cv2.putText(canvas, header, (left + 10, top + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
              (0, 0, 0), 1, cv2.LINE_AA)
  legend_y = top + 36
  for i, (name, errs) in enumerate(errors.items()):
    colour = PALETTE[i % len(PALETTE)]
    errs = np.sort(np.asarray(errs, np.float64))
    xs = np.linspace(0, x_max, 400)
    recall = np.searchsorted(errs, xs, side='right') / max(len(errs), 1)
    points = np.array([to_px(x, y) for x, y in zip(xs, recall)], np.int32)
    cv2.polylines(canvas, [points], False, colour, 2, cv2.LINE_AA)
    aucs = metrics.error_auc(errs, thresholds)
    label = f'{name}: ' + ' / '.join(f'{100 * v:.1f}' for v in aucs.values())
    cv2.line(canvas, (left + 10, legend_y - 4), (left + 30, legend_y - 4), colour, 2)
    cv2.putText(canvas, label, (left + 36, legend_y), cv2.FONT_HERSHEY_SIMPLEX,
                0.45, (0, 0, 0), 1, cv2.LINE_AA)
    legend_y += 18
  return canvas


def save_auc_curves(path, *args, **kwargs) -> None:
  """`draw_auc_curves(...)` written to `path`."""
  visualize.write_picture(path, draw_auc_curves(*args, **kwargs))
