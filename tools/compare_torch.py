"""Side by side with the official PyTorch XoFTR: match agreement, latency, peak memory.

    python tools/compare_torch.py --official /tmp/xoftr_official \\
        --weights ../shared/fixtures/reference/xoftr_random.ckpt \\
        [--variant float32] [--variant bfloat16:model.compute_dtype=bfloat16] \\
        [--size 512x640] [--pairs 6] [--runs 10] [--warmup 2] [--rounds 2] [--threads 2]

`--official` is a checkout of github.com/OnderT/XoFTR (e.g. `git archive` of the
mirror into /tmp); torch and that code are imported only by this tool's torch
worker (run this script with a Python that has torch; the JAX workers need
only the project). Without `--official` only the JAX variants are compared
(the first one is the reference of the others).

Pairs: the fixture inputs (`infer_*.npz`: small, some of different sizes) and
METU-VisTIR thermal/visible pairs from `../shared/data` resized to `--size`
(H x W). Every implementation/variant runs in its own subprocess so that its
peak RSS is its own; `--rounds` alternates the subprocesses (A B A B ...) so
that load changes on a shared machine hit all of them alike. Latency is the
median over all rounds of `--runs` calls after `--warmup` calls on the first
METU pair; the official model runs in eval mode under `torch.no_grad()` with
`torch.set_num_threads(--threads)`.

Agreement with the reference (official model, else the first variant):
coarse and final match sets are compared by identity (b, i, j) and
(b, i, j, fine token0, token1); `jaccard` = |A n B| / |A u B|; keypoint
differences (px, Euclidean, max over both images) and confidence
differences over the common final matches.
"""
from __future__ import annotations

import argparse
import ast
import json
import pathlib
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO.parent / 'shared'
FIXTURE_INPUTS = ('infer_same_size.npz', 'infer_diff_size.npz', 'infer_batch_mask.npz')


# ----------------------------------------------------------------------------- inputs

def load_pairs(fixtures: pathlib.Path, data: pathlib.Path, size, num_metu: int) -> list[dict]:
  """Image pairs as NCHW float32 `[B, 1, H, W]` arrays (+ optional coarse masks).

  The METU pairs come first (the first one is the timing pair).
  """
  import cv2
  pairs = []
  thermal = sorted((data / 'metu_vistir_samples').glob('*/*/thermal/*.jpg'))
  if num_metu and not thermal:
    raise FileNotFoundError(f'no METU-VisTIR thermal images under {data}/metu_vistir_samples')
  h, w = size
  for path in thermal[:num_metu]:
    visible = path.parents[1] / 'visible' / path.name
    imgs = [cv2.resize(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), (w, h), interpolation=cv2.INTER_AREA)
            for p in (path, visible)]
    a, b = (np.asarray(i, np.float32)[None, None] / np.float32(255) for i in imgs)
    pairs.append({'name': f'metu/{path.parts[-4]}/{path.parts[-3]}/{path.stem}', 'image0': a,
                  'image1': b})
  for name in FIXTURE_INPUTS:
    if (fixtures / name).is_file():
      with np.load(fixtures / name) as z:
        pair = {'name': f'fixture/{name[:-4]}', 'image0': z['image0'], 'image1': z['image1']}
        if 'mask0' in z:
          pair.update(mask0=z['mask0'], mask1=z['mask1'])
      pairs.append(pair)
  return pairs


def parse_overrides(spec: str) -> tuple[str, dict]:
  """'name:key=value,key=value' -> (name, {dotted key: python value})."""
  name, _, rest = spec.partition(':')
  overrides = {}
  for item in filter(None, rest.split(',')):
    key, eq, value = item.partition('=')
    if not eq:
      raise ValueError(f'variant override {item!r} is not key=value')
    try:
      overrides[key] = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      overrides[key] = value
  return name, overrides


# ----------------------------------------------------------------------------- workers

def _time_calls(fn, warmup: int, runs: int) -> list[float]:
  for _ in range(warmup):
    fn()
  times = []
  for _ in range(runs):
    t0 = time.perf_counter()
    fn()
    times.append(time.perf_counter() - t0)
  return times


def _rss_mib() -> float:
  with open('/proc/self/status') as f:
    for line in f:
      if line.startswith('VmRSS:'):
        return int(line.split()[1]) / 1024
  return float('nan')


