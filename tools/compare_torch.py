"""Side by side with the official PyTorch XoFTR: match agreement, latency, peak memory.

    python tools/compare_torch.py --official /tmp/xoftr_official \\
        --weights ../shared/fixtures/reference/xoftr_random.ckpt \\
        [--variant float32] [--variant bf16:model.matmul_dtype=bfloat16] \\
        [--size 512x640] [--pairs 6] [--runs 10] [--warmup 2] [--threads 2] \\
        [--baseline before=/tmp/base]

`--official` is a checkout of github.com/OnderT/XoFTR (e.g. `git archive` of the
mirror into /tmp); torch and that code are imported only by this tool's torch
worker (`--torch-python`: a Python with torch; the JAX workers need only the
project). Without `--official` only the JAX variants are compared (the first
one is the reference of the others). A variant is `name[:key=value,...]`,
config overrides. `--baseline NAME=DIR` adds the default configuration with the
model code of another checkout of this project (`git worktree add DIR <commit>`):
a change timed side by side with the code before it, in the same rounds.

Pairs: METU-VisTIR thermal/visible pairs from `../shared/data` resized to
`--size` (H x W; the first is the timing pair) and the fixture inputs
(`infer_*.npz`: small, some of different sizes, one batch of two padded pairs);
`--batch N` repeats the timing pair over a batch of N (throughput: N / median).
Every implementation/variant is a persistent subprocess (its peak RSS is its
own, compilation included): each loads, matches every pair, warms up, then
the timed calls on the timing pair are INTERLEAVED, one call per worker in
rotating order, so that load changes on a shared machine hit all of them
alike. Reported: median, min, max; ratios of medians, of minima (the least
disturbed runs) and the median of per-round ratios. The official model runs
in eval mode under `torch.no_grad()` with `torch.set_num_threads(--threads)`.

Agreement with the reference (official model, else the first variant):
coarse and final match sets are compared by identity (b, i, j) and
(b, i, j, fine token0, token1); `jaccard` = |A n B| / |A u B|; keypoint
differences (px, Euclidean, max over both images) and confidence
differences over the common final matches; pairs whose coarse candidates
overflowed `max_matches` are listed.

Training (`--training`): one training step and one MIM step replayed side by side,
by default in float64 (the official model `.to(torch.float64)` and its inputs; the
port with `jax_enable_x64` and every parameter and float input cast), from the
inputs, weights and recorded random draws of a fixture directory (`--fixtures`:
`train_step.npz`, `pretrain_step.npz`, the two small checkpoints; any directory of
that format, nothing is hard-coded). Per gradient tensor it reports
`max|d| / max|ref|` (PyTorch names and layouts; target `--training-rtol`, 1e-6),
the loss terms, the coarse ground truth and the fine-stage windows, and exits 1
on any miss. In float64 no ReLU input is within rounding of 0, so no
reconciliation is involved: this checks the backward pass itself.

    python tools/compare_torch.py --training --official /tmp/xoftr_official \
        --torch-python /tmp/torchvenv/bin/python [--fixtures DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
  sys.path.insert(0, str(REPO))   # xoftr_testing (the parity harness; not installed)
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
  from xoftr_jax import config_utils
  name, _, rest = spec.partition(':')
  return name, dict(map(config_utils.parse_override, filter(None, rest.split(','))))


def timed_compile(lowered, options: dict):
  """-> (compiled, wall s, process CPU s) of `lowered.compile(compiler_options=options)`.

  CPU seconds count every thread of the process (XLA may compile in parallel)
  and, unlike wall seconds, little of a background load."""
  t0, c0 = time.perf_counter(), time.process_time()
  compiled = lowered.compile(compiler_options=options)
  return compiled, time.perf_counter() - t0, time.process_time() - c0


def kernel_count(compiled) -> int:
  """Fusion instructions in the optimised HLO (each one a generated kernel on CPU)."""
  return sum(' fusion(' in line for line in compiled.as_text().splitlines())


def compare_compiles(lowered, variants, args: tuple, calls: int, first: int = 0) -> list[dict]:
  """XLA option variants of one program side by side in this process.

  `variants`: [(name, compiler options)]. Each is compiled from the same
  `lowered` (in rotated order starting at `first`: a process's first compile
  pays one-time costs), run once on `args` and compared with the first variant
  (`max_abs_diff` over every output), then `calls` calls are timed interleaved,
  the order rotating by round. -> one row per variant: compile wall and CPU s,
  kernels, the call walls and CPU s."""
  import jax
  jax.jit(lambda x: x + 1)(np.float32(0)).block_until_ready()   # the backend's one-time set-up
  order = [(first + i) % len(variants) for i in range(len(variants))]
  compiled, rows = {}, {}
  for i in order:
    compiled[i], wall, cpu = timed_compile(lowered, variants[i][1])
    rows[i] = {'variant': variants[i][0], 'options': variants[i][1], 'compile_s': wall,
               'compile_cpu_s': cpu, 'kernels': kernel_count(compiled[i]), 'walls': [], 'cpus': []}
  outs = {i: jax.tree.map(np.asarray, compiled[i](*args)) for i in order}
  for i in order:
    diffs = jax.tree.map(lambda a, b: float(np.max(np.abs(a.astype(np.float64) - b), initial=0)),
                         outs[i], outs[0])
    rows[i]['max_abs_diff'] = max(jax.tree.leaves(diffs))
  for r in range(calls):
    for i in order[r % len(order):] + order[:r % len(order)]:
      t0, c0 = time.perf_counter(), time.process_time()
      jax.block_until_ready(compiled[i](*args))
      rows[i]['walls'].append(time.perf_counter() - t0)
      rows[i]['cpus'].append(time.process_time() - c0)
  return [rows[i] for i in range(len(variants))]


def print_compile_table(rounds: list[list[dict]]) -> None:
  """The `compare_compiles` rows of several rounds: compile medians over the rounds
  (CPU ratio to the first variant), call time ratios to the first variant (median
  of the per-call ratios of the same round), the largest output difference."""
  print(f"{'variant':>12s} {'compile s':>9s} {'cpu s':>7s} {'ratio':>6s} {'kernels':>7s} "
        f"{'call s':>7s} {'call ratio':>10s} {'cpu ratio':>9s} {'max|d|':>8s}  options")
  ref = [rows[0] for rows in rounds]
  for k in range(len(rounds[0])):
    rows = [r[k] for r in rounds]
    med = lambda key, rs=rows: statistics.median(x[key] for x in rs)
    paired = lambda key, rs=rows: statistics.median(a / b for x, y in zip(rs, ref)
                                                    for a, b in zip(x[key], y[key]))
    print(f"{rows[0]['variant']:>12s} {med('compile_s'):9.1f} {med('compile_cpu_s'):7.1f} "
          f"{med('compile_cpu_s') / med('compile_cpu_s', ref):6.2f} {rows[0]['kernels']:7d} "
          f"{statistics.median(t for x in rows for t in x['walls']):7.3f} {paired('walls'):10.3f} "
          f"{paired('cpus'):9.3f} {max(x['max_abs_diff'] for x in rows):8.1e}  {rows[0]['options']}")


# ----------------------------------------------------------------------------- workers

def _import_checkout(repo: pathlib.Path) -> None:
  """Makes `import xoftr_jax` load `repo`'s package, with `repo/configs` as
  `xoftr_jax.configs` (the layout an install gives)."""
  import importlib.util
  sys.path.insert(0, str(repo))
  configs = repo / 'configs'
  if (configs / '__init__.py').is_file() and not (repo / 'xoftr_jax' / 'configs').is_dir():
    spec = importlib.util.spec_from_file_location('xoftr_jax.configs', configs / '__init__.py',
                                                  submodule_search_locations=[str(configs)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)


def jax_worker(job: dict) -> dict:
  if job.get('repo'):   # --baseline: the model code of another checkout
    _import_checkout(pathlib.Path(job['repo']))
  import jax
  import jax.numpy as jnp
  from xoftr_jax import checkpoint, config_utils, model as model_lib, runtime

  config = config_utils.apply_overrides(config_utils.load_config(job['config']), job['overrides'])
  net = model_lib.build(config)
  variables = checkpoint.read_weights(job['weights'], model_lib.variable_shapes(net))
  rss_loaded = _status_mib('VmRSS')
  fwd = jax.jit(lambda v, a, b, m0, m1: net.apply(v, a, b, m0, m1),
                compiler_options={} if job['plain_xla'] else runtime.compiler_options())
  compiled = {}

  def run(pair):
    args = [jnp.asarray(pair[k].transpose(0, 2, 3, 1)) for k in ('image0', 'image1')]
    args += [None, None] if 'mask0' not in pair else [jnp.asarray(pair['mask0']),
                                                       jnp.asarray(pair['mask1'])]
    key = tuple(None if a is None else a.shape for a in args)
    if key not in compiled:
      t0 = time.perf_counter()
      compiled[key] = (fwd.lower(variables, *args).compile(), time.perf_counter() - t0)
      runtime.release_compile_memory()   # as the API does
    fn = compiled[key][0]
    return (lambda: jax.block_until_ready(fn(variables, *args))), compiled[key][1]

  results, timed = [], None
  for pair in job['pairs']:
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
    results.append(res)
    timed = timed or call
  return {'impl': 'jax', 'device': str(jax.devices()[0]), 'pairs': results,
          'rss_loaded_mib': rss_loaded}, timed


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
  rss_loaded = _status_mib('VmRSS')
  thr = config['fine']['thr']

  results, timed = [], None
  for pair in job['pairs']:
    data = {k: torch.from_numpy(np.asarray(pair[k])) for k in ('image0', 'image1', 'mask0', 'mask1')
            if k in pair}

    def call(data=data):   # bound now: the timed call is the first pair's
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
    results.append(res)
    timed = timed or call
  return {'impl': 'torch', 'device': f'cpu, torch {torch.__version__}, {job["threads"]} threads',
          'pairs': results, 'rss_loaded_mib': rss_loaded}, timed


def worker_main(kind: str, job_path: str, out_path: str) -> int:
  job = json.loads(pathlib.Path(job_path).read_text())
  if kind == 'training':
    return training_torch_worker(job, out_path)
  with np.load(job['pairs_npz']) as z:
    pairs = []
    for n, name in enumerate(job['pair_names']):
      pair = {'name': name}
      pair.update({k: z[f'{n}/{k}'] for k in ('image0', 'image1', 'mask0', 'mask1')
                   if f'{n}/{k}' in z})
      pairs.append(pair)
  job['pairs'] = pairs
  result, timed = (torch_worker if kind == 'torch' else jax_worker)(job)
  return serve(timed, result, out_path, job['warmup'])   # timed calls of the first pair


# ----------------------------------------------------------------------------- interleaved timing
#
# Every implementation is a persistent worker subprocess (`--worker KIND JOB OUT` of the
# calling tool): it sets itself up, warms up, says 'ready', then makes one timed call per
# 'run' line. The driver starts the workers one after the other (no overlapping compiles)
# and sends 'run' to each in rotating order, so that load changes on a shared machine hit
# all of them alike (tools/benchmark_train.py uses the same machinery).

def _status_mib(field: str) -> float:
  with open('/proc/self/status') as f:
    for line in f:
      if line.startswith(field + ':'):
        return int(line.split()[1]) / 1024
  return float('nan')


def pin_cpus(threads: int) -> list[int]:
  """Keeps this process (and the thread pools it starts later) on `threads` CPUs, the
  same ones for every worker; call it before importing torch or jax."""
  cpus = sorted(os.sched_getaffinity(0))[:threads]
  os.sched_setaffinity(0, cpus)
  return cpus


def serve(timed, result: dict, out_path: str, warmup: int) -> int:
  """The worker's side: `warmup` calls, 'ready', then one timed call per 'run' line on
  stdin (its seconds printed) until any other line. `result` is written to `out_path` as
  JSON with `peak_rss_mib` (the whole process: set-up, compilation, every call) and
  `calls_peak_rss_mib` (the peak while the timed calls ran; NaN where the kernel refuses
  to reset the high-water mark)."""
  # The worker's xoftr_jax (with --baseline, that checkout's): it has reset_peak_rss from #18 on.
  from xoftr_jax import runtime
  for _ in range(warmup):
    timed()
  peak = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, _status_mib('VmHWM'))
  exact = runtime.reset_peak_rss()
  print('ready', flush=True)
  for line in sys.stdin:
    if line.strip() != 'run':
      break
    t0 = time.perf_counter()
    timed()
    print(time.perf_counter() - t0, flush=True)
  result['peak_rss_mib'] = max(peak, _status_mib('VmHWM'))
  result['calls_peak_rss_mib'] = _status_mib('VmHWM') if exact else float('nan')
  pathlib.Path(out_path).write_text(json.dumps(result))
  return 0


def start_workers(specs, tmp: pathlib.Path, script: str) -> dict:
  """`specs`: [(name, python, kind, job dict)] -> {name: worker process}, each ready.
  Started one after the other; worker `name` writes its result to `tmp/name.out.json`."""
  workers = {}
  for name, python, kind, job in specs:
    (tmp / f'{name}.job.json').write_text(json.dumps(job))
    print(f'{name}: setting up and warming up ...', file=sys.stderr, flush=True)
    proc = subprocess.Popen([python, script, '--worker', kind, str(tmp / f'{name}.job.json'),
                             str(tmp / f'{name}.out.json')], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    if proc.stdout.readline().strip() != 'ready':
      raise SystemExit(f'the {name} worker failed (see its messages above)')
    workers[name] = proc
  return workers


def interleaved_times(workers: dict, runs: int, pause_s: float = 0.3) -> dict:
  """`runs` timed calls of every worker, one call per worker per round in rotating
  order -> {name: [seconds]}."""
  import tqdm   # pylint: disable=import-outside-toplevel (the torch worker does without it)
  times = {name: [] for name in workers}
  names = list(workers)
  for n in tqdm.trange(runs, desc='interleaved timed runs', file=sys.stderr):
    for name in names[n % len(names):] + names[:n % len(names)]:   # rotating order
      time.sleep(pause_s)   # let the previous worker's spinning threads settle
      workers[name].stdin.write('run\n')
      workers[name].stdin.flush()
      times[name].append(float(workers[name].stdout.readline()))
  return times


def stop_workers(workers: dict, tmp: pathlib.Path) -> dict:
  """Ends every worker -> {name: its result}."""
  results = {}
  for name, proc in workers.items():
    proc.stdin.write('quit\n')
    proc.stdin.close()
    if proc.wait():
      raise SystemExit(f'the {name} worker exited with status {proc.returncode}')
    results[name] = json.loads((tmp / f'{name}.out.json').read_text())
  return results


def timing_ratios(t: list, ref: list) -> dict:
  """Median, min, max of `t` and its ratios to `ref`: of medians, of minima (the least
  disturbed runs) and the median of per-round ratios (same round, same load)."""
  return {'median_s': statistics.median(t), 'min_s': min(t), 'max_s': max(t), 'times': t,
          'ratio': statistics.median(t) / statistics.median(ref), 'min_ratio': min(t) / min(ref),
          'paired_ratio': statistics.median(a / b for a, b in zip(t, ref))}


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


# ----------------------------------------------------------------------------- training replay

MATCHING_INPUTS = ('image0', 'image1', 'mask0', 'mask1', 'scale0', 'scale1', 'depth0', 'depth1',
                   'K0', 'K1', 'T_0to1', 'T_1to0')
PRETRAIN_INPUTS = ('image0', 'image1', 'image0_norm', 'image1_norm', 'mask0', 'mask1',
                   'mae_mask0', 'mae_mask1')
TRAINING_RTOL = 1e-6      # per-tensor max|d| / max|ref| of the float64 replay


def _official_import(official: str):
  if official not in sys.path:
    sys.path.insert(0, official)


def _torch_inputs(arrays: dict, keys, dtype):
  """Fixture arrays -> torch tensors (floats in `dtype`, bools and ints as they are)."""
  import torch
  out = {}
  for k in keys:
    if k in arrays:
      t = torch.from_numpy(np.ascontiguousarray(arrays[k]))
      out[k] = t.to(dtype) if t.is_floating_point() else t
  return out


def _supervision_config(config: dict) -> dict:
  """The upper-case yacs keys the official supervision reads."""
  x = config['xoftr']
  return {'XOFTR': {'RESOLUTION': list(x['resolution']), 'FINE_WINDOW_SIZE': x['fine_window_size']}}


def official_matching_model(official: str, config: dict, state_dict: dict, dtype):
  """The official XoFTR in train mode with `state_dict` in `dtype`, its loss and the
  supervision's config node. config: the lower-cased full config (`small_config.json`)."""
  _official_import(official)
  from src.losses.xoftr_loss import XoFTRLoss           # the official code
  from src.xoftr import XoFTR
  model = XoFTR(config['xoftr'])
  model.load_state_dict(dict(state_dict))
  model.to(dtype).train()
  return model, XoFTRLoss(config), _supervision_config(config)


