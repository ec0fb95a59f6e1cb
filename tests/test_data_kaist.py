"""KAIST pretraining source on a tiny folder in the KAIST layout."""
import os

import cv2
import numpy as np
import pytest

from xoftr_jax.configs import data_presets
from xoftr_jax.data import batch
from xoftr_jax.data import io
from xoftr_jax.data import kaist
from xoftr_jax.data import pipeline

FRAMES = {'set00/V000': 10, 'set01/V001': 7}
W, H, RESIZE, PATCH = 80, 64, 128, 32


@pytest.fixture(scope='module')
def root(tmp_path_factory):
  root = tmp_path_factory.mktemp('kaist')
  rng = np.random.default_rng(0)
  for video, n in FRAMES.items():
    for modality in ('visible', 'lwir'):
      os.makedirs(root / video / modality)
    for i in range(n):
      visible = rng.integers(0, 200, (H, W, 3), dtype=np.uint8)
      cv2.imwrite(str(root / video / 'visible' / f'I{i:05d}.jpg'), visible)
      # LWIR: the inverted gray, so the two modalities are told apart.
      cv2.imwrite(str(root / video / 'lwir' / f'I{i:05d}.jpg'),
                  255 - cv2.cvtColor(visible, cv2.COLOR_BGR2GRAY))
  os.makedirs(root / 'set02' / 'notes')   # no visible/lwir: ignored
  return str(root)


def _source(root, **kwargs):
  return kaist.KaistPretrain(root, resize=RESIZE, patch_size=PATCH, **kwargs)


def test_pairs_follow_official_split_and_gap(root):
  # train: frames range(int(0 * n), int(0.9 * n), 2); val: range(int(0.9 n), n, 2).
  expected = {split: sum(len(range(int(a * n), int(b * n), 2)) for n in FRAMES.values())
              for split, (a, b) in {'train': (0, 0.9), 'val': (0.9, 1.0)}.items()}
  assert len(_source(root)) == expected['train'] == 8
  assert len(_source(root, split='val')) == expected['val'] == 2
  assert len(_source(root, frame_gap=1)) == 9 + 6
  for vis, lwir in _source(root).pairs:
    assert os.path.basename(vis) == os.path.basename(lwir)
    assert vis.split(os.sep)[-2] == 'visible' and lwir.split(os.sep)[-2] == 'lwir'


def test_example_format_norm_and_masks(root):
  source = _source(root)
  example = source.load(3, np.random.default_rng(0))
  batch.check_example(example)
  # 80x64 -> 128x102 -> df 8 -> 128x96, padded to 128x128.
  assert example['image0'].shape == (RESIZE, RESIZE)
  assert example['pixel_mask0'][:96].all() and not example['pixel_mask0'][96:].any()
  np.testing.assert_allclose(example['scale0'], [W / 128, H / 96])
  np.testing.assert_array_equal(example['H_0to1'], np.eye(3, dtype=np.float32))
  assert example['warp_kind'] == 1
  first = example['pair_id'].split('/')[-1].split('|')[0]
  path = next(p for p in source.pairs[3] if p.endswith(first))
  gray = io.read_image(path)
  expected = cv2.resize(gray, (128, 96)).astype(np.float32) / 255
  np.testing.assert_array_equal(example['image0'][:96], expected)
  np.testing.assert_array_equal(example['image0_norm'][:96], io.normalize_image(expected))
  assert not example['image0_norm'][96:].any()
  assert abs(example['image1_norm'][:96].mean()) < 1e-5
  assert abs(example['image1_norm'][:96].std() - 1) < 1e-4
  side = RESIZE // PATCH
  keep = int(side * side * (1 - 0.5 * (1 - 0.4)))
  for i in (0, 1):
    mask = example[f'mae_mask{i}']
    assert mask.shape == (side * side,) and mask.dtype == np.float32
    assert mask.sum() == side * side - keep
    assert not mask.reshape(side, side)[side - int(0.4 * side):].any()   # bottom margin


def test_order_swaps_with_the_generator(root):
  source = _source(root)
  swaps = []
  for seed in range(8):
    example = source.load(0, np.random.default_rng(seed))
    swaps.append(np.random.default_rng(seed).random() < 0.5)
    assert example['pair_id'].split('|')[0].endswith('lwir/I00000.jpg') == swaps[-1]
  assert 0 < sum(swaps) < len(swaps)


def test_validation_masks_fixed_by_seed(root):
  config = data_presets.get_config('kaist_pretrain')
  config.val.sources.kaist.root = root
  config.val.sources.kaist.resize, config.val.sources.kaist.patch_size = RESIZE, PATCH
  runs = []
  for _ in range(2):
    loader = pipeline.build_eval_loader(config.val, 1, process_index=0, process_count=1,
                                        worker_count=0)
    runs.append([b['mae_mask0'] for b in loader])
  assert len(runs[0]) == 2 and runs[0][0].shape == (1, (RESIZE // PATCH) ** 2)
  for a, b in zip(*runs):
    np.testing.assert_array_equal(a, b)


def test_errors_name_the_problem(root, tmp_path):
  with pytest.raises(ValueError, match='no KAIST video'):
    kaist.KaistPretrain(str(tmp_path))
  with pytest.raises(ValueError, match='split'):
    _source(root, split='test')
  with pytest.raises(ValueError, match='smaller than the MIM patch'):
    kaist.mim_mask(16, 32, 0.5, (0, 0, 0, 0), np.random.default_rng(0))
