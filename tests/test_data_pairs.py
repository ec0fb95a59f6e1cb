"""Homography sources: aligned pairs (RoadScene) and image folders (METU visible samples)."""
import collections
import os

import cv2
import numpy as np
import pytest

from xoftr_jax import homography
from xoftr_jax.data import batch
from xoftr_jax.data import image_folder
from xoftr_jax.data import io
from xoftr_jax.data import pairs

RESIZE = 320


@pytest.fixture(scope='module')
def roadscene(data_dir):
  root = data_dir / 'roadscene'
  if not root.exists():
    pytest.skip(f'{root} is absent')
  return str(root)


@pytest.fixture(scope='module')
def visible_folder(data_dir):
  for folder, subfolders, _ in sorted(os.walk(data_dir / 'metu_vistir_samples')):
    if 'visible' in subfolders:
      return os.path.join(folder, 'visible')
  pytest.skip('no METU visible folder')


def _blurred_samples(image, pts):
  image = cv2.GaussianBlur(image, (0, 0), 3)
  maps = pts[:, :, None].astype(np.float32)   # [N, 2, 1] -> two [N, 1] maps
  return cv2.remap(image, maps[:, 0], maps[:, 1], cv2.INTER_LINEAR)[:, 0]


def _valid_hw(pixel_mask):
  return pixel_mask.any(1).sum(), pixel_mask.any(0).sum()


def _check_homography_content(example):
  """Points of image0 mapped with H_0to1 (original pixels) land on the same content."""
  (h0, w0), (h1, w1) = (_valid_hw(example[f'pixel_mask{i}']) for i in (0, 1))
  xs, ys = np.meshgrid(np.arange(8, w0 - 8, 8.0), np.arange(8, h0 - 8, 8.0))
  grid = np.stack([xs.ravel(), ys.ravel()], 1)
  mapped = homography.apply(example['H_0to1'].astype(np.float64), grid * example['scale0'])
  mapped = mapped / example['scale1']
  inside = (mapped > 4).all(1) & (mapped[:, 0] < w1 - 4) & (mapped[:, 1] < h1 - 4)
  assert inside.sum() > 100
  v0 = _blurred_samples(example['image0'], grid[inside])
  v1 = _blurred_samples(example['image1'], mapped[inside])
  v_off = _blurred_samples(example['image1'], mapped[inside] + [5, 4])
  err, baseline = np.abs(v0 - v1).mean(), np.abs(v0 - v_off).mean()
  assert err < baseline / 3, (err, baseline)


def test_roadscene_split(roadscene):
  n = len(pairs.list_images(os.path.join(roadscene, 'visible')))
  train = pairs.AlignedPairs(roadscene, split='train', resize=RESIZE)
  test = pairs.AlignedPairs(roadscene, split='test', resize=RESIZE, homographies_per_pair=5)
  assert len(train) == n - 50 and len(test) == 5 * 50
  assert max(s for s, *_ in train.pairs) < min(s for s, *_ in test.pairs)
  assert test.name == 'roadscene'


def test_roadscene_format_and_geometry(roadscene):
  # Both "modalities" from the visible folder: the content check is then exact.
  source = pairs.AlignedPairs(roadscene, folders=('visible', 'visible'), split='test',
                              resize=RESIZE, homographies_per_pair=2)
  for index in (0, 1, 7):
    example = source.load(index, np.random.default_rng(index))
    batch.check_example(example)
    assert example['image0'].shape == (RESIZE, RESIZE) and example['warp_kind'] == 1
    np.testing.assert_array_equal(example['scale0'], example['scale1'])
    _check_homography_content(example)


