"""METU-VisTIR source: a scene_info npz in the published format over the real METU samples."""
import os

import cv2
import numpy as np
import pytest

from xoftr_jax.data import batch
from xoftr_jax.data import io
from xoftr_jax.data import megadepth
from xoftr_jax.data import vistir

DIST_VISIBLE = np.array([-0.12, 0.05, 0.001, -0.002, 0.0, 0.0, 0.0, 0.0])
DIST_THERMAL = np.array([-0.3, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def _intrinsics(w, h, f):
  return np.array([[f * w, 0, w / 2 - 3], [0, f * w, h / 2 + 2], [0, 0, 1]])


@pytest.fixture(scope='module')
def dataset(data_dir, tmp_path_factory):
  root = data_dir / 'metu_vistir_samples'
  scene = None
  for folder, subfolders, _ in sorted(os.walk(root)):
    if {'visible', 'thermal'} <= set(subfolders):
      names = sorted(set(os.listdir(os.path.join(folder, 'visible'))) &
                     set(os.listdir(os.path.join(folder, 'thermal'))))
      if len(names) >= 2:
        scene = (os.path.relpath(folder, root), names[:2])
        break
  assert scene is not None, f'no METU scene with two visible/thermal pairs under {root}'
  folder, names = scene
  image_paths, intrinsics, dists = [], [], []
  for name in names:
    paths = [os.path.join(folder, m, name) for m in ('visible', 'thermal')]
    sizes = [cv2.imread(str(root / p)).shape[1::-1] for p in paths]
    image_paths.append(paths)
    intrinsics.append([_intrinsics(*sizes[0], 0.9), _intrinsics(*sizes[1], 1.1)])
    dists.append([DIST_VISIBLE, DIST_THERMAL])
  poses = np.stack([np.eye(4), np.eye(4)])
  poses[1, :3, :3] = cv2.Rodrigues(np.array([0.02, 0.1, -0.03]))[0]
  poses[1, :3, 3] = [1.0, 0.2, -0.5]
  npz_root = tmp_path_factory.mktemp('vistir_index')
  np.savez(npz_root / 'scene_a.npz', image_paths=np.array(image_paths, object),
           intrinsics=np.array(intrinsics), distortion_coefs=np.array(dists), poses=poses,
           pair_infos=np.array([(0, 0), (0, 1)]))
  (npz_root / 'val_list.txt').write_text('scene_a.npz\n')
  source = vistir.VisTir(str(root), str(npz_root), list_path=str(npz_root / 'val_list.txt'),
                         split='val')
  return dict(root=root, source=source, image_paths=image_paths, intrinsics=intrinsics,
              poses=poses)


def test_format_no_padding(dataset):
  example = dataset['source'].load(1, np.random.default_rng(0))
  batch.check_example(example)
  assert len(dataset['source']) == 2 and 'depth0' not in example
  for side, path in enumerate((dataset['image_paths'][0][0], dataset['image_paths'][1][1])):
    h, w = cv2.imread(str(dataset['root'] / path)).shape[:2]
    w_new, h_new = io.resized_wh(w, h, 640, 8)
    assert example[f'image{side}'].shape == (h_new, w_new)
    assert example[f'mask{side}'].shape == (h_new // 8, w_new // 8)
    assert example[f'pixel_mask{side}'].all() and example[f'mask{side}'].all()
    np.testing.assert_allclose(example[f'scale{side}'], [w / w_new, h / h_new], rtol=1e-6)
  t_0to1, _ = megadepth.relative_poses(dataset['poses'][0], dataset['poses'][1])
  np.testing.assert_allclose(example['T_0to1'], dataset['poses'][1], atol=1e-6)
  np.testing.assert_array_equal(example['T_0to1'], t_0to1)
  assert example['pair_id'].startswith('VisTir/scene_a/')


def test_undistortion_moves_content_as_the_new_camera(dataset):
  """A pixel of the distorted original shows up where undistortPoints(K, dist, P=new_K) puts it."""
  example = dataset['source'].load(0, np.random.default_rng(0))
  path = dataset['root'] / dataset['image_paths'][0][0]
  original = io.read_image(path).astype(np.float32) / 255
  K = dataset['intrinsics'][0][0]
  h, w = original.shape
  new_K, _ = cv2.getOptimalNewCameraMatrix(K, DIST_VISIBLE, (w, h), 0, (w, h))
  np.testing.assert_allclose(example['K0'], new_K, rtol=1e-6)
  xs, ys = np.meshgrid(np.linspace(0.2 * w, 0.8 * w, 12), np.linspace(0.2 * h, 0.8 * h, 9))
  pts = np.stack([xs.ravel(), ys.ravel()], 1)
  undistorted = cv2.undistortPoints(pts[:, None], K, DIST_VISIBLE, P=new_K)[:, 0]
  resized = undistorted / example['scale0']
  # Compare blurred intensities (the output is resampled twice).
  blur = lambda im, s: cv2.GaussianBlur(im, (0, 0), s)
  def sample(image, p):
    maps = p[:, :, None].astype(np.float32)   # [N, 2, 1] -> two [N, 1] maps
    return cv2.remap(image, maps[:, 0], maps[:, 1], cv2.INTER_LINEAR)[:, 0]
  scale = float(example['scale0'][0])
  v_orig = sample(blur(original, 3 * scale), pts)
  v_out = sample(blur(example['image0'], 3), resized)
  v_shift = sample(blur(example['image0'], 3), resized + [4, -3])
  err, baseline = np.abs(v_orig - v_out).mean(), np.abs(v_orig - v_shift).mean()
  assert err < 0.02 and err < baseline / 4, (err, baseline)
  # Not the identity: distortion moved these points by pixels.
  assert np.abs(undistorted - pts).max() > 5


def test_missing_keys_are_named(tmp_path):
  np.savez(tmp_path / 's.npz', image_paths=np.zeros(1), pair_infos=np.zeros((0, 2)))
  with pytest.raises(KeyError, match='distortion_coefs'):
    vistir.VisTir(str(tmp_path), str(tmp_path), scenes=('s',))
