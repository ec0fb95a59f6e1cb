"""grain loaders: fixed shapes, epochs, determinism across workers, state, sharding."""
import collections

import cv2
import numpy as np
import pytest

from xoftr_jax.configs import data_presets
from xoftr_jax.data import batch
from xoftr_jax.data import pipeline

NUM_IMAGES, RESIZE = 12, 32


@pytest.fixture(scope='module')
def folder(tmp_path_factory):
  root = tmp_path_factory.mktemp('images')
  rng = np.random.default_rng(0)
  for i in range(NUM_IMAGES):
    image = cv2.GaussianBlur(rng.uniform(0, 255, (40, 48, 3)), (0, 0), 2).astype(np.uint8)
    cv2.imwrite(str(root / f'im{i:02d}.png'), image)
  return str(root)


def _config(folder, **source_options):
  config = data_presets.get_config('image_folder').train
  config.sources.images.root = folder
  config.sources.images.resize = RESIZE
  config.sources.images.update(source_options)
  return config


def _loader(config, batch_size=4, **kwargs):
  kwargs = dict(dict(process_index=0, process_count=1, worker_count=0), **kwargs)
  return pipeline.build_train_loader(config, batch_size, **kwargs)


def _take(iterator, n):
  return [next(iterator) for _ in range(n)]


def _assert_same(batches_a, batches_b):
  assert len(batches_a) == len(batches_b)
  for a, b in zip(batches_a, batches_b):
    assert a.keys() == b.keys()
    for key in a:
      np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_fixed_shapes_and_epochs(folder):
  loader = _loader(_config(folder), num_epochs=2)
  assert loader.steps_per_epoch == 3 and loader.examples_per_epoch == NUM_IMAGES
  batches = list(loader)
  assert len(batches) == 6
  for b in batches:
    batch.check_example(b, batched=True)
    assert b['image0'].shape == (4, RESIZE, RESIZE) and b['mask0'].shape == (4, 4, 4)
    assert b['H_0to1'].shape == (4, 3, 3) and b['warp_kind'].tolist() == [1] * 4
  epochs = [[i for b in batches[e * 3:(e + 1) * 3] for i in b['pair_id']] for e in (0, 1)]
  assert sorted(epochs[0]) == sorted(epochs[1]) and len(set(epochs[0])) == NUM_IMAGES
  assert epochs[0] != epochs[1]   # reshuffled every epoch
  # Epoch e is a pure function of (seed, e): a fresh loader repeats it.
  _assert_same(batches[:3], list(_loader(_config(folder), num_epochs=1)))


def test_process_defaults_to_jax(folder):
  import jax
  loader = pipeline.build_train_loader(_config(folder), 4, worker_count=0)
  assert jax.process_count() == 1
  assert loader.steps_per_epoch == NUM_IMAGES // 4


def test_seed_changes_everything(folder):
  config = _config(folder)
  first = next(iter(_loader(config)))
  config.seed = 67
  other = next(iter(_loader(config)))
  assert first['pair_id'].tolist() != other['pair_id'].tolist()


def test_same_batches_with_workers_and_resumed_state(folder):
  config = _config(folder)
  reference = _take(iter(_loader(config, worker_count=0)), 5)
  iterator = iter(_loader(config, worker_count=2))
  _assert_same(_take(iterator, 2), reference[:2])
  state = iterator.get_state()
  iterator.close()
  resumed = iter(_loader(config, worker_count=2))
  resumed.set_state(state)
  _assert_same(_take(resumed, 3), reference[2:])   # crosses the epoch boundary
  resumed.close()


def test_state_round_trip_in_process(folder):
  config = _config(folder)
  iterator = iter(_loader(config))
  _take(iterator, 4)
  state = iterator.get_state()
  expected = _take(iterator, 2)
  restored = iter(_loader(config))
  restored.set_state(state)
  _assert_same(_take(restored, 2), expected)


