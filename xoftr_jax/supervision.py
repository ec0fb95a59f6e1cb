"""Ground-truth supervision for training: coarse (1/8) and fine (1/2) levels.

Static-shape, jit-able port of the official `compute_supervision_coarse` /
`compute_supervision_fine` (`src/xoftr/utils/supervision.py`, `geometry.py`).
The geometry comes from a *warp* object that maps points `[M, N, 2]` of image0
into image1 (or back) and says which warped points are valid:

* `DepthPoseWarp`: depth maps + intrinsics + relative pose (the official
  MegaDepth supervision, bit-exact on CPU);
* `HomographyWarp`: one homography per pair (any image collection, or aligned
  visible/thermal pairs warped by a random homography).

Everything downstream (GT matrices, fine GT, the sub-pixel loss) only calls
`warp.warp` / `warp.subpixel_distance`, so it does not care which one it is.
All points are (x, y) pixels of the ORIGINAL image resolution (network input
pixels times `scale` = (w_scale, h_scale)).

Dense outputs replace the official index lists: `conf_matrix_gt [B, L, S]`
(bool) plus `gt_match_ids`, which maps a position k in the official
`nonzero(conf_matrix_gt)` list to its `(b, i, j)` without `nonzero`.
"""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from xoftr_jax import indexing


def _rounded(x):
  """`x`, materialised so that XLA cannot contract it into an FMA.

  An identity for every value (NaN stays NaN), but the select between the
  product and the following add stops LLVM from fusing `a * b + c` into one
  rounding. Used where the official PyTorch matmul rounds each product.
  """
  return jnp.where(jnp.isnan(x), jnp.nan, x)


def _matmul_sequential(a, b):
  """`a @ b` (`[..., I, K] @ [..., K, J]`) summed like PyTorch's small bmm.

  Each product rounded, then summed in order k = 0, 1, ... without FMA: the
  official `K.inverse() @ p` and the epipolar products round this way.
  """
  products = _rounded(a[..., :, :, None] * b[..., None, :, :])    # [..., I,K,J]
  total = products[..., 0, :]
  for k in range(1, a.shape[-1]):
    total = total + products[..., k, :]
  return total


def _divide(a, b):
  """`a / b` with `b` broadcast to `a`, rounded once like PyTorch.

  XLA rewrites `a / broadcast(b)` into `a * broadcast(1 / b)` (two roundings);
  the barrier hides the broadcast from that rewrite.
  """
  return a / jax.lax.optimization_barrier(jnp.broadcast_to(b, a.shape))


def _intrinsics_inverse(k):
  """Inverse of pinhole intrinsics `[M, 3, 3]` (upper triangular, K[2] = e3).

  The operations of the official `K.inverse()`: `torch.linalg.inv` solves
  `K X = I` (LAPACK `getrf` + `getrs`), i.e. back substitution with one division
  per entry, so `X[0, 2] = -(cx / fx)` is rounded ONCE. (The reciprocal-times-
  offset of `getri`, `-((1 / fx) * cx)`, differs from it by 1 ulp for about a
  quarter of all intrinsics; checked against torch 2.13 + MKL on 20000 random
  float32 intrinsics: the division form matches all of them.) Skew follows the
  same back substitution (the project's intrinsics have none).
  """
  fx, skew, cx = k[:, 0, 0], k[:, 0, 1], k[:, 0, 2]
  fy, cy = k[:, 1, 1], k[:, 1, 2]
  one = jnp.ones_like(fx)
  inv_fy = _divide(one, fy)
  inv_12 = _divide(-cy, fy)
  inv_00 = _divide(one, fx)
  inv_01 = _divide(-_rounded(inv_fy * skew), fx)
  inv_02 = _divide(-cx - _rounded(inv_12 * skew), fx)
  zero = jnp.zeros_like(fx)
  return jnp.stack([
      jnp.stack([inv_00, inv_01, inv_02], -1),
      jnp.stack([zero, inv_fy, inv_12], -1),
      jnp.stack([zero, zero, one], -1)], -2)


def _lookup_depth(depth, b_ids, xy_int):
  """`depth[b, y, x]` for integer points `[M, N, 2]` (indices clamped)."""
  _, h, w = depth.shape
  x = jnp.clip(xy_int[..., 0], 0, w - 1)
  y = jnp.clip(xy_int[..., 1], 0, h - 1)
  return depth[b_ids[:, None], y, x]


