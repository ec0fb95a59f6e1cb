"""geometry.verify on synthetic correspondences with known ground truth."""
import numpy as np
import pytest

from xoftr_jax import geometry


def _apply(h, pts):
  p = np.c_[pts, np.ones(len(pts))] @ h.T
  return p[:, :2] / p[:, 2:]


H_TRUE = np.array([[0.9, 0.1, 20.0], [-0.05, 1.1, 10.0], [1e-4, -2e-4, 1.0]])


def _homography_matches(n_in=150, n_out=50, seed=0):
  rng = np.random.default_rng(seed)
  k0 = rng.uniform(0, 640, (n_in + n_out, 2))
  k1 = _apply(H_TRUE, k0) + rng.normal(0, 0.3, (n_in + n_out, 2))
  k1[n_in:] = rng.uniform(0, 640, (n_out, 2))   # outliers: random points
  truth = np.arange(n_in + n_out) < n_in
  perm = rng.permutation(n_in + n_out)
  return k0[perm], k1[perm], truth[perm]


def test_homography_recovered_with_outliers():
  k0, k1, truth = _homography_matches()
  v = geometry.verify(k0, k1, model='homography', threshold=3.0)
  assert v['num_matches'] == 200 and v['model'].shape == (3, 3)
  h = v['model'] / v['model'][2, 2]
  corners = np.array([[0, 0], [640, 0], [640, 480], [0, 480]], float)
  assert np.abs(_apply(h, corners) - _apply(H_TRUE, corners)).max() < 1.0
  assert v['inliers'].dtype == bool and v['inliers'].shape == (200,)
  # Every true match is an inlier; a random outlier lands within 3 px by chance at most rarely.
  assert v['inliers'][truth].all()
  assert v['inliers'][~truth].sum() <= 1
  assert v['num_inliers'] == int(v['inliers'].sum())


def _two_view_scene(n_in=120, n_out=40, seed=1):
  rng = np.random.default_rng(seed)
  kmat = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
  pts = np.c_[rng.uniform(-3, 3, (n_in, 2)), rng.uniform(4, 12, n_in)]   # 3-D, depth 4..12
  angle = np.deg2rad(10)
  rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
  t = np.array([-1.0, 0.2, 0.1])

  def project(x):
    p = x @ kmat.T
    return p[:, :2] / p[:, 2:]

  k0, k1 = project(pts), project(pts @ rot.T + t)
  k0 = np.r_[k0, rng.uniform(0, 640, (n_out, 2))]
  k1 = np.r_[k1, rng.uniform(0, 640, (n_out, 2))]
  tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
  kinv = np.linalg.inv(kmat)
  f_true = kinv.T @ tx @ rot @ kinv
  return k0, k1, np.arange(n_in + n_out) < n_in, f_true


def _epipolar_distance(f, k0, k1):
  x0, x1 = np.c_[k0, np.ones(len(k0))], np.c_[k1, np.ones(len(k1))]
  lines = x0 @ f.T    # epipolar lines in image1
  return np.abs(np.sum(lines * x1, 1)) / np.linalg.norm(lines[:, :2], axis=1)


def test_fundamental_from_two_view_scene():
  k0, k1, truth, f_true = _two_view_scene()
  v = geometry.verify(k0, k1, model='fundamental', threshold=1.0)
  assert v['model'].shape == (3, 3) and v['num_matches'] == len(k0)
  assert v['inliers'][truth].all()
  assert v['inliers'][~truth].sum() <= 4   # random points near an epipolar line by chance
  # The estimate explains the true matches as well as the true F does.
  assert _epipolar_distance(v['model'], k0[truth], k1[truth]).max() < 1e-3 * 640
  assert _epipolar_distance(f_true, k0[truth], k1[truth]).max() < 1e-6
  assert np.linalg.matrix_rank(v['model'] / np.abs(v['model']).max(), tol=1e-6) == 2


@pytest.mark.parametrize('model,n', [('homography', 3), ('fundamental', 7),
                                     ('homography', 0), ('fundamental', 0)])
def test_fewer_than_minimal_set(model, n):
  k = np.random.default_rng(0).uniform(0, 100, (n, 2))
  v = geometry.verify(k, k + 1, model=model)
  assert v['model'] is None and v['num_inliers'] == 0 and v['num_matches'] == n
  assert v['inliers'].shape == (n,) and v['inliers'].dtype == bool and not v['inliers'].any()


def test_degenerate_sets_give_no_model():
  same = np.full((20, 2), 5.0)   # every point identical
  line = np.c_[np.linspace(0, 100, 20), np.zeros(20)]   # every point on one line
  for points in (same, line):
    for model in geometry.MODELS:
      v = geometry.verify(points, points, model=model)
      assert v['model'] is None and v['num_inliers'] == 0 and v['num_matches'] == 20
      assert v['inliers'].shape == (20,) and not v['inliers'].any()
  rng = np.random.default_rng(3)   # unrelated points: at most a handful of inliers
  v = geometry.verify(rng.uniform(0, 640, (100, 2)), rng.uniform(0, 640, (100, 2)))
  assert v['num_inliers'] < 15


@pytest.mark.parametrize('args,kwargs,message', [
    ((np.zeros((5, 3)), np.zeros((5, 2))), {}, 'keypoints0 must have shape'),
    ((np.zeros((5, 2)), np.zeros(10)), {}, 'keypoints1 must have shape'),
    ((np.zeros((5, 2)), np.zeros((6, 2))), {}, 'same length'),
    ((np.zeros((5, 2)), np.zeros((5, 2))), {'model': 'affine'}, 'model must be one of'),
    ((np.zeros((5, 2)), np.zeros((5, 2))), {'threshold': 0}, 'threshold'),
    ((np.zeros((5, 2)), np.zeros((5, 2))), {'confidence': 1.0}, 'confidence'),
    ((np.full((5, 2), np.nan), np.zeros((5, 2))), {}, 'keypoints0 contains NaN'),
])
def test_bad_arguments_are_one_line_errors(args, kwargs, message):
  with pytest.raises(ValueError, match=message) as err:
    geometry.verify(*args, **kwargs)
  assert '\n' not in str(err.value)
