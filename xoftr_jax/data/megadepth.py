"""MegaDepth in the LoFTR index format (the official `MegaDepthDataset`).

Layout (LoFTR / XoFTR `data/megadepth`):

    <root>/phoenix/S6/zl548/MegaDepth_v1/<scene>/dense0/imgs/*.jpg
    <root>/phoenix/S6/zl548/MegaDepth_v1/<scene>/dense0/depths/*.h5   (dataset 'depth')
    <npz_root>/<scene_info>.npz   image_paths, depth_paths, intrinsics, poses, pair_infos
    <list_path>                    one scene_info name per line (without .npz)

`pair_infos` holds `((idx0, idx1), overlap_score, central_matches)`; pairs with
`overlap_score > min_overlap_score` are kept (0 in the 'test' split, as the
official loader forces). `image_paths` are rewritten from the D2-Net layout to
`phoenix/S6/zl548/MegaDepth_v1/<scene>/dense0/imgs/<file>` (the official
`correct_image_paths`, applied unconditionally there; a flag here).
"""
from __future__ import annotations

import os
import posixpath

import h5py
import numpy as np

from xoftr_jax.data import augment as augment_lib
from xoftr_jax.data import io
from xoftr_jax.data import sources


def correct_image_path(path: str) -> str:
  """D2-Net undistorted path -> MegaDepth_v1 path (official `correct_image_paths`)."""
  folds = path.split('/')
  if len(folds) < 4:
    raise ValueError(f'cannot correct MegaDepth image path {path!r} (expected '
                     '<dir>/<scene>/<dir>/<file>)')
  return posixpath.join('phoenix/S6/zl548/MegaDepth_v1/', folds[1], 'dense0/imgs', folds[3])


def read_depth(path: str, pad_size: int | None) -> np.ndarray:
  """float32 depth `[h, w]` from a MegaDepth h5, zero padded to `[pad_size, pad_size]`."""
  with h5py.File(path, 'r') as f:
    if 'depth' not in f:
      raise KeyError(f'{path}: no "depth" dataset (keys {list(f.keys())})')
    depth = np.asarray(f['depth'], np.float32)
  return depth if pad_size is None else io.pad_bottom_right(depth, pad_size)


def relative_poses(pose0: np.ndarray, pose1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """World-to-camera poses `[4, 4]` -> (T_0to1, T_1to0) float32 as the official loaders.

  `T_0to1 = T1 @ inv(T0)` in float64 then cast; `T_1to0` inverts the float32 matrix.
  """
  t_0to1 = np.matmul(pose1, np.linalg.inv(pose0)).astype(np.float32)[:4, :4]
  return t_0to1, np.linalg.inv(t_0to1).astype(np.float32)


_SCENE_KEYS = ('image_paths', 'depth_paths', 'intrinsics', 'poses', 'pair_infos')


class MegaDepth(sources.ScenePairs):
  """All pairs of the listed scenes; one subset per scene for scene-balanced sampling."""

  name = 'MegaDepth'

  def __init__(self, root: str, npz_root: str, list_path: str | None = None,
               scenes: tuple[str, ...] | None = None, split: str = 'train',
               min_overlap_score: float = 0.0, resize: int | None = 640, df: int | None = 8,
               pad: bool = True, depth_pad_size: int | None = 2000, load_depth: bool = True,
               augment: str | None = 'pseudo_thermal', correct_image_paths: bool = True,
               coarse_stride: int = 8):
    if split not in ('train', 'val', 'test'):
      raise ValueError(f"MegaDepth split must be 'train', 'val' or 'test', got {split!r}")
    if augment not in (None, 'pseudo_thermal'):
      raise ValueError(f"MegaDepth augment must be None or 'pseudo_thermal', got {augment!r}")
    if split == 'test':
      min_overlap_score = 0.0  # As the official loader (it warns and sets 0).
    self.root = root
    self.options = sources.ImageOptions(resize, df, pad, coarse_stride)
    self.depth_pad_size = depth_pad_size
    self.load_depth = load_depth
    self.augment = augment
    infos = sources.load_scene_infos(npz_root, list_path, scenes, _SCENE_KEYS,
                                     f'MegaDepth {split} scenes')
    self.scene_ids, self.scenes, pairs = [], [], []
    for scene_id, scene in infos:
      kept = [(len(self.scenes), i0, i1) for (i0, i1), score, *_ in scene.pop('pair_infos')
              if score > min_overlap_score]
      if kept:
        if correct_image_paths:
          scene['image_paths'] = np.array(
              [None if p is None else correct_image_path(str(p)) for p in scene['image_paths']],
              dtype=object)
        self.scene_ids.append(scene_id)
        self.scenes.append(scene)
        pairs.extend(kept)
    if not pairs:
      raise ValueError(f'MegaDepth: no pair with overlap > {min_overlap_score} in '
                       f'{len(infos)} scenes')
    self.pairs = np.asarray(pairs, np.int64)  # [N, 3] (scene, idx0, idx1)

  def _read_gray(self, path: str, pseudo_thermal: bool, rng: np.random.Generator) -> np.ndarray:
    if self.augment is None:
      return io.read_image(path)
    # With an augmentation the official loader reads both images in colour
    # and converts with RGB2GRAY, the unaugmented one too.
    rgb = io.read_image(path, color=True)
    return augment_lib.pseudo_thermal(rgb, rng) if pseudo_thermal else io.rgb_to_gray(rgb)

  def load(self, index: int, rng: np.random.Generator) -> dict:
    scene_k, idx0, idx1 = self.pairs[self._check_index(index)]
    scene = self.scenes[scene_k]
    paths = [scene['image_paths'][i] for i in (idx0, idx1)]
    # Official random_switch: image `im_num` stays visible, the other one
    # becomes pseudo-thermal.
    thermal_side = int(rng.integers(2))
    grays = [self._read_gray(os.path.join(self.root, p), side == thermal_side, rng)
             for side, p in enumerate(paths)]
    example = io.pair_fields(self.options.prepare(grays[0]), self.options.prepare(grays[1]))
    if self.load_depth:
      for side, i in enumerate((idx0, idx1)):
        example[f'depth{side}'] = read_depth(
            os.path.join(self.root, scene['depth_paths'][i]), self.depth_pad_size)
    t_0to1, t_1to0 = relative_poses(scene['poses'][idx0], scene['poses'][idx1])
    example.update(
        K0=np.asarray(scene['intrinsics'][idx0], np.float32).reshape(3, 3),
        K1=np.asarray(scene['intrinsics'][idx1], np.float32).reshape(3, 3),
        T_0to1=t_0to1, T_1to0=t_1to0, warp_kind=np.int32(sources.WARP_DEPTH),
        pair_id=sources.make_pair_id(self.name, self.scene_ids[scene_k],
                                     os.path.basename(paths[0]), os.path.basename(paths[1])),
        dataset_name=self.name)
    return example