def _matmul(a, b):
  return jnp.matmul(a, b, precision=jax.lax.Precision.HIGHEST)


def _warp_with_depth(pts, b_ids, depth_src, depth_dst, t_src_to_dst, k_src,
                     k_dst):
  """The official `warp_kpts`: points `[M, N, 2]` of row m in pair `b_ids[m]`.

  Returns (warped `[M, N, 2]`, valid `[M, N]`): valid = nonzero source depth
  (sampled at the rounded point), strictly inside the destination depth map
  (`0 < x < W_d - 1`, its padded size), and relative depth error < 0.2 (the
  destination depth is sampled at the truncated warped point).
  """
  depth = _lookup_depth(depth_src, b_ids, jnp.round(pts).astype(jnp.int32))
  pts_h = jnp.concatenate([pts, jnp.ones_like(pts[..., :1])], -1)
  pts_h = pts_h * depth[..., None]                                 # [M, N, 3]
  # K^-1 @ p: this official matmul rounds each product (no FMA); the next two
  # accumulate with FMA, as XLA's dot does.
  cam = _matmul_sequential(_intrinsics_inverse(k_src[b_ids]),
                           jnp.swapaxes(pts_h, 1, 2))              # [M, 3, N]
  t = t_src_to_dst[b_ids]
  cam_dst = _matmul(t[:, :3, :3], cam) + t[:, :3, 3:4]
  depth_computed = cam_dst[:, 2, :]
  proj = jnp.swapaxes(_matmul(k_dst[b_ids], cam_dst), 1, 2)       # [M, N, 3]
  warped = _divide(proj[..., :2], proj[..., 2:] + 1e-4)

  h, w = depth_dst.shape[1:]
  covisible = ((warped[..., 0] > 0) & (warped[..., 0] < w - 1) &
               (warped[..., 1] > 0) & (warped[..., 1] < h - 1))
  warped_int = jnp.where(covisible[..., None], warped, 0.0).astype(jnp.int32)
  depth_dst_at = _lookup_depth(depth_dst, b_ids, warped_int)
  consistent = jnp.abs((depth_dst_at - depth_computed) / depth_dst_at) < 0.2
  return warped, (depth != 0) & covisible & consistent


def _batch_ids(pts, b_ids):
  return jnp.arange(pts.shape[0]) if b_ids is None else b_ids


@flax.struct.dataclass
class DepthPoseWarp:
  """Depth + pose geometry (the official MegaDepth / ScanNet supervision).

  depth0/1: `[B, Hd, Wd]` depth at original resolution (zero = unknown; may be
    zero-padded, covisibility is checked against this padded size as the
    official code does); K0/1: `[B, 3, 3]` pinhole intrinsics of the original
    resolution; T_0to1/T_1to0: `[B, 4, 4]` relative poses.
  padded_cells_invalid: False (default) reproduces the official code: coarse
    cells in the padding (mask False) are placed at (0, 0) and warped like
    real points (harmless where the depth at (0, 0) is 0). True: they never
    produce ground truth.
  """
  depth0: jax.Array
  depth1: jax.Array
  K0: jax.Array
  K1: jax.Array
  T_0to1: jax.Array
  T_1to0: jax.Array
  padded_cells_invalid: bool = flax.struct.field(pytree_node=False,
                                                 default=False)

  def warp(self, pts, reverse=False, b_ids=None):
    """Warps `[M, N, 2]` points image0 -> image1 (`reverse`: image1 -> image0).

    Row m belongs to pair `b_ids[m]` (default: row m is pair m).
    Returns (warped points `[M, N, 2]`, valid `[M, N]`).
    """
    b_ids = _batch_ids(pts, b_ids)
    if reverse:
      return _warp_with_depth(pts, b_ids, self.depth1, self.depth0,
                              self.T_1to0, self.K1, self.K0)
    return _warp_with_depth(pts, b_ids, self.depth0, self.depth1, self.T_0to1,
                            self.K0, self.K1)

  def subpixel_distance(self, pts0, pts1, b_ids):
    """Squared symmetric epipolar distance `[M]` of matches `[M, 2]`.

    The official loss version: coordinates normalised by K, `E = [t]x R`,
    `+1e-9` in both denominators; products summed in PyTorch's order (the
    residual `p1^T E p0` cancels, so the order shows at 1e-3 relative).
    """
    t = self.T_0to1[b_ids]
    tx, ty, tz = t[:, 0, 3], t[:, 1, 3], t[:, 2, 3]
    zero = jnp.zeros_like(tx)
    t_cross = jnp.stack([jnp.stack([zero, -tz, ty], -1),
                         jnp.stack([tz, zero, -tx], -1),
                         jnp.stack([-ty, tx, zero], -1)], -2)
    essential = _matmul_sequential(t_cross, t[:, :3, :3])          # [M, 3, 3]

    def normalise(pts, k):
      k = k[b_ids]
      xy = (pts - k[:, :2, 2]) / jnp.stack([k[:, 0, 0], k[:, 1, 1]], -1)
      return jnp.concatenate([xy, jnp.ones_like(xy[:, :1])], -1)

    p0, p1 = normalise(pts0, self.K0), normalise(pts1, self.K1)
    ep0 = _matmul_sequential(p0[:, None], jnp.swapaxes(essential, 1, 2))[:, 0]
    etp1 = _matmul_sequential(p1[:, None], essential)[:, 0]         # [M, 3]
    p1ep0 = _matmul_sequential(p1[:, None], ep0[:, :, None])[:, 0, 0]
    def line_norm_sq(line):   # squares rounded, no FMA (as PyTorch)
      return (_rounded(line[:, 0]**2) + _rounded(line[:, 1]**2)) + 1e-9

    return p1ep0**2 * (1.0 / line_norm_sq(ep0) + 1.0 / line_norm_sq(etp1))


