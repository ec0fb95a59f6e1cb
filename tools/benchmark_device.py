"""One short device check (GPU/TPU or CPU): compile time, latency at 512x640, batched throughput.

    python tools/benchmark_device.py [--size 512x640] [--batches 1 4 8] [--runs 10]
        [--set model.matmul_dtype=bfloat16 ...] [--weights W]

For each batch size: the first-call compile of the jitted matcher (seconds),
the median latency of `--runs` calls after 2 warm-ups (`block_until_ready`)
and pairs/s = batch / median. Inputs: the METU-VisTIR pair of
benchmark_inference.py (random images without ../shared/data), repeated over
the batch. Prints the device, so figures from different machines are not mixed.
"""
import argparse
import os
import statistics
import sys
import time

import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from benchmark_inference import SHARED, load_inputs  # noqa: E402 (tools/ is not a package)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--size', default='512x640', help='HxW')
  parser.add_argument('--batches', type=int, nargs='+', default=[1, 4, 8])
  parser.add_argument('--runs', type=int, default=10)
  parser.add_argument('--config', default='xoftr_default')
  parser.add_argument('--set', nargs='*', default=[], help='config overrides key=value')
  parser.add_argument('--weights', default=str(SHARED / 'fixtures/reference/xoftr_random.ckpt'))
  args = parser.parse_args(argv)
  from xoftr_jax import checkpoint, config_utils, model as model_lib, runtime
  config = config_utils.apply_overrides(config_utils.load_config(args.config),
                                        dict(map(config_utils.parse_override, args.set)))
  net = model_lib.build(config)
  if os.path.exists(args.weights):
    variables = checkpoint.read_weights(args.weights, model_lib.variable_shapes(net))
  else:   # a device machine without ../shared: random weights (same cost, other matches)
    print(f'no {args.weights}: random weights', file=sys.stderr)
    variables = model_lib.init_variables(net, jax.random.PRNGKey(0))
  h, w = map(int, args.size.split('x'))
  fwd = jax.jit(net.apply, compiler_options=runtime.compiler_options())
  print(f'device {jax.devices()[0]} ({jax.default_backend()}), {args.size}, config {args.config} '
        f"{' '.join(args.set)}")
  print(f"{'batch':>5s} {'compile s':>9s} {'median s':>9s} {'min s':>7s} {'pairs/s':>8s} {'matches':>8s}")
  for batch in args.batches:
    img0, img1 = (jax.device_put(a) for a in load_inputs(h, w, batch, random=False))
    t0 = time.perf_counter()
    compiled = fwd.lower(variables, img0, img1).compile()
    compile_s = time.perf_counter() - t0
    runtime.release_compile_memory()
    call = lambda: jax.block_until_ready(compiled(variables, img0, img1))
    for _ in range(2):
      out = call()
    times = []
    for _ in range(args.runs):
      t0 = time.perf_counter()
      call()
      times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    print(f'{batch:5d} {compile_s:9.2f} {med:9.4f} {min(times):7.4f} {batch / med:8.2f} '
          f'{int(out.valid.sum()):8d}', flush=True)
  return 0


if __name__ == '__main__':
  sys.exit(main())