def jax_worker(job: dict) -> dict:
  import jax
  import jax.numpy as jnp
  from xoftr_jax import checkpoint, config_utils, model as model_lib

  config = config_utils.load_config(job['config'])
  for key, value in job['overrides'].items():
    node = config
    *parents, leaf = key.split('.')
    for p in parents:
      node = node[p]
    if leaf not in node:
      raise ValueError(f'unknown config key {key}')
    node[leaf] = type(node[leaf])(value) if isinstance(node[leaf], (int, float)) else value
  net = model_lib.build(config)
  variables = checkpoint.read_weights(job['weights'], model_lib.variable_shapes(net))
  rss_loaded = _rss_mib()
  fwd = jax.jit(lambda v, a, b, m0, m1: net.apply(v, a, b, m0, m1),
                compiler_options={} if job['plain_xla'] else model_lib.compiler_options())
  compiled = {}

  def run(pair):
    args = [jnp.asarray(pair[k].transpose(0, 2, 3, 1)) for k in ('image0', 'image1')]
    args += [None, None] if 'mask0' not in pair else [jnp.asarray(pair['mask0']),
                                                       jnp.asarray(pair['mask1'])]
    key = tuple(None if a is None else a.shape for a in args)
    if key not in compiled:
      t0 = time.perf_counter()
      compiled[key] = (fwd.lower(variables, *args).compile(), time.perf_counter() - t0)
      model_lib.release_compile_memory()   # as the API does
    fn = compiled[key][0]
    return (lambda: jax.block_until_ready(fn(variables, *args))), compiled[key][1]

  results = []
  for n, pair in enumerate(job['pairs']):
    call, compile_s = run(pair)
    out = jax.tree.map(np.asarray, call())
    b, k = out.valid.shape
    bk = np.repeat(np.arange(b), k).reshape(b, k)
    cv, fv = out.coarse.valid, out.valid
    tok0, tok1 = out.fine.token0.reshape(b, k), out.fine.token1.reshape(b, k)
    res = {'name': pair['name'], 'compile_s': compile_s,
           'coarse': np.stack([bk[cv], out.coarse.i_ids[cv], out.coarse.j_ids[cv]], -1).tolist(),
           'final': np.stack([bk[fv], out.coarse.i_ids[fv], out.coarse.j_ids[fv], tok0[fv], tok1[fv]],
                             -1).tolist(),
           'kpts0': out.keypoints0[fv].tolist(), 'kpts1': out.keypoints1[fv].tolist(),
           'conf': out.confidence[fv].tolist(), 'num_overflow': out.coarse.num_overflow.tolist()}
    if n == 0:
      res['times'] = _time_calls(call, job['warmup'], job['runs'])
    results.append(res)
  return {'impl': 'jax', 'device': str(jax.devices()[0]), 'pairs': results,
          'rss_loaded_mib': rss_loaded}


def torch_worker(job: dict) -> dict:
  import torch
  sys.path.insert(0, job['official'])
  from src.config.default import get_cfg_defaults   # the official code
  from src.xoftr import XoFTR

  def lower(node):
    return {k.lower(): lower(v) for k, v in node.items()} if isinstance(node, dict) else node

  torch.set_num_threads(job['threads'])
  config = lower(get_cfg_defaults(inference=True))['xoftr']
  model = XoFTR(config).eval()
  state = torch.load(job['weights'], map_location='cpu')['state_dict']
  model.load_state_dict(state)
  rss_loaded = _rss_mib()
  thr = config['fine']['thr']

  results = []
  for n, pair in enumerate(job['pairs']):
    data = {k: torch.from_numpy(np.asarray(pair[k])) for k in ('image0', 'image1', 'mask0', 'mask1')
            if k in pair}

    def call():
      d = dict(data)
      with torch.no_grad():
        model(d)
      return d

    d = call()
    coarse = torch.stack([d['b_ids'], d['i_ids'], d['j_ids']], -1).numpy()
    final = np.zeros((0, 5), np.int64)
    if len(coarse):
      # The kept windows and tokens, as the official get_fine_sub_match finds them
      # (its in-place fallback is already applied to the stored conf_matrix_fine).
      conf = d['conf_matrix_fine']
      mask = (conf > thr) & (conf == conf.amax(dim=(1, 2), keepdim=True))
      mask_v, all_j = mask.max(dim=2)
      win, tok0 = torch.where(mask_v)
      tok1 = all_j[win, tok0]
      keep = conf[win, tok0, tok1] != 0
      win, tok0, tok1 = win[keep].numpy(), tok0[keep].numpy(), tok1[keep].numpy()
      final = np.concatenate([coarse[win], tok0[:, None], tok1[:, None]], -1)
    if len(final) != len(d['mkpts0_f']):
      raise RuntimeError(f"{pair['name']}: recovered {len(final)} final ids for "
                         f"{len(d['mkpts0_f'])} official matches")
    res = {'name': pair['name'], 'coarse': coarse.tolist(), 'final': final.tolist(),
           'kpts0': d['mkpts0_f'].numpy().tolist(), 'kpts1': d['mkpts1_f'].numpy().tolist(),
           'conf': d['mconf_f'].numpy().tolist()}
    if n == 0:
      res['times'] = _time_calls(call, job['warmup'], job['runs'])
    results.append(res)
  return {'impl': 'torch', 'device': f'cpu, torch {torch.__version__}, {job["threads"]} threads',
          'pairs': results, 'rss_loaded_mib': rss_loaded}