def _apply_homography(h, pts):
  """Maps `[M, N, 2]` through `h` `[M, 3, 3]`; returns (points, w `[M, N]`)."""
  proj = jnp.einsum('mij,mnj->mni', h,
                    jnp.concatenate([pts, jnp.ones_like(pts[..., :1])], -1),
                    precision=jax.lax.Precision.HIGHEST)
  w = proj[..., 2]
  # w <= 0: the point maps through the horizon; keep the output finite.
  w_safe = jnp.where(w > 1e-8, w, 1.0)
  return _divide(proj[..., :2], w_safe[..., None]), w


@flax.struct.dataclass
class HomographyWarp:
  """Planar geometry: one homography per pair.

  H_0to1/H_1to0: `[B, 3, 3]`, original-resolution pixels image0 -> image1 and
    back. extent0/1: `[B, 2]` (width, height) of each image in original pixels
    (input size times scale, padding included, like the official check against
    the padded depth map). A warped point is valid when it maps in front of the
    horizon (w > 0) and strictly inside the destination, `0 < x < width - 1`;
    `compute_supervision_coarse` also drops a point whose nearest cell is padding.
  Points mapping through the horizon come back as NaN (they never match).
  padded_cells_invalid: True (default): coarse cells in the padding never
    produce ground truth (the official trick of placing them at (0, 0) relies
    on the depth there being 0; a homography maps (0, 0) to a real pixel).
  """
  H_0to1: jax.Array
  H_1to0: jax.Array
  extent0: jax.Array
  extent1: jax.Array
  padded_cells_invalid: bool = flax.struct.field(pytree_node=False,
                                                 default=True)

  def warp(self, pts, reverse=False, b_ids=None):
    """Same contract as `DepthPoseWarp.warp`."""
    b_ids = _batch_ids(pts, b_ids)
    h, extent = ((self.H_1to0, self.extent0) if reverse else
                 (self.H_0to1, self.extent1))
    warped, w = _apply_homography(h[b_ids], pts)
    warped = jnp.where((w > 1e-8)[..., None], warped, jnp.nan)
    width, height = extent[b_ids, 0][:, None], extent[b_ids, 1][:, None]
    valid = ((warped[..., 0] > 0) & (warped[..., 0] < width - 1) &
             (warped[..., 1] > 0) & (warped[..., 1] < height - 1))
    return warped, valid

  def subpixel_distance(self, pts0, pts1, b_ids):
    """Squared symmetric transfer error `[M]`, normalised like the epipolar one.

    `|H p0 - p1|^2 / f1^2 + |H^-1 p1 - p0|^2 / f0^2` with the pseudo focal
    length `f = max(width, height)` of each image (a pinhole camera with a
    ~53 degree field of view along its longer side). The epipolar distance is
    a point-to-line distance in K-normalised coordinates; this is the
    point-to-point distance in the same units, so the official `< 1e-4` filter
    and weight 1e4 keep their meaning (transfer error below ~1% of the image
    size). Matches mapping through the horizon get +inf (never selected).
    """
    warped0, w0 = _apply_homography(self.H_0to1[b_ids], pts0[:, None])
    warped1, w1 = _apply_homography(self.H_1to0[b_ids], pts1[:, None])
    f0 = jnp.max(self.extent0[b_ids], -1)
    f1 = jnp.max(self.extent1[b_ids], -1)
    dist = (jnp.sum((warped0[:, 0] - pts1)**2, -1) / f1**2 +
            jnp.sum((warped1[:, 0] - pts0)**2, -1) / f0**2)
    in_front = (w0[:, 0] > 1e-8) & (w1[:, 0] > 1e-8)
    return jnp.where(in_front, dist, jnp.inf)


