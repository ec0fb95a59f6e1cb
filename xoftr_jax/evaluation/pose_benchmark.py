"""Relative pose on METU-VisTIR (the official `test_relative_pose.py` protocol).

Data layout (official): `<root>/index/val_test_list/test_list.txt` names one
scene-info npz per line, found in `<root>/index/scene_info_test/`. Each npz
(allow_pickle) holds `image_paths [N, 2]` (per view: image of camera 0,
image of camera 1, relative to <root>), `intrinsics [N, 2, 3, 3]`,
`distortion_coefs [N, 2, D]`, `poses [N, 4, 4]` (world -> camera) and
`pair_infos [P, 2]` (view ids). Pair (id0, id1) matches
`image_paths[id0][0]` against `image_paths[id1][1]`, with
T_0to1 = poses[id1] @ inv(poses[id0]).

Per image, as the official loader does: read (gray unless `read_color`),
undistort with `cv2.getOptimalNewCameraMatrix(K, dist, (w, h), alpha=0)`,
resize the longer side to 640 and floor both sides to a multiple of 8. The
matcher sees the resized images; keypoints are scaled back to the undistorted
full-resolution pixels, and the pose is estimated there with the new
intrinsics (`metrics.estimate_pose`, 1.5 px, conf 0.99999). Pose error =
max(R_err, t_err); AUC at 5/10/20 degrees per scene (`metrics.error_auc`);
a set (the npz name before '_scene', e.g. 'cloudy_cloudy', 'cloudy_sunny') is
the MEAN OF ITS SCENES' AUCs, like the official `aggregiate_scenes`.
Additions to the official script (which reports only the AUCs): matching
precision (fraction of all matches with symmetric epipolar error < 5e-4,
averaged over pairs, as in the official validation), numbers of matches and
inliers, and an overall AUC pooled over all pairs.
"""
from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Any

import cv2
import numpy as np
import tqdm

from xoftr_jax.evaluation import matchers as matchers_lib
from xoftr_jax.evaluation import metrics
from xoftr_jax.evaluation import plotting


@dataclasses.dataclass(frozen=True)
class PoseProtocol:
  resize: int | None = 640  # Longer side; None keeps the native size.
  df: int = 8
  ransac_thr: float = 1.5
  ransac_conf: float = 0.99999
  auc_thresholds: tuple[float, ...] = metrics.POSE_AUC_THRESHOLDS
  epi_err_thr: float = 5e-4
  read_color: bool = False  # The official test reads gray.

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class PosePair:
  scene: str
  image0: str  # Relative to the data root.
  image1: str
  k0: np.ndarray  # [3, 3], original resolution, distorted.
  k1: np.ndarray
  dist0: np.ndarray  # [D]
  dist1: np.ndarray
  t_0to1: np.ndarray  # [4, 4]


def load_scene(npz_path: str | pathlib.Path) -> list[PosePair]:
  """The pairs of one scene-info npz (scene name = file name without .npz)."""
  npz_path = pathlib.Path(npz_path)
  info = np.load(npz_path, allow_pickle=True)
  missing = {'image_paths', 'intrinsics', 'distortion_coefs', 'poses',
             'pair_infos'} - set(info.files)
  if missing:
    raise ValueError(f'{npz_path} is not a METU-VisTIR scene info: missing {sorted(missing)}')
  scene = npz_path.name.split('.')[0]
  pairs = []
  for id0, id1 in info['pair_infos']:
    pose0 = np.asarray(info['poses'][id0], np.float64)
    pose1 = np.asarray(info['poses'][id1], np.float64)
    pairs.append(PosePair(
        scene=scene,
        image0=str(info['image_paths'][id0][0]),
        image1=str(info['image_paths'][id1][1]),
        k0=np.asarray(info['intrinsics'][id0][0], np.float64).reshape(3, 3),
        k1=np.asarray(info['intrinsics'][id1][1], np.float64).reshape(3, 3),
        dist0=np.asarray(info['distortion_coefs'][id0][0], np.float64),
        dist1=np.asarray(info['distortion_coefs'][id1][1], np.float64),
        t_0to1=pose1 @ np.linalg.inv(pose0)))
  return pairs


