"""METU-VisTIR relative pose benchmark on a tiny synthetic data set in its format.

The real METU-VisTIR test split (with poses) is not in ../shared, so the test
writes scene-info npz files with synthetic geometry: two scenes, random 3D
points, known cameras. Each image is a constant gray level that encodes its
view id, which lets an oracle matcher return the exact projections of the 3D
points into the images it is given (after the benchmark's own undistortion
and resize).
"""
import pathlib

import cv2
import numpy as np
import pytest

from xoftr_jax.evaluation import matchers, metrics, report
from xoftr_jax.evaluation import pose_benchmark as bench

SIZES = ((480, 640), (256, 320))  # (H, W) of camera 0 (visible) and 1 (thermal).
NUM_VIEWS = 3


def _rotation(axis, degrees):
  axis = np.asarray(axis, np.float64)
  return cv2.Rodrigues(axis / np.linalg.norm(axis) * np.deg2rad(degrees))[0]


def _write_dataset(root: pathlib.Path, scenes, seed=0):
  """Writes the official layout; returns {scene: (points [P, 3], poses, intrinsics)}."""
  rng = np.random.default_rng(seed)
  truth = {}
  (root / 'index/scene_info_test').mkdir(parents=True)
  (root / 'index/val_test_list').mkdir(parents=True)
  for s, scene in enumerate(scenes):
    points = np.concatenate([rng.uniform(-3, 3, (300, 2)), rng.uniform(6, 12, (300, 1))], 1)
    poses, paths, intrinsics, dists = [], [], [], []
    for v in range(NUM_VIEWS):
      pose = np.eye(4)
      pose[:3, :3] = _rotation(rng.normal(size=3), rng.uniform(2, 6))
      # A wide baseline (2 units at depth 6-12): a short one leaves t so weakly
      # determined that a wrong RANSAC model can keep every point within 1.5 px.
      direction = rng.normal(size=3)
      pose[:3, 3] = 2.0 * direction / np.linalg.norm(direction)
      poses.append(pose)
      view_paths, view_k = [], []
      for cam, (h, w) in enumerate(SIZES):
        f = (0.9 if cam == 0 else 1.2) * w
        view_k.append(np.array([[f, 0, w / 2 - 3], [0, f * 1.01, h / 2 + 2], [0, 0, 1]]))
        rel = f'{scene}/{"visible" if cam == 0 else "thermal"}/IM_{v:05d}.png'
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / rel), np.full((h, w), 40 + 60 * v + 10 * s, np.uint8))
        view_paths.append(rel)
      paths.append(view_paths)
      intrinsics.append(view_k)
      dists.append([np.zeros(5), np.zeros(5)])
    np.savez(root / f'index/scene_info_test/{scene}.npz',
             image_paths=np.array(paths, object), intrinsics=np.array(intrinsics),
             distortion_coefs=np.array(dists), poses=np.array(poses),
             pair_infos=np.array([(0, 1), (1, 2), (0, 2)], object))
    truth[scene] = (points, poses, intrinsics)
  (root / 'index/val_test_list/test_list.txt').write_text(''.join(f'{s}.npz\n' for s in scenes))
  return truth


class OracleMatcher:
  """Exact projections of the scene points into the two (resized) images."""
  name = 'oracle'

  def __init__(self, truth):
    self.truth = truth

  def settings(self):
    return {'weights': None}

  def _project(self, image, cam):
    level = int(image[0, 0])
    for s, (points, poses, intrinsics) in enumerate(self.truth.values()):
      for v in range(NUM_VIEWS):
        if level == 40 + 60 * v + 10 * s:
          h, w = SIZES[cam]
          k = intrinsics[v][cam]
          new_k, _ = cv2.getOptimalNewCameraMatrix(k, np.zeros(5), (w, h), 0, (w, h))
          cam_points = points @ poses[v][:3, :3].T + poses[v][:3, 3]
          pixels = (cam_points @ new_k.T)[:, :2] / cam_points[:, 2:]
          return pixels * np.array([image.shape[1] / w, image.shape[0] / h])
    raise AssertionError(f'unknown image level {level}')

  def match(self, image0, image1):
    pts0, pts1 = self._project(image0, 0), self._project(image1, 1)
    return matchers.make_result(pts0, pts1, np.ones(len(pts0)))


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
  root = tmp_path_factory.mktemp('metu')
  truth = _write_dataset(root, ['cloudy_cloudy_scene_1', 'cloudy_sunny_scene_1'])
  return root, truth