def _image_hw(batch, key):
  image = batch[key]
  if image.ndim not in (3, 4):
    raise ValueError(f'batch[{key!r}] must be [B, H, W] (or [B, 1, H, W]), '
                     f'got shape {image.shape}')
  return image.shape[-2:]


def _float(x):
  """`x` as JAX's default float (float32; float64 under `jax_enable_x64`, e.g. the
  float64 replay of `tools/compare_torch.py --training`)."""
  return jnp.asarray(x, jnp.result_type(float))


def _scale(batch, key):
  """`batch[key]` `[B, 2]` (w_scale, h_scale), or ones when absent."""
  if key in batch:
    return _float(batch[key])
  return jnp.ones((batch['image0'].shape[0], 2), jnp.float32)


def warp_from_batch(batch, padded_cells_invalid=None):
  """The warp described by `batch`: `H_0to1` (homography) or depth + pose.

  `padded_cells_invalid`: override the warp's default (see the classes).
  """
  kwargs = ({} if padded_cells_invalid is None else
            {'padded_cells_invalid': padded_cells_invalid})
  if 'H_0to1' in batch:
    h_0to1 = _float(batch['H_0to1'])
    h_1to0 = (_float(batch['H_1to0']) if 'H_1to0' in batch
              else jnp.linalg.inv(h_0to1))
    extents = []
    for image_key, scale_key in (('image0', 'scale0'), ('image1', 'scale1')):
      h, w = _image_hw(batch, image_key)
      extents.append(jnp.array([w, h], jnp.float32) * _scale(batch, scale_key))
    return HomographyWarp(h_0to1, h_1to0, *extents, **kwargs)
  needed = ('depth0', 'depth1', 'K0', 'K1', 'T_0to1', 'T_1to0')
  missing = [k for k in needed if k not in batch]
  if missing:
    raise KeyError(f'batch has neither H_0to1 nor the depth/pose keys; '
                   f'missing {missing}')
  return DepthPoseWarp(*(_float(batch[k]) for k in needed),
                       **kwargs)


def _grid(h, w):
  """Integer (x, y) grid `[h * w, 2]`, row-major (`index = y * w + x`)."""
  ys, xs = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing='ij')
  return jnp.stack([xs, ys], -1).reshape(-1, 2).astype(jnp.float32)


def _nearest_cell(pts, w, h):
  """Flat index `y * w + x` of the rounded points; out of bounds -> 0."""
  pts = jnp.round(pts)
  # Clip before the integer cast (non-finite / huge values); -1 and w stay
  # out of bounds, so the classification is unchanged.
  x = jnp.clip(jnp.nan_to_num(pts[..., 0], nan=-1.0), -1, w).astype(jnp.int32)
  y = jnp.clip(jnp.nan_to_num(pts[..., 1], nan=-1.0), -1, h).astype(jnp.int32)
  inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
  return jnp.where(inside, x + y * w, 0)