def official_matching_data(arrays: dict, dtype) -> dict:
  """Fixture-format inputs (NCHW images, coarse masks, depth, intrinsics, poses,
  scales) as the official batch dict."""
  data = _torch_inputs(arrays, MATCHING_INPUTS, dtype)
  data.update(dataset_name=['MegaDepth'], pair_names=[('a', 'b')] * data['image0'].shape[0])
  return data


def official_matching_forward(model, loss_fn, spv_cfg, data: dict) -> None:
  """`PL_XoFTR._trainval_inference` on `data` (in place): coarse supervision, the
  model, fine supervision, the loss (`data['loss']`)."""
  from src.xoftr.utils.supervision import compute_supervision_coarse, compute_supervision_fine
  compute_supervision_coarse(data, spv_cfg)
  model(data)
  compute_supervision_fine(data, spv_cfg)
  loss_fn(data)


def official_matching_step(official: str, config: dict, state_dict: dict, arrays: dict, dtype,
                           draws=None):
  """One official training step: `PL_XoFTR._trainval_inference`, then `loss.backward()`.

  config: the lower-cased full config (`small_config.json`); state_dict: the
  checkpoint's; arrays: fixture-format inputs (NCHW images, coarse masks, depth,
  intrinsics, poses, scales); dtype: torch dtype of the model and the float inputs.
  draws: `[(high, indices), ...]` replacing the `torch.randint` calls of the coarse
  sampling in order (each `high` is checked); None: torch's own draws.
  Returns (data dict after the step, {parameter name: grad as numpy}, [(high, draw)]).
  """
  import torch
  model, loss_fn, spv_cfg = official_matching_model(official, config, state_dict, dtype)
  data = official_matching_data(arrays, dtype)
  recorded, queue, randint = [], list(draws or []), torch.randint

  def replay(high, size, **kwargs):
    if draws is None:
      out = randint(high, size, **kwargs)
    else:
      want_high, idx = queue.pop(0)
      if int(want_high) != int(high):
        raise RuntimeError(f'torch.randint(high={high}) where the recorded draw has high={want_high}')
      out = torch.as_tensor(np.asarray(idx), dtype=torch.int64)
    recorded.append((int(high), out.clone().numpy()))
    return out

  torch.randint = replay   # called by the coarse sampling only
  try:
    official_matching_forward(model, loss_fn, spv_cfg, data)
  finally:
    torch.randint = randint
  grads = _official_backward(model, data)
  data['sym_epi_dist'] = _official_sym_epi_dist(loss_fn, data)
  return data, grads, recorded


