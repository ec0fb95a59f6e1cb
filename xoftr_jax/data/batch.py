"""The batch format contract (see the `xoftr_jax.data` docstring) and its checker."""
from __future__ import annotations

import numpy as np

WARP_DEPTH = 0
WARP_HOMOGRAPHY = 1

# key: (dtype, trailing shape; None = image-dependent, checked separately)
_COMMON = {
    'image0': (np.float32, None), 'image1': (np.float32, None),
    'pixel_mask0': (np.bool_, None), 'pixel_mask1': (np.bool_, None),
    'mask0': (np.bool_, None), 'mask1': (np.bool_, None),
    'scale0': (np.float32, (2,)), 'scale1': (np.float32, (2,)),
    'warp_kind': (np.int32, ()),
}
_DEPTH = {'K0': (np.float32, (3, 3)), 'K1': (np.float32, (3, 3)),
          'T_0to1': (np.float32, (4, 4)), 'T_1to0': (np.float32, (4, 4))}
_HOMOGRAPHY = {'H_0to1': (np.float32, (3, 3))}
_OPTIONAL = {'depth0': (np.float32, None), 'depth1': (np.float32, None),
             'image0_norm': (np.float32, None), 'image1_norm': (np.float32, None),
             'mae_mask0': (np.float32, None), 'mae_mask1': (np.float32, None)}


def check_example(example: dict, batched: bool = False) -> None:
  """Raises ValueError naming the first key that breaks the batch format.

  `batched`: every array has a leading batch axis `[B, ...]` (one warp kind).
  """
  lead = 1 if batched else 0
  if 'warp_kind' not in example:
    raise ValueError('example has no warp_kind')
  kinds = np.unique(example['warp_kind'])
  if len(kinds) != 1 or int(kinds[0]) not in (WARP_DEPTH, WARP_HOMOGRAPHY):
    raise ValueError(f'warp_kind must be one of 0 (depth/pose), 1 (homography), got {kinds}')
  spec = dict(_COMMON, **(_DEPTH if int(kinds[0]) == WARP_DEPTH else _HOMOGRAPHY))
  missing = sorted(set(spec) - set(example)) + ([] if 'pair_id' in example else ['pair_id'])
  if missing:
    raise ValueError(f'example misses {missing}')
  spec.update({k: v for k, v in _OPTIONAL.items() if k in example})
  batch_sizes = set()
  for key, (dtype, shape) in spec.items():
    value = np.asarray(example[key])
    if value.dtype != dtype:
      raise ValueError(f'{key}: dtype {value.dtype}, expected {np.dtype(dtype)}')
    if shape is not None and value.shape[lead:] != shape:
      raise ValueError(f'{key}: shape {value.shape}, expected [{"B, " * lead}{shape}]')
    if batched:
      batch_sizes.add(value.shape[0])
  if len(batch_sizes) > 1:
    raise ValueError(f'arrays disagree on the batch size: {sorted(batch_sizes)}')
  for i in (0, 1):
    image, pixel_mask, mask = (np.asarray(example[f'{k}{i}'])
                               for k in ('image', 'pixel_mask', 'mask'))
    if image.ndim != 2 + lead or pixel_mask.shape != image.shape:
      raise ValueError(f'image{i} {image.shape} / pixel_mask{i} {pixel_mask.shape}: expected '
                       f'equal [{"B, " * lead}H, W]')
    if image.min() < 0 or image.max() > 1:
      raise ValueError(f'image{i} values outside [0, 1]: [{image.min()}, {image.max()}]')
    if np.any(image[~pixel_mask] != 0):
      raise ValueError(f'image{i} is not zero where pixel_mask{i} is False')
    stride = image.shape[-1] // mask.shape[-1]
    if not np.array_equal(mask, pixel_mask[..., ::stride, ::stride]):
      raise ValueError(f'mask{i} {mask.shape} is not pixel_mask{i}[::{stride}, ::{stride}]')
    if f'image{i}_norm' in example and np.asarray(example[f'image{i}_norm']).shape != image.shape:
      raise ValueError(f'image{i}_norm shape differs from image{i} {image.shape}')
