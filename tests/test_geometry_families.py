"""Training geometry beyond the paper's family: homography families, photometric changes, negatives."""
import dataclasses

import cv2
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from xoftr_jax import homography, losses, supervision
from xoftr_jax.data import augment
from xoftr_jax.data import sources

W, H = 480, 320


def test_default_family_is_the_papers_formula():
  """Anchors at the centre reproduce T(c) R S P T(-c) and draw nothing extra."""
  rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
  params = homography.sample_params(rng_a)
  s, t = params.scale, np.deg2rad(params.rotation_deg)
  px, py = params.perspective
  c = np.array([[1, 0, W / 2], [0, 1, H / 2], [0, 0, 1.0]])
  c_inv = np.array([[1, 0, -W / 2], [0, 1, -H / 2], [0, 0, 1.0]])
  rot = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
  persp = np.array([[1, 0, 0], [0, 1, 0], [2 * px / W, 2 * py / H, 1]])
  expected = c @ rot @ np.diag([s, s, 1]) @ persp @ c_inv
  np.testing.assert_allclose(homography.compose(params, W, H), expected / expected[2, 2],
                             rtol=1e-12)
  # Exactly four draws: the next value of both streams agrees after skipping them.
  rng_b.uniform(size=4)
  assert rng_a.random() == rng_b.random()


def test_anchors_map_a0_to_a1_with_the_drawn_scale():
  ranges = homography.HomographyRanges(scale=(0.5, 2.0), log_scale=True, perspective=(0, 0),
                                       rotation_deg=(-10, 10), anchor0=(0.2, 0.8),
                                       anchor1=(0.5, 0.5))
  rng = np.random.default_rng(0)
  scales = []
  for _ in range(200):
    p = homography.sample_params(rng, ranges)
    h = homography.compose(p, W, H)
    a0 = np.array([[p.anchor0[0] * W, p.anchor0[1] * H]])
    np.testing.assert_allclose(homography.apply(h, a0), [[W / 2, H / 2]], atol=1e-9)
    step = homography.apply(h, a0 + [[1.0, 0.0]]) - homography.apply(h, a0)
    np.testing.assert_allclose(np.linalg.norm(step), p.scale, rtol=1e-9)
    assert 0.2 <= p.anchor0[0] <= 0.8 and 0.2 <= p.anchor0[1] <= 0.8
    scales.append(p.scale)
  # Log-uniform: zoom in and zoom out about equally often.
  assert 0.35 < np.mean(np.array(scales) > 1) < 0.65
  assert min(scales) >= 0.5 and max(scales) <= 2.0


def test_shift_translates_the_anchor():
  ranges = homography.HomographyRanges(scale=(1, 1), perspective=(0, 0), rotation_deg=(0, 0),
                                       shift=(-0.3, 0.3))
  shifts = []
  for seed in range(50):
    h = homography.sample_homography(np.random.default_rng(seed), W, H, ranges)
    np.testing.assert_allclose(h[:2, :2], np.eye(2), atol=1e-12)
    shifts.append(h[:2, 2] / [W, H])
  shifts = np.array(shifts)
  assert np.abs(shifts).max() <= 0.3 and np.abs(shifts).max() > 0.2


def test_origin_perspective_fixes_the_origin_of_the_similarity():
  """Perspective at the origin: the centre goes where the similarity sends it, divided by w."""
  ranges = homography.HomographyRanges(perspective_at='origin')
  p = homography.sample_params(np.random.default_rng(1), ranges)
  h = homography.compose(p, W, H)
  similarity = homography.compose(dataclasses.replace(p, perspective=(0.0, 0.0)), W, H)
  px, py = p.perspective
  pt = homography.apply(similarity, [[100.0, 50.0]])[0]
  w = 1 + 2 * px * pt[0] / W + 2 * py * pt[1] / H
  np.testing.assert_allclose(homography.apply(h, [[100.0, 50.0]])[0], pt / w, rtol=1e-9)
  np.testing.assert_allclose(homography.apply(h, [[0.0, 0.0]]),
                             homography.apply(similarity, [[0.0, 0.0]]) /
                             (1 + 2 * px * homography.apply(similarity, [[0.0, 0.0]])[0, 0] / W +
                              2 * py * homography.apply(similarity, [[0.0, 0.0]])[0, 1] / H),
                             rtol=1e-9)


