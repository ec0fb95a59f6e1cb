"""MegaDepth source on a tiny scene written in the LoFTR index format (npz + h5).

The scene is a textured plane seen by two cameras: image1 is image0 warped
by the plane homography, depth maps are the exact plane depths, so a point
warped with the returned depth + pose must land on the same texture.
"""
import os

import cv2
import h5py
import numpy as np
import pytest

from xoftr_jax import homography
from xoftr_jax.data import batch
from xoftr_jax.data import io
from xoftr_jax.data import megadepth
from xoftr_jax.data import pipeline

SIZES_WH = ((160, 120), (120, 160), (96, 96))   # image0, image1, an unused third view
RESIZE, DEPTH_PAD = 96, 192
PLANE_N, PLANE_D = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0]), 5.0


def _rotation(rx, ry, rz):
  return cv2.Rodrigues(np.array([rx, ry, rz], np.float64))[0]


def _plane_depth(K, n, d, w, h):
  """Depth z at every pixel of a camera seeing the plane n^T X = d."""
  x, y = np.meshgrid(np.arange(w), np.arange(h))
  rays = np.linalg.inv(K) @ np.stack([x.ravel(), y.ravel(), np.ones(x.size)])
  return (d / (n @ rays)).reshape(h, w).astype(np.float32)


def _write_scene(root, npz_root, scene, texture_seed):
  rng = np.random.default_rng(texture_seed)
  (w0, h0), (w1, h1), (w2, h2) = SIZES_WH
  K0 = np.array([[150.0, 0, w0 / 2], [0, 150.0, h0 / 2], [0, 0, 1]])
  K1 = np.array([[140.0, 0, w1 / 2], [0, 145.0, h1 / 2], [0, 0, 1]])
  R, t = _rotation(0.05, -0.1, 0.08), np.array([0.4, -0.2, 0.3])
  pose0 = np.eye(4)
  pose1 = np.eye(4)
  pose1[:3, :3], pose1[:3, 3] = R, t
  # Smooth colour texture (bilinear resampling keeps it comparable).
  tex = cv2.GaussianBlur(rng.uniform(0, 255, (h0, w0, 3)), (0, 0), 3)
  tex = ((tex - tex.min()) / np.ptp(tex) * 255).astype(np.uint8)
  h_1from0 = K1 @ (R + np.outer(t, PLANE_N) / PLANE_D) @ np.linalg.inv(K0)
  image1 = cv2.warpPerspective(tex, h_1from0, (w1, h1), flags=cv2.INTER_LINEAR)
  n1, d1 = R @ PLANE_N, PLANE_D + (R @ PLANE_N) @ t
  depths = [_plane_depth(K0, PLANE_N, PLANE_D, w0, h0), _plane_depth(K1, n1, d1, w1, h1),
            np.ones((h2, w2), np.float32)]
  images = [tex, image1, tex[:h2, :w2]]
  base = os.path.join('phoenix/S6/zl548/MegaDepth_v1', scene, 'dense0')
  image_paths, depth_paths = [], []
  for i, (image, depth) in enumerate(zip(images, depths)):
    os.makedirs(os.path.join(root, base, 'imgs'), exist_ok=True)
    os.makedirs(os.path.join(root, base, 'depths'), exist_ok=True)
    cv2.imwrite(os.path.join(root, base, 'imgs', f'{i}.png'), image[..., ::-1])
    with h5py.File(os.path.join(root, base, 'depths', f'{i}.h5'), 'w') as f:
      f['depth'] = depth
    image_paths.append(f'Undistorted_SfM/{scene}/images/{i}.png')   # D2-Net layout
    depth_paths.append(os.path.join(base, 'depths', f'{i}.h5'))
  image_paths.append(None)   # an image that is in no pair (as in real scene_info files)
  depth_paths.append(None)
  obj = lambda items: np.array(items + [None], dtype=object)[:-1]
  pair_infos = obj([((0, 1), 0.6, np.zeros((0, 2))), ((1, 0), 0.5, np.zeros((0, 2))),
                    ((0, 2), 0.05, np.zeros((0, 2)))])
  np.savez(os.path.join(npz_root, f'{scene}.npz'), image_paths=np.array(image_paths, object),
           depth_paths=np.array(depth_paths, object),
           intrinsics=obj([K0, K1, K0, None]), poses=obj([pose0, pose1, pose0, None]),
           pair_infos=pair_infos)
  return h_1from0


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
  root = tmp_path_factory.mktemp('megadepth')
  npz_root = root / 'index'
  os.makedirs(npz_root)
  h_1from0 = _write_scene(str(root), str(npz_root), '0000', 0)
  _write_scene(str(root), str(npz_root), '0001', 1)
  list_path = root / 'train_list.txt'
  list_path.write_text('0000\n0001 extra-words-ignored\n')
  return dict(root=str(root), npz_root=str(npz_root), list_path=str(list_path),
              h_1from0=h_1from0)


