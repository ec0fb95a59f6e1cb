"""A visible / pseudo-thermal example pair with a known homography, built on any machine.

The photo is scikit-image's bundled `data/motorcycle_left.png` (the left view of
the Middlebury "Motorcycle" stereo scene, 500 x 741; the optional `demo` extra
installs it; read from the installed files, skimage itself is not imported) or
any RGB image. With seed 2 (the default) the shipped weights recover the
homography within about 6 px. That photo was picked by trying six of
scikit-image's photos with four seeds each (the seed re-picked for the current
weights): the shipped tiny model gets between 1.7 and 55 px of corner error on
them (docs/model_card.md). It is a demo, not a
benchmark; the RoadScene table is. Image0 is the photo in gray;
image1 is the photo rendered pseudo-thermal (`data.augment.pseudo_thermal`, the
training augmentation) and warped by a random homography in the paper's ranges
(`homography.sample_homography`). `run` matches them and scores the RANSAC
homography by its mean corner error, as tools/eval_homography.py does.
"""
from __future__ import annotations

import importlib.util
import pathlib

import numpy as np

from xoftr_jax import homography
from xoftr_jax.data import augment, io
from xoftr_jax.evaluation import homography_benchmark

PHOTO = 'motorcycle_left.png'
SEED = 2


def example_photo_path() -> pathlib.Path:
  """Path of scikit-image's bundled `motorcycle_left.png`; a clear error without scikit-image."""
  spec = importlib.util.find_spec('skimage')
  path = (pathlib.Path(spec.origin).parent / 'data' / PHOTO) if spec and spec.origin else None
  if path is None or not path.is_file():
    raise FileNotFoundError("the example photo comes with scikit-image: pip install "
                            "'xoftr-jax[demo]' (or pass --image PATH, any RGB photo)")
  return path


def example_pair(rgb: np.ndarray, seed: int = SEED):
  """uint8 RGB `[H, W, 3]` -> (visible gray `[H, W]`, pseudo-thermal gray `[H, W]`, H_0to1 `[3, 3]`).

  The pseudo-thermal image is still aligned with the visible one: warp it by
  `H_0to1` (what `run` does) to get the matching problem.
  """
  if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
    raise ValueError(f'the example photo must be uint8 RGB [H, W, 3], got {rgb.dtype} {rgb.shape}')
  rng = np.random.default_rng(seed)
  thermal = augment.pseudo_thermal(rgb, rng)
  h_0to1 = homography.sample_homography(rng, rgb.shape[1], rgb.shape[0])
  return io.rgb_to_gray(rgb), thermal, h_0to1


def read_photo(image: str | pathlib.Path | None = None) -> np.ndarray:
  """uint8 RGB `[H, W, 3]` of `image` (default: the bundled photo)."""
  return io.read_image(example_photo_path() if image is None else image, color=True)


def run(matcher, image: str | pathlib.Path | np.ndarray | None = None, seed: int = SEED,
        ransac_thr: float = 3.0) -> homography_benchmark.Sample:
  """Builds the example pair from `image` (a path, default the bundled photo, or the uint8
  RGB photo of `read_photo`), matches and scores it."""
  rgb = image if isinstance(image, np.ndarray) else read_photo(image)
  visible, thermal, h_0to1 = example_pair(rgb, seed)
  return homography_benchmark.evaluate_sample(matcher, visible, thermal, h_0to1, ransac_thr)