def _official_backward(model, data: dict) -> dict:
  """`data['loss'].backward()` -> {parameter name: grad (0 where None)}; records in `data`
  the parameters without a gradient and the BatchNorm running statistics after the step."""
  import torch
  data['loss'].backward()
  data['grad_none_keys'] = [n for n, p in model.named_parameters() if p.grad is None]
  data['bn_after'] = {f'{name}.{k}': v.detach().numpy()
                      for name, m in model.named_modules() if isinstance(m, torch.nn.BatchNorm2d)
                      for k, v in (('running_mean', m.running_mean), ('running_var', m.running_var),
                                   ('num_batches_tracked', m.num_batches_tracked))}
  return {n: (p.grad if p.grad is not None else torch.zeros_like(p)).detach().numpy()
          for n, p in model.named_parameters()}


def _official_sym_epi_dist(loss_fn, data):
  from kornia.geometry.epipolar import numeric
  with __import__('torch').no_grad():
    t = data['T_0to1']
    e = numeric.cross_product_matrix(t[:, :3, 3]) @ t[:, :3, :3]
    b = data['m_bids']
    return loss_fn._symmetric_epipolar_distance(   # pylint: disable=protected-access
        data['mkpts0_f_train'], data['mkpts1_f_train'], e[b], data['K0'][b], data['K1'][b]).numpy()