def test_roadscene_homography_is_the_papers_sampler(roadscene):
  source = pairs.AlignedPairs(roadscene, split='test', resize=RESIZE)
  example = source.load(3, np.random.default_rng(11))
  h, w = io.read_image(source.pairs[3][1]).shape
  expected = homography.sample_homography(np.random.default_rng(11), w, h)
  np.testing.assert_array_equal(example['H_0to1'], expected.astype(np.float32))
  assert example['pair_id'] == f'roadscene/h0/visible/{os.path.basename(source.pairs[3][1])}|' \
                              f'infrared/{os.path.basename(source.pairs[3][2])}'
  # The real pair: image0 is the visible image resized, image1 the warped infrared.
  gray = io.read_image(source.pairs[3][1])
  np.testing.assert_array_equal(example['image0'], source.options.prepare(gray)['image'])
  warped, _ = homography.warp_image(io.read_image(source.pairs[3][2]), expected, w, h)
  np.testing.assert_array_equal(example['image1'], source.options.prepare(warped)['image'])


def test_random_swap_uses_the_generator(roadscene):
  source = pairs.AlignedPairs(roadscene, split='train', resize=RESIZE, random_swap=True)
  swaps = []
  for seed in range(6):
    example = source.load(0, np.random.default_rng(seed))
    swaps.append(np.random.default_rng(seed).random() < 0.5)
    assert example['pair_id'].split('/')[2].startswith('infrared') == swaps[-1]
  assert 0 < sum(swaps) < len(swaps)


@pytest.fixture
def tiny_pairs(tmp_path):
  rng = np.random.default_rng(0)
  for folder in ('vis', 'ir'):
    os.makedirs(tmp_path / folder)
  for i in range(4):
    image = rng.integers(0, 255, (40, 48), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / 'vis' / f'p{i}.png'), image)
    cv2.imwrite(str(tmp_path / 'ir' / f'p{i}.png'), 255 - image)
  return tmp_path


@pytest.mark.parametrize('pseudo', [False, True])
def test_unrelated_negatives_keep_image1s_modality(tiny_pairs, pseudo):
  """An unrelated negative replaces image1 by another pair's image of image1's modality
  (thermal unless the pair was swapped; pseudo-thermal for a pseudo_thermal source), so
  negatives stay cross-modal like the positives."""
  source = pairs.AlignedPairs(str(tiny_pairs), folders=('vis', 'ir'), split='train', num_test=0,
                              resize=48, random_swap=True, negative_prob=1.0,
                              pseudo_thermal=pseudo, geometry={'identity': dict(
                                  weight=1, scale=(1, 1), perspective=(0, 0),
                                  rotation_deg=(0, 0))})   # image1 exactly the file
  options = source.options
  images = {folder: [options.prepare(cv2.imread(str(tiny_pairs / folder / f'p{i}.png'), 0))
                     ['image'] for i in range(4)] for folder in ('vis', 'ir')}
  seen = collections.Counter()
  for seed in range(60):
    example = source.load(0, np.random.default_rng(seed))
    swapped = 'pseudo_thermal' not in example['pair_id'].split('/')[-1] if pseudo else (
        example['pair_id'].split('/')[2].startswith('ir'))
    found = [folder for folder, ims in images.items()
             if any(np.array_equal(example['image1'], im) for im in ims[1:])]
    # Unrelated (not featureless) negatives show another pair's file, or, pseudo-thermal
    # and unswapped, a rendering of one (no file matches; told from featureless by its std).
    expected = ['vis'] if swapped else ([] if pseudo else ['ir'])
    if found or (pseudo and not swapped and example['image1'].std() > 0.1):
      assert found == expected, (seed, swapped, found)
      seen[swapped] += 1
  assert seen[False] and seen[True]


