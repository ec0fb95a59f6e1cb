"""Random homographies, warping and corner error.

Shared by the homography data pipeline, the homography supervision and the
homography benchmark, so all of them draw from the same families of transforms.

A family (`HomographyRanges`) is a set of uniform ranges. One draw composes

    H = [P_origin] . T(a1) . R(theta) . S(s) . [P_centre] . T(-a0)

(image0 pixels -> image1 pixels, (x, y), x = column): the image0 point a0 goes
to the image1 point a1, rotated by theta and scaled by s around it. P has the
projective row (2 px / w, 2 py / h, 1). With `perspective_at='centre'` it acts
in coordinates centred on a0 (the paper's family: a perspective value p moves
the homogeneous scale at the image border by a factor (1 +/- p)); with
`perspective_at='origin'` it acts last, in pixel coordinates anchored at the
image origin (the same values then distort the far corner most).

The paper gives the ranges of its benchmark (scale [0.8, 1.2], perspective
distortion [-0.15, 0.15], rotation [-15, 15] degrees) but no formula; the
default family is that one, centred (a0 = a1 = image centre):

    H = T(c) . R(theta) . S(s) . P(px, py) . T(-c)

Other families move the anchors (a zoomed crop at any position of image0, as
a narrower thermal field of view; a translation of the view) or draw the scale
log-uniformly (zoom in and out equally often). Draws of the default family are
unchanged by these options: their extra values are drawn only when a range
is not a single value.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import cv2
import numpy as np


PERSPECTIVE_AT = ('centre', 'origin')


@dataclasses.dataclass(frozen=True)
class HomographyRanges:
  """One family of random homographies: uniform ranges of each parameter.

  `anchor0`: range of both coordinates of a0, as fractions of (w, h).
  `anchor1`: range of a1 likewise; None puts a1 at a0 + `shift` (fractions).
  """
  scale: tuple[float, float] = (0.8, 1.2)
  perspective: tuple[float, float] = (-0.15, 0.15)
  rotation_deg: tuple[float, float] = (-15.0, 15.0)
  log_scale: bool = False
  perspective_at: str = 'centre'
  anchor0: tuple[float, float] = (0.5, 0.5)
  anchor1: tuple[float, float] | None = None
  shift: tuple[float, float] = (0.0, 0.0)

  def __post_init__(self):
    if self.perspective_at not in PERSPECTIVE_AT:
      raise ValueError(f'perspective_at must be one of {PERSPECTIVE_AT}, '
                       f'got {self.perspective_at!r}')
    ranges = dict(scale=self.scale, perspective=self.perspective, rotation_deg=self.rotation_deg,
                  anchor0=self.anchor0, shift=self.shift)
    if self.anchor1 is not None:
      ranges['anchor1'] = self.anchor1
    for name, (lo, hi) in ranges.items():
      if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        raise ValueError(f'homography range {name} must be finite with lo <= hi, got {(lo, hi)}')
    if self.scale[0] <= 0:
      raise ValueError(f'homography scale range must be positive, got {self.scale}')


@dataclasses.dataclass(frozen=True)
class HomographyParams:
  scale: float
  perspective: tuple[float, float]
  rotation_deg: float
  perspective_at: str = 'centre'
  anchor0: tuple[float, float] = (0.5, 0.5)   # fractions of (w, h)
  anchor1: tuple[float, float] = (0.5, 0.5)


def _draw_pair(rng: np.random.Generator, bounds: tuple[float, float]) -> tuple[float, float]:
  """Two uniform draws in `bounds`; none (the value twice) when the range is one value."""
  lo, hi = bounds
  if lo == hi:
    return float(lo), float(lo)
  return float(rng.uniform(lo, hi)), float(rng.uniform(lo, hi))


def sample_params(rng: np.random.Generator,
                  ranges: HomographyRanges = HomographyRanges()) -> HomographyParams:
  """Draws one set of parameters uniformly inside `ranges` (scale log-uniformly if asked)."""
  if ranges.log_scale:
    scale = float(np.exp(rng.uniform(*np.log(ranges.scale))))
  else:
    scale = float(rng.uniform(*ranges.scale))
  perspective = (float(rng.uniform(*ranges.perspective)), float(rng.uniform(*ranges.perspective)))
  rotation = float(rng.uniform(*ranges.rotation_deg))
  anchor0 = _draw_pair(rng, ranges.anchor0)
  if ranges.anchor1 is not None:
    anchor1 = _draw_pair(rng, ranges.anchor1)
  else:
    shift = _draw_pair(rng, ranges.shift)
    anchor1 = (anchor0[0] + shift[0], anchor0[1] + shift[1])
  return HomographyParams(scale=scale, perspective=perspective, rotation_deg=rotation,
                          perspective_at=ranges.perspective_at, anchor0=anchor0, anchor1=anchor1)


def _translation(x: float, y: float) -> np.ndarray:
  return np.array([[1, 0, x], [0, 1, y], [0, 0, 1]], np.float64)


def compose(params: HomographyParams, width: int, height: int) -> np.ndarray:
  """The 3x3 float64 homography (image0 pixels -> image1 pixels) for `params`."""
  a0 = (params.anchor0[0] * width, params.anchor0[1] * height)
  a1 = (params.anchor1[0] * width, params.anchor1[1] * height)
  px, py = params.perspective
  persp = np.array([[1, 0, 0], [0, 1, 0], [2 * px / width, 2 * py / height, 1]],
                   np.float64)
  s = params.scale
  scale = np.diag([s, s, 1.0])
  t = np.deg2rad(params.rotation_deg)
  rot = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0],
                  [0, 0, 1]], np.float64)
  if params.perspective_at == 'centre':
    h = _translation(*a1) @ rot @ scale @ persp @ _translation(-a0[0], -a0[1])
  else:
    h = persp @ _translation(*a1) @ rot @ scale @ _translation(-a0[0], -a0[1])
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


def sample_mixture(rng: np.random.Generator, width: int, height: int,
                   families: Sequence[tuple[float, HomographyRanges]]) -> tuple[np.ndarray, int]:
  """A homography from a weighted mixture of families: (`[3, 3]`, index of the family drawn).

  One family is drawn by weight (no draw when there is one), then its parameters.
  """
  weights = np.array([w for w, _ in families], np.float64)
  if not len(weights) or np.any(~np.isfinite(weights)) or np.any(weights < 0) or not weights.sum():
    raise ValueError(f'homography family weights must be >= 0 with a positive sum, got {weights}')
  index = 0 if len(families) == 1 else int(rng.choice(len(families), p=weights / weights.sum()))
  return sample_homography(rng, width, height, families[index][1]), index