def official_pretrain_model(official: str, config: dict, state_dict: dict, dtype):
  """The official XoFTR_Pretrain in train mode with `state_dict` in `dtype`, and its loss."""
  _official_import(official)
  from src.losses.xoftr_loss_pretrain import XoFTRLossPretrain   # the official code
  from src.xoftr import XoFTR_Pretrain
  model = XoFTR_Pretrain(config['xoftr'])
  model.load_state_dict(dict(state_dict))
  model.to(dtype).train()
  return model, XoFTRLossPretrain(config)


def official_pretrain_forward(model, loss_fn, data: dict) -> None:
  """`PL_XoFTR_Pretrain._trainval_inference` with the MAE masks given (in place)."""
  from src.utils.pretrain_utils import get_target
  model(data)
  get_target(data)
  loss_fn(data)


def official_pretrain_step(official: str, config: dict, state_dict: dict, arrays: dict, dtype):
  """One official MIM step (`PL_XoFTR_Pretrain._trainval_inference` with the MAE masks
  given), then `loss.backward()`. Returns (data dict, {parameter name: grad})."""
  model, loss_fn = official_pretrain_model(official, config, state_dict, dtype)
  data = _torch_inputs(arrays, PRETRAIN_INPUTS, dtype)
  official_pretrain_forward(model, loss_fn, data)
  return data, _official_backward(model, data)


