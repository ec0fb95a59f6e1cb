"""Training-step benchmark: compile time, step time and peak memory.

Per config (JAX only):

    python tools/benchmark_train.py [--configs xoftr_small xoftr_default] [--size 320]
        [--batch 2] [--steps 5] [--objective matching|pretrain]

A synthetic batch (textured images, a known homography) feeds the full jitted
update step of train.py (supervision, model, losses, gradients, AdamW). Each
config runs in its own subprocess so the peak RSS belongs to it.

Process environments side by side (`--env NAME:VAR=VALUE,...`, repeatable; `VAR=` sets
an empty value), each config in a fresh process per environment and round, step time and
compile time also as ratios to the first environment:

    python tools/benchmark_train.py --configs xoftr_tiny --size 320 --batch 4 \
        --objective pretrain --env 4k:GLIBC_TUNABLES= \
        --env thp:GLIBC_TUNABLES=glibc.malloc.hugetlb=1 --rounds 2

XLA compile options side by side (`--xla`, repeatable; `default:` for none):

    python tools/benchmark_train.py --configs configs/cpu_smoke.py --size 128 \
        --xla default: --xla o0:xla_backend_optimization_level=0 [--program optimizer] \
        [--rounds 1] [--steps 4]

Per round one process lowers the step (or `--program optimizer`: clipping +
AdamW alone) once, compiles every variant from it (order rotated by round),
checks each variant's step against the first one's and times steps
interleaved: compile wall and process CPU s, kernels, step time ratios
(docs/performance.md, compile time).

Side by side with the official PyTorch training step (`--official`):

    python tools/benchmark_train.py --official /tmp/xoftr_official \
        --torch-python /tmp/torchvenv/bin/python [--fixtures DIR] \
        [--objective matching|pretrain] [--runs 10] [--warmup 2] [--threads 2]

The same config, weights and batch for both: a fixture directory's
`small_config.json`, `xoftr_small_random.ckpt` / `xoftr_small_pretrain_random.ckpt`
and `train_step.npz` / `pretrain_step.npz` (MegaDepth-style depth supervision,
batch 2 at 192 x 192 in the shared fixtures). One update step each: the official
`PL_XoFTR._trainval_inference` (coarse supervision, model, fine supervision,
loss), `backward`, `clip_grad_norm_(0.5)` and AdamW, as Lightning runs it; ours
the jitted `training.make_train_step` of train.py (the same, in one program, on
the CPU's float32 policy). Both workers are pinned to the same `--threads` CPUs
(`torch.set_num_threads` too) and timed by tools/compare_torch.py's machinery:
persistent workers, warm-up, then interleaved calls in rotating order so that a
background load hits both alike. Reported: step times (median, min, max) and
their ratios, our compile time, peak RSS of the whole process and while the
timed steps ran, as ratios to the official.
"""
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

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import compare_torch  # noqa: E402  (tools/: the official helpers and the timing machinery)

SHARED = compare_torch.SHARED
FIXTURE_FILES = {'matching': ('train_step.npz', 'xoftr_small_random.ckpt'),
                 'pretrain': ('pretrain_step.npz', 'xoftr_small_pretrain_random.ckpt')}


