"""Static-shape coarse selection vs a direct numpy transcription of the official mask logic."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xoftr_jax import coarse_matching as cm


def softmax(x, axis):
  e = np.exp(x - x.max(axis=axis, keepdims=True))
  return e / e.sum(axis=axis, keepdims=True)


def official_matches(sim, thr, border, hw0, hw1, mask0, mask1):
  """The official dense mask: union of row/col maxima over thr, border removal with padding."""
  b = sim.shape[0]
  c01, c10 = softmax(sim, 2), softmax(sim, 1)
  mask = ((c01 > thr) & (c01 == c01.max(2, keepdims=True))) | \
         ((c10 > thr) & (c10 == c10.max(1, keepdims=True)))
  m = mask.reshape(b, *hw0, *hw1)
  m[:, :border] = m[:, :, :border] = m[:, :, :, :border] = m[:, :, :, :, :border] = False
  for n in range(b):
    h0, w0 = mask0[n].sum(0).max(), mask0[n].sum(1).max()
    h1, w1 = mask1[n].sum(0).max(), mask1[n].sum(1).max()
    m[n, h0 - border:] = False
    m[n, :, w0 - border:] = False
    m[n, :, :, h1 - border:] = False
    m[n, :, :, :, w1 - border:] = False
  mask = m.reshape(sim.shape)
  conf = np.maximum(c01, c10)
  return [sorted((int(i), int(j), float(conf[n, i, j])) for i, j in zip(*np.nonzero(mask[n])))
          for n in range(b)]


def make_case(seed, hw0=(6, 7), hw1=(5, 8), pad=True):
  rng = np.random.default_rng(seed)
  b, l, s = 2, hw0[0] * hw0[1], hw1[0] * hw1[1]
  f0, f1 = rng.normal(size=(b, l, 8)), rng.normal(size=(b, s, 8))
  sim = np.einsum('nlc,nsc->nls', f0, f1).astype(np.float32) * 1.5
  mask0, mask1 = np.ones((b,) + hw0, bool), np.ones((b,) + hw1, bool)
  if pad:
    mask0[1, -2:, :] = False   # bottom padding of pair 1, image0
    mask1[1, :, -3:] = False   # right padding of pair 1, image1
  valid = mask0.reshape(b, -1)[:, :, None] & mask1.reshape(b, -1)[:, None, :]
  return np.where(valid, sim, -1e9).astype(np.float32), mask0, mask1


def run(sim, thr, border, hw0, hw1, mask0, mask1, k):
  sim = jnp.asarray(sim)
  cand = cm.select_candidates(cm.axis_stats(sim, 2), cm.axis_stats(sim, 1), thr, border,
                              hw0[1], hw1[1], cm.valid_extent(jnp.asarray(mask0)),
                              cm.valid_extent(jnp.asarray(mask1)))
  return jax.tree.map(np.asarray, cm.keep_top_k(*cand, k))


@pytest.mark.parametrize('seed', range(6))
@pytest.mark.parametrize('thr, border', [(0.2, 1), (0.3, 2), (0.05, 0)])
def test_same_matches_as_official_mask(seed, thr, border):
  hw0, hw1 = (6, 7), (5, 8)
  sim, mask0, mask1 = make_case(seed, hw0, hw1)
  ref = official_matches(sim.astype(np.float64), thr, border, hw0, hw1, mask0, mask1)
  out = run(sim, thr, border, hw0, hw1, mask0, mask1, k=hw0[0] * hw0[1] + hw1[0] * hw1[1])
  for n in range(2):
    v = out.valid[n]
    ours = list(zip(out.i_ids[n][v].tolist(), out.j_ids[n][v].tolist()))
    assert ours == [(i, j) for i, j, _ in ref[n]]          # same set, official (i, j) order
    np.testing.assert_allclose(out.confidence[n][v], [c for *_, c in ref[n]], rtol=1e-5)
    assert out.num_candidates[n] == len(ref[n]) and out.num_overflow[n] == 0
    assert not out.valid[n][len(ref[n]):].any()


def test_overflow_keeps_the_most_confident_and_counts_the_rest():
  hw0 = hw1 = (6, 6)
  sim, mask0, mask1 = make_case(3, hw0, hw1, pad=False)
  ref = official_matches(sim.astype(np.float64), 0.05, 0, hw0, hw1, mask0, mask1)
  k = 5
  out = run(sim, 0.05, 0, hw0, hw1, mask0, mask1, k=k)
  for n in range(2):
    assert len(ref[n]) > k
    best = sorted(ref[n], key=lambda t: -t[2])[:k]
    assert list(zip(out.i_ids[n].tolist(), out.j_ids[n].tolist())) == sorted((i, j) for i, j, _ in best)
    assert out.valid[n].all() and out.num_overflow[n] == len(ref[n]) - k


def test_fully_padded_rows_give_no_match():
  hw = (4, 4)
  sim, mask0, mask1 = make_case(0, hw, hw, pad=False)
  mask0[:] = False
  sim[:] = -1e9
  out = run(sim, 0.01, 0, hw, hw, mask0, mask1, k=8)
  # A uniform softmax (1/16) passes thr 0.01, but every cell lies outside the valid extent.
  assert not out.valid.any()