def _recorded_draws(z) -> list:
  """The fixture's torch.randint calls as (high, indices), in call order."""
  highs = [int(h) for h in z['randint_calls_high']]
  draws = [z['gt_pad_indices']]
  if len(highs) == 2:
    draws.insert(0, z['pred_indices'])
  return list(zip(highs[-len(draws):], draws))


def official_state_dict(path) -> dict:
  """A fixture checkpoint's state dict (torch tensors), the `matcher.` prefix stripped."""
  import torch
  return {k[len('matcher.'):] if k.startswith('matcher.') else k: v
          for k, v in torch.load(path, map_location='cpu')['state_dict'].items()}


def port_training_batch(arrays: dict, objective: str) -> dict:
  """A fixture's inputs (`train_step.npz` / `pretrain_step.npz`) as the port's batch
  (images `[B, H, W]`, numpy)."""
  from xoftr_jax import objectives
  if objective == 'matching':
    batch = {k: arrays[k] for k in objectives.MATCHING_KEYS if k in arrays}
    batch.update(image0=arrays['image0'][:, 0], image1=arrays['image1'][:, 0])
    return batch
  return {'image0_norm': arrays['image0_norm'][:, 0], 'image1_norm': arrays['image1_norm'][:, 0],
          **{k: arrays[k] for k in ('mae_mask0', 'mae_mask1', 'mask0', 'mask1')}}


def training_torch_worker(job: dict, out_path: str) -> int:
  """The official float64 replay of a fixture directory's two steps -> one .npz."""
  import torch
  torch.set_num_threads(job['threads'])
  fixtures = pathlib.Path(job['fixtures'])
  config = json.loads((fixtures / 'small_config.json').read_text())
  dtype = getattr(torch, job['dtype'])
  out = {}
  load = lambda name: official_state_dict(fixtures / name)
  if (fixtures / 'train_step.npz').is_file():
    with np.load(fixtures / 'train_step.npz') as z:
      arrays = dict(z)
    data, grads, _ = official_matching_step(job['official'], config, load('xoftr_small_random.ckpt'),
                                            arrays, dtype, _recorded_draws(arrays))
    out.update({f'train/grad/{k}': v for k, v in grads.items()})
    for k in ('loss_c', 'loss_f', 'loss_sub', 'loss'):
      out[f'train/{k}'] = float(data['loss_scalars'][k])
    for k in ('b_ids', 'i_ids', 'j_ids', 'm_bids'):
      out[f'train/{k}'] = data[k].numpy()
    out['train/conf_matrix_gt'] = data['conf_matrix_gt'].numpy() > 0
  if (fixtures / 'pretrain_step.npz').is_file():
    with np.load(fixtures / 'pretrain_step.npz') as z:
      arrays = dict(z)
    data, grads = official_pretrain_step(job['official'], config,
                                         load('xoftr_small_pretrain_random.ckpt'), arrays, dtype)
    out.update({f'pretrain/grad/{k}': v for k, v in grads.items()})
    out['pretrain/loss'] = float(data['loss'].detach())
    out['pretrain/b_ids'] = data['b_ids'].numpy()
  np.savez(out_path, **out)
  return 0