def load_index(data_root: str | pathlib.Path, list_path=None,
               npz_root=None) -> dict[str, list[PosePair]]:
  """scene -> pairs, for the scenes named in the test list (official layout)."""
  data_root = pathlib.Path(data_root)
  list_path = pathlib.Path(list_path or data_root / 'index/val_test_list/test_list.txt')
  npz_root = pathlib.Path(npz_root or data_root / 'index/scene_info_test')
  if not list_path.is_file():
    raise FileNotFoundError(f'scene list {list_path} does not exist (METU-VisTIR layout: '
                            '<root>/index/val_test_list/test_list.txt)')
  names = [line.split()[0] for line in list_path.read_text().splitlines() if line.strip()]
  return {name.split('.')[0]: load_scene(npz_root / name) for name in names}


def scene_set(scene: str) -> str:
  """'cloudy_sunny_scene_3' -> 'cloudy_sunny' (the official grouping)."""
  return scene.split('_scene')[0]


def prepare_image(path: pathlib.Path, k: np.ndarray, dist: np.ndarray,
                  protocol: PoseProtocol):
  """-> (matcher input, scale [2] = (w / w_new, h / h_new), new K `[3, 3]`, undistorted)."""
  image = cv2.imread(str(path), cv2.IMREAD_COLOR if protocol.read_color
                     else cv2.IMREAD_GRAYSCALE)
  if image is None:
    raise FileNotFoundError(f'could not read image {path}')
  if image.ndim == 3:
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
  h, w = image.shape[:2]
  new_k, _ = cv2.getOptimalNewCameraMatrix(k, dist, (w, h), 0, (w, h))
  undistorted = cv2.undistort(image, k, dist, None, new_k)
  w_new, h_new = w, h
  if protocol.resize:
    scale = protocol.resize / max(h, w)
    w_new, h_new = int(round(w * scale)), int(round(h * scale))
  w_new, h_new = w_new // protocol.df * protocol.df, h_new // protocol.df * protocol.df
  resized = cv2.resize(undistorted, (w_new, h_new))
  return resized, np.array([w / w_new, h / h_new]), new_k, undistorted


def evaluate_pair(matcher: matchers_lib.Matcher, pair: PosePair,
                  data_root: pathlib.Path, protocol: PoseProtocol):
  """-> (row of numbers, extras for pictures)."""
  image0, scale0, k0, full0 = prepare_image(data_root / pair.image0, pair.k0, pair.dist0, protocol)
  image1, scale1, k1, full1 = prepare_image(data_root / pair.image1, pair.k1, pair.dist1, protocol)
  start = time.perf_counter()
  matches = matcher.match(image0, image1)
  seconds = time.perf_counter() - start
  kpts0 = matches['keypoints0'].astype(np.float64) * scale0
  kpts1 = matches['keypoints1'].astype(np.float64) * scale1
  epi_errs = metrics.symmetric_epipolar_distance(
      kpts0, kpts1, metrics.essential_from_pose(pair.t_0to1), k0, k1)
  estimate = metrics.estimate_pose(kpts0, kpts1, k0, k1, protocol.ransac_thr,
                                   protocol.ransac_conf)
  if estimate is None:
    t_err = r_err = float('inf')
    inliers = np.zeros(len(kpts0), bool)
  else:
    r, t, inliers = estimate
    t_err, r_err = metrics.relative_pose_error(pair.t_0to1, r, t)
  (precision,) = metrics.epidist_prec([epi_errs], [protocol.epi_err_thr])
  row = {'scene': pair.scene, 'image0': pair.image0, 'image1': pair.image1,
         'R_err': r_err, 't_err': t_err, 'pose_error': max(r_err, t_err),
         'num_matches': len(kpts0), 'num_inliers': int(inliers.sum()),
         'precision': precision, 'seconds': seconds}
  extras = {'images': (full0, full1), 'kpts': (kpts0, kpts1), 'epi_errs': epi_errs,
            'inliers': inliers}
  return row, extras