def compute_supervision_coarse(batch, config, warp=None):
  """Coarse ground truth (the official `spvs_coarse`).

  Args:
    batch: `image0/1` `[B, H, W]`, optional `mask0/1` `[B, H/8, W/8]`,
      optional `scale0/1` `[B, 2]`, and the geometry keys of `warp_from_batch`.
    config: the full config (`config.model.resolution`).
    warp: a `DepthPoseWarp` / `HomographyWarp` (default: from the batch).

  Returns a dict:
    conf_matrix_gt: `[B, L, S]` bool. Cell i of image0 matches the cell its
      grid point warps to (and vice versa, OR-ed: one-to-many allowed);
      index 0 (a warp into cell 0, out of bounds or invalid) never matches.
    spv_w_pt0_i: `[B, L, 2]` image0 grid warped into image1 (invalid = (0, 0)).
    spv_pt1_i: `[B, S, 2]` image1 grid (padded cells at (0, 0)).
    spv_num_gt: number of GT positives (int32 scalar).
    spv_num_ids: `len(spv_b_ids)` of the official list = max(spv_num_gt, 1)
      (with no positive it holds one fallback entry (0, 0, 0)); the `high` of
      the official GT-pad `randint`.
  """
  warp = warp_from_batch(batch) if warp is None else warp
  stride = config.model.resolution[0]
  (h0_i, w0_i), (h1_i, w1_i) = _image_hw(batch, 'image0'), _image_hw(
      batch, 'image1')
  h0, w0 = h0_i // stride, w0_i // stride
  h1, w1 = h1_i // stride, w1_i // stride
  scale0 = stride * _scale(batch, 'scale0')[:, None]                # [B, 1, 2]
  scale1 = stride * _scale(batch, 'scale1')[:, None]
  grid_pt0_i = scale0 * _grid(h0, w0)[None]                       # [B, L, 2]
  grid_pt1_i = scale1 * _grid(h1, w1)[None]
  if 'mask0' in batch:
    mask0 = batch['mask0'].reshape(batch['mask0'].shape[0], -1).astype(bool)
    mask1 = batch['mask1'].reshape(batch['mask1'].shape[0], -1).astype(bool)
    grid_pt0_i = jnp.where(mask0[..., None], grid_pt0_i, 0.0)
    grid_pt1_i = jnp.where(mask1[..., None], grid_pt1_i, 0.0)

  w_pt0_i, valid0 = warp.warp(grid_pt0_i)
  w_pt1_i, valid1 = warp.warp(grid_pt1_i, reverse=True)
  if warp.padded_cells_invalid and 'mask0' in batch:
    valid0, valid1 = valid0 & mask0, valid1 & mask1
  w_pt0_i = jnp.where(valid0[..., None], w_pt0_i, 0.0)
  w_pt1_i = jnp.where(valid1[..., None], w_pt1_i, 0.0)

  nearest1 = _nearest_cell(_divide(w_pt0_i, scale1), w1, h1)       # [B, L]
  nearest0 = _nearest_cell(_divide(w_pt1_i, scale0), w0, h0)       # [B, S]
  if isinstance(warp, HomographyWarp) and warp.padded_cells_invalid and 'mask0' in batch:
    # A homography maps points into the other image's padding as well, where a depth map
    # is 0 (so the official depth check never lands there): such a point has no
    # correspondence. Without this, cells whose warp lands in the padding were positives
    # that the model's masked scores can never reach (not official: it has no homography).
    nearest1 = jnp.where(jnp.take_along_axis(mask1, nearest1, axis=1), nearest1, 0)
    nearest0 = jnp.where(jnp.take_along_axis(mask0, nearest0, axis=1), nearest0, 0)
  cells0, cells1 = jnp.arange(h0 * w0), jnp.arange(h1 * w1)
  conf_gt = (((nearest1[:, :, None] == cells1) & (nearest1 != 0)[:, :, None]) |
             ((nearest0[:, None, :] == cells0[:, None]) &
              (nearest0 != 0)[:, None, :]))
  num_gt = jnp.sum(conf_gt, dtype=jnp.int32)
  return {
      'conf_matrix_gt': conf_gt,
      'spv_w_pt0_i': w_pt0_i,
      'spv_pt1_i': grid_pt1_i,
      'spv_num_gt': num_gt,
      'spv_num_ids': jnp.maximum(num_gt, 1),
  }