def port_training_steps(fixtures: pathlib.Path, float64: bool = True) -> dict:
  """The port's two steps on a fixture directory (the official draws injected), in
  float64 (`jax_enable_x64`, every parameter and float input cast) or float32.
  Returns the same keys as `training_torch_worker`'s file."""
  import jax
  if float64:
    jax.config.update('jax_enable_x64', True)
  import jax.numpy as jnp
  from xoftr_jax import checkpoint, config_utils, mim, objectives, model as model_lib
  from xoftr_testing import reference
  dtype = jnp.float64 if float64 else jnp.float32
  cast = lambda tree: jax.tree.map(
      lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating)
      else jnp.asarray(a), tree)
  config = config_utils.from_official(json.loads((fixtures / 'small_config.json').read_text()))
  out = {}
  if (fixtures / 'train_step.npz').is_file():
    with np.load(fixtures / 'train_step.npz') as z:
      arrays = dict(z)
    net = model_lib.build(config)
    variables = cast(checkpoint.read_weights(fixtures / 'xoftr_small_random.ckpt',
                                             model_lib.variable_shapes(net)))
    batch = cast(objectives.select_arrays(port_training_batch(arrays, 'matching'),
                                          objectives.MATCHING_KEYS))
    injected = {k: jnp.asarray(arrays[k]) for k in objectives.INJECTABLE}
    grad_fn = jax.jit(jax.value_and_grad(
        lambda p, s, b: objectives.matching_loss(p, s, b, None, net, config, injected),
        has_aux=True))
    (_, (terms, _, aux)), grads = grad_fn(variables['params'], variables['batch_stats'], batch)
    out.update({f'train/grad/{k}': v for k, v in reference.torch_grads(grads).items()})
    for k in ('loss_c', 'loss_f', 'loss_sub', 'loss'):
      out[f'train/{k}'] = float(terms[k])
    co = aux['output'].coarse
    valid = np.asarray(co.valid)
    for k in ('b_ids', 'i_ids', 'j_ids'):
      out[f'train/{k}'] = np.asarray(getattr(co, k))[valid]
    out['train/conf_matrix_gt'] = np.asarray(aux['supervision']['conf_matrix_gt'])
  if (fixtures / 'pretrain_step.npz').is_file():
    with np.load(fixtures / 'pretrain_step.npz') as z:
      arrays = dict(z)
    net = mim.build(config)
    variables = cast(mim.read_weights(fixtures / 'xoftr_small_pretrain_random.ckpt', net))
    batch = cast(objectives.select_arrays(port_training_batch(arrays, 'pretrain'),
                                          objectives.PRETRAIN_KEYS))
    grad_fn = jax.jit(jax.value_and_grad(
        lambda p, s, b: objectives.pretrain_loss(p, s, b, net, config), has_aux=True))
    (_, (terms, _, aux)), grads = grad_fn(variables['params'], variables['batch_stats'], batch)
    out.update({f'pretrain/grad/{k}': v for k, v in reference.torch_grads(grads).items()})
    out['pretrain/loss'] = float(terms['loss'])
    out['pretrain/b_ids'] = np.asarray(aux['output'].b_ids)[np.asarray(aux['output'].valid)]
  return out


def training_agreement(ours: dict, ref: dict, rtol: float = TRAINING_RTOL) -> list[dict]:
  """Per-quantity agreement rows of two step replays (`port_training_steps` vs the official).

  Gradients: max|d| / max|ref| per tensor (PyTorch names and layouts; a tensor the
  reference has and the port does not create must be all zero there). Losses: relative
  difference. Index sets: identical.
  """
  from xoftr_jax import checkpoint
  rows = []
  for tag in ('train', 'pretrain'):
    grad_keys = sorted(k for k in ref if k.startswith(f'{tag}/grad/'))
    if not grad_keys:
      continue
    for key in grad_keys:
      r = np.asarray(ref[key], np.float64)
      if key not in ours:
        ok = not np.any(r)
        rows.append({'name': key, 'rel': 0.0 if ok else np.inf, 'passed': ok,
                     'note': 'not created here; reference gradient is zero' if ok else 'missing'})
        continue
      o = checkpoint.to_torch_layout(np.asarray(ours[key], np.float64), r.shape)
      scale = float(np.abs(r).max())
      err = float(np.abs(o - r).max())
      rel = err / scale if scale > 0 else (0.0 if err == 0 else np.inf)
      rows.append({'name': key, 'rel': rel, 'passed': rel <= rtol, 'note': f'max|ref| {scale:.3g}'})
    for key in sorted(k for k in ref if k.startswith(f'{tag}/loss')):
      o, r = float(ours[key]), float(ref[key])
      rel = abs(o - r) / max(abs(r), 1e-300)
      rows.append({'name': key, 'rel': rel, 'passed': rel <= rtol, 'note': f'{o:.12g} vs {r:.12g}'})
    for key in sorted(k for k in ref if k.startswith(tag + '/') and k.split('/')[-1] in
                      ('b_ids', 'i_ids', 'j_ids', 'conf_matrix_gt')):
      o, r = np.asarray(ours[key]), np.asarray(ref[key])
      same = o.shape == r.shape and bool(np.all(o == r))
      rows.append({'name': key, 'rel': 0.0 if same else np.inf, 'passed': same,
                   'note': 'identical' if same else f'shape {o.shape} vs {r.shape}'})
  return rows


