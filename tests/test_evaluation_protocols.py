"""The homography protocol suite P1-P7: ground truth, scoring, negatives, the tool.

Synthetic aligned pairs (a smooth texture and its negative as the 'infrared'
image), small, no model: the whole file runs in seconds.
"""
import hashlib
import json

import cv2
import numpy as np
import pytest

from xoftr_jax import homography
from xoftr_jax.evaluation import homography_benchmark as bench
from xoftr_jax.evaluation import matchers

SIZE = (96, 128)  # (H, W) of the synthetic pairs.
SUITE = bench.Suite(featureless_size=(48, 64))
BY_NAME = {p.name: p for p in bench.PROTOCOLS}
WITH_TRUTH = [p.name for p in bench.PROTOCOLS if p.has_ground_truth]


def _texture(seed, shape=SIZE):
  rng = np.random.default_rng(seed)
  coarse = rng.uniform(0, 255, (shape[0] // 8, shape[1] // 8)).astype(np.float32)
  smooth = cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
  return smooth.clip(0, 255).astype(np.uint8)


def _pairs(count=3, shape=SIZE):
  visible = [cv2.cvtColor(_texture(i, shape), cv2.COLOR_GRAY2RGB) for i in range(count)]
  infrared = [255 - _texture(i, shape) for i in range(count)]  # Another 'modality', same geometry.
  return bench.ArrayPairs([f'pair{i}.png' for i in range(count)], visible, infrared)


def _fingerprint(image0, image1):
  return hashlib.sha256(image0.tobytes() + b'|' + image1.tobytes()).digest()


def _grid_matches(h, image0, image1, step=8):
  """The true correspondences of a grid of image0 that land inside image1."""
  ys, xs = np.mgrid[4:image0.shape[0] - 4:step, 4:image0.shape[1] - 4:step]
  pts0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
  pts1 = homography.apply(h, pts0)
  inside = np.all((pts1 >= 0) & (pts1 <= [image1.shape[1] - 1, image1.shape[0] - 1]), axis=1)
  return pts0[inside], pts1[inside]


class GroundTruthMatcher:
  """Knows every case's ground truth (by the images' bytes) and returns true correspondences;
  `shuffle` pairs them up at random instead. No ground truth: no matches."""

  def __init__(self, truths, shuffle=False):
    self.truths, self.shuffle = truths, shuffle
    self.name = 'shuffled' if shuffle else 'perfect'

  def settings(self):
    return {'weights': None}

  def match(self, image0, image1):
    h = self.truths.get(_fingerprint(image0, image1))
    if h is None:
      return matchers.make_result(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    pts0, pts1 = _grid_matches(h, image0, image1)
    if self.shuffle:
      pts1 = pts1[np.random.default_rng(0).permutation(len(pts1))]
    return matchers.make_result(pts0, pts1, np.ones(len(pts0)))


@pytest.fixture(scope='module')
def pairs():
  return _pairs()


@pytest.fixture(scope='module')
def truths(pairs):
  out = {}
  for protocol in bench.PROTOCOLS:
    for case in bench.protocol_cases(protocol, pairs, SUITE):
      if case.h_gt is not None:
        out[_fingerprint(case.image0, case.image1)] = case.h_gt
  return out


def test_p1_is_todays_protocol_and_p2_the_same_draws_anchored_at_the_origin(pairs):
  legacy = bench.HomographyProtocol()
  p1, p2 = BY_NAME['P1_centred'], BY_NAME['P2_origin']
  assert p1.family == legacy.ranges == homography.HomographyRanges()
  assert (p1.seed, p1.num_homographies) == (legacy.seed, legacy.num_homographies)
  cases = list(bench.protocol_cases(p1, pairs, SUITE))
  assert len(cases) == bench.num_cases(p1, len(pairs.names)) == 3 * 5
  for case in cases:
    np.testing.assert_array_equal(
        case.h_gt, bench.pair_homographies(legacy, case.pair_index, SIZE[1], SIZE[0])[case.index])
  # P2: parameter for parameter P1's draw, composed with the perspective at the origin.
  for pair_index in range(3):
    rng1, rng2 = (np.random.default_rng([0, pair_index]) for _ in range(2))
    for h1, h2 in zip(bench.draw_homographies(p1.family, 0, pair_index, 5, 500, 330),
                      bench.draw_homographies(p2.family, 0, pair_index, 5, 500, 330)):
      a, b = homography.sample_params(rng1, p1.family), homography.sample_params(rng2, p2.family)
      assert dataclass_values(a, 'perspective_at') == dataclass_values(b, 'perspective_at')
      assert (a.perspective_at, b.perspective_at) == ('centre', 'origin')
      np.testing.assert_allclose(h1, homography.compose(a, 500, 330), rtol=1e-12)
      np.testing.assert_allclose(h2, homography.compose(b, 500, 330), rtol=1e-12)
      assert not np.allclose(h1, h2)
  # Fewer homographies per pair keep the first draws.
  short = SUITE.with_num_homographies(2).protocols[0]
  np.testing.assert_array_equal(bench.draw_homographies(short.family, 0, 1, 2, 500, 330),
                                bench.draw_homographies(p1.family, 0, 1, 5, 500, 330)[:2])


def dataclass_values(params, *skip):
  return {k: v for k, v in vars(params).items() if k not in skip}


def test_zoom_and_affine_families_have_their_geometry():
  width, height = 500, 330
  centre = np.array([width / 2, height / 2])
  p3, p7 = BY_NAME['P3_zoom'], BY_NAME['P7_affine']
  zooms, anchors, anisotropy, shears = [], [], [], []
  for pair_index in range(40):
    for h in bench.draw_homographies(p3.family, p3.seed, pair_index, 5, width, height):
      np.testing.assert_allclose(h[2], [0, 0, 1], atol=1e-12)  # No perspective.
      zoom = np.sqrt(np.linalg.det(h[:2, :2]))
      angle = np.degrees(np.arctan2(h[1, 0], h[0, 0]))
      zooms.append(zoom)
      assert 1.2 <= zoom <= 1.8 and abs(angle) <= 12.0
      anchor0 = homography.apply(np.linalg.inv(h), centre[None])[0] / [width, height]
      anchors.append(anchor0)  # The image1 centre shows this point of image0.
    for h in bench.draw_homographies(p7.family, p7.seed, pair_index, 5, width, height):
      np.testing.assert_allclose(h[2], [0, 0, 1], atol=1e-12)
      np.testing.assert_allclose(homography.apply(h, centre[None])[0], centre, atol=1e-9)
      singular = np.linalg.svd(h[:2, :2], compute_uv=False)
      anisotropy.append(singular[0] / singular[1])
      # Rotation removed, the linear part is upper triangular: shear k = L[0, 1] / L[1, 1].
      q, r = np.linalg.qr(h[:2, :2])
      r = np.diag(np.sign(np.diag(r))) @ r
      shears.append(r[0, 1] / r[1, 1])
  anchors = np.array(anchors)
  assert anchors.min() >= 0.3 - 1e-9 and anchors.max() <= 0.7 + 1e-9
  assert anchors.min() < 0.32 and anchors.max() > 0.68  # Spread over the range, per axis.
  assert min(zooms) < 1.23 and max(zooms) > 1.77
  # P7 is not a similarity: clearly anisotropic and sheared draws, both signs of shear.
  assert max(anisotropy) > 1.5 and np.median(anisotropy) > 1.1
  assert min(shears) < -0.25 and max(shears) > 0.25
  assert all(-0.3 - 1e-9 <= k <= 0.3 + 1e-9 for k in shears)
  with pytest.raises(ValueError, match='scale'):
    bench.AffineRanges(scale=(0.0, 1.0))


@pytest.mark.parametrize('name', WITH_TRUTH)
def test_ground_truth_agrees_with_the_image_content(pairs, name):
  """image1 at q shows image0 at H^-1(q) (the 'infrared' image is 255 - visible)."""
  protocol = BY_NAME[name]
  for case in bench.protocol_cases(protocol, pairs, SUITE):
    gray0 = matchers.to_gray(case.image0).astype(np.float32)
    gray1 = matchers.to_gray(case.image1).astype(np.float32)
    if protocol.kind == 'warp' or protocol.kind == 'identity':
      gray0 = 255 - gray0  # The query is the visible image, image1 shows the infrared one.
    ys, xs = np.mgrid[0:SIZE[0], 0:SIZE[1]].astype(np.float32)
    grid1 = np.stack([xs.ravel(), ys.ravel()], 1)
    for h, expect_match in ((case.h_gt, True), (np.linalg.inv(case.h_gt) @ _nudge(), False)):
      back = homography.apply(np.linalg.inv(h), grid1).astype(np.float32).reshape(*SIZE, 2)
      expected = cv2.remap(gray0, back[..., 0], back[..., 1], cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
      inside = ((back[..., 0] > 2) & (back[..., 0] < SIZE[1] - 3)
                & (back[..., 1] > 2) & (back[..., 1] < SIZE[0] - 3))
      assert inside.mean() > 0.2, case.key
      diff = np.abs(expected - gray1)[inside].mean()
      if expect_match:
        assert diff < 1.5, (case.key, diff)
      else:
        assert diff > 5.0, (case.key, diff)


def _nudge():
  """A small rotation + shift, so that the 'wrong' homography is wrong also for H = I."""
  t = np.deg2rad(4.0)
  return np.array([[np.cos(t), -np.sin(t), 5.0], [np.sin(t), np.cos(t), -3.0], [0, 0, 1]])


def test_perfect_matcher_scores_100_and_a_shuffled_one_0(pairs, truths):
  suite = SUITE.with_num_homographies(2)  # The first 2 draws of each pair: fewer RANSAC runs.
  perfect = bench.run_suite(GroundTruthMatcher(truths), pairs, suite, progress=False)
  shuffled = bench.run_suite(GroundTruthMatcher(truths, shuffle=True), pairs, suite,
                             progress=False)
  assert list(perfect['protocols']) == list(bench.PROTOCOL_NAMES)
  for name in WITH_TRUTH:
    good, bad = perfect['protocols'][name], shuffled['protocols'][name]
    assert good['digest'] == bad['digest']  # The same inputs for both methods.
    n = bench.num_cases(next(p for p in suite.protocols if p.name == name), 3)
    assert good['metrics']['num_samples'] == n == len(good['samples'])
    for t in SUITE.auc_thresholds:
      assert good['metrics'][f'auc@{t:g}'] > 99.9, name  # float32 keypoints: ~1e-4 px.
    assert good['metrics']['precision'] == 1.0 and good['metrics']['under@10'] == n
    assert good['metrics']['failures'] == 0
    assert good['metrics']['mean_inliers'] == good['metrics']['mean_matches'] >= 20
    assert bad['metrics']['auc@20'] < 5.0, name
    assert bad['metrics']['precision'] < 0.1 and bad['metrics']['under@10'] == 0, name
  # Without a ground truth the oracle returns nothing: P6 counts zeros.
  negatives = perfect['protocols']['P6_negatives']['metrics']
  assert negatives['unrelated']['mean_matches'] == negatives['featureless']['max_inliers'] == 0


def test_scoring_of_one_case():
  image = _texture(0)
  h = np.array([[1.0, 0, 4], [0, 1, -2], [0, 0, 1]])
  case = bench.Case('c', image, image, h, 0)
  pts0, pts1 = _grid_matches(h, image, image)
  wrong = pts1[:10] + [[5.0, 0.0]]  # 5 px off: beyond the 3 px of a correct match.
  matches = matchers.make_result(np.concatenate([pts0, pts0[:10]]),
                                 np.concatenate([pts1, wrong]), np.ones(len(pts0) + 10))
  row, correct, inliers = bench.score_case(case, matches, SUITE)
  assert row['num_correct'] == len(pts0) == correct.sum()
  assert row['precision'] == pytest.approx(len(pts0) / (len(pts0) + 10))
  assert row['corner_error'] < 1e-3 and row['num_inliers'] == inliers.sum() == len(pts0)
  empty = matchers.make_result(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
  row, _, _ = bench.score_case(case, empty, SUITE)
  assert row['corner_error'] == np.inf and row['precision'] == 0.0 and row['num_inliers'] == 0


class RandomMatcher:
  """`count` random matches for any input; refuses images under 8 px, like a model might."""
  name = 'random'

  def __init__(self, count):
    self.count = count

  def settings(self):
    return {'weights': None}

  def match(self, image0, image1):
    if min(image0.shape[:2] + image1.shape[:2]) < 8:
      raise ValueError('image too small')
    rng = np.random.default_rng(image0.size + image1.size)
    pts0 = rng.uniform(0, [image0.shape[1], image0.shape[0]], (self.count, 2))
    pts1 = rng.uniform(0, [image1.shape[1], image1.shape[0]], (self.count, 2))
    return matchers.make_result(pts0, pts1, np.ones(self.count))


def test_negatives_are_unrelated_pairs_and_featureless_images_and_are_counted():
  pairs = _pairs(count=4)
  protocol = BY_NAME['P6_negatives']
  cases = list(bench.protocol_cases(protocol, pairs, SUITE))
  assert len(cases) == bench.num_cases(protocol, 4) == 4 + 5
  unrelated = [c for c in cases if c.group == 'unrelated']
  partners = [bench.unrelated_partner(i, 4) for i in range(4)]
  assert sorted(partners) == [0, 1, 2, 3] and all(i != j for i, j in enumerate(partners))
  for case, j in zip(unrelated, partners):
    assert case.h_gt is None
    np.testing.assert_array_equal(case.image0, pairs.load(case.pair_index)[0])
    np.testing.assert_array_equal(case.image1, pairs.load(j)[1])
  featureless = {c.key.split('/')[1]: c for c in cases if c.group == 'featureless'}
  assert set(featureless) == {'constant_0', 'constant_255', 'constant_128', 'noise',
                              'tiny_1x1_vs_7x7'}
  for value in (0, 255, 128):
    case = featureless[f'constant_{value}']
    assert case.image0.shape == SUITE.featureless_size
    assert np.all(case.image0 == value) and np.all(case.image1 == value)
  noise = featureless['noise']
  assert not np.array_equal(noise.image0, noise.image1) and 30 < noise.image0.std() < 45
  tiny = featureless['tiny_1x1_vs_7x7']
  assert tiny.image0.shape == (1, 1) and tiny.image1.shape == (7, 7)

  results = bench.run_suite(RandomMatcher(12), pairs, SUITE.select(['P6_negatives']),
                            progress=False)
  metrics = results['protocols']['P6_negatives']['metrics']
  rows = results['protocols']['P6_negatives']['samples']
  assert metrics['unrelated'] == {
      'num_samples': 4, 'mean_matches': 12.0, 'max_matches': 12, 'refused': 0,
      'mean_inliers': np.mean([r['num_inliers'] for r in rows[:4]]),
      'max_inliers': max(r['num_inliers'] for r in rows[:4])}
  # RANSAC fits any 4 points exactly: random matches still give >= 4 "inliers".
  assert all(4 <= r['num_inliers'] <= 12 for r in rows[:4])
  assert metrics['featureless']['num_samples'] == 5 and metrics['featureless']['refused'] == 1
  assert metrics['featureless']['mean_matches'] == pytest.approx(12 * 4 / 5)
  refused = [r for r in rows if r['refused']]
  assert [r['key'] for r in refused] == ['featureless/tiny_1x1_vs_7x7']
  assert refused[0]['num_matches'] == 0 and 'too small' in refused[0]['refused']
  for row, case in zip(rows, cases):  # Inliers are RANSAC's on the returned matches.
    if row['refused']:
      continue
    matches = RandomMatcher(12).match(case.image0, case.image1)
    _, inliers = bench.estimate_homography(matches['keypoints0'], matches['keypoints1'], 3.0)
    assert row['num_inliers'] == inliers.sum()


def test_only_featureless_cases_may_be_refused(pairs):
  case = next(bench.protocol_cases(BY_NAME['P1_centred'], pairs, SUITE))
  small = bench.Case('x', case.image0[:4, :4], case.image1[:4, :4], case.h_gt, 0)
  with pytest.raises(ValueError, match='too small'):
    bench.match_case(RandomMatcher(5), small)


def test_suite_selection_and_bad_protocols():
  assert [p.name for p in SUITE.select(['P7_affine', 'P1_centred']).protocols] == [
      'P1_centred', 'P7_affine']
  with pytest.raises(ValueError, match='unknown protocols'):
    SUITE.select(['P8'])
  with pytest.raises(ValueError, match='family'):
    bench.Protocol('x', 'warp', 'no family')
  with pytest.raises(ValueError, match='kind'):
    bench.Protocol('x', 'zoom', 'bad kind')


def _write_roadscene(root, count=52, shape=(64, 80)):
  for folder in ('visible', 'infrared'):
    (root / folder).mkdir(parents=True)
  for i in range(count):
    gray = _texture(100 + i, shape)
    cv2.imwrite(str(root / 'visible' / f'F_{i:03d}.png'), cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR))
    cv2.imwrite(str(root / 'infrared' / f'F_{i:03d}.png'), 255 - gray)


def test_suite_tool_writes_one_table_for_every_method(tmp_path, load_tool):
  tool = load_tool('eval_homography')
  data, out = tmp_path / 'roadscene', tmp_path / 'out'
  _write_roadscene(data)
  common = ['--suite', '--data_root', str(data), '--max_pairs', '2', '--num_homographies', '2',
            '--output-dir', str(out)]
  tool.main([*common, '--matcher', 'orb', '--num_homographies', '1', '--label', 'orb_other'])
  tool.main([*common, '--matcher', 'sift'])
  tool.main([*common, '--matcher', 'orb'])
  # The table holds the last run and the runs on its inputs: orb_other drew other ones.
  sift = tool.read_suite(out / 'sift' / 'suite.json')
  orb = tool.read_suite(out / 'orb' / 'suite.json')
  # The test split is the last 50 of the 52 sorted names; --max_pairs keeps its first 2.
  assert sift['data']['split'] == 'test' and sift['data']['names'] == ['F_002.png', 'F_003.png']
  for name in bench.PROTOCOL_NAMES:
    assert sift['protocols'][name]['digest'] == orb['protocols'][name]['digest']
  p1 = sift['protocols']['P1_centred']
  assert p1['metrics']['num_samples'] == 4 == len(p1['samples'])
  errors = [r['corner_error'] for r in p1['samples']]
  assert p1['metrics']['auc@20'] == pytest.approx(
      100 * bench.metrics.error_auc(errors, (20.0,))['auc@20'])
  assert p1['metrics']['precision'] == pytest.approx(np.mean([r['precision'] for r in p1['samples']]))
  json.loads((out / 'sift' / 'suite.json').read_text())  # Strict JSON.

  table = (out / 'table.md').read_text().splitlines()
  header = next(line for line in table if line.startswith('| run |'))
  for short in ('P1', 'P2', 'P3', 'P4', 'P5', 'P7'):
    assert f'| {short} AUC@3/5/10/20 |' in header and f'| {short} prec |' in header
  assert '| P6 unrelated m / i |' in header and '| P6 featureless m / i |' in header
  rows = [line for line in table if line.startswith('| orb') or line.startswith('| sift')]
  assert [r.split(' | ')[0] for r in rows] == ['| orb', '| sift', '| orb', '| sift']
  assert not any('orb_other' in line for line in table)
  summary = json.loads((out / 'table.json').read_text())
  assert [r['label'] for r in summary['runs']] == ['orb', 'sift']
  assert summary['runs'][1]['metrics']['P1_centred'] == sift['protocols']['P1_centred']['metrics']
  assert summary['digests']['P3_zoom'] == sift['protocols']['P3_zoom']['digest']
  for name in bench.PROTOCOL_NAMES:
    assert (out / f'auc_{name}.png').exists() == (name != 'P6_negatives')
    assert list((out / 'sift' / 'figures' / name).glob('*.png')), name


def test_suite_tool_arguments(tmp_path, load_tool):
  tool = load_tool('eval_homography')
  with pytest.raises(SystemExit):
    tool.parse_args(['--suite', '--matcher', 'sift', '--seed', '1'])
  with pytest.raises(SystemExit):
    tool.parse_args(['--matcher', 'sift', '--protocols', 'P1_centred'])
  args = tool.parse_args(['--suite', '--matcher', 'xoftr', '--checkpoint', 'w/my.npz',
                          '--set', 'model.match_coarse.thr=0.3', '--set', 'preprocess.resize=320'])
  assert matchers.parse_overrides(args.overrides) == {'model.match_coarse.thr': 0.3,
                                                      'preprocess.resize': 320}
  assert tool.default_label(args) == 'xoftr_my_model.match_coarse.thr=0.3_preprocess.resize=320'
  with pytest.raises(ValueError, match='xoftr only'):
    matchers.from_arguments(tool.parse_args(['--suite', '--matcher', 'sift', '--set', 'a=1']))
