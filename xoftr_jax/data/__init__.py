"""Data pipelines (grain) for XoFTR training and evaluation.

Every source yields ONE batch format. Per example a dict of numpy arrays;
batched, every array gets a leading `B` axis (strings become `[B]` str arrays).

Always present:
  image0, image1        float32 [H, W]      gray u8/255 in [0, 1], zero padded bottom-right
                                            (square) when the source pads
  pixel_mask0/1         bool [H, W]         True = real pixel (all True without padding)
  mask0, mask1          bool [H/8, W/8]     coarse validity, pixel_mask[::8, ::8] (the
                                            official nearest 1/8 interpolation)
  scale0, scale1        float32 [2]         (w_orig / w_resized, h_orig / h_resized)
  warp_kind             int32 []            0 = depth/pose, 1 = homography
  pair_id               str                 '<dataset>/<scene>/<name0>|<name1>'
  dataset_name          str
warp_kind 0 (MegaDepth, METU-VisTIR):
  K0, K1                float32 [3, 3]      intrinsics at ORIGINAL resolution
  T_0to1, T_1to0        float32 [4, 4]      relative poses (cam0 -> cam1 and back)
  depth0, depth1        float32 [Hd, Wd]    original-resolution depth zero padded to
                                            `depth_pad_size` (2000 for MegaDepth); only
                                            where depth exists (MegaDepth train/val)
warp_kind 1 (aligned pairs, image folders, KAIST):
  H_0to1                float32 [3, 3]      ORIGINAL-resolution (x, y) of image0 -> image1;
                                            multiply the coarse grid by 8 * scale exactly
                                            as for depth
MIM pretraining (KAIST) adds:
  image0_norm, image1_norm  float32 [H, W]  (x - mean) / (biased std + 1e-6) of the
                                            UNPADDED image, then zero padded
  mae_mask0, mae_mask1      float32 [L]     1 = masked, row-major patches of patch_size

Entry points: `build_train_loader`, `build_eval_loader` (pipeline.py),
`build_source`, the sources (megadepth, kaist, vistir, pairs, image_folder),
`augment.pseudo_thermal` and `batch.check_example`. Example configs:
`xoftr_jax.configs.data_presets`. See docs/data.md.

The names above are imported on first use, so the inference path's
`xoftr_jax.data.io` / `augment` do not load grain, h5py or the readers (the
[train] extra).
"""
import importlib

_LAZY = {'check_example': 'batch', 'WARP_DEPTH': 'batch', 'WARP_HOMOGRAPHY': 'batch',
         'build_eval_loader': 'pipeline', 'build_source': 'pipeline',
         'build_train_loader': 'pipeline', 'example_rng': 'pipeline', 'Loader': 'pipeline',
         'mim_masked_patches': 'pipeline'}
__all__ = sorted(_LAZY)


def __getattr__(name: str):
  if name in _LAZY:
    return getattr(importlib.import_module(f'xoftr_jax.data.{_LAZY[name]}'), name)
  raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