def test_processes_get_disjoint_shards(folder):
  config = _config(folder)
  shards = [[i for b in _loader(config, 2, process_index=p, process_count=2, num_epochs=1)
             for i in b['pair_id']] for p in (0, 1)]
  assert len(shards[0]) == len(shards[1]) == NUM_IMAGES // 2
  assert not set(shards[0]) & set(shards[1])
  assert len(set(shards[0]) | set(shards[1])) == NUM_IMAGES
  # 12 examples over 5 processes with batch 2: 2 per process, the rest dropped.
  assert _loader(config, 2, process_index=4, process_count=5).steps_per_epoch == 1


def test_scene_balanced_order():
  sampler = dict(kind='scene_balance', n_samples_per_subset=4, replacement=False,
                 shuffle=True, repeat=2)
  sizes = (5, 2, 9)
  order = pipeline.epoch_order(sampler, sizes, seed=3, epoch=0)
  assert order.shape == (24,) and order.dtype == np.int64
  first, second = order[:12], order[12:]
  assert sorted(first) == sorted(second)
  subset = np.searchsorted(np.cumsum(sizes), first, side='right')
  assert collections.Counter(subset.tolist()) == {0: 4, 1: 4, 2: 4}
  assert len(set(first[subset == 2].tolist())) == 4     # without replacement
  assert set(first[subset == 1].tolist()) == {5, 6}     # small subset: all, then padding
  np.testing.assert_array_equal(order, pipeline.epoch_order(sampler, sizes, 3, 0))
  assert not np.array_equal(order, pipeline.epoch_order(sampler, sizes, 3, 1))
  sampler.update(replacement=True, shuffle=False, repeat=1)
  order = pipeline.epoch_order(sampler, sizes, 3, 0)
  assert ((order[:4] < 5) & (order[4:8] >= 5) & (order[4:8] < 7) & (order[8:] >= 7)).all()
  np.testing.assert_array_equal(pipeline.epoch_order({'kind': 'sequential'}, sizes, 3, 0),
                                np.arange(16))


def test_eval_loader_keeps_everything_in_order(folder):
  config = _config(folder)
  loader = pipeline.build_eval_loader(config, 5, process_index=0, process_count=1,
                                      worker_count=0)
  batches = list(loader)
  assert [len(b['pair_id']) for b in batches] == [5, 5, 2] and loader.steps_per_epoch == 3
  names = [i for b in batches for i in b['pair_id']]
  assert names == sorted(names) and len(names) == NUM_IMAGES
  again = list(pipeline.build_eval_loader(config, 5, process_index=0, process_count=1,
                                          worker_count=0))
  _assert_same(batches, again)   # same homographies every evaluation
  shard = [i for b in pipeline.build_eval_loader(config, 1, process_index=1, process_count=5,
                                                 worker_count=0) for i in b['pair_id']]
  assert shard == names[1::5]


def test_two_sources_concatenate(folder):
  config = _config(folder)
  config.sources.more = config.sources.images.copy_and_resolve_references()
  loader = _loader(config)
  assert len(loader.source) == 2 * NUM_IMAGES and loader.source.subset_sizes == (12, 12)
  config.sources.more.resize = 48
  with pytest.raises(ValueError, match='different example formats'):
    _loader(config)


def test_config_errors_name_the_problem(folder):
  config = _config(folder, pad=False)
  with pytest.raises(ValueError, match='needs static image shapes'):
    _loader(config)
  assert len(next(iter(_loader(config, 1)))['pair_id']) == 1
  with pytest.raises(ValueError, match='fewer than batch_size'):
    _loader(_config(folder), 8, process_index=0, process_count=2)
  config = _config(folder)
  config.sources.images.kind = 'imagefolder'
  with pytest.raises(ValueError, match="unknown kind 'imagefolder'"):
    _loader(config)
  config = _config(folder)
  config.sources.images.rezise = 3
  with pytest.raises(ValueError, match=r"unknown options \['rezise'\]"):
    _loader(config)
  config = _config(folder)
  config.sampler.kind = 'balanced'
  with pytest.raises(ValueError, match="unknown sampler kind 'balanced'"):
    _loader(config)
  with pytest.raises(ValueError, match='process_index 2'):
    _loader(_config(folder), process_index=2, process_count=2)
