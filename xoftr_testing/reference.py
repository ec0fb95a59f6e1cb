"""Parity checks against golden data from the official PyTorch model.

A fixture directory (`../shared/fixtures/reference` or any other in the same
format) holds the official config (`default_config.json`), weights
(`xoftr_random.ckpt`) and `.npz` files of inputs and every intermediate and
final output (their README documents each array). `inference_checks(dir)`
runs this port on the same inputs through the jitted path and returns one
`Check` per compared quantity; sizes, thresholds and counts are read from the
files. `training_checks(dir)` does the same for one training step and one
MIM pretraining step (losses, gradients, BatchNorm statistics; see the
training section below). Used by the test suite and by
`tools/check_reference.py`.

Tolerances (the project's parity contract): features max|d| <= 1e-4 max|ref| +
1e-5; keypoints 1e-3 px; confidences 1e-4; match sets and ids identical.

`compiler_options` (XLA debug options for every program the checks compile,
e.g. `{'xla_backend_optimization_level': 3}`; None: the process's XLA_FLAGS)
lets a caller check parity at a codegen other than the process's: the test
suite compiles the rest unoptimised but parity at XLA's defaults, what users
run (an unoptimised MIM step's backbone weight gradient is measured 1.6x its
tolerance from a float64 replay on an AMD EPYC, 0.16x at the defaults; the
official float32 step is 0.14x).
"""
from __future__ import annotations

import dataclasses
import gc
import json
import pathlib
import re
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from xoftr_jax import checkpoint, config_utils, mim, objectives, runtime, model as model_lib

INFERENCE_FILES = ('infer_same_size.npz', 'infer_diff_size.npz', 'infer_batch_mask.npz',
                   'infer_zero_matches.npz')
KEYPOINT_TOL = 1e-3
CONFIDENCE_TOL = 1e-4


@dataclasses.dataclass
class Check:
  name: str
  max_abs: float
  max_rel: float
  passed: bool
  note: str = ''


def feature_check(name, ours, ref) -> Check:
  ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
  if ours.shape != ref.shape:
    return Check(name, np.inf, np.inf, False, f'shape {ours.shape} vs reference {ref.shape}')
  scale = float(np.abs(ref).max()) if ref.size else 0.0
  err = float(np.abs(ours - ref).max()) if ref.size else 0.0
  return Check(name, err, err / max(scale, 1e-30), err <= 1e-4 * scale + 1e-5)


def abs_check(name, ours, ref, tol) -> Check:
  ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
  if ours.shape != ref.shape:
    return Check(name, np.inf, np.inf, False, f'shape {ours.shape} vs reference {ref.shape}')
  err = float(np.abs(ours - ref).max()) if ref.size else 0.0
  scale = float(np.abs(ref).max()) if ref.size else 0.0
  return Check(name, err, err / max(scale, 1e-30), err <= tol, f'tolerance {tol:g}')


def equal_check(name, ours, ref) -> Check:
  ours, ref = np.asarray(ours), np.asarray(ref)
  same = ours.shape == ref.shape and bool(np.all(ours == ref))
  note = '' if same else (f'shape {ours.shape} vs {ref.shape}' if ours.shape != ref.shape
                          else f'{int(np.sum(ours != ref))} entries differ')
  return Check(name, 0.0 if same else np.inf, 0.0 if same else np.inf, same, note)


def set_check(name, ours, ref) -> Check:
  ours, ref = set(map(tuple, ours)), set(map(tuple, ref))
  same = ours == ref
  note = f'{len(ref)} matches' if same else (
      f'{len(ours - ref)} extra, {len(ref - ours)} missing of {len(ref)}')
  return Check(name, 0.0 if same else np.inf, 0.0 if same else np.inf, same, note)


