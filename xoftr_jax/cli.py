"""Command line: `python -m xoftr_jax match IMAGE0 IMAGE1 --weights PATH ...`."""
from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np


def _match(args) -> int:
  from xoftr_jax import api, config_utils, visualize
  if args.weights is None:
    print(f'error: --weights is required. {api.WEIGHTS_HELP}', file=sys.stderr)
    return 2
  config = (config_utils.load_config(args.config) if args.config
            else api.config_for_weights(args.weights))
  config.preprocess.resize = args.resize
  if args.coarse_threshold is not None:
    config.model.match_coarse.thr = args.coarse_threshold
  if args.fine_threshold is not None:
    config.model.fine.thr = args.fine_threshold
  if args.max_matches is not None:
    config.model.match_coarse.max_matches = args.max_matches
  try:
    matcher = api.Matcher.from_checkpoint(args.weights, config)
    t0 = time.perf_counter()
    result = matcher.match(args.image0, args.image1)
    seconds = time.perf_counter() - t0
  except (FileNotFoundError, ValueError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  n = len(result['confidence'])
  print(f'{n} matches ({seconds:.2f} s including compilation)')
  if result['num_overflow']:
    print(f"warning: {int(result['num_overflow'])} coarse candidates exceeded --max-matches")
  if args.output:
    np.savez(args.output, keypoints0=result['keypoints0'], keypoints1=result['keypoints1'],
             confidence=result['confidence'])
    print(f'matches written to {args.output}')
  if args.plot:
    visualize.save_matches(args.plot, api.load_image(args.image0), api.load_image(args.image1),
                           result['keypoints0'], result['keypoints1'], result['confidence'])
    print(f'match picture written to {args.plot}')
  return 0


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(prog='python -m xoftr_jax', description=__doc__)
  sub = parser.add_subparsers(dest='command', required=True)
  m = sub.add_parser('match', help='match two images')
  m.add_argument('image0')
  m.add_argument('image1')
  m.add_argument('--weights', help='official .ckpt or converted .npz weights')
  m.add_argument('--config', help='config name in configs/ or path (default: the one stored '
                 'in a .npz, else xoftr_default)')
  m.add_argument('--resize', type=int, default=640,
                 help='longer side for the model (0: native size, must be a multiple of 8)')
  m.add_argument('--coarse-threshold', type=float, help='coarse confidence threshold (0.3)')
  m.add_argument('--fine-threshold', type=float, help='fine confidence threshold (0.1)')
  m.add_argument('--max-matches', type=int, help='coarse match slots per pair (1024)')
  m.add_argument('--output', help='write keypoints0, keypoints1, confidence to this .npz')
  m.add_argument('--plot', help='write a match picture (PNG) here')
  m.set_defaults(func=_match)
  return parser


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  return args.func(args)