def test_mixture_draws_families_by_weight_and_rejects_bad_weights():
  identity = homography.HomographyRanges(scale=(1, 1), perspective=(0, 0), rotation_deg=(0, 0))
  families = ((3.0, identity), (1.0, homography.HomographyRanges()))
  rng = np.random.default_rng(0)
  drawn = [homography.sample_mixture(rng, W, H, families) for _ in range(400)]
  ids = np.array([i for _, i in drawn])
  assert 0.68 < np.mean(ids == 0) < 0.82
  for h, i in drawn[:20]:
    if i == 0:
      np.testing.assert_allclose(h, np.eye(3), atol=1e-12)
  with pytest.raises(ValueError, match='weights'):
    homography.sample_mixture(rng, W, H, ((0.0, identity),))
  with pytest.raises(ValueError, match='perspective_at'):
    homography.HomographyRanges(perspective_at='corner')
  with pytest.raises(ValueError, match='scale'):
    homography.HomographyRanges(scale=(0.0, 1.0))


def test_geometry_config_is_parsed_and_checked():
  families = sources.homography_families({'id': {'weight': 1, 'scale': [1, 1]},
                                          'zoom': {'weight': 2, 'log_scale': True,
                                                   'scale': (0.5, 2)}})
  assert [w for w, _ in families] == [1.0, 2.0]
  assert families[0][1].scale == (1, 1) and families[1][1].log_scale
  assert sources.homography_families(None)[0][1] == homography.HomographyRanges()
  with pytest.raises(ValueError, match="'id'.*unknown options \\['zoom'\\]"):
    sources.homography_families({'id': {'weight': 1, 'zoom': 2}})
  with pytest.raises(ValueError, match='no weight'):
    sources.homography_families({'id': {'scale': (1, 1)}})


def test_photometric_changes_and_thermal_inversion():
  rng = np.random.default_rng(0)
  gray = (np.add.outer(np.arange(64), np.arange(96)) * 2 % 256).astype(np.uint8)
  outs = [augment.photometric(gray, np.random.default_rng(s)) for s in range(20)]
  assert all(o.dtype == np.uint8 and o.shape == gray.shape for o in outs)
  assert sum(not np.array_equal(o, gray) for o in outs) >= 15
  np.testing.assert_array_equal(augment.photometric(gray, np.random.default_rng(4)),
                                augment.photometric(gray, np.random.default_rng(4)))
  off = augment.PhotometricParams(gamma_prob=0, contrast_prob=0, blur_prob=0, noise_prob=0)
  np.testing.assert_array_equal(augment.photometric(gray, rng, off), gray)
  np.testing.assert_array_equal(augment.photometric(gray, rng, off, invert_prob=1.0), 255 - gray)
  for seed in range(6):
    image = augment.featureless_image(np.random.default_rng(seed), (40, 50))
    assert image.shape == (40, 50) and image.dtype == np.uint8


def test_pair_augment_off_draws_nothing():
  """The official recipe's examples do not change when the new options are off."""
  gray = (np.random.default_rng(0).random((120, 160)) * 255).astype(np.uint8)
  options = sources.ImageOptions(resize=160, df=8, pad=True)
  a = sources.homography_example(gray, gray, np.random.default_rng(7),
                                 homography.HomographyRanges(), options)
  h = homography.sample_homography(np.random.default_rng(7), 160, 120)
  np.testing.assert_allclose(a['H_0to1'], h.astype(np.float32))