def gt_match_ids(conf_matrix_gt, k):
  """`(b, i, j)` of entries `k` `[K]` of the official `nonzero(conf_gt)` list.

  The list is in row-major `(b, i, j)` order. `k` is clipped to the list; with
  no positive the official list is the single fallback `(0, 0, 0)`, which is
  returned for every k. Found by cumulative counts + search, no `nonzero`
  (`indexing.nonzero_at`, which the coarse sampling uses too).
  """
  return indexing.nonzero_at(conf_matrix_gt, k)


def compute_supervision_fine(batch, config, b_ids, i_ids, j_ids, valid=None,
                             warp=None):
  """Fine ground truth (the official `spvs_fine`) for coarse matches `[M]`.

  Each match gets the window of `W_f x W_f` points of the 1/2 grid centred on
  its coarse cell (zero padding: points outside the grid are placed at
  (0, 0) and warped like real points). Token k of window0 matches token l of
  window1 when k's warped point rounds to l and l's warped point rounds back
  to k (mutual nearest); token 0 never matches; as in the official code the
  warp's validity is ignored (NaN points, e.g. through a homography's
  horizon, never match).

  Args:
    batch, config, warp: as `compute_supervision_coarse`
      (`config.model.resolution`, `config.model.fine_window_size`).
    b_ids, i_ids, j_ids: `[M]` coarse matches (pair, cell of image0/image1).
    valid: optional `[M]` bool; invalid slots get an all-zero GT.

  Returns conf_matrix_f_gt `[M, W_f**2, W_f**2]` float32 (0/1).
  """
  warp = warp_from_batch(batch) if warp is None else warp
  if valid is not None:
    b_ids, i_ids, j_ids = (jnp.where(valid, ids, 0)
                           for ids in (b_ids, i_ids, j_ids))
  stride_c, stride_f = config.model.resolution
  win = config.model.fine_window_size
  (h0_i, w0_i), (h1_i, w1_i) = _image_hw(batch, 'image0'), _image_hw(
      batch, 'image1')
  w0_c, w1_c = w0_i // stride_c, w1_i // stride_c
  f_per_c = (h0_i // stride_f) // (h0_i // stride_c)   # official hw0_f // hw0_c
  scale_f_c = stride_c // stride_f
  offsets = _grid(win, win) - win // 2                             # [WW, 2]

  def window_points(cell_ids, w_c, h_i, w_i, scale_key):
    """Original-resolution points `[M, WW, 2]` of the windows, their origin."""
    cell = jnp.stack([cell_ids % w_c, cell_ids // w_c], -1).astype(jnp.float32)
    grid_f = f_per_c * cell[:, None] + offsets                      # [M, WW, 2]
    inside = ((grid_f[..., 0] >= 0) & (grid_f[..., 0] < w_i // stride_f) &
              (grid_f[..., 1] >= 0) & (grid_f[..., 1] < h_i // stride_f))
    scale = stride_f * _scale(batch, scale_key)[b_ids][:, None]     # [M, 1, 2]
    pts = jnp.where(inside[..., None], scale * grid_f, 0.0)
    origin = cell * scale_f_c - win // 2                            # [M, 2]
    return pts, origin, scale

  pts0, origin0, scale0 = window_points(i_ids, w0_c, h0_i, w0_i, 'scale0')
  pts1, origin1, scale1 = window_points(j_ids, w1_c, h1_i, w1_i, 'scale1')
  w_pt0, _ = warp.warp(pts0, b_ids=b_ids)
  w_pt1, _ = warp.warp(pts1, reverse=True, b_ids=b_ids)
  w_pt0_f = _divide(w_pt0, scale1) - origin1[:, None]
  w_pt1_f = _divide(w_pt1, scale0) - origin0[:, None]
  nearest1 = _nearest_cell(w_pt0_f, win, win)                      # [M, WW]
  nearest0 = _nearest_cell(w_pt1_f, win, win)
  loop_back = jnp.take_along_axis(nearest0, nearest1, axis=1)
  tokens = jnp.arange(win * win)
  correct = (loop_back == tokens) & (tokens != 0)
  if valid is not None:
    correct = correct & valid[:, None]
  conf_f_gt = (nearest1[..., None] == tokens) & correct[..., None]
  return conf_f_gt.astype(jnp.float32)