class InferenceRunner:
  """The port with a fixture directory's config and weights; compiles once per setting."""

  def __init__(self, fixture_dir, compiler_options: dict | None = None):
    self.dir = pathlib.Path(fixture_dir)
    self.compiler_options = compiler_options
    self.base = config_utils.from_official(json.loads((self.dir / 'default_config.json').read_text()))
    net = model_lib.build(self.base)
    self.variables = checkpoint.read_weights(self.dir / 'xoftr_random.ckpt',
                                             model_lib.variable_shapes(net))
    self._program = (None, None)   # (key, jitted fn): only the last setting's is kept

  def __call__(self, image0, image1, mask0=None, mask1=None, coarse_thr=None, fine_thr=None,
               border_rm=None, capture=None):
    """NCHW float32 images (as stored) -> (XoFTROutput, intermediates, K).

    `capture`: the names of the top-level intermediates to return (None: all of
    them; `()`: none). The program returns only those, so one that
    needs no per-window intermediates does not hold them (at 2 x 320x320 they are
    ~0.9 GB of outputs, and the dense fine stage ~2 GB of buffers).
    """
    cfg = self.base.copy_and_resolve_references()
    if coarse_thr is not None:
      cfg.model.match_coarse.thr = float(coarse_thr)
    if fine_thr is not None:
      cfg.model.fine.thr = float(fine_thr)
    if border_rm is not None:
      cfg.model.match_coarse.border_rm = int(border_rm)
    # A dense path only where a captured stage needs it (the streaming similarity
    # never holds the matrix; the fine stage's per-window intermediates are not
    # kept inside its chunk loop; capturing does not switch either): otherwise the
    # configured, chunked path runs (tests/test_inference_options.py: the same
    # matches), and the fine stage never holds all windows' buffers at once.
    if capture is None or 'sim_matrix' in capture:
      cfg.model.match_coarse.row_chunk = 0
    if capture is None or any(n == 'fine_process' or n.startswith('win_') for n in capture):
      cfg.model.fine_chunk = 0
    # Enough slots for every possible candidate (L + S), so nothing overflows.
    k = (image0.shape[2] * image0.shape[3] + image1.shape[2] * image1.shape[3]) // 64
    key = (cfg.to_json(), k, capture)
    if self._program[0] != key:
      self._program = (None, None)               # free the previous program before compiling
      net = model_lib.build(cfg)

      def apply(v, a, b, m0, m1):  # what is not returned is dead code to XLA
        out, state = net.apply(v, a, b, m0, m1, max_matches=k, mutable=['intermediates'])
        inter = state['intermediates']
        return out, inter if capture is None else {name: inter[name] for name in capture}
      self._program = (key, jax.jit(apply, compiler_options=self.compiler_options))
    to_nhwc = lambda x: jnp.asarray(np.asarray(x, np.float32).transpose(0, 2, 3, 1))
    m0 = None if mask0 is None else jnp.asarray(mask0)
    m1 = None if mask1 is None else jnp.asarray(mask1)
    out, inter = self._program[1](self.variables, to_nhwc(image0), to_nhwc(image1), m0, m1)
    out = jax.tree.map(np.asarray, out)
    inter = jax.tree.map(lambda a: np.asarray(a[0]) if isinstance(a, tuple) else np.asarray(a),
                         inter, is_leaf=lambda a: isinstance(a, tuple))
    return out, inter, k


def _nchw(x):
  return np.asarray(x).transpose(0, 3, 1, 2)


def _slots(out, b_ids, i_ids, j_ids):
  """Flat slot (b * K + position) of each reference coarse match, or -1 if absent."""
  k = out.coarse.valid.shape[1]
  where = {}
  for b in range(out.coarse.valid.shape[0]):
    for p in np.nonzero(out.coarse.valid[b])[0]:
      where[(b, int(out.coarse.i_ids[b, p]), int(out.coarse.j_ids[b, p]))] = b * k + p
  return np.array([where.get((int(b), int(i), int(j)), -1) for b, i, j in zip(b_ids, i_ids, j_ids)])


