"""METU-VisTIR evaluation pairs in the published scene_info format (official `VisTirDataset`).

Layout (XoFTR `data/METU_VisTIR`):

    <root>/<weather>/<scene>/{visible,thermal}/*.jpg
    <npz_root>/<scene_info>.npz   image_paths [N, 2], intrinsics [N, 2, (3, 3)],
                                  distortion_coefs [N, 2, k], poses [N, (4, 4)],
                                  pair_infos [(idx0, idx1), ...]
    <list_path>                    one scene_info name per line

Image0 of pair (idx0, idx1) is modality 0 of `idx0` (`image_paths[idx0][0]`,
`intrinsics[idx0][0]`, ...) and image1 is modality 1 of `idx1`. Each image is
undistorted with `cv2.getOptimalNewCameraMatrix(K, dist, (w, h), 0, (w, h))`
and `cv2.undistort`, its intrinsics replaced by the new camera matrix, then
resized (longer side 640, df 8) without padding; `K0`/`K1` stay at the
(undistorted) original resolution and `scale0`/`scale1` relate the two.
"""
from __future__ import annotations

import os

import cv2
import numpy as np

from xoftr_jax.data import io
from xoftr_jax.data import megadepth
from xoftr_jax.data import sources


def undistort(gray: np.ndarray, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Undistorted uint8 image and its new camera matrix `[3, 3]` float64 (alpha 0)."""
  h, w = gray.shape
  new_K, _ = cv2.getOptimalNewCameraMatrix(K, dist, (w, h), 0, (w, h))
  return cv2.undistort(gray, K, dist, None, new_K), new_K


class VisTir(sources.ScenePairs):
  """METU-VisTIR val/test pairs with intrinsics and relative poses (no depth)."""

  name = 'VisTir'

  def __init__(self, root: str, npz_root: str, list_path: str | None = None,
               scenes: tuple[str, ...] | None = None, split: str = 'test',
               resize: int | None = 640, df: int | None = 8, pad: bool = False,
               coarse_stride: int = 8):
    if split not in ('val', 'test'):
      raise ValueError(f"VisTir split must be 'val' or 'test', got {split!r}")
    self.root = root
    self.options = sources.ImageOptions(resize, df, pad, coarse_stride)
    infos = sources.load_scene_infos(
        npz_root, list_path, scenes,
        ('image_paths', 'intrinsics', 'distortion_coefs', 'poses', 'pair_infos'),
        f'VisTir {split} scenes')
    self.scene_ids = [scene_id for scene_id, _ in infos]
    self.scenes = [scene for _, scene in infos]
    pairs = [(k, int(i0), int(i1)) for k, scene in enumerate(self.scenes)
             for i0, i1 in scene.pop('pair_infos')]
    if not pairs:
      raise ValueError(f'VisTir: no pairs in {len(infos)} scenes')
    self.pairs = np.asarray(pairs, np.int64)  # [N, 3] (scene, idx0, idx1)

  def load(self, index: int, rng: np.random.Generator) -> dict:
    del rng  # Evaluation data: nothing random.
    scene_k, idx0, idx1 = self.pairs[self._check_index(index)]
    scene = self.scenes[scene_k]
    fields, intrinsics, names = [], [], []
    for side, idx in enumerate((idx0, idx1)):
      path = str(scene['image_paths'][idx][side])
      K = np.asarray(scene['intrinsics'][idx][side], np.float64).reshape(3, 3)
      dist = np.asarray(scene['distortion_coefs'][idx][side], np.float64)
      gray, new_K = undistort(io.read_image(os.path.join(self.root, path)), K, dist)
      fields.append(self.options.prepare(gray))
      intrinsics.append(new_K.astype(np.float32))
      names.append(path)
    example = io.pair_fields(*fields)
    t_0to1, t_1to0 = megadepth.relative_poses(scene['poses'][idx0], scene['poses'][idx1])
    example.update(K0=intrinsics[0], K1=intrinsics[1], T_0to1=t_0to1, T_1to0=t_1to0,
                   warp_kind=np.int32(sources.WARP_DEPTH),
                   pair_id=sources.make_pair_id(self.name, self.scene_ids[scene_k], *names),
                   dataset_name=self.name)
    return example