def training_main(args) -> int:
  """--training: the official float64 step replay beside the port's, per-tensor agreement."""
  fixtures = pathlib.Path(args.fixtures)
  if not args.official:
    raise SystemExit('--training needs --official (a checkout of the official repository)')
  tmp = pathlib.Path(tempfile.mkdtemp(prefix='compare_torch_training_'))
  job = {'fixtures': str(fixtures), 'official': args.official, 'threads': args.threads,
         'dtype': args.training_dtype}
  (tmp / 'job.json').write_text(json.dumps(job))
  print(f'official {args.training_dtype} replay of {fixtures} ...', file=sys.stderr, flush=True)
  subprocess.run([args.torch_python, __file__, '--worker', 'training', str(tmp / 'job.json'),
                  str(tmp / 'official.npz')], check=True)
  with np.load(tmp / 'official.npz') as z:
    ref = dict(z)
  print(f'port {args.training_dtype} replay ...', file=sys.stderr, flush=True)
  ours = port_training_steps(fixtures, float64=args.training_dtype == 'float64')
  rows = training_agreement(ours, ref, args.training_rtol)
  print(f"{'quantity':64s} {'max rel err':>12s}  result")
  for r in rows:
    print(f"{r['name']:64s} {r['rel']:12.3g}  {'pass' if r['passed'] else 'FAIL'}  {r['note']}")
  for tag in ('train', 'pretrain'):
    grads = [r for r in rows if r['name'].startswith(f'{tag}/grad/')]
    if grads:
      worst = max(grads, key=lambda r: r['rel'])
      print(f"{tag}: {sum(r['passed'] for r in grads)}/{len(grads)} gradient tensors within "
            f"{args.training_rtol:g} relative; worst {worst['rel']:.2e} ({worst['name']})")
  n_fail = sum(not r['passed'] for r in rows)
  print(f'{len(rows) - n_fail} passed, {n_fail} failed')
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(rows, indent=1))
  return 0 if n_fail == 0 else 1


# ----------------------------------------------------------------------------- driver