def test_negative_pairs_have_no_ground_truth(small_config):
  gray = (np.random.default_rng(0).random((96, 128)) * 255).astype(np.uint8)
  options = sources.ImageOptions(resize=128, df=8, pad=True)
  negatives = sources.PairAugment(negative_prob=1.0)
  other = np.full((50, 60), 90, np.uint8)
  examples = [sources.homography_example(gray, gray, np.random.default_rng(s),
                                         homography.HomographyRanges(), options, negatives,
                                         unrelated=lambda: other) for s in range(4)]
  batch = {k: jnp.asarray(np.stack([e[k] for e in examples]))
           for k in ('image0', 'image1', 'mask0', 'mask1', 'scale0', 'scale1', 'H_0to1')}
  spv = supervision.compute_supervision_coarse(batch, small_config)
  assert int(spv['spv_num_gt']) == 0
  # image1 is warped like a positive's: the paper's family leaves a black corner or edge.
  assert all((e['image1'][:96] == 0).any() for e in examples)
  positives = sources.homography_example(gray, gray, np.random.default_rng(0),
                                         homography.HomographyRanges(), options)
  one = {k: jnp.asarray(positives[k])[None] for k in batch}
  assert int(supervision.compute_supervision_coarse(one, small_config)['spv_num_gt']) > 50
  with pytest.raises(ValueError, match='negative_prob'):
    sources.PairAugment(negative_prob=1.5)


def test_crop_pairs_overlap_or_are_apart():
  """Two crops of one size inside the image, along one axis: overlapping by at least
  CROP_OVERLAP of their length, or (same-scene negatives) apart by at least the gap."""
  for seed in range(300):
    rng = np.random.default_rng(seed)
    disjoint = bool(seed % 2)
    a, b = np.array(sources.crop_pair(rng, W, H, disjoint))
    assert np.all(a[:2] >= 0) and np.all(a[2:] <= [W, H]) and np.all(b[:2] >= 0)
    assert np.all(b[2:] <= [W, H])
    np.testing.assert_array_equal(a[2:] - a[:2], b[2:] - b[:2])
    axis = 0 if a[2] - a[0] < W else 1      # the cropped side (the other is whole)
    length = (a[2:] - a[:2])[axis]
    assert sources.CROP_LENGTH[0] - 0.01 <= length / (W, H)[axis] <= sources.CROP_LENGTH[1] + 0.01
    overlap = length - abs(int(a[axis]) - int(b[axis]))
    if disjoint:
      assert -overlap >= sources.CROP_GAP * (W, H)[axis] - 1
    else:
      assert overlap >= sources.CROP_OVERLAP * length - 1
  # Two disjoint crops fit on every side length (rounding once overshot one by a pixel).
  for size in range(50, 1000, 7):
    for seed in range(20):
      a, b = sources.crop_pair(np.random.default_rng(seed), size, size, disjoint=True)
      assert max(a[2], b[2]) <= size and max(a[3], b[3]) <= size


