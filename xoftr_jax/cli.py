"""Command line: `python -m xoftr_jax match IMAGE0 IMAGE1 [...]` and `python -m xoftr_jax demo`.

Without `--weights` the weights that ship with the package are used
(docs/model_card.md). `demo` builds a visible / pseudo-thermal pair with a known
homography (`xoftr_jax.demo`), matches it and prints the homography error.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _matcher(args):
  """The `api.Matcher` that the shared options describe (weights, config, thresholds)."""
  from xoftr_jax import api
  options = {'preprocess.resize': args.resize, 'model.match_coarse.thr': args.coarse_threshold,
             'model.fine.thr': args.fine_threshold,
             'model.match_coarse.max_matches': args.max_matches}
  return api.Matcher.from_checkpoint(args.weights, args.config,
                                     {k: v for k, v in options.items() if v is not None})


def _report(args, result, seconds: float, image0, image1, text=None) -> None:
  n = len(result['confidence'])
  print(f'{n} matches ({seconds:.2f} s including compilation)')
  if result['num_overflow']:
    print(f"warning: {int(result['num_overflow'])} coarse candidates exceeded --max-matches")
  if args.output:
    np.savez(args.output, keypoints0=result['keypoints0'], keypoints1=result['keypoints1'],
             confidence=result['confidence'])
    print(f'matches written to {args.output}')
  if args.plot:
    from xoftr_jax import visualize
    visualize.save_matches(args.plot, image0, image1, result['keypoints0'],
                           result['keypoints1'], result['confidence'], text=text)
    print(f'match picture written to {args.plot}')


def _match(args) -> None:
  from xoftr_jax import api
  matcher = _matcher(args)
  t0 = time.perf_counter()
  result = matcher.match(args.image0, args.image1)
  _report(args, result, time.perf_counter() - t0, api.load_image(args.image0),
          api.load_image(args.image1))


def _demo(args) -> None:
  from xoftr_jax import demo
  matcher = _matcher(args)
  t0 = time.perf_counter()
  sample = demo.run(matcher, args.image, seed=demo.SEED if args.seed is None else args.seed)
  h, w = sample.image0.shape
  error = (f'{sample.corner_error:.2f} px' if np.isfinite(sample.corner_error)
           else 'no estimate (fewer than 4 matches)')
  lines = [f'{sample.num_matches} matches, {sample.num_inliers} RANSAC inliers (3 px)',
           f'homography mean corner error {error} ({w} x {h} image)']
  _report(args, sample.matches, time.perf_counter() - t0, sample.image0, sample.image1, lines)
  print('\n'.join(lines))


def _add_model_options(p: argparse.ArgumentParser) -> None:
  p.add_argument('--weights', help='official .ckpt or converted .npz weights (default: the '
                 'shipped weights, docs/model_card.md)')
  p.add_argument('--config', help='config name in configs/ or path (default: the one stored '
                 'in a .npz, else xoftr_default)')
  p.add_argument('--resize', type=int,
                 help="longer side for the model (default: the config's preprocess.resize, "
                 '640 for official weights; 0: native size, must be a multiple of 8)')
  p.add_argument('--coarse-threshold', type=float, help='coarse confidence threshold (0.3)')
  p.add_argument('--fine-threshold', type=float, help='fine confidence threshold (0.1)')
  p.add_argument('--max-matches', type=int, help='coarse match slots per pair')
  p.add_argument('--output', help='write keypoints0, keypoints1, confidence to this .npz')
  p.add_argument('--plot', help='write a match picture (PNG) here')


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(prog='python -m xoftr_jax', description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  sub = parser.add_subparsers(dest='command', required=True)
  m = sub.add_parser('match', help='match two images')
  m.add_argument('image0')
  m.add_argument('image1')
  _add_model_options(m)
  m.set_defaults(func=_match)
  d = sub.add_parser('demo', help='match a visible photo with its pseudo-thermal rendering under '
                     'a random homography and print the homography error')
  d.add_argument('--image', help="RGB photo (default: scikit-image's bundled motorcycle_left.png)")
  d.add_argument('--seed', type=int, help='pseudo-thermal rendering and homography '
                 '(default: xoftr_jax.demo.SEED)')
  _add_model_options(d)
  d.set_defaults(func=_demo)
  return parser


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  try:
    args.func(args)
  except (FileNotFoundError, ValueError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  return 0
