"""Samples per second of the RoadScene homography pipeline for 0, 1 and 2 workers.

    python tools/benchmark_data.py [--root ../shared/data/roadscene] [--batch_size 8]
        [--steps 20] [--resize 640] [--workers 0 1 2]

Each worker count builds a fresh training loader (aligned pairs, random
homography, padded to a square of `--resize`), skips `--warmup` batches (the
worker start-up) and times the next `--steps` batches.
"""
from __future__ import annotations

import argparse
import os
import time

import tqdm

from xoftr_jax.configs import data_presets
from xoftr_jax.data import pipeline

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def benchmark(config, batch_size: int, worker_count: int, warmup: int, steps: int) -> float:
  """Samples per second over `steps` batches after `warmup` batches."""
  loader = pipeline.build_train_loader(config, batch_size, process_index=0, process_count=1,
                                       worker_count=worker_count)
  iterator = iter(loader)
  for _ in range(warmup):
    next(iterator)
  start = time.perf_counter()
  for _ in tqdm.trange(steps, desc=f'{worker_count} workers', leave=False):
    next(iterator)
  elapsed = time.perf_counter() - start
  iterator.close()
  return steps * batch_size / elapsed


def main():
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--root', default=os.path.join(REPO, '..', 'shared', 'data', 'roadscene'))
  parser.add_argument('--batch_size', type=int, default=8)
  parser.add_argument('--steps', type=int, default=20)
  parser.add_argument('--warmup', type=int, default=2)
  parser.add_argument('--resize', type=int, default=640)
  parser.add_argument('--workers', type=int, nargs='+', default=[0, 1, 2])
  args = parser.parse_args()
  if not os.path.isdir(args.root):
    parser.error(f'--root {args.root} is not a directory (RoadScene: visible/ and infrared/)')
  config = data_presets.get_config('roadscene').train
  config.sources.roadscene.root = args.root
  config.sources.roadscene.resize = args.resize
  print(f'RoadScene train pairs, batch {args.batch_size}, {args.resize}x{args.resize}, '
        f'{args.steps} timed batches, {os.cpu_count()} CPUs')
  print('workers  samples/s')
  for workers in args.workers:
    rate = benchmark(config, args.batch_size, workers, args.warmup, args.steps)
    print(f'{workers:7d}  {rate:9.1f}')


if __name__ == '__main__':
  main()