def test_index_follows_the_official_layout(dataset):
  root, truth = dataset
  scenes = bench.load_index(root)
  assert list(scenes) == list(truth)
  pair = scenes['cloudy_sunny_scene_1'][1]  # View ids (1, 2).
  assert pair.image0.endswith('visible/IM_00001.png') and pair.image1.endswith('thermal/IM_00002.png')
  _, poses, intrinsics = truth['cloudy_sunny_scene_1']
  np.testing.assert_allclose(pair.t_0to1, poses[2] @ np.linalg.inv(poses[1]), atol=1e-12)
  np.testing.assert_allclose(pair.k1, intrinsics[2][1])
  assert bench.scene_set('cloudy_sunny_scene_1') == 'cloudy_sunny'


def test_images_are_resized_like_the_official_loader(dataset):
  root, _ = dataset
  pair = bench.load_index(root)['cloudy_cloudy_scene_1'][0]
  protocol = bench.PoseProtocol()
  image0, scale0, _, full0 = bench.prepare_image(root / pair.image1, pair.k1, pair.dist1, protocol)
  assert full0.shape == SIZES[1] and image0.shape == (512, 640)  # Longer side 640.
  np.testing.assert_allclose(scale0, [0.5, 0.5])
  odd = bench.PoseProtocol(resize=300)  # 300 x 240 -> floored to 296 x 240.
  image, scale, _, _ = bench.prepare_image(root / pair.image1, pair.k1, pair.dist1, odd)
  assert image.shape == (240, 296)
  np.testing.assert_allclose(scale, [320 / 296, 256 / 240])


def test_perfect_matches_give_zero_pose_error_and_full_auc(dataset, tmp_path):
  root, truth = dataset
  results = bench.run(OracleMatcher(truth), root, bench.load_index(root),
                      figures_dir=tmp_path, num_figures=1)
  rows = results['samples']
  assert len(rows) == 6
  assert max(max(r['R_err'], r['t_err']) for r in rows) < 1e-2
  assert all(r['precision'] == 1.0 and r['num_inliers'] == r['num_matches'] == 300 for r in rows)
  overall = results['metrics']['overall']
  assert overall['auc@5'] > 99.9 and overall['auc@20'] > 99.99
  assert overall['prec@5e-04'] == 100.0
  assert set(results['metrics']['sets']) == {'cloudy_cloudy', 'cloudy_sunny'}
  assert len(list(tmp_path.glob('*/*.png'))) == 2  # One picture per scene.


def test_sets_average_their_scenes_aucs():
  protocol = bench.PoseProtocol()
  def row(scene, err):
    return {'scene': scene, 'R_err': err, 't_err': 0.0, 'pose_error': err, 'num_matches': 10,
            'num_inliers': 5, 'precision': 0.5, 'seconds': 0.1}
  rows = [row('a_x_scene_1', 1.0), row('a_x_scene_1', 30.0), row('a_x_scene_2', np.inf)]
  summary = bench.summarize(rows, protocol)
  scene1 = metrics.error_auc([1.0, 30.0])
  assert summary['scenes']['a_x_scene_1']['auc@5'] == pytest.approx(100 * scene1['auc@5'])
  assert summary['scenes']['a_x_scene_2']['failures'] == 1
  # The set is the mean of its scenes (official), not the pooled AUC.
  assert summary['sets']['a_x']['auc@5'] == pytest.approx(50 * scene1['auc@5'])
  pooled = metrics.error_auc([1.0, 30.0, np.inf])
  assert summary['overall']['auc@5'] == pytest.approx(100 * pooled['auc@5'])
  assert summary['overall']['prec@5e-04'] == pytest.approx(50.0)
  assert summary['sets']['a_x']['prec@5e-04'] == pytest.approx(50.0)
  assert summary['sets']['a_x']['num_pairs'] == 3


def test_eval_pose_tool_runs_and_counts_failures(dataset, tmp_path, load_tool):
  """SIFT finds nothing on the constant synthetic images: every pair fails."""
  root, _ = dataset
  tool = load_tool('eval_pose')
  tool.main(['--data_root', str(root), '--matcher', 'sift', '--out_dir', str(tmp_path),
             '--num_figures', '0'])
  results = report.read_results(tmp_path / 'sift' / 'results.json', ('R_err', 't_err', 'pose_error'))
  assert results['metrics']['overall']['failures'] == 6
  assert results['metrics']['overall']['auc@20'] == 0.0
  assert all(r['pose_error'] == np.inf for r in results['samples'])
  table = (tmp_path / 'table.md').read_text()
  assert '| sift | - | cloudy_sunny |' in table and 'overall (pooled)' in table
  assert (tmp_path / 'auc_curves.png').stat().st_size > 0


def test_missing_index_is_reported(tmp_path):
  with pytest.raises(FileNotFoundError, match='test_list.txt'):
    bench.load_index(tmp_path)