def synthetic_batch(size: int, batch: int, objective: str, patch: int):
  import cv2
  import numpy as np
  from xoftr_jax import homography
  from xoftr_jax.data import kaist
  rng = np.random.default_rng(0)
  out = {k: [] for k in ('image0', 'image1', 'H_0to1')}
  for _ in range(batch):
    tex = cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), 2.0)
    tex = cv2.normalize(tex, None, 0, 1, cv2.NORM_MINMAX)
    h = homography.sample_homography(rng, size, size)
    out['image0'].append(tex)
    out['image1'].append(homography.warp_image(tex, h, size, size)[0])
    out['H_0to1'].append(h.astype(np.float32))
  b = {k: np.stack(v) for k, v in out.items()}
  b['mask0'] = b['mask1'] = np.ones((batch, size // 8, size // 8), bool)
  b['scale0'] = b['scale1'] = np.ones((batch, 2), np.float32)
  if objective == 'pretrain':
    for n in (0, 1):
      img = b[f'image{n}']
      b[f'image{n}_norm'] = (img - img.mean((1, 2), keepdims=True)) / (img.std((1, 2), keepdims=True) + 1e-6)
      # The official mask recipe (ratio 0.5, bottom margin 0.4), as the data pipeline draws it.
      b[f'mae_mask{n}'] = np.stack([kaist.mim_mask(size, patch, 0.5, (0.0, 0.4, 0.0, 0.0), rng)
                                    for _ in range(batch)])
  return b


def _setup(args, name: str):
  """(config, net, tx, state, batch) of config `name` on the synthetic batch."""
  import jax
  import jax.numpy as jnp
  from xoftr_jax import config_utils, optimizer, training
  from xoftr_jax.configs import training_common
  config = training_common.add_training_fields(config_utils.load_config(name), args.objective)
  config.batch_size = args.batch
  config.model.match_coarse.train_pad_num_gt_min = min(
      config.model.match_coarse.train_pad_num_gt_min,
      int(0.5 * config.model.match_coarse.train_coarse_percent * args.batch * (args.size // 8) ** 2))
  net, init = training.build_model(config)
  tx, _ = optimizer.build_optimizer(config.optim, args.batch, 1000)
  v = init(net, jax.random.PRNGKey(0))
  state = training.TrainState(step=jnp.zeros((), jnp.int32), params=v['params'],
                              batch_stats=v.get('batch_stats', {}), opt_state=tx.init(v['params']),
                              rng=jax.random.PRNGKey(1))
  batch = synthetic_batch(args.size, args.batch, args.objective, config.model.pretrain_patch_size)
  if args.objective == 'pretrain':
    training.check_mim_masks(config, batch)   # the config's MIM window slots hold these masks
  batch = {k: jnp.asarray(batch[k]) for k in training.batch_keys(config) if k in batch}
  return config, net, tx, state, batch


def measure(args, name: str) -> dict:
  import jax
  from xoftr_jax import runtime, training
  jax.config.update('jax_enable_compilation_cache', False)   # compiles, not cache reads
  config, net, tx, state, batch = _setup(args, name)
  step = jax.jit(training.make_train_step(config, net, tx), donate_argnums=0)
  t0 = time.perf_counter()
  compiled = step.lower(state, batch).compile(runtime.compiler_options())   # as train.py
  compile_s = time.perf_counter() - t0
  runtime.release_compile_memory()   # as train.py does before its first step
  state, m = compiled(state, batch)
  jax.block_until_ready(m)
  times = []
  for _ in range(args.steps):
    t0 = time.perf_counter()
    state, m = compiled(state, batch)
    jax.block_until_ready(m)
    times.append(time.perf_counter() - t0)
  n_params = sum(x.size for x in jax.tree.leaves(state.params))
  return {'config': name, 'params_m': n_params / 1e6, 'compile_s': compile_s,
          'step_s': statistics.median(times), 'device': str(jax.devices()[0]),
          'peak_rss_mib': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _flat_inside(tx):
  """`tx` run on parameters, gradients and moments ravelled into one vector inside
  the update, the state kept per leaf (its checkpoint layout): the lever "fewer
  optimiser kernels without changing the saved state" (`--program optimizer-flat`)."""
  import jax
  from jax.flatten_util import ravel_pytree

  def update(grads, state, params):
    tree = jax.tree.structure(params)
    is_tree = lambda t: jax.tree.structure(t) == tree
    unravel = ravel_pytree(params)[1]
    flat = lambda t: ravel_pytree(t)[0] if is_tree(t) else t
    updates, new = tx.update(flat(grads), jax.tree.map(flat, state, is_leaf=is_tree), flat(params))
    back = lambda t, f: unravel(f) if is_tree(t) else f
    return unravel(updates), jax.tree.map(back, state, new, is_leaf=is_tree)
  return tx._replace(update=update)


def measure_xla(args, name: str, first: int) -> dict:
  """XLA option variants (`--xla`) of config `name`'s update step (or its optimiser
  update alone) side by side in one process (`compare_torch.compare_compiles`)."""
  import jax
  import optax
  from xoftr_jax import training
  config, net, tx, state, batch = _setup(args, name)
  jax.config.update('jax_enable_compilation_cache', False)   # compiles, not cache reads
  if args.program.startswith('optimizer'):   # the optimiser's update alone (params as gradients)
    inner = _flat_inside(tx) if args.program == 'optimizer-flat' else tx
    def update(state, batch):
      del batch
      updates, opt_state = inner.update(state.params, state.opt_state, state.params)
      return optax.apply_updates(state.params, updates), opt_state
  else:
    update = training.make_train_step(config, net, tx)
  t0, c0 = time.perf_counter(), time.process_time()
  lowered = jax.jit(update).lower(state, batch)
  lower_s, lower_cpu_s = time.perf_counter() - t0, time.process_time() - c0
  variants = [compare_torch.parse_overrides(v) for v in args.xla]
  return {'rows': compare_torch.compare_compiles(lowered, variants, (state, batch), args.steps, first),
          'lower_s': lower_s, 'lower_cpu_s': lower_cpu_s,
          'peak_rss_mib': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def xla_main(args) -> int:
  """`--xla`: per config, `--rounds` processes of `measure_xla`, the variants' order
  rotated by round; the table of `compare_torch.print_compile_table`."""
  for name in args.configs:
    rounds = []
    for r in range(args.rounds):
      cmd = [sys.executable, __file__, '--xla-one', name, str(r), '--size', str(args.size),
             '--batch', str(args.batch), '--steps', str(args.steps), '--objective', args.objective]
      cmd += ['--program', args.program] + [a for v in args.xla for a in ('--xla', v)]
      rounds.append(json.loads(subprocess.run(cmd, check=True, stdout=subprocess.PIPE,
                                              text=True).stdout.strip().splitlines()[-1]))
    print(f'{name}, {args.objective} {args.program}, {args.size}x{args.size}, batch {args.batch}: '
          f'{args.rounds} round(s), {args.steps} interleaved steps each')
    print(f"tracing + lowering (once per process, before any compile): median "
          f"{statistics.median(ro['lower_s'] for ro in rounds):.1f} s, "
          f"{statistics.median(ro['lower_cpu_s'] for ro in rounds):.1f} CPU s")
    compare_torch.print_compile_table([ro['rows'] for ro in rounds])
    if args.json:
      with open(args.json, 'a') as f:
        f.write(json.dumps({'config': name, 'rounds': rounds}) + '\n')
  return 0


# ----------------------------------------------------------------------------- vs official

def _fixture(job: dict):
  """(official config dict, weights path, input arrays) of the job's fixture directory."""
  import numpy as np
  fixtures = pathlib.Path(job['fixtures'])
  inputs, weights = FIXTURE_FILES[job['objective']]
  with np.load(fixtures / inputs) as z:
    arrays = dict(z)
  return json.loads((fixtures / 'small_config.json').read_text()), fixtures / weights, arrays


def torch_train_worker(job: dict):
  """The official update step on the fixture batch -> (result, timed step)."""
  cpus = compare_torch.pin_cpus(job['threads'])
  import torch
  torch.set_num_threads(job['threads'])
  torch.manual_seed(0)
  config, weights, arrays = _fixture(job)
  state_dict = compare_torch.official_state_dict(weights)
  if job['objective'] == 'matching':
    model, loss_fn, spv_cfg = compare_torch.official_matching_model(
        job['official'], config, state_dict, torch.float32)
    inputs = lambda: compare_torch.official_matching_data(arrays, torch.float32)
    forward = lambda data: compare_torch.official_matching_forward(model, loss_fn, spv_cfg, data)
  else:
    model, loss_fn = compare_torch.official_pretrain_model(job['official'], config, state_dict,
                                                           torch.float32)
    inputs = lambda: compare_torch._torch_inputs(arrays, compare_torch.PRETRAIN_INPUTS,
                                                 torch.float32)
    forward = lambda data: compare_torch.official_pretrain_forward(model, loss_fn, data)
  # The official build_optimizer (AdamW, ADAMW_DECAY 0.1); Lightning's gradient_clip_val 0.5.
  opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.1)
  rss_loaded = compare_torch._status_mib('VmRSS')

  def step():   # one Lightning training step (the forward writes into its batch dict)
    data = inputs()
    forward(data)
    opt.zero_grad(set_to_none=True)
    data['loss'].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 0.5)
    opt.step()

  return {'impl': 'official', 'device': f'CPUs {cpus}, torch {torch.__version__}, '
          f'{job["threads"]} threads', 'rss_loaded_mib': rss_loaded}, step


def jax_train_worker(job: dict):
  """train.py's jitted update step on the fixture batch -> (result, timed step)."""
  cpus = compare_torch.pin_cpus(job['threads'])
  import jax
  import jax.numpy as jnp
  from xoftr_jax import checkpoint, config_utils, mim, model as model_lib, objectives, optimizer
  from xoftr_jax import runtime, training
  from xoftr_jax.configs import training_common
  official, weights, arrays = _fixture(job)
  objective = job['objective']
  config = training_common.add_training_fields(config_utils.from_official(official), objective)
  if objective == 'pretrain':
    # The official pretraining data (the fixture's masks: MASK_RATIO 0.5, margins (0, 0.4, 0,
    # 0)): train.py sizes the MIM window slots by it (mim.XoFTRPretrain); checked below.
    from xoftr_jax.configs import data_presets
    config.data = data_presets.get_config('kaist_pretrain')
  config = config_utils.apply_overrides(config, job['overrides'])
  batch = compare_torch.port_training_batch(arrays, objective)
  if objective == 'pretrain':
    training.check_mim_masks(config, batch)   # as train.py: the slots hold the fixture's masks
  config.batch_size = int(batch['mask0'].shape[0])
  net, _ = training.build_model(config)
  shapes = (model_lib if objective == 'matching' else mim).variable_shapes(net)
  variables = checkpoint.read_weights(weights, shapes)
  tx, _ = optimizer.build_optimizer(config.optim, config.batch_size, 1000)
  state = training.TrainState(step=jnp.zeros((), jnp.int32), params=variables['params'],
                              batch_stats=variables['batch_stats'],
                              opt_state=tx.init(variables['params']), rng=jax.random.PRNGKey(0))
  state = jax.device_put(state)
  batch = objectives.select_arrays(batch, training.batch_keys(config))
  rss_loaded = compare_torch._status_mib('VmRSS')
  t0 = time.perf_counter()
  compiled = jax.jit(training.make_train_step(config, net, tx), donate_argnums=0).lower(
      state, batch).compile(runtime.compiler_options())   # as train.py
  compile_s = time.perf_counter() - t0
  runtime.release_compile_memory()   # as train.py does before its first step
  held = [state]

  def step():
    held[0], metrics = compiled(held[0], batch)
    jax.block_until_ready((held[0], metrics))

  return {'impl': 'jax', 'device': f'CPUs {cpus}, {jax.devices()[0]}, jax {jax.__version__}',
          'compile_s': compile_s, 'rss_loaded_mib': rss_loaded,
          'compute_dtype': training.compute_dtype(config)}, step


def worker_main(kind: str, job_path: str, out_path: str) -> int:
  job = json.loads(pathlib.Path(job_path).read_text())
  result, step = (torch_train_worker if kind == 'torch' else jax_train_worker)(job)
  return compare_torch.serve(step, result, out_path, job['warmup'])


def official_main(args) -> int:
  """--official: the official training step and ours side by side (module docstring)."""
  fixtures = pathlib.Path(args.fixtures)
  missing = [n for n in ('small_config.json', *FIXTURE_FILES[args.objective])
             if not (fixtures / n).is_file()]
  if missing:
    raise SystemExit(f'{fixtures}: no {", ".join(missing)} (give --fixtures)')
  job = {'fixtures': str(fixtures), 'objective': args.objective, 'official': args.official,
         'threads': args.threads, 'warmup': args.warmup}
  variants = [compare_torch.parse_overrides(v) for v in (args.variant or ['jax'])]
  specs = [('official', args.torch_python, 'torch', job)] + [
      (name, sys.executable, 'jax', dict(job, overrides=ov)) for name, ov in variants]
  tmp = pathlib.Path(tempfile.mkdtemp(prefix='benchmark_train_'))
  workers = compare_torch.start_workers(specs, tmp, __file__)
  times = compare_torch.interleaved_times(workers, args.runs)
  results = compare_torch.stop_workers(workers, tmp)
  ref, ref_result = times['official'], results['official']
  print(f'\n{args.objective} update step on {fixtures} (small config, batch of the fixture), '
        f'{args.runs} interleaved runs each after {args.warmup} warm-ups')
  print(f"{'impl':>10s} {'median s':>9s} {'min s':>7s} {'max s':>7s} {'ratio':>6s} "
        f"{'ratio of min':>12s} {'paired ratio':>12s} {'compile s':>9s} {'peak RSS MiB':>12s} "
        f"{'ratio':>6s} {'steps peak MiB':>14s} {'ratio':>6s} {'RSS loaded':>10s}  device")
  summary = {'objective': args.objective, 'fixtures': str(fixtures), 'impls': {}}
  for name in workers:
    t, r = compare_torch.timing_ratios(times[name], ref), results[name]
    peak, steps = r['peak_rss_mib'], r['calls_peak_rss_mib']
    row = {**t, 'compile_s': r.get('compile_s', float('nan')), 'peak_rss_mib': peak,
           'peak_rss_ratio': peak / ref_result['peak_rss_mib'], 'steps_peak_rss_mib': steps,
           'steps_peak_rss_ratio': steps / ref_result['calls_peak_rss_mib'],
           'rss_loaded_mib': r['rss_loaded_mib'], 'device': r['device']}
    print(f"{name:>10s} {t['median_s']:9.3f} {t['min_s']:7.3f} {t['max_s']:7.3f} {t['ratio']:6.2f} "
          f"{t['min_ratio']:12.2f} {t['paired_ratio']:12.2f} {row['compile_s']:9.1f} "
          f"{peak:12.0f} {row['peak_rss_ratio']:6.2f} {steps:14.0f} "
          f"{row['steps_peak_rss_ratio']:6.2f} {r['rss_loaded_mib']:10.0f}  {r['device']}")
    summary['impls'][name] = row
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(summary, indent=1))
  return 0


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--configs', nargs='+', default=['xoftr_small', 'xoftr_default'])
  parser.add_argument('--size', type=int, default=320, help='square image side (multiple of 64)')
  parser.add_argument('--batch', type=int, default=2)
  parser.add_argument('--steps', type=int, default=5)
  parser.add_argument('--objective', default='matching', choices=('matching', 'pretrain'))
  parser.add_argument('--official', help='checkout of the official XoFTR repository: time its '
                      'training step side by side with ours on a fixture batch')
  parser.add_argument('--torch-python', default=sys.executable,
                      help='--official: Python with torch for the official worker')
  parser.add_argument('--fixtures', default=str(SHARED / 'fixtures/reference'),
                      help='--official: fixture directory (small_config.json, the step inputs '
                      'and small checkpoints)')
  parser.add_argument('--variant', action='append',
                      help="--official: JAX variant 'name[:key=value,...]' (config overrides), "
                      "repeatable; default one, 'jax'")
  parser.add_argument('--runs', type=int, default=10, help='--official: timed steps each')
  parser.add_argument('--warmup', type=int, default=2, help='--official: untimed steps first')
  parser.add_argument('--threads', type=int, default=2, help='--official: CPUs (and torch '
                      'threads) of each worker')
  parser.add_argument('--json', help='--official, --xla: write the results here')
  parser.add_argument('--xla', action='append',
                      help="XLA option variant 'name[:option=value,...]' (compiler options of the "
                      "step's compile; 'default:' for none), repeatable: compile time (wall and "
                      "CPU), kernels, step time ratios and the step's agreement, variants side by side")
  parser.add_argument('--program', default='step', choices=('step', 'optimizer', 'optimizer-flat'),
                      help="--xla: the whole update step, the optimiser's update alone, or that "
                      "on one ravelled vector inside the update (the state kept per leaf)")
  parser.add_argument('--rounds', type=int, default=1,
                      help='--xla, --env: processes per variant (variant order rotated)')
  parser.add_argument('--env', action='append',
                      help='NAME:VAR=VALUE,...: run each config in this environment too (repeatable)')
  parser.add_argument('--one', help=argparse.SUPPRESS)
  parser.add_argument('--xla-one', nargs=2, help=argparse.SUPPRESS)   # internal: config first
  parser.add_argument('--worker', nargs=3, help=argparse.SUPPRESS)   # internal: kind job out
  args = parser.parse_args(argv)
  if args.env and (args.official or args.xla):
    parser.error('--env compares whole processes of the per-config benchmark, not with '
                 '--official or --xla (set the environment of the whole command for those)')
  try:
    envs = [_parse_env(e) for e in args.env] if args.env else [('', {})]
  except ValueError as e:
    parser.error(str(e))
  if len({label for label, _ in envs}) < len(envs):
    parser.error('--env: two environments with the same name')
  if args.rounds < 1:
    parser.error('--rounds must be at least 1')
  if args.worker:
    return worker_main(*args.worker)
  if args.official:
    return official_main(args)
  if args.xla_one:
    print(json.dumps(measure_xla(args, args.xla_one[0], int(args.xla_one[1]))))
    return 0
  if args.xla:
    return xla_main(args)
  if args.one:
    print(json.dumps(measure(args, args.one)))
    return 0
  rows = []
  for name in args.configs:
    cmd = [sys.executable, __file__, '--one', name, '--size', str(args.size), '--batch',
           str(args.batch), '--steps', str(args.steps), '--objective', args.objective]
    runs = {label: [] for label, _ in envs}
    for r in range(args.rounds if args.env else 1):
      for label, env in envs[r % len(envs):] + envs[:r % len(envs)]:   # order rotated by round
        out = subprocess.run(cmd, check=True, capture_output=True, text=True,
                             env=dict(os.environ, **env)).stdout
        runs[label].append(json.loads(out.strip().splitlines()[-1]))
    for label, _ in envs:
      median = lambda key: statistics.median(x[key] for x in runs[label])
      rows.append(dict(runs[label][0], env=label, compile_s=median('compile_s'),
                       step_s=median('step_s'), peak_rss_mib=max(x['peak_rss_mib'] for x in runs[label])))
  print(f'{args.objective} step, {args.size}x{args.size}, batch {args.batch}, device {rows[0]["device"]}'
        + (f', median of {args.rounds} processes per environment' if args.env else ''))
  print(f"{'config':>16s} {'env':>8s} {'params M':>9s} {'compile s':>9s} {'step s':>8s} "
        f"{'steps/s':>8s} {'pairs/s':>8s} {'peak RSS MiB':>12s} {'step ratio':>10s} {'compile ratio':>13s}")
  for r in rows:
    base = next(b for b in rows if b['config'] == r['config'])
    print(f"{r['config']:>16s} {r['env']:>8s} {r['params_m']:9.2f} {r['compile_s']:9.1f} "
          f"{r['step_s']:8.3f} {1 / r['step_s']:8.2f} {args.batch / r['step_s']:8.2f} "
          f"{r['peak_rss_mib']:12.0f} {r['step_s'] / base['step_s']:10.2f} "
          f"{r['compile_s'] / base['compile_s']:13.2f}")
  return 0


def _parse_env(spec: str) -> tuple:
  """'NAME:VAR=VALUE,VAR=VALUE' -> (NAME, {VAR: VALUE}); a value may hold ':' and '=',
  not ','."""
  name, sep, assignments = spec.partition(':')
  pairs = [a.partition('=') for a in assignments.split(',')] if sep else []
  if (not name or '=' in name or not pairs
      or any(not var.strip() or not eq for var, eq, _ in pairs)):
    raise ValueError(f'--env {spec!r}: expected NAME:VAR=VALUE[,VAR=VALUE] (a value cannot '
                     'hold a comma)')
  return name, {var: value for var, _, value in pairs}


if __name__ == '__main__':
  from xoftr_jax import runtime   # noqa: E402  (as train.py runs: huge pages for the heap)
  runtime.reexec_with_hugepage_malloc()
  sys.exit(main())