def test_crop_pairs_are_true_translations_and_negatives_have_no_ground_truth(small_config):
  """A cropped positive's H_0to1 maps image0's pixels onto the same pixels of image1 (one
  image on both sides, so values are comparable); disjoint crops of one scene and cropped
  unrelated images give no ground truth, also through resizing and square padding."""
  rng = np.random.default_rng(1)
  gray = cv2.GaussianBlur((rng.random((96, 144)) * 255).astype(np.float32), (0, 0), 4)
  gray = cv2.normalize(gray, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
  options = sources.ImageOptions(resize=144, df=8, pad=True)
  identity = homography.HomographyRanges(scale=(1, 1), perspective=(0, 0), rotation_deg=(0, 0))
  crops = sources.PairAugment(crop_prob=1.0)
  keys = ('image0', 'image1', 'mask0', 'mask1', 'scale0', 'scale1', 'H_0to1')
  for seed in range(6):
    e = sources.homography_example(gray, gray, np.random.default_rng(seed), identity, options,
                                   crops)
    h_0to1 = e['H_0to1'].astype(np.float64)
    assert np.allclose(h_0to1[:2, :2], np.eye(2)) and np.any(h_0to1[:2, 2] != 0)
    # image0 pixel -> original crop pixel (scale0) -> image1's crop (H) -> image1 pixel.
    s0, s1 = e['scale0'].astype(np.float64), e['scale1'].astype(np.float64)
    ys, xs = np.mgrid[0:144, 0:144].reshape(2, -1)
    to = (homography.apply(h_0to1, (np.stack([xs, ys], 1) + 0.5) * s0) / s1 - 0.5).astype(np.float32)
    sampled = cv2.remap(e['image1'].astype(np.float32), to[:, 0].reshape(144, 144),
                        to[:, 1].reshape(144, 144), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=-1).reshape(-1)
    real1 = np.repeat(np.repeat(e['mask1'], 8, 0), 8, 1).reshape(-1)
    inside = (sampled >= 0) & np.repeat(np.repeat(e['mask0'], 8, 0), 8, 1).reshape(-1)
    inside &= real1[np.clip(to[:, 1].round().astype(int), 0, 143) * 144
                    + np.clip(to[:, 0].round().astype(int), 0, 143)]
    assert inside.mean() > 0.1
    image0 = e['image0'].astype(np.float32).reshape(-1)
    assert np.abs(sampled[inside] - image0[inside]).mean() < 2.0 / 255 * image0.max()
    one = {k: jnp.asarray(e[k])[None] for k in keys}
    assert int(supervision.compute_supervision_coarse(one, small_config)['spv_num_gt']) > 10
  options = sources.ImageOptions(resize=128, df=8, pad=True)
  for share in (1.0, 0.0):     # two crops of one scene; a crop of the unrelated image
    negatives = sources.PairAugment(negative_prob=1.0, crop_prob=1.0, same_scene_share=share)
    examples = [sources.homography_example(gray, gray, np.random.default_rng(s), identity,
                                           options, negatives, unrelated=lambda: gray[::-1])
                for s in range(8)]
    assert all(e['image0'].shape == (128, 128) for e in examples)
    batch = {k: jnp.asarray(np.stack([e[k] for e in examples])) for k in keys}
    assert int(supervision.compute_supervision_coarse(batch, small_config)['spv_num_gt']) == 0
  with pytest.raises(ValueError, match='crop_prob'):
    sources.PairAugment(crop_prob=2.0)
  with pytest.raises(ValueError, match='crop_prob needs pad=True'):
    sources.homography_example(gray, gray, np.random.default_rng(0), identity,
                               sources.ImageOptions(resize=128, df=8, pad=False), crops)


def test_crop_layout_is_drawn_apart_from_the_class(small_config):
  """Negatives are as frequent among cropped pairs as among the others (a crop tells
  nothing of the class), and cropped negatives are of one scene by `same_scene_share`."""
  gray = cv2.GaussianBlur((np.random.default_rng(0).random((60, 80)) * 255).astype(np.uint8),
                          (3, 3), 0)
  options = sources.ImageOptions(resize=80, df=8, pad=True)
  augment = sources.PairAugment(negative_prob=0.3, crop_prob=0.5, same_scene_share=0.5)
  examples = [sources.homography_example(gray, gray, np.random.default_rng(seed),
                                         homography.HomographyRanges(), options, augment,
                                         unrelated=lambda: gray[::-1])
              for seed in range(400)]
  keys = ('image0', 'image1', 'mask0', 'mask1', 'scale0', 'scale1', 'H_0to1')
  batch = {k: jnp.asarray(np.stack([e[k] for e in examples])) for k in keys}
  gt = np.asarray(supervision.compute_supervision_coarse(batch, small_config)['conf_matrix_gt'])
  negative = ~gt.any((1, 2))
  masks = np.stack([e['mask0'] for e in examples])        # [N, 10, 10]: a crop is narrower
  cropped = (masks.any(1).sum(1) < 10) | (masks.any(2).sum(1) < 6)
  same_scene = np.array([e['H_0to1'][0, 2] < sources.NO_OVERLAP_SHIFT * 80 for e in examples])
  assert 0.4 < cropped.mean() < 0.6
  assert 0.2 < negative[cropped].mean() < 0.4 and 0.2 < negative[~cropped].mean() < 0.4
  assert not same_scene[negative & ~cropped].any()
  assert 0.25 < same_scene[negative & cropped].mean() < 0.75


def test_no_ground_truth_lands_in_the_padding(small_config):
  """A homography that moves image1's content up maps image1's cells into image0's
  bottom padding: those are no positives (the model masks padded cells)."""
  options = sources.ImageOptions(resize=128, df=8, pad=True)
  gray = cv2.GaussianBlur((np.random.default_rng(2).random((80, 128)) * 255).astype(np.uint8),
                          (5, 5), 0)
  example = sources.homography_example(gray, gray, np.random.default_rng(0),
                                       homography.HomographyRanges(), options)
  shift = np.array([[1, 0, 0], [0, 1, -40], [0, 0, 1]], np.float32)   # image0 -> image1: up 40 px
  batch = {k: jnp.asarray(example[k])[None] for k in ('image0', 'image1', 'mask0', 'mask1',
                                                       'scale0', 'scale1')}
  batch['H_0to1'] = jnp.asarray(shift)[None]
  gt = np.asarray(supervision.compute_supervision_coarse(batch, small_config)['conf_matrix_gt'])[0]
  mask0, mask1 = (np.asarray(example[k]).reshape(-1) for k in ('mask0', 'mask1'))
  assert gt.sum() > 20
  assert not gt[~mask0].any() and not gt[:, ~mask1].any()


def test_unmatched_loss_pushes_only_cells_without_correspondence():
  config = ml_collections.ConfigDict({'loss': {'focal_alpha': 0.25, 'focal_gamma': 2.0,
                                               'coarse_weight': 0.5,
                                               'coarse_unmatched_weight': 2.0}})
  conf01 = jnp.full((1, 4, 4), 0.1).at[0, 1, 2].set(0.9).at[0, 3, 3].set(0.8)
  conf10 = jnp.ones((1, 4, 4))
  gt = jnp.zeros((1, 4, 4), bool).at[0, 1, 2].set(True)
  value = float(losses.unmatched_loss(conf01, conf10, gt, config))
  # Unmatched rows 2, 3 (row 0 is cell 0, never supervised) and columns 1, 3.
  fl = lambda p: -0.25 * p**2 * np.log(1 - p)
  expected = 0.5 * 2.0 * (fl(0.1) + fl(0.8) + fl(0.1) + fl(0.8)) / 4
  np.testing.assert_allclose(value, expected, rtol=1e-5)
  all_gt = jnp.ones((1, 4, 4), bool)
  assert float(losses.unmatched_loss(conf01, conf10, all_gt, config)) == 0.0
  # A padded column takes no part.
  mask1 = jnp.array([[[True, True], [True, False]]])
  masked = float(losses.unmatched_loss(conf01, conf10, gt, config, None, mask1))
  expected = 0.5 * 2.0 * (fl(0.1) + fl(0.1) + fl(0.1)) / 3
  np.testing.assert_allclose(masked, expected, rtol=1e-5)


@pytest.mark.parametrize('variant', ['broad', 'conservative', 'scratch', 'mim', 'mim_zoom',
                                     'small_hard'])
def test_general_config_builds_its_sources(data_dir, variant):
  """configs/xoftr_tiny_general.py: every family, augmentation and negative reaches the examples."""
  if not (data_dir / 'roadscene').exists():
    pytest.skip(f'{data_dir / "roadscene"} is absent')
  from xoftr_jax import data as data_lib
  from xoftr_jax.configs import xoftr_tiny_general
  config = xoftr_tiny_general.get_config(variant)
  recipe = xoftr_tiny_general.VARIANTS[variant]
  for source in config.data.train.sources.values():
    source.root = str(data_dir / source.root.split('../shared/data/')[-1])
  source = data_lib.build_source(config.data.train)
  assert {s.name for s in source.sources} == {'metu_thermal', 'metu_vistir_samples', 'roadscene',
                                              'roadscene_pseudo'}
  first = source.sources[0]
  assert len(first.families) == (6 + 2 * bool(recipe.get('mild_zoom'))
                                 + bool(recipe.get('rotation')))
  assert first.pair_augment.negative_prob == recipe['negative_prob']
  assert first.pair_augment.same_scene_share == recipe.get('same_scene_share', 0.0)
  assert first.pair_augment.crop_prob == recipe.get('crop_prob', 0.0)
  assert first.pair_augment.photometric is not None
  assert config.loss.coarse_unmatched_weight == recipe['unmatched_weight']
  examples = [source.load(i, np.random.default_rng(i)) for i in range(0, len(source), 40)]
  negatives = [e for e in examples if e['H_0to1'][0, 2] >= sources.NO_OVERLAP_SHIFT * 100]
  assert all(e['image0'].shape == (320, 320) for e in examples) and len(negatives) < len(examples)