def worker_main(kind: str, job_path: str, out_path: str) -> int:
  job = json.loads(pathlib.Path(job_path).read_text())
  with np.load(job['pairs_npz']) as z:
    pairs = []
    for n, name in enumerate(job['pair_names']):
      pair = {'name': name}
      pair.update({k: z[f'{n}/{k}'] for k in ('image0', 'image1', 'mask0', 'mask1')
                   if f'{n}/{k}' in z})
      pairs.append(pair)
  job['pairs'] = pairs
  result = (torch_worker if kind == 'torch' else jax_worker)(job)
  result['peak_rss_mib'] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
  pathlib.Path(out_path).write_text(json.dumps(result))
  return 0


# ----------------------------------------------------------------------------- agreement

def agreement(ours: dict, ref: dict) -> dict:
  """Match-set agreement of one pair's results with a reference's."""
  out = {}
  for level in ('coarse', 'final'):
    a, b = set(map(tuple, ours[level])), set(map(tuple, ref[level]))
    out[level] = (len(a), len(b), len(a & b), len(a & b) / max(len(a | b), 1))
  index = {tuple(m): n for n, m in enumerate(ref['final'])}
  common = [(n, index[tuple(m)]) for n, m in enumerate(ours['final']) if tuple(m) in index]
  if common:
    o, r = map(np.asarray, zip(*common))
    kp = lambda res, idx: np.stack([np.asarray(res['kpts0'])[idx], np.asarray(res['kpts1'])[idx]])
    dist = np.linalg.norm(kp(ours, o) - kp(ref, r), axis=-1).max(axis=0)
    dconf = np.abs(np.asarray(ours['conf'])[o] - np.asarray(ref['conf'])[r])
    out.update(kpt_max=float(dist.max()), kpt_median=float(np.median(dist)),
               conf_max=float(dconf.max()))
  return out


def summarize(ours_pairs, ref_pairs) -> dict:
  """Agreement over all pairs: totals of the per-pair counts, worst keypoint/confidence diffs."""
  rows = [agreement(o, r) for o, r in zip(ours_pairs, ref_pairs)]
  tot = {}
  for level in ('coarse', 'final'):
    n_ours, n_ref, n_common = (sum(r[level][i] for r in rows) for i in range(3))
    union = n_ours + n_ref - n_common
    tot[level] = {'ours': n_ours, 'ref': n_ref, 'common': n_common,
                  'jaccard': n_common / max(union, 1),
                  'identical_pairs': sum(r[level][3] == 1.0 for r in rows)}
  for key in ('kpt_max', 'conf_max'):
    vals = [r[key] for r in rows if key in r]
    tot[key] = max(vals) if vals else float('nan')
  meds = [r['kpt_median'] for r in rows if 'kpt_median' in r]
  tot['kpt_median'] = float(np.median(meds)) if meds else float('nan')
  tot['per_pair'] = rows
  return tot


# ----------------------------------------------------------------------------- driver

