"""Inference benchmark: compile time, steady-state latency, peak memory and FLOPs.

    python tools/benchmark_inference.py [--weights W] [--config xoftr_default]
        [--sizes 480x640 512x640] [--runs 10] [--max-matches 1024]

Each size runs in its own subprocess so the reported peak RSS belongs to it.
Latency is the median of `--runs` calls after two warm-ups, with
`block_until_ready`. Static shapes: the cost does not depend on how many
matches the weights produce (all `max_matches` slots go through the fine stage).
"""
import argparse
import json
import resource
import statistics
import subprocess
import sys
import time


def measure(args, h, w) -> dict:
  import jax
  import jax.numpy as jnp
  import numpy as np
  from xoftr_jax import checkpoint, config_utils, model as model_lib

  config = config_utils.load_config(args.config)
  config.model.match_coarse.max_matches = args.max_matches
  net = model_lib.build(config)
  variables = (checkpoint.read_weights(args.weights, model_lib.variable_shapes(net)) if args.weights
               else model_lib.init_variables(net, jax.random.PRNGKey(0)))
  rng = np.random.default_rng(0)
  img = jnp.asarray(rng.random((args.batch, h, w, 1), np.float32))
  fwd = jax.jit(net.apply)
  t0 = time.perf_counter()
  compiled = fwd.lower(variables, img, img).compile()
  compile_s = time.perf_counter() - t0
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  for _ in range(2):
    jax.block_until_ready(compiled(variables, img, img))
  times = []
  for _ in range(args.runs):
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(variables, img, img))
    times.append(time.perf_counter() - t0)
  return {'size': f'{h}x{w}', 'batch': args.batch, 'device': str(jax.devices()[0]),
          'compile_s': compile_s, 'median_s': statistics.median(times), 'min_s': min(times),
          'max_s': max(times), 'gflop': (cost or {}).get('flops', float('nan')) / 1e9,
          'peak_rss_mib': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--weights')
  parser.add_argument('--config', default='xoftr_default')
  parser.add_argument('--sizes', nargs='+', default=['480x640', '512x640'], help='HxW')
  parser.add_argument('--runs', type=int, default=10)
  parser.add_argument('--batch', type=int, default=1)
  parser.add_argument('--max-matches', type=int, default=1024)
  parser.add_argument('--one', help=argparse.SUPPRESS)   # internal: measure one size, print JSON
  args = parser.parse_args(argv)
  if args.one:
    h, w = map(int, args.one.split('x'))
    print(json.dumps(measure(args, h, w)))
    return 0
  rows = []
  for size in args.sizes:
    cmd = [sys.executable, __file__, '--one', size, '--config', args.config, '--runs', str(args.runs),
           '--batch', str(args.batch), '--max-matches', str(args.max_matches)]
    if args.weights:
      cmd += ['--weights', args.weights]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    rows.append(json.loads(out.strip().splitlines()[-1]))
  print(f"config {args.config}, max_matches {args.max_matches}, batch {args.batch}, "
        f"device {rows[0]['device']}")
  print(f"{'HxW':>9s} {'compile s':>9s} {'median s':>9s} {'min s':>7s} {'max s':>7s} "
        f"{'GFLOP':>7s} {'GFLOP/s':>8s} {'peak RSS MiB':>12s}")
  for r in rows:
    print(f"{r['size']:>9s} {r['compile_s']:9.2f} {r['median_s']:9.3f} {r['min_s']:7.3f} "
          f"{r['max_s']:7.3f} {r['gflop']:7.1f} {r['gflop'] / r['median_s']:8.1f} {r['peak_rss_mib']:12.0f}")
  return 0


if __name__ == '__main__':
  sys.exit(main())
