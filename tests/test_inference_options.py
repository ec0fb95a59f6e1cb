"""Inference options: streaming coarse statistics, chunked fine stage, bfloat16 policy.

The fast paths (`match_coarse.row_chunk`, `fine_chunk`) must give the matches
of the plain path (dense similarity, all slots in one batch) that the parity
tests check against the official model.
"""
import json

import jax
import jax.extend.core
import jax.numpy as jnp
import numpy as np
import pytest

from xoftr_jax import checkpoint, coarse_matching as cm, config_utils, layers, model as model_lib
from xoftr_testing import programs

FIXTURES = ('infer_same_size.npz', 'infer_diff_size.npz', 'infer_batch_mask.npz')


def _random_case(seed, b=2, l=300, s=260, c=32):
  rng = np.random.default_rng(seed)
  f0 = rng.normal(size=(b, l, c)).astype(np.float32)
  f1 = rng.normal(size=(b, s, c)).astype(np.float32)
  f1[:, :50] = f0[:, :50] + 0.05 * rng.normal(size=(b, 50, c))   # confident matches
  mask0 = np.ones((b, l), bool)
  mask1 = np.ones((b, s), bool)
  mask0[1, -40:] = False   # padded rows, and a fully padded pair of rows/columns
  mask1[1, -70:] = False
  return tuple(map(jnp.asarray, (f0, f1, mask0, mask1)))


@pytest.mark.parametrize('chunk', [7, 64, 128, 300, 512])
def test_streaming_stats_equal_dense(chunk):
  f0, f1, mask0, mask1 = _random_case(0)
  sim = cm.masked_similarity(f0, f1, mask0, mask1, 0.1)
  dense_rows, dense_cols = cm.axis_stats(sim, 2), cm.axis_stats(sim, 1)
  rows, cols = jax.jit(lambda *a: cm.streaming_axis_stats(*a, 0.1, chunk))(f0, f1, mask0, mask1)
  for ours, ref in ((rows, dense_rows), (cols, dense_cols)):
    # The block products may round differently from the full product (1 ulp).
    np.testing.assert_allclose(ours.max, ref.max, rtol=1e-6)
    np.testing.assert_array_equal(ours.argmax, ref.argmax)
    np.testing.assert_allclose(ours.norm, ref.norm, rtol=5e-6)
  # Fully padded columns: uniform softmax over the L rows, argmax 0, as dense.
  np.testing.assert_array_equal(cols.argmax[1, -70:], 0)
  np.testing.assert_allclose(cols.norm[1, -70:], f0.shape[1], rtol=1e-6)


def test_block_diagonal_linear_attention_equals_per_head():
  from xoftr_jax.coarse_transformer import linear_attention
  rng = np.random.default_rng(2)
  q, k, v = (jnp.asarray(rng.normal(size=(2, n, 8, 16)), jnp.float32) for n in (120, 90, 90))
  q_mask = jnp.ones((2, 120)).at[1, -30:].set(0)
  kv_mask = jnp.ones((2, 90)).at[1, -20:].set(0)
  q1 = (jax.nn.elu(q) + 1) * q_mask[:, :, None, None]
  k1 = (jax.nn.elu(k) + 1) * kv_mask[:, :, None, None]
  v1 = v * kv_mask[:, :, None, None]
  kv = jnp.einsum('nshd,nshv->nhdv', k1, v1)
  ref = jnp.einsum('nlhd,nhdv->nlhv', q1, kv) / (
      jnp.einsum('nlhd,nhd->nlh', q1, k1.sum(axis=1)) + 1e-6)[..., None]
  with jax.default_matmul_precision('highest'):
    out = linear_attention(q, k, v, q_mask, kv_mask)
  np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(out[1, -30:], 0.0)   # masked queries


