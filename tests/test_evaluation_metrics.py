"""Metric parity with the official `src/utils/metrics.py` (fixture metrics.npz)."""
import cv2
import numpy as np
import pytest

from xoftr_jax.evaluation import metrics


@pytest.fixture(scope='module')
def ref(fixtures_dir):
  return dict(np.load(fixtures_dir / 'metrics.npz'))


def test_essential_matrix_matches_official(ref):
  e = metrics.essential_from_pose(ref['T_0to1'])
  np.testing.assert_allclose(e, ref['E_gt_f64_numpy'], rtol=0, atol=1e-15)
  np.testing.assert_allclose(e, ref['E_gt_f32'], rtol=1e-6, atol=1e-7)


def test_epipolar_distance_matches_official(ref):
  e = metrics.essential_from_pose(ref['T_0to1'])
  errs = metrics.symmetric_epipolar_distance(ref['kpts0'], ref['kpts1'], e,
                                             ref['K0'], ref['K1'])
  # Same float64 formula as the official numpy version: identical.
  np.testing.assert_allclose(errs, ref['epi_err_numpy'], rtol=1e-12, atol=0)
  # The official torch version runs in float32: close, not equal.
  np.testing.assert_allclose(errs, ref['epi_err_torch'], rtol=1e-3, atol=1e-9)


def test_epipolar_distance_has_no_epsilon():
  # A match on the epipole direction has zero denominators: inf/nan, not a
  # clipped value (the loss version adds 1e-9, the metric does not).
  k = np.eye(3)
  t_0to1 = np.eye(4)
  t_0to1[:3, 3] = [0.0, 0.0, 1.0]  # Forward motion: epipole at the origin.
  errs = metrics.symmetric_epipolar_distance(np.zeros((1, 2)), np.zeros((1, 2)),
                                             metrics.essential_from_pose(t_0to1), k, k)
  assert not np.isfinite(errs[0])


def test_batched_epipolar_errors_match_official(ref):
  num_batches = len(ref['batched_T_0to1'])
  k0 = np.stack([ref['K0']] * num_batches)
  k1 = np.stack([ref['K1']] * num_batches)
  errs = metrics.batched_epipolar_errors(ref['kpts0'], ref['kpts1'], ref['batched_m_bids'],
                                         ref['batched_T_0to1'], k0, k1)
  assert errs.shape == ref['batched_epi_errs'].shape
  np.testing.assert_allclose(errs, ref['batched_epi_errs'], rtol=1e-3, atol=1e-9)


# An angle from arccos near 0: a cosine 1 ulp below 1 (a dot product or norm summed in
# another order, e.g. by another numpy build) is already sqrt(2 eps) rad = 1.2e-6 deg.
ARCCOS_ATOL_DEG = 2 * np.rad2deg(np.sqrt(2 * np.finfo(np.float64).eps))


def test_relative_pose_error_matches_official(ref):
  for r, t, t_err, r_err in zip(ref['rpe_R'], ref['rpe_t'], ref['rpe_t_err'], ref['rpe_R_err']):
    got_t, got_r = metrics.relative_pose_error(ref['T_0to1'], r, t)
    np.testing.assert_allclose([got_t, got_r], [t_err, r_err], rtol=1e-12, atol=ARCCOS_ATOL_DEG)


@pytest.mark.parametrize('name,thresh', [('1p5', 1.5), ('0p5', 0.5)])
def test_estimate_pose_matches_official(ref, name, thresh):
  r, t, inliers = metrics.estimate_pose(ref['kpts0'], ref['kpts1'], ref['K0'], ref['K1'],
                                        thresh, conf=0.99999)
  t_err, r_err = metrics.relative_pose_error(ref['T_0to1'], r, t)
  if cv2.__version__ == str(ref['cv2_version']):
    # Same OpenCV: RANSAC is seeded inside OpenCV, the result is identical.
    np.testing.assert_allclose(r, ref[f'ransac{name}_R'], atol=1e-12)
    np.testing.assert_allclose(t, ref[f'ransac{name}_t'], atol=1e-12)
    np.testing.assert_array_equal(inliers, ref[f'ransac{name}_inliers'])
    np.testing.assert_allclose([t_err, r_err], [ref[f'ransac{name}_t_err'],
                                                ref[f'ransac{name}_R_err']], atol=1e-9)
  else:
    # Another OpenCV may draw other RANSAC samples: the estimate must be as
    # good, not identical (same inliers up to a few borderline points).
    assert np.mean(inliers == ref[f'ransac{name}_inliers']) > 0.95
    assert abs(t_err - ref[f'ransac{name}_t_err']) < 1.0
    assert abs(r_err - ref[f'ransac{name}_R_err']) < 0.5


def test_estimate_pose_needs_five_points(ref):
  assert bool(ref['estimate_pose_lt5_is_none'])
  assert metrics.estimate_pose(ref['kpts0'][:4], ref['kpts1'][:4], ref['K0'], ref['K1'], 1.5) is None


def test_error_auc_matches_official(ref):
  for case in 'abc':
    aucs = metrics.error_auc(ref[f'auc_errors_{case}'])
    assert list(aucs) == ['auc@5', 'auc@10', 'auc@20']
    np.testing.assert_allclose(list(aucs.values()), ref[f'auc_{case}'], rtol=1e-12, atol=1e-15)
  # The official function ignores its thresholds argument (always 5/10/20);
  # ours honours it, and its default gives the official numbers.
  np.testing.assert_allclose(list(metrics.error_auc(ref['auc_errors_a']).values()),
                             ref['auc_a_thresholds_arg_ignored'], rtol=1e-12)


