"""Random homographies (the XoFTR paper's protocol), warping and corner error.

Shared by the homography data pipeline, the homography supervision and the
RoadScene benchmark, so all of them draw the same family of transforms.

The paper gives the ranges (scale [0.8, 1.2], perspective distortion
[-0.15, 0.15], rotation [-15, 15] degrees) but no formula. We compose, around
the image centre c = (w/2, h/2):

    H = T(c) . R(theta) . S(s) . P(px, py) . T(-c)

where P has the projective row (2 px / w, 2 py / h, 1): a perspective value
p moves the homogeneous scale at the image border by a factor (1 +/- p), i.e.
it is the relative foreshortening at the edge, independent of the image size.
All coordinates are (x, y) pixels, x = column.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np


@dataclasses.dataclass(frozen=True)
class HomographyRanges:
  scale: tuple[float, float] = (0.8, 1.2)
  perspective: tuple[float, float] = (-0.15, 0.15)
  rotation_deg: tuple[float, float] = (-15.0, 15.0)


@dataclasses.dataclass(frozen=True)
class HomographyParams:
  scale: float
  perspective: tuple[float, float]
  rotation_deg: float


def sample_params(rng: np.random.Generator,
                  ranges: HomographyRanges = HomographyRanges()) -> HomographyParams:
  """Draws one set of parameters uniformly inside `ranges`."""
  return HomographyParams(
      scale=float(rng.uniform(*ranges.scale)),
      perspective=(float(rng.uniform(*ranges.perspective)),
                   float(rng.uniform(*ranges.perspective))),
      rotation_deg=float(rng.uniform(*ranges.rotation_deg)))


def compose(params: HomographyParams, width: int, height: int) -> np.ndarray:
  """The 3x3 float64 homography (image0 pixels -> image1 pixels) for `params`."""
  cx, cy = width / 2.0, height / 2.0
  to_centre = np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1]], np.float64)
  from_centre = np.array([[1, 0, cx], [0, 1, cy], [0, 0, 1]], np.float64)
  px, py = params.perspective
  persp = np.array([[1, 0, 0], [0, 1, 0], [2 * px / width, 2 * py / height, 1]],
                   np.float64)
  s = params.scale
  scale = np.diag([s, s, 1.0])
  t = np.deg2rad(params.rotation_deg)
  rot = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0],
                  [0, 0, 1]], np.float64)
  h = from_centre @ rot @ scale @ persp @ to_centre
  return h / h[2, 2]


def sample_homography(rng: np.random.Generator, width: int, height: int,
                      ranges: HomographyRanges = HomographyRanges()) -> np.ndarray:
  """A random 3x3 homography for an image of `width` x `height` pixels."""
  return compose(sample_params(rng, ranges), width, height)


def apply(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
  """Maps points `[N, 2]` (x, y) through the homography `h` `[3, 3]`."""
  pts = np.asarray(pts, np.float64)
  homog = np.concatenate([pts, np.ones_like(pts[:, :1])], axis=1) @ h.T
  return homog[:, :2] / homog[:, 2:3]


def warp_image(image: np.ndarray, h: np.ndarray, width: int, height: int,
               interpolation: int = cv2.INTER_LINEAR) -> tuple[np.ndarray, np.ndarray]:
  """Warps `image` by `h` onto a `height` x `width` canvas.

  Returns the warped image and its validity mask `[height, width]` (True
  where the pixel comes from inside the source image).
  """
  warped = cv2.warpPerspective(image, h, (width, height), flags=interpolation,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
  ones = np.ones(image.shape[:2], np.uint8)
  valid = cv2.warpPerspective(ones, h, (width, height), flags=cv2.INTER_NEAREST,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
  return warped, valid.astype(bool)


def corner_error(h_est: np.ndarray | None, h_gt: np.ndarray, width: int,
                 height: int) -> float:
  """Mean distance (pixels) of the four image corners mapped by `h_est` vs `h_gt`.

  The LoFTR HPatches protocol. `h_est=None` (estimation failed) gives inf.
  """
  if h_est is None or not np.all(np.isfinite(h_est)):
    return float('inf')
  corners = np.array([[0, 0], [width - 1, 0], [0, height - 1],
                      [width - 1, height - 1]], np.float64)
  err = np.linalg.norm(apply(h_est, corners) - apply(h_gt, corners), axis=1)
  return float(err.mean())