def test_streaming_never_holds_the_similarity_matrix():
  l = s = 4096
  args = (jax.ShapeDtypeStruct((1, l, 256), jnp.float32), jax.ShapeDtypeStruct((1, s, 256), jnp.float32),
          jax.ShapeDtypeStruct((1, l), jnp.bool_), jax.ShapeDtypeStruct((1, s), jnp.bool_))
  temp = lambda fn: jax.jit(fn).lower(*args).compile().memory_analysis().temp_size_in_bytes
  dense = temp(lambda *a: (lambda sim: (cm.axis_stats(sim, 2), cm.axis_stats(sim, 1)))(
      cm.masked_similarity(*a, 0.1)))
  streamed = temp(lambda *a: cm.streaming_axis_stats(*a, 0.1, 128))
  assert dense >= l * s * 4            # the dense pass holds the [L, S] float32 matrix
  assert streamed < l * s * 4 / 4      # a few [128, S] blocks and the padded features


@pytest.fixture(scope='module')
def fixture_setup(fixtures_dir):
  base = config_utils.from_official(json.loads((fixtures_dir / 'default_config.json').read_text()))
  variables = checkpoint.read_weights(fixtures_dir / 'xoftr_random.ckpt',
                                      model_lib.variable_shapes(model_lib.build(base)))
  inputs = []
  for name in FIXTURES:
    with np.load(fixtures_dir / name) as z:
      nhwc = lambda a: jnp.asarray(a.transpose(0, 2, 3, 1))
      masks = (jnp.asarray(z['mask0']), jnp.asarray(z['mask1'])) if 'mask0' in z else (None, None)
      inputs.append((name, nhwc(z['image0']), nhwc(z['image1'])) + masks)
  return base, variables, inputs


def _run(base, variables, inputs, k, settings: dict) -> dict:
  """`{name: overrides}` -> `{name: [output per input]}`; the programs are compiled
  two at a time (`xoftr_testing.programs.compile_all`)."""
  lowered = {}
  for name, overrides in settings.items():
    net = model_lib.build(config_utils.apply_overrides(base, overrides))
    fwd = jax.jit(lambda v, a, b, m0, m1, net=net: net.apply(v, a, b, m0, m1, max_matches=k))
    lowered.update({(name, i): fwd.lower(variables, *x[1:]) for i, x in enumerate(inputs)})
  compiled = programs.compile_all(lowered)
  return {name: [jax.tree.map(np.asarray, compiled[name, i](variables, *x[1:]))
                 for i, x in enumerate(inputs)] for name in settings}


@pytest.fixture(scope='module')
def plain_and_fast(fixture_setup):
  base, variables, inputs = fixture_setup
  # 450 slots, chunks of 96: the last chunk overlaps the one before it.
  out = _run(base, variables, inputs, 450, {
      'plain': {'model.fine_chunk': 0, 'model.match_coarse.row_chunk': 0},
      'fast': {'model.fine_chunk': 96, 'model.match_coarse.row_chunk': 100}})
  return [x[0] for x in inputs], out['plain'], out['fast']


def test_fast_paths_give_the_plain_matches(plain_and_fast):
  names, plain, fast = plain_and_fast
  for name, p, f in zip(names, plain, fast):
    assert int(p.coarse.num_overflow.max()) == 0, name
    assert int(p.coarse.valid.sum()) > 96, f'{name}: too few matches to need several chunks'
    for field in ('i_ids', 'j_ids', 'valid', 'num_candidates'):
      np.testing.assert_array_equal(getattr(f.coarse, field), getattr(p.coarse, field), err_msg=name)
    np.testing.assert_allclose(f.coarse.confidence, p.coarse.confidence, atol=1e-6, err_msg=name)
    np.testing.assert_array_equal(f.valid, p.valid, err_msg=name)
    v = p.coarse.valid
    for field in ('token0', 'token1', 'keep'):
      np.testing.assert_array_equal(getattr(f.fine, field)[v], getattr(p.fine, field)[v], err_msg=name)
    np.testing.assert_allclose(f.keypoints0, p.keypoints0, atol=1e-4, err_msg=name)
    np.testing.assert_allclose(f.keypoints1, p.keypoints1, atol=1e-4, err_msg=name)
    np.testing.assert_allclose(f.confidence, p.confidence, atol=1e-5, err_msg=name)


