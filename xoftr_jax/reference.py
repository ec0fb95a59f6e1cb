"""Parity checks against golden data from the official PyTorch model.

A fixture directory (`../shared/fixtures/reference` or any other in the same
format) holds the official config (`default_config.json`), weights
(`xoftr_random.ckpt`) and `.npz` files of inputs and every intermediate and
final output (their README documents each array). `inference_checks(dir)`
runs this port on the same inputs through the jitted path and returns one
`Check` per compared quantity; sizes, thresholds and counts are read from the
files. Used by the test suite and by `tools/check_reference.py`.

Tolerances (the project's parity contract): features max|d| <= 1e-4 max|ref| +
1e-5; keypoints 1e-3 px; confidences 1e-4; match sets and ids identical.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from xoftr_jax import checkpoint, config_utils, model as model_lib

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

  def __init__(self, fixture_dir):
    self.dir = pathlib.Path(fixture_dir)
    self.base = config_utils.from_official(json.loads((self.dir / 'default_config.json').read_text()))
    net = model_lib.build(self.base)
    self.variables = checkpoint.read_weights(self.dir / 'xoftr_random.ckpt',
                                             model_lib.variable_shapes(net))
    self._compiled = {}

  def __call__(self, image0, image1, mask0=None, mask1=None, coarse_thr=None, fine_thr=None,
               border_rm=None):
    """NCHW float32 images (as stored) -> (XoFTROutput, intermediates, K)."""
    cfg = self.base.copy_and_resolve_references()
    if coarse_thr is not None:
      cfg.model.match_coarse.thr = float(coarse_thr)
    if fine_thr is not None:
      cfg.model.fine.thr = float(fine_thr)
    if border_rm is not None:
      cfg.model.match_coarse.border_rm = int(border_rm)
    # Enough slots for every possible candidate (L + S), so nothing overflows.
    k = (image0.shape[2] * image0.shape[3] + image1.shape[2] * image1.shape[3]) // 64
    key = (cfg.to_json(), k)
    if key not in self._compiled:
      net = model_lib.build(cfg)
      self._compiled[key] = jax.jit(lambda v, a, b, m0, m1: net.apply(
          v, a, b, m0, m1, max_matches=k, mutable=['intermediates']))
    to_nhwc = lambda x: jnp.asarray(np.asarray(x, np.float32).transpose(0, 2, 3, 1))
    m0 = None if mask0 is None else jnp.asarray(mask0)
    m1 = None if mask1 is None else jnp.asarray(mask1)
    out, state = self._compiled[key](self.variables, to_nhwc(image0), to_nhwc(image1), m0, m1)
    out = jax.tree.map(np.asarray, out)
    inter = jax.tree.map(lambda a: np.asarray(a[0]) if isinstance(a, tuple) else np.asarray(a),
                         state['intermediates'], is_leaf=lambda a: isinstance(a, tuple))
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
  out, it, _ = run(z['image0'], z['image1'], coarse_thr=z['cfg_coarse_thr'], fine_thr=z['cfg_fine_thr'])
  c = [feature_check(f'{tag}/feat_c{n}_loftr', it[f'feat_c{n}_loftr'], z[f'feat_c{n}_loftr'])
       for n in (0, 1)]
  return c + _sim_stats_checks(tag, it['sim_matrix'], z) + _match_checks(tag, out, z)


def _batch_mask_checks(run, z):
  tag = 'batch_mask'
  out, it, _ = run(z['image0'], z['image1'], z['mask0'], z['mask1'],
                   coarse_thr=z['cfg_coarse_thr'], fine_thr=z['cfg_fine_thr'])
  c = [feature_check(f'{tag}/image{n}_norm', _nchw(it[f'image{n}_norm']), z[f'image{n}_norm'])
       for n in (0, 1)]
  c += _sim_stats_checks(tag, it['sim_matrix'], z) + _match_checks(tag, out, z)
  if 'n_coarse_per_pair' in z:
    c.append(equal_check(f'{tag}/n_coarse_per_pair', out.coarse.valid.sum(1), z['n_coarse_per_pair']))
    c.append(equal_check(f'{tag}/n_fine_per_pair', out.valid.sum(1), z['n_fine_per_pair']))
  return c


def _zero_matches_checks(run, z):
  tag = 'zero_matches'
  out, _, _ = run(z['image0'], z['image1'], coarse_thr=z['cfg_coarse_thr'], fine_thr=z['cfg_fine_thr'])
  finite = all(np.all(np.isfinite(a)) for a in jax.tree.leaves(out) if np.issubdtype(a.dtype, np.floating))
  c = [equal_check(f'{tag}/n_coarse', out.coarse.valid.sum(), len(z['b_ids'])),
       equal_check(f'{tag}/n_fine', out.valid.sum(), len(z['mkpts0_f'])),
       Check(f'{tag}/outputs_finite', 0.0, 0.0, finite, 'no NaN/inf in any output')]
  out, _, _ = run(z['image0'], z['image1'], coarse_thr=z['fb_cfg_coarse_thr'],
                  fine_thr=z['fb_cfg_fine_thr'])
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


def inference_checks(fixture_dir, files=INFERENCE_FILES, runner: InferenceRunner | None = None):
  """All inference parity checks for the fixture files present in `fixture_dir`."""
  fixture_dir = pathlib.Path(fixture_dir)
  run = runner or InferenceRunner(fixture_dir)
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