def test_error_auc_quirks():
  # An error equal to the threshold does not count (searchsorted left) ...
  assert metrics.error_auc([5.0], (5.0,))['auc@5'] == 0.0
  # ... the curve holds its last recall up to the threshold: one error at 1
  # out of 2 (other inf): recall 0 -> 0.5 over [0, 1], then 0.5 until 10.
  np.testing.assert_allclose(metrics.error_auc([1.0, np.inf], (10.0,))['auc@10'],
                             (0.25 * 1 + 0.5 * 9) / 10)
  # Other thresholds are honoured (homography AUC at 3/5/10).
  assert list(metrics.error_auc([1.0], metrics.HOMOGRAPHY_AUC_THRESHOLDS)) == [
      'auc@3', 'auc@5', 'auc@10']
  assert metrics.error_auc([], (5.0,))['auc@5'] == 0.0


def test_epidist_prec_matches_official(ref):
  # The README's recipe: [epi[:50], epi[50:120], empty] -> the empty pair has precision 0.
  epi = ref['epi_err_numpy']
  (prec,) = metrics.epidist_prec([epi[:50], epi[50:120], epi[:0]], [5e-4])
  np.testing.assert_allclose(prec, ref['prec_5e-4'], rtol=1e-12)


def test_aggregate_metrics_matches_official(ref):
  # The README's toy input: identifiers p0, p1, p2, p1 (p1 keeps its last entry).
  epi = ref['epi_err_numpy']
  out = metrics.aggregate_metrics(['p0', 'p1', 'p2', 'p1'], ref['agg_R_errs'],
                                  ref['agg_t_errs'], [epi[:50], epi[50:120], epi[:0], epi[:10]])
  np.testing.assert_allclose([out['auc@5'], out['auc@10'], out['auc@20']], ref['agg_auc'],
                             rtol=1e-12)
  np.testing.assert_allclose(out['prec@5e-04'], ref['agg_prec'], rtol=1e-12)


def test_aggregate_metrics_keeps_last_duplicate():
  epi = [np.zeros(3)] * 2
  last = metrics.aggregate_metrics(['a', 'a'], [30.0, 1.0], [0.0, 0.0], epi)
  first = metrics.aggregate_metrics(['a'], [30.0], [0.0], epi[:1])
  assert last['auc@5'] == pytest.approx(0.9)  # Only the error 1.0 is kept.
  assert first['auc@5'] == 0.0
  with pytest.raises(ValueError, match='differ in length'):
    metrics.aggregate_metrics(['a'], [1.0, 2.0], [0.0], epi)


def _synthetic_two_view(rng, num_points=200):
  k0 = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
  k1 = np.array([[450.0, 0, 300], [0, 455.0, 250], [0, 0, 1]])
  angle = np.deg2rad(8.0)
  r = cv2.Rodrigues(np.array([0.2, 1.0, 0.1]) / np.linalg.norm([0.2, 1.0, 0.1]) * angle)[0]
  t_0to1 = np.eye(4)
  t_0to1[:3, :3], t_0to1[:3, 3] = r, [-0.8, 0.1, 0.2]
  x0 = np.concatenate([rng.uniform(-2, 2, (num_points, 2)), rng.uniform(4, 9, (num_points, 1))], 1)
  x1 = x0 @ r.T + t_0to1[:3, 3]
  project = lambda k, x: (x @ k.T)[:, :2] / x[:, 2:]
  return project(k0, x0), project(k1, x1), k0, k1, t_0to1


def test_perfect_correspondences_give_zero_error_and_full_auc():
  pts0, pts1, k0, k1, t_0to1 = _synthetic_two_view(np.random.default_rng(0))
  r, t, inliers = metrics.estimate_pose(pts0, pts1, k0, k1, thresh=1.5)
  t_err, r_err = metrics.relative_pose_error(t_0to1, r, t)
  assert inliers.all()
  assert t_err < 1e-3 and r_err < 1e-3
  epi = metrics.symmetric_epipolar_distance(pts0, pts1, metrics.essential_from_pose(t_0to1),
                                            k0, k1)
  assert epi.max() < 1e-20
  aucs = metrics.aggregate_metrics(['pair'], [r_err], [t_err], [epi])
  assert all(v == pytest.approx(1.0, abs=1e-4) for v in aucs.values())
  assert metrics.error_auc(np.zeros(10), metrics.HOMOGRAPHY_AUC_THRESHOLDS) == {
      'auc@3': 1.0, 'auc@5': 1.0, 'auc@10': 1.0}


def test_bad_points_are_rejected():
  with pytest.raises(ValueError, match=r'\[N, 2\]'):
    metrics.estimate_pose(np.zeros((10, 3)), np.zeros((10, 2)), np.eye(3), np.eye(3), 1.0)
  with pytest.raises(ValueError, match='differ in length'):
    metrics.symmetric_epipolar_distance(np.zeros((3, 2)), np.zeros((4, 2)), np.eye(3),
                                        np.eye(3), np.eye(3))