def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--official', help='checkout of the official XoFTR repository (omit: JAX only)')
  parser.add_argument('--weights', default=str(SHARED / 'fixtures/reference/xoftr_random.ckpt'))
  parser.add_argument('--config', default='xoftr_default')
  parser.add_argument('--variant', action='append',
                      help="JAX variant 'name[:key=value,...]' (config overrides); repeatable; "
                      "default: float32 and bf16 (model.matmul_dtype=bfloat16)")
  parser.add_argument('--size', default='512x640', help='HxW of the METU pairs')
  parser.add_argument('--pairs', type=int, default=6, help='number of METU pairs')
  parser.add_argument('--fixtures', default=str(SHARED / 'fixtures/reference'))
  parser.add_argument('--data', default=str(SHARED / 'data'))
  parser.add_argument('--runs', type=int, default=10)
  parser.add_argument('--batch', type=int, default=1,
                      help='the timing pair repeated over a batch of this size (throughput)')
  parser.add_argument('--warmup', type=int, default=2)
  parser.add_argument('--threads', type=int, default=2, help='torch threads')
  parser.add_argument('--plain-xla', action='store_true',
                      help="JAX without the model's XLA compiler options (runtime.compiler_options)")
  parser.add_argument('--torch-python', default=sys.executable,
                      help='Python with torch for the official worker (default: this one)')
  parser.add_argument('--baseline', action='append',
                      help="NAME=DIR: also run the default configuration from another checkout of "
                      "this project (e.g. `git worktree add /tmp/base HEAD~1`), to time a change side "
                      "by side; repeatable")
  parser.add_argument('--json', help='write all results here')
  parser.add_argument('--training', action='store_true',
                      help='replay the training and MIM steps of --fixtures (train_step.npz, '
                      'pretrain_step.npz) in the official code and in the port, side by side, '
                      'and report per-tensor gradient agreement (needs --official)')
  parser.add_argument('--training-dtype', choices=('float64', 'float32'), default='float64')
  parser.add_argument('--training-rtol', type=float, default=TRAINING_RTOL,
                      help='per-tensor max|d| / max|ref| bound of --training')
  parser.add_argument('--worker', nargs=3, help=argparse.SUPPRESS)   # internal: kind job out
  args = parser.parse_args(argv)
  if args.worker:
    return worker_main(*args.worker)
  if args.training:
    return training_main(args)

  size = tuple(map(int, args.size.split('x')))
  pairs = load_pairs(pathlib.Path(args.fixtures), pathlib.Path(args.data), size, args.pairs)
  if not pairs:
    raise SystemExit('no image pairs found (give --fixtures / --data)')
  if args.batch > 1:   # throughput: the timing pair repeated over a batch
    pairs[0] = {'name': f"{pairs[0]['name']} x{args.batch}",
                **{k: np.repeat(pairs[0][k], args.batch, 0) for k in ('image0', 'image1')}}
  variants = [parse_overrides(v) for v in (args.variant or
                                           ['float32', 'bf16:model.matmul_dtype=bfloat16'])]
  impls = ([('official', 'torch', {})] if args.official else []) + [
      (name, 'jax', ov) for name, ov in variants]
  repos = {}   # name -> the checkout whose xoftr_jax its worker imports (default: this one)
  for spec in args.baseline or []:
    name, _, checkout = spec.partition('=')
    if not name or not (pathlib.Path(checkout) / 'xoftr_jax' / 'model.py').is_file():
      raise SystemExit(f'--baseline {spec!r}: expected NAME=DIR, DIR a checkout of this project')
    impls.insert(1 if args.official else 0, (name, 'jax', {}))
    repos[name] = str(pathlib.Path(checkout).resolve())
  tmp = pathlib.Path(tempfile.mkdtemp(prefix='compare_torch_'))
  arrays = {f'{n}/{k}': v for n, p in enumerate(pairs) for k, v in p.items() if k != 'name'}
  np.savez(tmp / 'pairs.npz', **arrays)
  specs = [(name, args.torch_python if kind == 'torch' else sys.executable, kind,
            {'pairs_npz': str(tmp / 'pairs.npz'), 'pair_names': [p['name'] for p in pairs],
             'weights': args.weights, 'config': args.config, 'overrides': overrides,
             'official': args.official, 'threads': args.threads, 'warmup': args.warmup,
             'plain_xla': args.plain_xla, 'repo': repos.get(name)})
           for name, kind, overrides in impls]
  workers = start_workers(specs, tmp, __file__)
  times = interleaved_times(workers, args.runs)
  results = stop_workers(workers, tmp)

  ref_name = impls[0][0]
  timing_pair = pairs[0]
  h, w = timing_pair['image0'].shape[2:]
  print(f'\n{len(pairs)} pairs; timing pair {timing_pair["name"]} ({h}x{w} HxW, batch {args.batch}), '
        f'{args.runs} interleaved runs each after {args.warmup} warm-ups')
  print(f"{'impl':>10s} {'median s':>9s} {'min s':>7s} {'max s':>7s} {'ratio':>6s} "
        f"{'ratio of min':>12s} {'paired ratio':>12s} {'compile s':>9s} {'peak RSS MiB':>12s} "
        f"{'RSS loaded':>10s} {'pairs/s':>7s}  device")
  summary = {'pairs': [p['name'] for p in pairs], 'impls': {}}
  for name, _, _ in impls:
    t = timing_ratios(times[name], times[ref_name])
    r = results[name]
    compile_s = r['pairs'][0].get('compile_s', float('nan'))
    print(f"{name:>10s} {t['median_s']:9.3f} {t['min_s']:7.3f} {t['max_s']:7.3f} {t['ratio']:6.2f} "
          f"{t['min_ratio']:12.2f} {t['paired_ratio']:12.2f} {compile_s:9.2f} "
          f"{r['peak_rss_mib']:12.0f} {r['rss_loaded_mib']:10.0f} {args.batch / t['median_s']:7.2f}  "
          f"{r['device']}")
    summary['impls'][name] = {**t, 'compile_s': compile_s, 'peak_rss_mib': r['peak_rss_mib'],
                              'device': r['device']}
    if 'num_overflow' in r['pairs'][0]:
      summary['impls'][name]['num_overflow'] = [sum(p['num_overflow']) for p in r['pairs']]
  print(f'\nagreement with {ref_name} (all {len(pairs)} pairs):')
  print(f"{'impl':>10s} {'coarse ours/ref/common':>24s} {'jaccard':>7s} {'final ours/ref/common':>23s} "
        f"{'jaccard':>7s} {'same sets':>9s} {'kpt max px':>10s} {'kpt med':>8s} {'conf max':>8s}")
  for name, _, _ in impls[1:]:
    s = summarize(results[name]['pairs'], results[ref_name]['pairs'])
    c, f = s['coarse'], s['final']
    print(f"{name:>10s} {c['ours']:>8d}/{c['ref']}/{c['common']:<8d} {c['jaccard']:7.4f} "
          f"{f['ours']:>7d}/{f['ref']}/{f['common']:<8d} {f['jaccard']:7.4f} "
          f"{f['identical_pairs']:>4d}/{len(pairs):<4d} {s['kpt_max']:10.2e} {s['kpt_median']:8.1e} "
          f"{s['conf_max']:8.1e}")
    overflow = summary['impls'][name].get('num_overflow', [])
    if any(overflow):
      print(f"{'':>10s} coarse candidates beyond max_matches (dropped): " + ', '.join(
          f'{p}: {o}' for p, o in zip(summary['pairs'], overflow) if o))
    summary['impls'][name]['agreement'] = s
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(summary, indent=1))
  return 0


if __name__ == '__main__':
  sys.exit(main())