def _source(dataset, **kwargs):
  options = dict(root=dataset['root'], npz_root=dataset['npz_root'],
                 list_path=dataset['list_path'], resize=RESIZE, depth_pad_size=DEPTH_PAD,
                 augment=None)
  options.update(kwargs)
  return megadepth.MegaDepth(**options)


def test_path_correction():
  assert (megadepth.correct_image_path('Undistorted_SfM/0015/images/3.jpg') ==
          'phoenix/S6/zl548/MegaDepth_v1/0015/dense0/imgs/3.jpg')
  with pytest.raises(ValueError, match='cannot correct'):
    megadepth.correct_image_path('3.jpg')


def test_overlap_filter_and_subsets(dataset):
  assert len(_source(dataset)) == 6 and _source(dataset).subset_sizes == (3, 3)
  assert len(_source(dataset, min_overlap_score=0.1)) == 4
  assert len(_source(dataset, min_overlap_score=0.55)) == 2
  # The test split keeps every pair (official: min_overlap_score forced to 0).
  assert len(_source(dataset, split='test', min_overlap_score=0.55)) == 6
  with pytest.raises(ValueError, match='no pair with overlap'):
    _source(dataset, min_overlap_score=0.9)


def test_shapes_dtypes_masks(dataset):
  example = _source(dataset).load(0, np.random.default_rng(0))
  batch.check_example(example)
  assert example['image0'].shape == (RESIZE, RESIZE) == example['image1'].shape
  assert example['depth0'].shape == (DEPTH_PAD, DEPTH_PAD) and example['depth0'].dtype == np.float32
  # 160x120 -> 96x72 (bottom padded); 120x160 -> 72x96 (right padded).
  assert example['pixel_mask0'][:72].all() and not example['pixel_mask0'][72:].any()
  assert example['pixel_mask1'][:, :72].all() and not example['pixel_mask1'][:, 72:].any()
  assert example['mask0'].shape == (RESIZE // 8, RESIZE // 8) and example['mask0'][:9].all()
  assert not example['mask0'][9:].any()
  np.testing.assert_allclose(example['scale0'], [160 / 96, 120 / 72])
  np.testing.assert_allclose(example['scale1'], [120 / 72, 160 / 96])
  assert not example['depth0'][120:].any() and example['depth0'][:120, :160].all()
  np.testing.assert_allclose(example['T_0to1'] @ example['T_1to0'], np.eye(4), atol=1e-6)
  assert example['warp_kind'] == 0 and example['pair_id'] == 'MegaDepth/0000/0.png|1.png'


def _bilinear(image, pts):
  maps = pts[:, :, None].astype(np.float32)   # [N, 2, 1] -> two [N, 1] maps
  return cv2.remap(image, maps[:, 0], maps[:, 1], cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_CONSTANT, borderValue=-1)[:, 0]


def _warp_depth(pts, depth_src, K_src, K_dst, T):
  """Official-style warp of original pixels (x, y) with depth at round()."""
  z = depth_src[np.round(pts[:, 1]).astype(int), np.round(pts[:, 0]).astype(int)]
  cam = np.linalg.inv(K_src) @ (np.concatenate([pts, np.ones((len(pts), 1))], 1) * z[:, None]).T
  cam = T[:3, :3] @ cam + T[:3, 3:]
  proj = (K_dst @ cam).T
  return proj[:, :2] / proj[:, 2:], cam[2]


def test_depth_pose_warp_lands_on_same_content(dataset):
  ex = _source(dataset).load(0, np.random.default_rng(0))
  # Coarse-cell grid of the resized image0, inside its valid (unpadded) part.
  ys, xs = np.nonzero(ex['mask0'])
  # Integer original pixels, so the depth lookup at round() is exact.
  orig0 = np.round(np.stack([xs, ys], 1) * 8 * ex['scale0'].astype(np.float64))
  grid = orig0 / ex['scale0']
  orig1, _ = _warp_depth(orig0, ex['depth0'], ex['K0'], ex['K1'], ex['T_0to1'])
  # Same place as the plane homography that rendered image1.
  np.testing.assert_allclose(orig1, homography.apply(dataset['h_1from0'], orig0), atol=1e-3)
  resized1 = orig1 / ex['scale1']
  inside = ((resized1 > 2).all(1) & (resized1[:, 0] < 70) & (resized1[:, 1] < 94) &
            (grid > 2).all(1))
  assert inside.sum() > 30
  v0 = _bilinear(ex['image0'], grid[inside])
  v1 = _bilinear(ex['image1'], resized1[inside])
  shuffled = _bilinear(ex['image1'], np.random.default_rng(0).permutation(resized1[inside]))
  err, baseline = np.abs(v0 - v1).mean(), np.abs(v0 - shuffled).mean()
  assert err < 0.03 and err < baseline / 4, (err, baseline)
  # And back with depth1 / T_1to0 to where it started.
  back, _ = _warp_depth(np.round(orig1[inside]), ex['depth1'], ex['K1'], ex['K0'], ex['T_1to0'])
  np.testing.assert_allclose(back, orig0[inside], atol=1.0)


def test_pseudo_thermal_on_exactly_one_image(dataset):
  source = _source(dataset, augment='pseudo_thermal')
  # With an augmentation both images are read in colour and RGB2GRAY'd (the
  # official imread_gray), which is not IMREAD_GRAYSCALE for PNGs.
  scene = source.scenes[0]
  plain = [source.options.prepare(io.rgb_to_gray(io.read_image(
      os.path.join(dataset['root'], scene['image_paths'][i]), color=True)))['image']
           for i in (0, 1)]
  for seed in range(4):
    augmented = source.load(0, np.random.default_rng(seed))
    thermal_side = int(np.random.default_rng(seed).integers(2))
    for side in (0, 1):
      same = np.array_equal(augmented[f'image{side}'], plain[side])
      assert same == (side != thermal_side)


def test_depth_optional_and_pad_size(dataset):
  example = _source(dataset, load_depth=False).load(1, np.random.default_rng(0))
  assert 'depth0' not in example and 'K0' in example
  example = _source(dataset, depth_pad_size=None).load(1, np.random.default_rng(0))
  assert example['depth0'].shape == (160, 120) and example['depth1'].shape == (120, 160)


def test_scene_balanced_train_loader(dataset):
  config = pipeline_config(dataset)
  loader = pipeline.build_train_loader(config, 2, process_index=0, process_count=1,
                                       worker_count=0, num_epochs=1)
  assert loader.examples_per_epoch == 8 and loader.steps_per_epoch == 4
  ids = []
  for b in loader:
    batch.check_example(b, batched=True)
    assert b['depth0'].shape == (2, DEPTH_PAD, DEPTH_PAD)
    ids.extend(b['pair_id'].tolist())
  assert len(ids) == 8
  assert sum(i.startswith('MegaDepth/0000/') for i in ids) == 4   # 4 per scene per epoch


def pipeline_config(dataset):
  from xoftr_jax.configs import data_presets
  config = data_presets.get_config('megadepth_vistir').train
  config.sampler.n_samples_per_subset = 4
  source = config.sources.megadepth
  source.root, source.npz_root, source.list_path = (dataset['root'], dataset['npz_root'],
                                                    dataset['list_path'])
  source.resize, source.depth_pad_size = RESIZE, DEPTH_PAD
  return config