def test_split_file_and_errors(tiny_pairs):
  split_file = tiny_pairs / 'split.txt'
  split_file.write_text('# name split\np0 train\np1 test\np2 train\np3 train\n')
  kwargs = dict(folders=('vis', 'ir'), split_file=str(split_file), resize=48)
  assert [s for s, *_ in pairs.AlignedPairs(str(tiny_pairs), split='train', **kwargs).pairs] == \
      ['p0', 'p2', 'p3']
  assert len(pairs.AlignedPairs(str(tiny_pairs), split='test', **kwargs)) == 1
  split_file.write_text('p0 train\n')
  with pytest.raises(ValueError, match='no split for 3 pairs'):
    pairs.AlignedPairs(str(tiny_pairs), **kwargs)
  split_file.write_text('p0\n')
  with pytest.raises(ValueError, match='split.txt:1'):
    pairs.AlignedPairs(str(tiny_pairs), **kwargs)
  os.remove(tiny_pairs / 'ir' / 'p3.png')
  with pytest.raises(ValueError, match=r"without a partner.*p3"):
    pairs.AlignedPairs(str(tiny_pairs), folders=('vis', 'ir'), num_test=1)


def test_image_folder_geometry_without_augmentation(visible_folder):
  source = image_folder.ImageFolder(visible_folder, augment=None, resize=RESIZE)
  assert len(source) == len(image_folder.find_images(visible_folder))
  example = source.load(0, np.random.default_rng(0))
  batch.check_example(example)
  _check_homography_content(example)


def test_image_folder_pseudo_thermal_side(visible_folder):
  source = image_folder.ImageFolder(visible_folder, resize=RESIZE)
  plain = source.options.prepare(io.rgb_to_gray(io.read_image(source.paths[1], color=True)))
  sides = []
  for seed in range(6):
    example = source.load(1, np.random.default_rng(seed))
    batch.check_example(example)
    sides.append(int(np.random.default_rng(seed).integers(2)))
    # image0 is never warped: it is the plain visible image unless it got the augmentation.
    assert np.array_equal(example['image0'], plain['image']) == (sides[-1] == 1)
  assert 0 < sum(sides) < len(sides)


def test_pseudo_thermal_pairs_read_only_the_visible_side(tiny_pairs):
  # RGB visible images; the infrared folder holds black images that must not be read.
  rng = np.random.default_rng(1)
  for i in range(4):
    cv2.imwrite(str(tiny_pairs / 'vis' / f'p{i}.png'), rng.integers(0, 255, (40, 48, 3), np.uint8))
    cv2.imwrite(str(tiny_pairs / 'ir' / f'p{i}.png'), np.zeros((40, 48), np.uint8))
  kwargs = dict(folders=('vis', 'ir'), num_test=1, resize=48, scale_range=(1.0, 1.0),
                perspective_range=(0.0, 0.0), rotation_range_deg=(0.0, 0.0))
  train = pairs.AlignedPairs(str(tiny_pairs), pseudo_thermal=True, **kwargs)
  assert [s for s, *_ in train.pairs] == ['p0', 'p1', 'p2']      # the split still holds
  example = train.load(0, np.random.default_rng(0))
  batch.check_example(example)
  visible = io.rgb_to_gray(io.read_image(str(tiny_pairs / 'vis' / 'p0.png'), color=True))
  np.testing.assert_allclose(example['image0'][:40, :48], visible / 255.0, atol=1e-6)
  thermal = example['image1'][:40, :48]
  assert thermal.std() > 0.05 and np.abs(thermal - visible / 255.0).mean() > 0.05
  assert example['pair_id'].endswith('#pseudo_thermal')
  with pytest.raises(ValueError, match='not MIM'):
    pairs.AlignedPairs(str(tiny_pairs), pseudo_thermal=True, mim_patch_size=16, **kwargs)


def test_image_folder_include_pattern(tmp_path):
  for rel in ('a/s1/visible/x.jpg', 'a/s1/thermal/x.jpg', 'b/s2/visible/y.png', 'top.png'):
    (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(tmp_path / rel), np.zeros((8, 8, 3), np.uint8))
  found = image_folder.find_images(str(tmp_path), include='*/*/visible/*')
  assert [os.path.relpath(p, tmp_path) for p in found] == ['a/s1/visible/x.jpg', 'b/s2/visible/y.png']
  assert len(image_folder.find_images(str(tmp_path))) == 4
  with pytest.raises(ValueError, match="matching '\\*/ir/\\*'"):
    image_folder.find_images(str(tmp_path), include='*/ir/*')