def _aucs_percent(errors, thresholds) -> dict[str, float]:
  return {k: 100.0 * v for k, v in metrics.error_auc(errors, thresholds).items()}


def summarize(rows: list[dict[str, Any]], protocol: PoseProtocol) -> dict[str, Any]:
  """Per-scene, per-set (mean of scene AUCs) and pooled metrics, AUCs in percent."""
  def stats(group):
    return {**_aucs_percent([r['pose_error'] for r in group], protocol.auc_thresholds),
            f'prec@{protocol.epi_err_thr:.0e}': 100.0 * float(np.mean([r['precision'] for r in group])),
            'num_pairs': len(group),
            'failures': int(sum(not np.isfinite(r['pose_error']) for r in group)),
            'mean_matches': float(np.mean([r['num_matches'] for r in group])),
            'mean_inliers': float(np.mean([r['num_inliers'] for r in group]))}

  scenes = {}
  for row in rows:
    scenes.setdefault(row['scene'], []).append(row)
  per_scene = {scene: stats(group) for scene, group in scenes.items()}
  per_set = {}
  for scene, values in per_scene.items():
    per_set.setdefault(scene_set(scene), []).append(values)
  # Like the official aggregation: a set's AUC (and here precision) is the
  # mean over its scenes.
  mean_keys = [*_aucs_percent([], protocol.auc_thresholds), f'prec@{protocol.epi_err_thr:.0e}']
  per_set = {name: {**{k: float(np.mean([v[k] for v in group])) for k in mean_keys},
                    'num_scenes': len(group),
                    'num_pairs': sum(v['num_pairs'] for v in group)}
             for name, group in per_set.items()}
  overall = stats(rows)  # Pooled over all pairs.
  overall['seconds_per_pair'] = float(np.mean([r['seconds'] for r in rows]))
  return {'sets': per_set, 'scenes': per_scene, 'overall': overall}


def run(matcher: matchers_lib.Matcher, data_root: str | pathlib.Path,
        scenes: dict[str, list[PosePair]], protocol: PoseProtocol = PoseProtocol(),
        max_pairs_per_scene: int | None = None,
        figures_dir: str | pathlib.Path | None = None,
        num_figures: int = 2) -> dict[str, Any]:
  """Runs the benchmark on `scenes` -> a JSON-ready dict (settings, metrics, rows)."""
  data_root = pathlib.Path(data_root)
  work = [(scene, i, pair) for scene, pairs in scenes.items()
          for i, pair in enumerate(pairs[:max_pairs_per_scene])]
  if not work:
    raise ValueError('no pairs to evaluate')
  rows = []
  for scene, i, pair in tqdm.tqdm(work, desc=f'pose {matcher.name}', unit='pair'):
    row, extras = evaluate_pair(matcher, pair, data_root, protocol)
    rows.append(row)
    if figures_dir is not None and i < num_figures:
      path = pathlib.Path(figures_dir) / scene
      path.mkdir(parents=True, exist_ok=True)
      stem = f'{pathlib.Path(pair.image0).stem}_{pathlib.Path(pair.image1).stem}'
      plotting.save_pose_figure(
          path / f'{i:03d}_{stem}.png', *extras['images'], *extras['kpts'],
          extras['epi_errs'], extras['inliers'], protocol.epi_err_thr,
          [matcher.name, f"R_err {row['R_err']:.2f} deg  t_err {row['t_err']:.2f} deg"])
  return {
      'benchmark': 'metu_vistir_relative_pose',
      'method': matcher.name,
      'weights': matcher.settings().get('weights'),
      'settings': matcher.settings(),
      'protocol': protocol.to_dict(),
      'metrics': summarize(rows, protocol),
      'versions': {'opencv': cv2.__version__, 'numpy': np.__version__},
      'samples': rows,
  }
