"""Matcher.match_batch / match_iter, warmup, the compile lock, devices, batch_indexes."""
import threading

import cv2
import jax
import numpy as np
import pytest

from xoftr_jax import api, config_utils, model as model_lib
from xoftr_testing import weights


@pytest.fixture(scope='module')
def matcher():
  """Tiny config, random weights, 64-pixel resize, every candidate accepted: fast to compile."""
  config = config_utils.load_config('xoftr_tiny')
  config.preprocess.resize = 64
  config.model.match_coarse.max_matches = 32
  config.model.match_coarse.thr = 0.0
  config.model.fine.thr = 0.0
  return api.Matcher(weights.random_variables(model_lib.build(config)), config, device='cpu')


def textured(h, w, seed):
  rng = np.random.default_rng(seed)
  return cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.uint8), (5, 5), 1.5)


class _CountingLower:
  """Wraps a jitted function; counts `lower` calls (one per compilation)."""

  def __init__(self, fn):
    self.fn, self.calls = fn, 0

  def lower(self, *args):
    self.calls += 1
    return self.fn.lower(*args)


def test_concurrent_first_calls_compile_once(matcher, monkeypatch):
  spy = _CountingLower(matcher._forward)
  monkeypatch.setattr(matcher, '_forward', spy)
  pair = (textured(96, 128, 1), textured(96, 128, 2))
  results = [None] * 3
  def work(n):
    results[n] = matcher.match(*pair)
  threads = [threading.Thread(target=work, args=(n,)) for n in range(3)]
  for t in threads:
    t.start()
  for t in threads:
    t.join()
  assert spy.calls == 1 and len(matcher.compiled_shapes) == 1
  assert len(results[0]['confidence']) > 0
  for r in results[1:]:
    np.testing.assert_array_equal(r['keypoints0'], results[0]['keypoints0'])


def test_match_batch_equals_match_pair_by_pair(matcher):
  """Three pairs, two input shapes (a portrait image0 in the last), batches of 2."""
  pairs = [(textured(96, 128, 1), textured(96, 128, 2)), (textured(90, 120, 3), textured(96, 128, 4)),
           (textured(128, 96, 5), textured(96, 128, 6))]
  matcher.warmup([((96, 128), (96, 128))], batch_size=2)
  compiled = set(matcher.compiled_shapes)
  assert ((2, 64, 64, 1), (2, 64, 64, 1)) in compiled
  batch = matcher.match_batch(pairs, batch_size=2)
  # Pairs 0 and 1 share a bucket and ran as one batch of 2 (warmed up); pair 2 alone at batch 1.
  assert set(matcher.compiled_shapes) - compiled <= {((1, 64, 64, 1), (1, 64, 64, 1))}
  for pair, got in zip(pairs, batch):
    want = matcher.match(*pair)
    for key in ('keypoints0', 'keypoints1', 'confidence'):
      np.testing.assert_allclose(got[key], want[key], atol=1e-5)
  out = api.batch_indexes(batch)
  counts = [len(r['confidence']) for r in batch]
  assert sum(counts) > 0 and counts[0] > 0
  np.testing.assert_array_equal(out['batch_indexes'], np.repeat(np.arange(3), counts))
  np.testing.assert_array_equal(out['keypoints1'], np.concatenate([r['keypoints1'] for r in batch]))


def test_match_batch_degenerate_and_bad_pairs(matcher):
  with pytest.warns(api.DegenerateImageWarning, match='image1'):
    out = matcher.match_batch([(textured(96, 128, 1), np.zeros((96, 128), np.uint8))])
  assert out[0]['confidence'].shape == (0,)
  with pytest.raises(ValueError, match='pair 0 must be'):
    matcher.match_batch([textured(96, 128, 1)])
  with pytest.raises(ValueError, match='batch_size'):
    matcher.match_batch([], batch_size=0)
  assert matcher.match_batch([]) == []
  assert api.batch_indexes([])['keypoints0'].shape == (0, 2)


def test_devices_are_named():
  assert api.resolve_device('cpu') == jax.devices('cpu')[0]
  assert api.resolve_device(None) == jax.devices()[0]
  with pytest.raises(ValueError, match="device 'cpu:99' is not available"):
    api.resolve_device('cpu:99')