def _match_checks(tag, out, z, prefix=''):
  """Coarse set, coarse keypoints, fine keypoints/confidences against one fixture."""
  g = lambda name: z[prefix + name]
  checks = []
  cv = out.coarse.valid
  ours = [(b, int(out.coarse.i_ids[b, p]), int(out.coarse.j_ids[b, p]))
          for b in range(cv.shape[0]) for p in np.nonzero(cv[b])[0]]
  ref = list(zip(g('b_ids').tolist(), g('i_ids').tolist(), g('j_ids').tolist()))
  checks.append(set_check(f'{tag}/coarse_matches', ours, ref))
  if not checks[-1].passed:
    return checks
  slots = _slots(out, g('b_ids'), g('i_ids'), g('j_ids'))
  flat = lambda a: a.reshape((-1,) + a.shape[2:])
  if prefix + 'mkpts0_c' in z:
    checks.append(abs_check(f'{tag}/mkpts0_c', flat(out.keypoints0_c)[slots], g('mkpts0_c'), KEYPOINT_TOL))
    checks.append(abs_check(f'{tag}/mkpts1_c', flat(out.keypoints1_c)[slots], g('mkpts1_c'), KEYPOINT_TOL))
  kept = slots[flat(out.valid)[slots]]            # final matches, official coarse-list order
  checks.append(equal_check(f'{tag}/n_fine', len(kept), len(g('mkpts0_f'))))
  if checks[-1].passed:
    checks.append(abs_check(f'{tag}/mkpts0_f', flat(out.keypoints0)[kept], g('mkpts0_f'), KEYPOINT_TOL))
    checks.append(abs_check(f'{tag}/mkpts1_f', flat(out.keypoints1)[kept], g('mkpts1_f'), KEYPOINT_TOL))
    checks.append(abs_check(f'{tag}/mconf_f', flat(out.confidence)[kept], g('mconf_f'), CONFIDENCE_TOL))
    checks.append(equal_check(f'{tag}/m_bids', kept // cv.shape[1], g('m_bids')))
  if prefix + 'conf_matrix_fine' in z:
    checks.append(feature_check(f'{tag}/conf_matrix_fine', flat(out.fine.conf_matrix)[slots],
                                g('conf_matrix_fine')))
  return checks


def _sim_stats_checks(tag, sim, z):
  return [feature_check(f'{tag}/sim_rowmax', sim.max(2), z['sim_rowmax']),
          equal_check(f'{tag}/sim_rowargmax', sim.argmax(2), z['sim_rowargmax']),
          feature_check(f'{tag}/sim_colmax', sim.max(1), z['sim_colmax']),
          equal_check(f'{tag}/sim_colargmax', sim.argmax(1), z['sim_colargmax'])]


def _same_size_checks(run, z):
  tag = 'same_size'
  out, it, _ = run(z['image0'], z['image1'], coarse_thr=z['cfg_coarse_thr'],
                   fine_thr=z['cfg_fine_thr'], border_rm=z['cfg_border_rm'])
  c = [feature_check(f'{tag}/image0_norm', _nchw(it['image0_norm']), z['image0_norm']),
       feature_check(f'{tag}/image1_norm', _nchw(it['image1_norm']), z['image1_norm'])]
  for n in (0, 1):
    c.append(feature_check(f'{tag}/feat_c{n}', _nchw(it[f'feat_c{n}']), z[f'feat_c{n}']))
    for lvl, rows in (('m', z[f'feat_m{n}_rows0_4'].shape[2]), ('f', z[f'feat_f{n}_rows0_8'].shape[2])):
      full = _nchw(it[f'feat_{lvl}{n}'])
      key = f'feat_{lvl}{n}_rows0_{rows}'
      c.append(feature_check(f'{tag}/{key}', full[:, :, :rows], z[key]))
      c.append(feature_check(f'{tag}/feat_{lvl}{n}_chan_mean', full.mean((0, 2, 3)),
                             z[f'feat_{lvl}{n}_chan_mean']))
      c.append(feature_check(f'{tag}/feat_{lvl}{n}_chan_sqmean', (full.astype(np.float64) ** 2).mean((0, 2, 3)),
                             z[f'feat_{lvl}{n}_chan_sqmean']))
  c.append(feature_check(f'{tag}/pe', it['pe'].transpose(2, 0, 1)[None], z['pe']))
  c.append(feature_check(f'{tag}/feat_c0_loftr_layer0', it['loftr_coarse']['feat_c0_loftr_layer0'],
                         z['feat_c0_loftr_layer0']))
  for n in (0, 1):
    c.append(feature_check(f'{tag}/feat_c{n}_loftr', it[f'feat_c{n}_loftr'], z[f'feat_c{n}_loftr']))
  c.append(feature_check(f'{tag}/sim_matrix', it['sim_matrix'], z['sim_matrix']))
  c += _match_checks(tag, out, z)
  if not c[-1].passed or not all(ch.passed for ch in c if ch.name.endswith('coarse_matches')):
    return c
  slots = _slots(out, z['b_ids'], z['i_ids'], z['j_ids'])
  win = slots[z['win_idx']]
  fp = it['fine_process']
  for key in sorted(k for k in z.files if k.startswith('win_') and k != 'win_idx'):
    ours = it[key] if key in ('win_f0_out', 'win_f1_out') else fp[key]
    c.append(feature_check(f'{tag}/{key}', ours[win], z[key]))
  keep = slots[z['fine_keep_idx']]
  c.append(equal_check(f'{tag}/fine_win_i', out.fine.token0.reshape(-1)[keep], z['fine_win_i']))
  c.append(equal_check(f'{tag}/fine_win_j', out.fine.token1.reshape(-1)[keep], z['fine_win_j']))
  c.append(feature_check(f'{tag}/subpixel_mlp_out',
                         out.fine.subpixel_raw.reshape(-1, 4)[keep], z['subpixel_mlp_out']))
  return c


def _diff_size_checks(run, z):
  tag = 'diff_size'
  out, it, _ = run(z['image0'], z['image1'], coarse_thr=z['cfg_coarse_thr'], fine_thr=z['cfg_fine_thr'],
                   capture=('feat_c0_loftr', 'feat_c1_loftr', 'sim_matrix'))
  c = [feature_check(f'{tag}/feat_c{n}_loftr', it[f'feat_c{n}_loftr'], z[f'feat_c{n}_loftr'])
       for n in (0, 1)]
  return c + _sim_stats_checks(tag, it['sim_matrix'], z) + _match_checks(tag, out, z)


def _batch_mask_checks(run, z):
  tag = 'batch_mask'
  out, it, _ = run(z['image0'], z['image1'], z['mask0'], z['mask1'],
                   coarse_thr=z['cfg_coarse_thr'], fine_thr=z['cfg_fine_thr'],
                   capture=('image0_norm', 'image1_norm', 'sim_matrix'))
  c = [feature_check(f'{tag}/image{n}_norm', _nchw(it[f'image{n}_norm']), z[f'image{n}_norm'])
       for n in (0, 1)]
  c += _sim_stats_checks(tag, it['sim_matrix'], z) + _match_checks(tag, out, z)
  if 'n_coarse_per_pair' in z:
    c.append(equal_check(f'{tag}/n_coarse_per_pair', out.coarse.valid.sum(1), z['n_coarse_per_pair']))
    c.append(equal_check(f'{tag}/n_fine_per_pair', out.valid.sum(1), z['n_fine_per_pair']))
  return c


def _zero_matches_checks(run, z):
  tag = 'zero_matches'
  out, _, _ = run(z['image0'], z['image1'], coarse_thr=z['cfg_coarse_thr'], fine_thr=z['cfg_fine_thr'],
                  capture=())
  finite = all(np.all(np.isfinite(a)) for a in jax.tree.leaves(out) if np.issubdtype(a.dtype, np.floating))
  c = [equal_check(f'{tag}/n_coarse', out.coarse.valid.sum(), len(z['b_ids'])),
       equal_check(f'{tag}/n_fine', out.valid.sum(), len(z['mkpts0_f'])),
       Check(f'{tag}/outputs_finite', 0.0, 0.0, finite, 'no NaN/inf in any output')]
  out, _, _ = run(z['image0'], z['image1'], coarse_thr=z['fb_cfg_coarse_thr'],
                  fine_thr=z['fb_cfg_fine_thr'], capture=())
  c += _match_checks(f'{tag}/fallback', out, z, prefix='fb_')
  kept = np.nonzero(out.valid.reshape(-1))[0]
  if 'fb_conf_matrix_fine_after_000' in z:
    first = np.argmax(out.coarse.valid.reshape(-1))
    c.append(abs_check(f'{tag}/fallback/conf_matrix_fine_000',
                       out.fine.conf_matrix.reshape((-1,) + out.fine.conf_matrix.shape[2:])[first, 0, 0],
                       z['fb_conf_matrix_fine_after_000'], CONFIDENCE_TOL))
  if len(kept) == len(z['fb_subpixel_mlp_out']):
    c.append(feature_check(f'{tag}/fallback/subpixel_mlp_out',
                           out.fine.subpixel_raw.reshape(-1, 4)[kept], z['fb_subpixel_mlp_out']))
  return c


_CHECKS = {'infer_same_size.npz': _same_size_checks, 'infer_diff_size.npz': _diff_size_checks,
           'infer_batch_mask.npz': _batch_mask_checks, 'infer_zero_matches.npz': _zero_matches_checks}


def inference_checks(fixture_dir, files=INFERENCE_FILES, compiler_options: dict | None = None):
  """All inference parity checks for the fixture files present in `fixture_dir`
  (`compiler_options`: see the module docstring)."""
  fixture_dir = pathlib.Path(fixture_dir)
  if not any((fixture_dir / name).exists() for name in files):
    return []
  run = InferenceRunner(fixture_dir, compiler_options)
  checks = []
  for name in files:
    path = fixture_dir / name
    if path.exists():
      with np.load(path) as z:
        checks += _CHECKS[name](run, z)
  return checks


def format_table(checks) -> str:
  rows = [f"{'check':52s} {'max abs err':>12s} {'max rel err':>12s}  result"]
  for c in checks:
    rows.append(f'{c.name:52s} {c.max_abs:12.3g} {c.max_rel:12.3g}  '
                f"{'pass' if c.passed else 'FAIL'}{'  (' + c.note + ')' if c.note else ''}")
  n_fail = sum(not c.passed for c in checks)
  rows.append(f'{len(checks) - n_fail} passed, {n_fail} failed')
  return '\n'.join(rows)


# --------------------------------------------------------------------- training
#
# `training_checks(dir)` replays `train_step.npz` (small config,
# `xoftr_small_random.ckpt`) and `pretrain_step.npz`
# (`xoftr_small_pretrain_random.ckpt`) through `objectives.matching_loss` /
# `objectives.pretrain_loss` (the official draws injected) and compares
# supervision, sampling, every model output the files hold, the losses, every
# gradient (PyTorch names and layouts), the global gradient norm and the
# updated BatchNorm statistics.
#
# ReLU kinks. A ReLU whose pre-activation is within float32 rounding of 0
# passes or blocks its gradient depending on the last bits of the forward
# pass, which no independent float32 implementation reproduces (measured on
# train_step: 2 of ~1e6 backbone pre-activations, |x| <= 6.3e-7 on a scale of
# ~10, fall on the other side of 0 in the official run than in a float64
# replay; each changes the gradients of every layer below it by up to 2%).
# `reconcile_relu_kinks` therefore lets the reference decide exactly those
# ties, at every ReLU on the gradient path (`ReluSites`: the fine stages' MLPs,
# the coarse transformer's FFN, the backbone), from the last called to the
# first: a pre-activation with |x| < KINK_RTOL x (its layer's max) has its
# gradient gate flipped iff that halves the reference mismatch of the
# parameter gradient the flip moves exactly (the preceding BatchNorm's or
# Linear's bias in its channel: the sum of the gate's outputs, moved by the
# cotangent there; for a bias-free Linear its weight row, moved by cotangent x
# input). The flipped gradient is then recomputed exactly (the forward pass is
# unchanged), and every tolerance applies to it.
#
# Continuous supervision (the warped grids) is compared within WARP_TOL px,
# discrete supervision exactly.

TRAINING_FILES = ('train_step.npz', 'pretrain_step.npz')
LOSS_RTOL = 1e-4
GRAD_RTOL, GRAD_ATOL = 1e-3, 1e-6
NORM_RTOL = 1e-4
STATS_TOL = 1e-5
KINK_RTOL = 1e-6
# Continuous supervision (warped grids, original-resolution pixels): float32 warps of
# two implementations agree to rounding, not to the bit (the last bits depend on
# XLA's and the BLAS build's operation order); 1e-4 px is ~100x that and far below
# the 0.5-cell rounding that the discrete ground truth (kept exact) depends on.
WARP_TOL = 1e-4
KINK_MAX = 16     # more gate flips than this would hide a real difference


def rel_check(name, ours, ref, rtol) -> Check:
  ours, ref = float(np.asarray(ours, np.float64)), float(np.asarray(ref, np.float64))
  err = abs(ours - ref)
  rel = err / max(abs(ref), 1e-30)
  return Check(name, err, rel, rel <= rtol, f'{ours:.7g} vs {ref:.7g}')


def grad_check(name, ours, ref) -> Check:
  ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
  if ours.shape != ref.shape:
    return Check(name, np.inf, np.inf, False, f'shape {ours.shape} vs reference {ref.shape}')
  scale = float(np.abs(ref).max())
  err = float(np.abs(ours - ref).max())
  return Check(name, err, err / max(scale, 1e-30), err <= GRAD_RTOL * scale + GRAD_ATOL)


# Dense pairs with a ReLU between them (the official `nn.Sequential(Linear, ReLU, Linear)`
# indices 0 and 2): the coarse transformer's FFN (`mlp_0`/`mlp_2`), the sub-pixel MLP
# and the window position-embedding MLPs.
_DENSE_RELU_PAIRS = {'mlp_0': 'mlp_2', 'subpixel_mlp_0': 'subpixel_mlp_2',
                     'pos_mlp_0': 'pos_mlp_2'}


class ReluSites:
  """`nn.intercept_methods` interceptor exposing every ReLU on the gradient path.

  Works through the modules around each ReLU (no change to the model):
  * backbone (`ResNet82`): site 'stem' (after the first BatchNorm, consumed by
    the first block), '<block>/a' (after bn1, consumed by conv2), '<block>/b'
    (after bn2 + shortcut, the block output);
  * every Dense pair of `_DENSE_RELU_PAIRS`: the output of `X_0` is the
    pre-activation, the input of `X_2` its ReLU (site '<parent path>/X#<call>',
    one per call: each coarse layer runs once per image).
  Records each pre-activation in `pre` (and the input of `X_0` in `inputs`) and
  adds to each ReLU output `deltas[site]` (zeros: differentiating w.r.t. them
  gives the output cotangents) and `flips[site] * (x - stop_gradient(x))` (zero in
  the forward pass; +1 / -1 opens / closes the gradient gate at x).
  `params[site]` is the flax path of the module whose parameter gradient a flip
  moves exactly: the BatchNorm before a backbone ReLU (its bias), `X_0` (its bias,
  or without one its kernel).
  """

  def __init__(self, deltas=None, flips=None):
    self.deltas, self.flips = deltas or {}, flips or {}
    self.pre, self.inputs, self.params, self.order, self._bn = {}, {}, {}, [], {}
    self._pending, self._calls = {}, {}

  def _site(self, name, out, pre):
    self.pre[name] = pre
    self.order.append(name)
    if name in self.deltas:
      out = out + self.deltas[name]
    if name in self.flips:
      out = out + self.flips[name] * (pre - jax.lax.stop_gradient(pre))
    return out

  def __call__(self, next_fun, args, kwargs, context):
    path = tuple(context.module.path)
    if context.method_name != '__call__' or len(path) < 2:
      return next_fun(*args, **kwargs)
    if path[-1] in _DENSE_RELU_PAIRS:            # X_0: its output is the pre-activation
      out = next_fun(*args, **kwargs)
      self._pending[path[:-1] + (_DENSE_RELU_PAIRS[path[-1]],)] = (path, args[0], out)
      return out
    if path in self._pending:                    # X_2: its input is relu(pre)
      first, inp, pre = self._pending.pop(path)
      parent = '/'.join(first[:-1])
      n = self._calls[first] = self._calls.get(first, -1) + 1
      name = f'{parent}/{first[-1]}#{n}'
      self.params[name], self.inputs[name] = first, inp
      return next_fun(self._site(name, args[0], pre), *args[1:], **kwargs)
    if path[0] != 'backbone':
      return next_fun(*args, **kwargs)
    if len(path) == 2 and re.fullmatch(r'layer\d+_\d+', path[1]):   # a BasicBlock
      block, x = path[1], args[0]
      if 'stem' not in self.pre:
        x = self._site('stem', x, self._bn['stem'])
        self.params['stem'] = ('backbone', 'bn1')
      out = next_fun(x, *args[1:], **kwargs)
      shortcut = self._bn.get(f'{block}/downsample_1', x)
      self.params[f'{block}/b'] = ('backbone', block, 'bn2')
      return self._site(f'{block}/b', out, self._bn[f'{block}/bn2'] + shortcut)
    if len(path) == 3 and path[2] == 'conv2':
      self.params[f'{path[1]}/a'] = ('backbone', path[1], 'bn1')
      x = self._site(f'{path[1]}/a', args[0], self._bn[f'{path[1]}/bn1'])
      return next_fun(x, *args[1:], **kwargs)
    out = next_fun(*args, **kwargs)
    if path == ('backbone', 'bn1'):
      self._bn['stem'] = out
    elif len(path) == 3 and path[2] in ('bn1', 'bn2', 'downsample_1'):
      self._bn[f'{path[1]}/{path[2]}'] = out
    return out


def site_stage(site: str) -> str:
  """The stage a ReLU site belongs to (for reports)."""
  if site.startswith('loftr_coarse/'):
    return 'coarse transformer'
  if site.startswith('fine_process/'):
    return 'fine process'
  if site.startswith('fine_matching/'):
    return 'fine matching'
  return 'backbone'


class ProbeResult(NamedTuple):
  """One step through `make_probe`: the step's outputs, and per ReLU site the
  pre-activation (`pre`), the input of a bias-free Dense before it (`inputs`) and
  the cotangent of its output (`cot`)."""
  terms: dict
  grads: dict
  stats: dict
  aux: dict
  pre: dict
  inputs: dict
  cot: dict


def make_probe(loss_fn, compiler_options: dict | None = None):
  """`(params, batch_stats, batch, deltas, flips) -> ProbeResult` (jitted, compiled at
  its first call with `compiler_options`: later calls keep its shapes and dtypes), and
  `site_info`.

  `loss_fn(params, batch_stats, batch) -> (loss, (terms, stats, aux))`.
  `site_info(params, batch_stats, batch)` -> ({site: ShapeDtypeStruct of the
  pre-activation}, the sites in call order, {site: parameter path}).
  """
  def wrapped(params, deltas, batch_stats, batch, flips):
    relus = ReluSites(deltas, flips)
    with nn.intercept_methods(relus):
      loss, (terms, stats, aux) = loss_fn(params, batch_stats, batch)
    return loss, (terms, stats, aux, relus.pre, relus.inputs)

  grad_fn = jax.value_and_grad(wrapped, argnums=(0, 1), has_aux=True)

  @jax.jit
  def step(params, batch_stats, batch, deltas, flips):
    (_, (terms, stats, aux, pre, inputs)), (grads, cot) = grad_fn(params, deltas, batch_stats,
                                                                  batch, flips)
    return ProbeResult(terms, grads, stats, aux, pre, inputs, cot)

  compiled = []

  def probe(*args):
    if not compiled:
      compiled.append(step.lower(*args).compile(compiler_options))
      # The compile's freed heap would otherwise sit under the step's temporaries
      # (measured on the MIM fixture step: 3.72 GB peak without, 3.27 GB with).
      runtime.release_compile_memory()
    return compiled[0](*args)

  def site_info(params, batch_stats, batch):
    relus = ReluSites()
    def forward(params, batch_stats, batch):
      with nn.intercept_methods(relus):
        loss_fn(params, batch_stats, batch)
      return relus.pre
    shapes = jax.eval_shape(forward, params, batch_stats, batch)
    return shapes, list(relus.order), dict(relus.params)

  return probe, site_info


def torch_grads(grads) -> dict:
  """Flax gradient tree -> {PyTorch parameter name: array in the Flax layout}."""
  return {checkpoint.torch_key('params', path): np.asarray(value)
          for path, value in traverse_util.flatten_dict(grads).items()}


def _test_parameter(flat_params, module):
  """The parameter a gate flip before `module`'s ReLU moves exactly: its bias, else its kernel."""
  return module + ('bias',) if module + ('bias',) in flat_params else module + ('kernel',)


def _flip_move(result, site, param, p, cot):
  """How a gate flip at pre-activation index `p` moves the gradient of `param`, in the
  PyTorch layout: row `p[-1]` (the channel) of it, by the cotangent there for a bias
  or by cotangent x input over the inputs for a Linear weight `[out, in]`."""
  if param[-1] == 'bias':
    return cot
  return cot * np.asarray(result.inputs[site], np.float64)[p[:-1]]


def reconcile_relu_kinks(probe, site_info, variables, batch, ref_grads):
  """Runs `probe` with the reference's decisions at ReLU rounding ties (see above).

  Every ReLU of `ReluSites` is visited from the deepest (last called) to the
  first, so the fine stages' and the coarse transformer's ReLUs (deepest layer
  first) come before the backbone's. Returns (probe outputs with the final flips,
  list of (site, index, x, scale), the gradients before any flip).
  """
  params, stats = variables['params'], variables['batch_stats']
  shapes, order, modules = site_info(params, stats, batch)
  flat_params = traverse_util.flatten_dict(params)
  zeros = {name: jnp.zeros(s.shape, s.dtype) for name, s in shapes.items()}
  flips = {name: np.zeros(s.shape, np.float32) for name, s in shapes.items()}
  result = jax.tree.map(np.asarray, probe(params, stats, batch, zeros, flips))
  raw_grads = result.grads
  done = []
  for site in reversed(order):
    pre, cot = result.pre[site], result.cot[site]
    param = _test_parameter(flat_params, modules[site])
    ref = np.asarray(ref_grads[checkpoint.torch_key('params', param)], np.float64)
    ours = checkpoint.to_torch_layout(
        np.asarray(traverse_util.flatten_dict(result.grads)[param], np.float64), ref.shape)
    resid = ours - ref
    tol = GRAD_RTOL * np.abs(ref).max() + GRAD_ATOL
    scale = float(np.abs(pre).max())
    moves = []
    for p in map(tuple, np.argwhere(np.abs(pre) < KINK_RTOL * scale)):
      is_open = pre[p] > 0
      move = _flip_move(result, site, param, p, float(cot[p]))
      moves.append((float(np.linalg.norm(move)), p, is_open, -move if is_open else move))
    changed = False
    for _, p, is_open, move in sorted(moves, key=lambda m: -m[0]):
      r = resid[p[-1]]
      if np.abs(r).max() > 0.1 * tol and np.linalg.norm(r + move) < 0.5 * np.linalg.norm(r):
        flips[site][p] = -1.0 if is_open else 1.0
        resid[p[-1]] = r + move
        done.append((site, p, float(pre[p]), scale))
        changed = True
    if changed:
      result = jax.tree.map(np.asarray, probe(params, stats, batch, zeros, flips))
  return result, done, raw_grads


def _gradient_checks(tag, grads, stats, z, ref_grads, flips, raw_grads):
  """Per-tensor gradients, the global norm, the updated BatchNorm statistics."""
  checks = []
  raw_failures = _raw_failures(raw_grads, ref_grads)
  ours = torch_grads(grads)
  none_keys = set(str(k) for k in z['grad_none_keys']) if 'grad_none_keys' in z else set()
  expected = set(ref_grads) - none_keys
  checks.append(equal_check(f'{tag}/grad_keys', sorted(ours), sorted(expected)))
  checks.append(Check(f'{tag}/grad_none_keys_zero', 0.0, 0.0,
                      all(not np.any(ref_grads[k]) for k in none_keys),
                      f'{len(none_keys)} parameters without gradient (not created here)'))
  total = 0.0
  for key in sorted(ours):
    if key in ref_grads:
      value = checkpoint.to_torch_layout(ours[key], ref_grads[key].shape)
      checks.append(grad_check(f'{tag}/grad/{key}', value, ref_grads[key]))
    total += float(np.sum(np.square(ours[key], dtype=np.float64)))
  checks.append(rel_check(f'{tag}/grad_global_norm', np.sqrt(total), z['grad_global_norm'],
                          NORM_RTOL))
  worst = max((abs(x) / s for _, _, x, s in flips), default=0.0)
  stages = {}
  for site, *_ in flips:
    stages[site_stage(site)] = stages.get(site_stage(site), 0) + 1
  where = ', '.join(f'{n} {stage}' for stage, n in stages.items()) or 'none'
  checks.append(Check(f'{tag}/relu_kinks', float(len(flips)), worst, len(flips) <= KINK_MAX,
                      f'{len(flips)} ReLU rounding ties decided as the reference ({where}; |x| <= '
                      f'{worst:.1e} x layer max); without: {raw_failures} tensors off'))
  for path, value in traverse_util.flatten_dict(stats).items():
    key = 'bn_after.' + checkpoint.torch_key('batch_stats', path)
    if key not in z:
      checks.append(Check(key, np.inf, np.inf, False, 'not in the fixture'))
    elif path[-1] == 'num_batches_tracked':
      checks.append(equal_check(f'{tag}/{key}', value, z[key]))
    else:
      checks.append(abs_check(f'{tag}/{key}', value, z[key], STATS_TOL))
  n_ref = sum(k.startswith('bn_after.') for k in z.files)
  checks.append(equal_check(f'{tag}/num_bn_stats', len(traverse_util.flatten_dict(stats)), n_ref))
  return checks


def _raw_failures(grads, ref_grads) -> int:
  ours = torch_grads(grads)
  return sum(not grad_check(k, checkpoint.to_torch_layout(v, ref_grads[k].shape),
                            ref_grads[k]).passed for k, v in ours.items() if k in ref_grads)


def _fixture_config(fixture_dir):
  return config_utils.from_official(json.loads((fixture_dir / 'small_config.json').read_text()))


def _train_step_checks(fixture_dir, z, ref_grads, compiler_options):
  tag = 'train'
  config = _fixture_config(fixture_dir)
  net = model_lib.build(config)
  variables = checkpoint.read_weights(fixture_dir / 'xoftr_small_random.ckpt',
                                      model_lib.variable_shapes(net))
  batch = {k: z[k] for k in objectives.MATCHING_KEYS if k in z}
  batch.update(image0=z['image0'][:, 0], image1=z['image1'][:, 0])
  batch = objectives.select_arrays(batch, objectives.MATCHING_KEYS)
  injected = {k: jnp.asarray(z[k]) for k in objectives.INJECTABLE}
  loss_fn = lambda p, s, b: objectives.matching_loss(p, s, b, None, net, config, injected)
  probe, site_info = make_probe(loss_fn, compiler_options)
  (terms, grads, stats, aux, *_), flips, raw = reconcile_relu_kinks(
      probe, site_info, variables, batch, ref_grads)
  spv, out = aux['supervision'], aux['output']
  co, fine = out.coarse, out.fine
  c = [equal_check(f'{tag}/conf_matrix_gt', spv['conf_matrix_gt'], z['conf_matrix_gt'] > 0),
       abs_check(f'{tag}/spv_w_pt0_i', spv['spv_w_pt0_i'], z['spv_w_pt0_i'], WARP_TOL),
       abs_check(f'{tag}/spv_pt1_i', spv['spv_pt1_i'], z['spv_pt1_i'], WARP_TOL),
       equal_check(f'{tag}/spv_num_gt', spv['spv_num_gt'], len(z['spv_b_ids'])),
       equal_check(f'{tag}/randint_highs', [co.num_pred, spv['spv_num_ids']],
                   z['randint_calls_high']),
       equal_check(f'{tag}/num_matches_train', co.num_train, z['num_matches_train']),
       feature_check(f'{tag}/conf_matrix_0_to_1', out.conf_matrix_0_to_1, z['conf_matrix_0_to_1']),
       feature_check(f'{tag}/conf_matrix_1_to_0', out.conf_matrix_1_to_0, z['conf_matrix_1_to_0'])]
  valid = co.valid
  c.append(equal_check(f'{tag}/num_fine_windows', valid.sum(), len(z['b_ids'])))
  if not c[-1].passed:
    return c
  for key in ('b_ids', 'i_ids', 'j_ids', 'is_gt_pad'):
    ours = getattr(co, key)[valid]
    c.append(equal_check(f'{tag}/{key}', ours, z[key]))
  pred = valid & ~co.is_gt_pad
  c += [abs_check(f'{tag}/coarse_mkpts0_c', out.keypoints0_c[pred], z['coarse_mkpts0_c'],
                  KEYPOINT_TOL),
        abs_check(f'{tag}/coarse_mkpts1_c', out.keypoints1_c[pred], z['coarse_mkpts1_c'],
                  KEYPOINT_TOL),
        abs_check(f'{tag}/coarse_mconf', co.confidence[pred], z['coarse_mconf'], CONFIDENCE_TOL),
        feature_check(f'{tag}/conf_matrix_fine', fine.conf_matrix[valid], z['conf_matrix_fine']),
        equal_check(f'{tag}/conf_matrix_f_gt', aux['conf_matrix_f_gt'][valid],
                    z['conf_matrix_f_gt'])]
  match = out.match_valid.reshape(-1)
  c.append(equal_check(f'{tag}/n_fine', match.sum(), len(z['m_bids'])))
  if c[-1].passed:
    flat = lambda a: a.reshape((-1,) + a.shape[2:])[match]
    m_bids = np.broadcast_to(co.b_ids[:, None], out.match_valid.shape)
    c += [equal_check(f'{tag}/m_bids', flat(m_bids), z['m_bids']),
          abs_check(f'{tag}/mkpts0_f_train', flat(out.keypoints0_f), z['mkpts0_f_train'],
                    KEYPOINT_TOL),
          abs_check(f'{tag}/mkpts1_f_train', flat(out.keypoints1_f), z['mkpts1_f_train'],
                    KEYPOINT_TOL),
          abs_check(f'{tag}/mconf_f', flat(fine.confidence), z['mconf_f'], CONFIDENCE_TOL),
          feature_check(f'{tag}/sym_epi_dist', terms['sub_distance'][match], z['sym_epi_dist']),
          equal_check(f'{tag}/n_sub_loss_terms', terms['num_sub_terms'], z['n_sub_loss_terms'])]
  c += [rel_check(f'{tag}/{k}', terms[k], z[k], LOSS_RTOL)
        for k in ('loss_c', 'loss_f', 'loss_sub', 'loss')]
  return c + _gradient_checks(tag, grads, stats, z, ref_grads, flips, raw)


def _pretrain_step_checks(fixture_dir, z, ref_grads, compiler_options):
  tag = 'pretrain'
  config = _fixture_config(fixture_dir)
  net = mim.build(config)
  variables = mim.read_weights(fixture_dir / 'xoftr_small_pretrain_random.ckpt', net)
  batch = {'image0_norm': z['image0_norm'][:, 0], 'image1_norm': z['image1_norm'][:, 0],
           'mae_mask0': z['mae_mask0'], 'mae_mask1': z['mae_mask1'],
           'mask0': z['mask0'], 'mask1': z['mask1']}
  batch = objectives.select_arrays(batch, objectives.PRETRAIN_KEYS)
  loss_fn = lambda p, s, b: objectives.pretrain_loss(p, s, b, net, config)
  probe, site_info = make_probe(loss_fn, compiler_options)
  (terms, grads, stats, aux, *_), flips, raw = reconcile_relu_kinks(
      probe, site_info, variables, batch, ref_grads)
  out = aux['output']
  c = [equal_check(f'{tag}/masked_image0', out.masked_image0, z['masked_image0'][:, 0]),
       equal_check(f'{tag}/masked_image1', out.masked_image1, z['masked_image1'][:, 0]),
       equal_check(f'{tag}/target0', aux['target0'], z['target0']),
       equal_check(f'{tag}/target1', aux['target1'], z['target1'])]
  valid = out.valid
  c.append(equal_check(f'{tag}/num_windows', valid.sum(), len(z['b_ids'])))
  if c[-1].passed:
    for key in ('b_ids', 'i_ids', 'j_ids', 'ids_image0', 'ids_image1'):
      c.append(equal_check(f'{tag}/{key}', getattr(out, key)[valid], z[key]))
    c += [feature_check(f'{tag}/pred0', out.pred0[valid], z['pred0']),
          feature_check(f'{tag}/pred1', out.pred1[valid], z['pred1'])]
  c += [rel_check(f'{tag}/{k}', terms[k], z[k], LOSS_RTOL) for k in ('loss0', 'loss1', 'loss')]
  return c + _gradient_checks(tag, grads, stats, z, ref_grads, flips, raw)


_TRAINING_CHECKS = {'train_step.npz': (_train_step_checks, 'train_step_grads.npz'),
                    'pretrain_step.npz': (_pretrain_step_checks, 'pretrain_step_grads.npz')}


def training_checks(fixture_dir, files=TRAINING_FILES, compiler_options: dict | None = None):
  """The training and MIM step parity checks for the fixture files present
  (`compiler_options`: see the module docstring)."""
  fixture_dir = pathlib.Path(fixture_dir)
  checks = []
  for name in files:
    fn, grads_name = _TRAINING_CHECKS[name]
    if (fixture_dir / name).exists():
      with np.load(fixture_dir / name) as z, np.load(fixture_dir / grads_name) as g:
        checks += fn(fixture_dir, z, dict(g), compiler_options)
      # What one step leaves (its programs, the freed compile heap) would sit under the
      # next step's compile: the matching step's ~1.7 GB under the MIM step's peak.
      gc.collect()
      jax.clear_caches()
      runtime.release_compile_memory()
  return checks