def test_precision_policy_casts_operands_and_keeps_float32_outputs():
  x = jnp.asarray(np.random.default_rng(1).normal(size=(4, 8, 8, 16)), jnp.float32)
  dense, conv = layers.dense(8, 'd'), layers.conv(8, 3, 'c')
  pd = dense.init(jax.random.PRNGKey(0), x)
  pc = conv.init(jax.random.PRNGKey(0), x)
  with layers.precision_policy('bfloat16', 'bfloat16'):
    yd, yc = dense.apply(pd, x), conv.apply(pc, x)
  assert yd.dtype == yc.dtype == jnp.float32
  bf = lambda a: a.astype(jnp.bfloat16).astype(jnp.float32)
  np.testing.assert_allclose(yd, bf(x) @ bf(pd['params']['kernel']), rtol=1e-5, atol=1e-5)
  ref = conv.apply(jax.tree.map(bf, pc), bf(x))
  np.testing.assert_allclose(yc, ref, rtol=1e-5, atol=1e-5)
  # Outside the context: plain float32, different from the bf16-rounded result.
  assert float(jnp.abs(dense.apply(pd, x) - yd).max()) > 1e-4
  with pytest.raises(ValueError, match='bfloat16'):
    with layers.precision_policy('float16'):
      pass


def test_bfloat16_matmuls_agree_with_float32(fixture_setup, plain_and_fast):
  """bf16 operands move a few decisions near the thresholds; most matches stay identical
  (on the first fixture pair: one compile)."""
  base, variables, inputs = fixture_setup
  _, plain, _ = plain_and_fast
  bf16 = _run(base, variables, inputs[:1], 450, {'bf16': {'model.matmul_dtype': 'bfloat16'}})['bf16']
  common = total = 0
  kpt_diffs = []
  for p, q in zip(plain, bf16):
    def final(o):   # (b, i, j) -> final keypoint in image1
      b, k = np.nonzero(o.valid)
      return {(bb, o.coarse.i_ids[bb, kk], o.coarse.j_ids[bb, kk]): o.keypoints1[bb, kk]
              for bb, kk in zip(b, k)}
    a, c = final(p), final(q)
    common, total = common + len(a.keys() & c.keys()), total + len(a.keys() | c.keys())
    kpt_diffs += [np.abs(a[key] - c[key]).max() for key in a.keys() & c.keys()]
  assert common / total > 0.8
  assert np.median(kpt_diffs) < 0.5   # pixels


@pytest.fixture(scope='module')
def padded_and_unpadded(fixture_setup, plain_and_fast):
  """The same-size and different-size fixture pairs, as given (the plain results, which the
  fast paths are checked to reproduce) and zero-padded to one common bucket (one compile)."""
  base, variables, inputs = fixture_setup
  _, plain, _ = plain_and_fast
  net = model_lib.build(base)
  fwd = jax.jit(lambda v, a, b, n0, n1: net.apply(v, a, b, size0=n0, size1=n1, max_matches=450))
  pairs = [(x, p) for x, p in zip(inputs, plain) if x[3] is None]
  images = [im for x, _ in pairs for im in x[1:3]]
  h = max(im.shape[1] for im in images) + 64    # ragged padding, both sides of every pair
  w = max(im.shape[2] for im in images) + 128
  pad = lambda x: jnp.pad(x, ((0, 0), (0, h - x.shape[1]), (0, w - x.shape[2]), (0, 0)))
  results = []
  for (name, a, b, _, _), unpadded in pairs:
    sizes = [jnp.asarray([x.shape[1:3]], jnp.int32) for x in (a, b)]
    results.append((name, unpadded, jax.tree.map(np.asarray, fwd(variables, pad(a), pad(b), *sizes))))
  return results