def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--official', help='checkout of the official XoFTR repository (omit: JAX only)')
  parser.add_argument('--weights', default=str(SHARED / 'fixtures/reference/xoftr_random.ckpt'))
  parser.add_argument('--config', default='xoftr_default')
  parser.add_argument('--variant', action='append',
                      help="JAX variant 'name[:key=value,...]' (config overrides); repeatable; "
                      "default: float32 and bfloat16")
  parser.add_argument('--size', default='512x640', help='HxW of the METU pairs')
  parser.add_argument('--pairs', type=int, default=6, help='number of METU pairs')
  parser.add_argument('--fixtures', default=str(SHARED / 'fixtures/reference'))
  parser.add_argument('--data', default=str(SHARED / 'data'))
  parser.add_argument('--runs', type=int, default=10)
  parser.add_argument('--warmup', type=int, default=2)
  parser.add_argument('--rounds', type=int, default=2)
  parser.add_argument('--threads', type=int, default=2, help='torch threads')
  parser.add_argument('--plain-xla', action='store_true',
                      help="JAX without the model's XLA compiler options (model.compiler_options)")
  parser.add_argument('--torch-python', default=sys.executable,
                      help='Python with torch for the official worker (default: this one)')
  parser.add_argument('--json', help='write all results here')
  parser.add_argument('--worker', nargs=3, help=argparse.SUPPRESS)   # internal: kind job out
  args = parser.parse_args(argv)
  if args.worker:
    return worker_main(*args.worker)

  size = tuple(map(int, args.size.split('x')))
  pairs = load_pairs(pathlib.Path(args.fixtures), pathlib.Path(args.data), size, args.pairs)
  if not pairs:
    raise SystemExit('no image pairs found (give --fixtures / --data)')
  variants = [parse_overrides(v) for v in (args.variant or
                                           ['float32', 'bfloat16:model.compute_dtype=bfloat16'])]
  impls = ([('official', 'torch', {})] if args.official else []) + [
      (name, 'jax', ov) for name, ov in variants]
  tmp = pathlib.Path(tempfile.mkdtemp(prefix='compare_torch_'))
  arrays = {f'{n}/{k}': v for n, p in enumerate(pairs) for k, v in p.items() if k != 'name'}
  np.savez(tmp / 'pairs.npz', **arrays)
  results = {name: [] for name, _, _ in impls}
  for rnd in range(args.rounds):
    for name, kind, overrides in impls:
      job = {'pairs_npz': str(tmp / 'pairs.npz'), 'pair_names': [p['name'] for p in pairs],
             'weights': args.weights, 'config': args.config, 'overrides': overrides,
             'official': args.official, 'threads': args.threads, 'runs': args.runs,
             'warmup': args.warmup, 'plain_xla': args.plain_xla}
      (tmp / 'job.json').write_text(json.dumps(job))
      python = args.torch_python if kind == 'torch' else sys.executable
      print(f'round {rnd + 1}/{args.rounds}: {name} ...', file=sys.stderr, flush=True)
      subprocess.run([python, __file__, '--worker', kind, str(tmp / 'job.json'), str(tmp / 'out.json')],
                     check=True)
      results[name].append(json.loads((tmp / 'out.json').read_text()))

  ref_name = impls[0][0]
  timing_pair = pairs[0]
  h, w = timing_pair['image0'].shape[2:]
  print(f'\n{len(pairs)} pairs; timing pair {timing_pair["name"]} ({h}x{w} HxW, batch 1), '
        f'{args.runs} runs after {args.warmup} warm-ups x {args.rounds} rounds')
  print(f"{'impl':>10s} {'median s':>9s} {'min s':>7s} {'max s':>7s} {'round medians':>20s} "
        f"{'ratio':>6s} {'compile s':>9s} {'peak RSS MiB':>12s} {'RSS loaded':>10s}  device")
  summary = {'pairs': [p['name'] for p in pairs], 'impls': {}}
  ref_median = None
  for name, kind, _ in impls:
    rounds = results[name]
    times = [t for r in rounds for t in r['pairs'][0]['times']]
    med = statistics.median(times)
    ref_median = ref_median or med
    round_meds = ' '.join(f"{statistics.median(r['pairs'][0]['times']):.2f}" for r in rounds)
    compile_s = rounds[-1]['pairs'][0].get('compile_s', float('nan'))
    peak = max(r['peak_rss_mib'] for r in rounds)
    print(f"{name:>10s} {med:9.3f} {min(times):7.3f} {max(times):7.3f} {round_meds:>20s} "
          f"{med / ref_median:6.2f} {compile_s:9.2f} {peak:12.0f} "
          f"{rounds[-1]['rss_loaded_mib']:10.0f}  {rounds[-1]['device']}")
    summary['impls'][name] = {'median_s': med, 'times': times, 'ratio': med / ref_median,
                              'compile_s': compile_s, 'peak_rss_mib': peak,
                              'device': rounds[-1]['device']}
  print(f'\nagreement with {ref_name} (all {len(pairs)} pairs):')
  print(f"{'impl':>10s} {'coarse ours/ref/common':>24s} {'jaccard':>7s} {'final ours/ref/common':>23s} "
        f"{'jaccard':>7s} {'same sets':>9s} {'kpt max px':>10s} {'kpt med':>8s} {'conf max':>8s}")
  for name, _, _ in impls[1:]:
    s = summarize(results[name][-1]['pairs'], results[ref_name][-1]['pairs'])
    c, f = s['coarse'], s['final']
    print(f"{name:>10s} {c['ours']:>8d}/{c['ref']}/{c['common']:<8d} {c['jaccard']:7.4f} "
          f"{f['ours']:>7d}/{f['ref']}/{f['common']:<8d} {f['jaccard']:7.4f} "
          f"{f['identical_pairs']:>4d}/{len(pairs):<4d} {s['kpt_max']:10.2e} {s['kpt_median']:8.1e} "
          f"{s['conf_max']:8.1e}")
    summary['impls'][name]['agreement'] = s
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(summary, indent=1))
  return 0


if __name__ == '__main__':
  sys.exit(main())
