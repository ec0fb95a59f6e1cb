"""Throughput of many pairs: `Matcher.match` pair by pair vs `Matcher.match_batch`, side by side.

    python tools/benchmark_batch.py [--weights W] [--config NAME] [--pairs 32]
        [--batch-size 8] [--set preprocess.resize=640 ...]

Pairs: RoadScene visible/infrared pairs from ../shared/data (their sizes vary,
so bucketing groups them). Both ways run the same pairs in one process, after
a warm-up pass of each (every executable compiled first), so the figures are
steady-state pairs/s; the ratio batch / single is the gain of stacking pairs
and dispatching asynchronously. The results of both ways are checked equal.
"""
import argparse
import pathlib
import time

import numpy as np

SHARED = pathlib.Path(__file__).resolve().parents[2] / 'shared'


def roadscene_pairs(n: int) -> list[tuple[str, str]]:
  visible = sorted((SHARED / 'data/roadscene/visible').glob('*'))[:n]
  if len(visible) < n:
    raise SystemExit(f'error: {n} pairs asked, {len(visible)} RoadScene pairs in {SHARED}/data')
  return [(str(v), str(v.parent.parent / 'infrared' / v.name)) for v in visible]


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--weights', help='default: the shipped weights')
  parser.add_argument('--config')
  parser.add_argument('--pairs', type=int, default=32)
  parser.add_argument('--batch-size', type=int, default=8)
  parser.add_argument('--set', nargs='*', default=[], help='config overrides key=value')
  args = parser.parse_args()
  import jax  # pylint: disable=import-outside-toplevel
  from xoftr_jax import api, config_utils  # pylint: disable=import-outside-toplevel
  overrides = dict(config_utils.parse_override(s) for s in args.set) if args.set else None
  matcher = api.Matcher.from_checkpoint(args.weights, args.config, overrides)
  pairs = roadscene_pairs(args.pairs)
  single = lambda: [matcher.match(*p) for p in pairs]
  batch = lambda: matcher.match_batch(pairs, args.batch_size)
  for name, run in (('single', single), ('batch', batch)):   # compile every executable
    t0 = time.perf_counter()
    run()
    print(f'warm-up {name}: {time.perf_counter() - t0:.1f} s')
  timings, results = {}, {}
  for name, run in (('single', single), ('batch', batch)):
    t0 = time.perf_counter()
    results[name] = run()
    timings[name] = time.perf_counter() - t0
  for a, b in zip(results['single'], results['batch']):
    np.testing.assert_allclose(a['keypoints0'], b['keypoints0'], atol=1e-3)
  print(f"{jax.devices()[0].device_kind}, {len(pairs)} RoadScene pairs, resize "
        f"{matcher.config.preprocess.resize}, {len(matcher.compiled_shapes)} executables")
  for name in ('single', 'batch'):
    label = 'match (one pair a call)' if name == 'single' else f'match_batch (batch_size {args.batch_size})'
    print(f'{label:<34} {len(pairs) / timings[name]:8.2f} pairs/s')
  print(f"{'ratio batch / single':<34} {timings['single'] / timings['batch']:8.2f}x")


if __name__ == '__main__':
  main()
