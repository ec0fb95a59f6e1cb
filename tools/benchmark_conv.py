"""One 3x3 backbone convolution in every formulation tried for XLA:CPU, timed side by side.

  python tools/benchmark_conv.py [--size 256x320] [--channels 128] [--runs 7]

The backbone is about 70% of the model's time at 512 x 640 (docs/performance.md),
so a faster 3x3 convolution is the main lever for CPU latency. Each row below is
the same stride-1 'SAME' convolution `[1, H, W, C] -> [1, H, W, C]`, compiled and
timed in this one process; the relative error is against the first row.

* `conv`: `lax.conv_general_dilated`, fp32 or bf16 operands, with the model's
  compiler options (Eigen convolutions) or XLA's defaults (YNNPACK).
* `taps-out`: one bf16 dot of the input against all 9 taps, `[HW, C] @ [C, 9C]`
  (AMX on CPUs that have it), then the sum of 9 shifted slices of the result.
* `rows-out`: 3 horizontal input shifts concatenated, one bf16 dot to the 3 row
  taps, then the sum of 3 shifted output slices.
"""
from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from xoftr_jax import runtime


def conv(x, w, dtype):
  return jax.lax.conv_general_dilated(x.astype(dtype), w.astype(dtype), (1, 1), 'SAME',
                                      dimension_numbers=('NHWC', 'HWIO', 'NHWC'),
                                      preferred_element_type=jnp.float32)


def taps_out(x, w):
  """[1, H, W, C] -> [1, H, W, O] via `[HW, C] @ [C, 9 O]` and 9 shifted output slices."""
  _, h, ww, c = x.shape
  o = w.shape[-1]
  xp = jnp.pad(x.astype(jnp.bfloat16), ((0, 0), (1, 1), (1, 1), (0, 0)))
  taps = jnp.transpose(w, (2, 0, 1, 3)).reshape(c, 9 * o).astype(jnp.bfloat16)
  y = jnp.dot(xp.reshape(-1, c), taps, preferred_element_type=jnp.float32)
  y = y.reshape(1, h + 2, ww + 2, 3, 3, o)
  return sum(y[:, dy:dy + h, dx:dx + ww, dy, dx] for dy in range(3) for dx in range(3))


def rows_out(x, w):
  """[1, H, W, C] -> [1, H, W, O] via 3 concatenated input shifts, one dot, 3 output slices."""
  _, h, ww, c = x.shape
  o = w.shape[-1]
  xp = jnp.pad(x.astype(jnp.bfloat16), ((0, 0), (1, 1), (1, 1), (0, 0)))
  shifted = jnp.concatenate([xp[:, :, dx:dx + ww] for dx in range(3)], axis=-1)  # [1, h+2, w, 3c]
  rows = jnp.transpose(w, (1, 2, 0, 3)).reshape(3 * c, 3 * o).astype(jnp.bfloat16)
  y = jnp.dot(shifted.reshape(-1, 3 * c), rows, preferred_element_type=jnp.float32)
  y = y.reshape(1, h + 2, ww, 3, o)
  return sum(y[:, dy:dy + h, :, dy] for dy in range(3))


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--size', default='256x320', help='HxW of the feature map')
  parser.add_argument('--channels', type=int, default=128)
  parser.add_argument('--runs', type=int, default=7)
  args = parser.parse_args(argv)
  h, w = map(int, args.size.split('x'))
  c = args.channels
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.standard_normal((1, h, w, c)), jnp.float32)
  kernel = jnp.asarray(rng.standard_normal((3, 3, c, c)) * 0.05, jnp.float32)
  model_options = runtime.compiler_options()
  rows = [
      ('conv fp32, model options', lambda a, b: conv(a, b, jnp.float32), model_options),
      ('conv fp32, XLA defaults', lambda a, b: conv(a, b, jnp.float32), {}),
      ('conv bf16, model options', lambda a, b: conv(a, b, jnp.bfloat16), model_options),
      ('conv bf16, XLA defaults', lambda a, b: conv(a, b, jnp.bfloat16), {}),
      ('taps-out bf16', taps_out, model_options),
      ('rows-out bf16', rows_out, model_options),
  ]
  gflop = 2 * 9 * h * w * c * c / 1e9
  print(f'{args.size}, {c} -> {c} channels, {gflop:.1f} GFLOP, {jax.devices()[0].device_kind}')
  print(f"{'formulation':28s} {'median ms':>10s} {'min ms':>8s} {'GFLOP/s':>8s} {'rel err':>8s}")
  reference = None
  for name, fn, options in rows:
    compiled = jax.jit(fn).lower(x, kernel).compile(compiler_options=options)
    out = compiled(x, kernel).block_until_ready()
    reference = out if reference is None else reference
    times = []
    for _ in range(args.runs):
      start = time.perf_counter()
      compiled(x, kernel).block_until_ready()
      times.append(time.perf_counter() - start)
    error = float(jnp.abs(out - reference).max() / jnp.abs(reference).max())
    median = statistics.median(times)
    print(f'{name:28s} {1e3 * median:10.1f} {1e3 * min(times):8.1f} {gflop / median:8.0f} '
          f'{error:8.1e}')


if __name__ == '__main__':
  main()