def test_padded_images_give_the_unpadded_matches(padded_and_unpadded):
  assert len(padded_and_unpadded) == 2
  for name, plain, padded in padded_and_unpadded:
    assert int(plain.valid.sum()) > 10, name
    # Cell ids are flat indices: compare through (x, y) since padding changes the widths.
    for level in ('keypoints0_c', 'keypoints1_c'):
      np.testing.assert_array_equal(getattr(padded, level), getattr(plain, level), err_msg=name)
    np.testing.assert_array_equal(padded.coarse.valid, plain.coarse.valid, err_msg=name)
    np.testing.assert_array_equal(padded.valid, plain.valid, err_msg=name)
    np.testing.assert_allclose(padded.keypoints0, plain.keypoints0, atol=1e-3, err_msg=name)
    np.testing.assert_allclose(padded.keypoints1, plain.keypoints1, atol=1e-3, err_msg=name)
    np.testing.assert_allclose(padded.confidence, plain.confidence, atol=1e-4, err_msg=name)


def test_size_arguments_are_checked(fixture_setup):
  base, variables, inputs = fixture_setup
  net = model_lib.build(base)
  _, a, b, _, _ = inputs[0]
  size = jnp.asarray([a.shape[1:3]], jnp.int32)
  with pytest.raises(ValueError, match='both size0 and size1'):
    net.apply(variables, a, b, size0=size)
  mask = jnp.ones((1, a.shape[1] // 8, a.shape[2] // 8), bool)
  with pytest.raises(ValueError, match='not both'):
    net.apply(variables, a, b, mask, mask, size0=size, size1=size)


def test_matcher_buckets_a_stream_of_sizes(fixtures_dir):
  """Four sizes in one bucket compile once; bucketed matches equal the un-bucketed ones."""
  from xoftr_jax import api
  with np.load(fixtures_dir / 'infer_same_size.npz') as z:
    gray0, gray1 = z['image0_u8'], z['image1_u8']
  config = config_utils.from_official(json.loads((fixtures_dir / 'default_config.json').read_text()))
  config.preprocess.resize = 0
  config.model.match_coarse.max_matches = 512
  variables = checkpoint.read_weights(fixtures_dir / 'xoftr_random.ckpt',
                                      model_lib.variable_shapes(model_lib.build(config)))
  bucketed = api.Matcher(variables, config)
  crops = [(128, 192), (120, 184), (112, 192), (128, 168)]   # one 64-px bucket: 128 x 192
  results = [bucketed.match(gray0[:h, :w], gray1[:h, :w]) for h, w in crops]
  assert bucketed.bucket == config.preprocess.bucket > 0
  assert len(bucketed.compiled_shapes) == 1, bucketed.compiled_shapes
  config.preprocess.bucket = 0
  plain = api.Matcher(variables, config).match(gray0[:120, :184], gray1[:120, :184])
  assert len(plain['confidence']) > 10
  np.testing.assert_allclose(results[1]['keypoints0'], plain['keypoints0'], atol=1e-3)
  np.testing.assert_allclose(results[1]['keypoints1'], plain['keypoints1'], atol=1e-3)
  with pytest.raises(ValueError, match='multiple of preprocess.df'):
    config.preprocess.bucket = 100
    api.Matcher(variables, config)


def test_capturing_intermediates_keeps_the_program(small_config):
  """mutable=['intermediates'] traces the configured (streaming, chunked) path, not the
  dense one: the same loops and the same primitives, plus the sown outputs."""
  cfg = small_config.copy_and_resolve_references()
  cfg.model.match_coarse.row_chunk = 16
  cfg.model.fine_chunk = 8
  net = model_lib.build(cfg)
  variables = model_lib.variable_shapes(net)
  img = jax.ShapeDtypeStruct((1, 64, 64, 1), jnp.float32)

  def primitives(**kwargs):
    jaxpr = jax.make_jaxpr(lambda v, a, b: net.apply(v, a, b, max_matches=32, **kwargs))(
        variables, img, img)
    names = []
    def walk(j):
      for eqn in j.eqns:
        names.append(eqn.primitive.name)
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
          walk(sub)
    walk(jaxpr.jaxpr)
    return names

  plain, captured = primitives(), primitives(mutable=['intermediates'])
  assert 'scan' in plain and 'while' in plain          # the streaming and chunked paths
  assert sorted(plain) == sorted(captured)
