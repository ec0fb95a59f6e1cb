"""Training-step benchmark: compile time, steps/s and peak memory per config.

    python tools/benchmark_train.py [--configs xoftr_small xoftr_default] [--size 320]
        [--batch 2] [--steps 5] [--objective matching|pretrain]

A synthetic batch (textured images, a known homography) feeds the full jitted
update step of train.py (supervision, model, losses, gradients, AdamW). Each
config runs in its own subprocess so the peak RSS belongs to it.
"""
import argparse
import json
import resource
import statistics
import subprocess
import sys
import time


def synthetic_batch(size: int, batch: int, objective: str, patch: int):
  import cv2
  import numpy as np
  from xoftr_jax import homography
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
      b[f'mae_mask{n}'] = (rng.random((batch, (size // patch) ** 2)) < 0.5).astype(np.float32)
  return b


def measure(args, name: str) -> dict:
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
  batch = {k: jnp.asarray(batch[k]) for k in training.batch_keys(config) if k in batch}
  step = jax.jit(training.make_train_step(config, net, tx), donate_argnums=0)
  t0 = time.perf_counter()
  compiled = step.lower(state, batch).compile()
  compile_s = time.perf_counter() - t0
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


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--configs', nargs='+', default=['xoftr_small', 'xoftr_default'])
  parser.add_argument('--size', type=int, default=320, help='square image side (multiple of 64)')
  parser.add_argument('--batch', type=int, default=2)
  parser.add_argument('--steps', type=int, default=5)
  parser.add_argument('--objective', default='matching', choices=('matching', 'pretrain'))
  parser.add_argument('--one', help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if args.one:
    print(json.dumps(measure(args, args.one)))
    return 0
  rows = []
  for name in args.configs:
    cmd = [sys.executable, __file__, '--one', name, '--size', str(args.size), '--batch',
           str(args.batch), '--steps', str(args.steps), '--objective', args.objective]
    rows.append(json.loads(subprocess.run(cmd, check=True, capture_output=True,
                                          text=True).stdout.strip().splitlines()[-1]))
  print(f'{args.objective} step, {args.size}x{args.size}, batch {args.batch}, device {rows[0]["device"]}')
  print(f"{'config':>16s} {'params M':>9s} {'compile s':>9s} {'step s':>8s} {'steps/s':>8s} "
        f"{'pairs/s':>8s} {'peak RSS MiB':>12s}")
  for r in rows:
    print(f"{r['config']:>16s} {r['params_m']:9.2f} {r['compile_s']:9.1f} {r['step_s']:8.3f} "
          f"{1 / r['step_s']:8.2f} {args.batch / r['step_s']:8.2f} {r['peak_rss_mib']:12.0f}")
  return 0


if __name__ == '__main__':
  sys.exit(main())
