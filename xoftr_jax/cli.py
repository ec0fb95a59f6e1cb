"""Command line: `python -m xoftr_jax match IMAGE0 IMAGE1 [...]` and `python -m xoftr_jax demo`.

Without `--weights` the weights that ship with the package are used
(docs/model_card.md). `demo` builds a visible / pseudo-thermal pair with a known
homography (`xoftr_jax.demo`), matches it and prints the homography error.

Every failure is one line `error: ...` on stderr naming the file, key or flag,
and exit status 2 (`--debug` shows the traceback instead). Flags are checked
when parsed, output paths before any work: `--output` writes exactly the path
it is given (a directory, a missing or unwritable parent, or an input file
is refused up front).
"""
from __future__ import annotations

import argparse
import math
import os
import pathlib
import sys
import tempfile
import time
import traceback
import warnings

import numpy as np

from xoftr_jax import config_utils


class UsageError(Exception):
  """A bad command line or path: reported as one line, exit 2."""


class ArgumentParser(argparse.ArgumentParser):
  """argparse whose errors are one line `error: ...` and exit 2 (no usage block)."""

  def error(self, message):
    raise UsageError(message)


def _flag_type(convert, ok, what: str):
  """An argparse `type` that says what the value must be (argparse names the flag)."""
  def parse(text):
    try:
      value = convert(text)
    except (ValueError, OverflowError):
      value = None
    if value is None or not ok(value):
      raise argparse.ArgumentTypeError(f'must be {what}, got {text!r}')
    return value
  return parse


def int_flag(lo: int, hi: int):
  return _flag_type(int, lambda v: lo <= v <= hi, f'an integer in [{lo}, {hi}]')


def unit_flag():
  return _flag_type(float, lambda v: math.isfinite(v) and 0 <= v <= 1, 'a number in [0, 1]')


def check_output(flag: str, path: str, inputs=()) -> pathlib.Path:
  """`path` if a file can be written there without touching an input; else UsageError."""
  if not path:
    raise UsageError(f'{flag}: empty path')
  out = pathlib.Path(path)
  if out.is_dir():
    raise UsageError(f'{flag} {path}: is a directory; give a file name')
  if out.exists() and not out.is_file():
    raise UsageError(f'{flag} {path}: exists and is not a regular file')
  parent = out.parent
  if not parent.is_dir():
    raise UsageError(f'{flag} {path}: the directory {parent} does not exist')
  if not os.access(parent, os.W_OK | os.X_OK) or (out.exists() and not os.access(out, os.W_OK)):
    raise UsageError(f'{flag} {path}: not writable')
  for other in inputs:
    if other and out.exists() and pathlib.Path(other).exists() and out.samefile(other):
      raise UsageError(f'{flag} {path}: is an input file; give another name')
  return out


def _check_input(flag: str, path) -> None:
  if path is not None and not pathlib.Path(path).is_file():
    raise UsageError(f'{flag} {path}: does not exist or is not a file')


def _check_paths(args) -> None:
  """All paths before any work: inputs exist, outputs can be written."""
  images = [getattr(args, n, None) for n in ('image0', 'image1', 'image')]
  if args.weights is not None and not pathlib.Path(args.weights).is_file():
    from xoftr_jax import api  # pylint: disable=import-outside-toplevel
    raise UsageError(f'--weights {args.weights}: does not exist or is not a file. {api.WEIGHTS_HELP}')
  for flag, path in (('image0', getattr(args, 'image0', None)),
                     ('image1', getattr(args, 'image1', None)),
                     ('--image', getattr(args, 'image', None))):
    _check_input(flag, path)
  if args.config and args.config.endswith('.py'):
    _check_input('--config', args.config)
  inputs = [p for p in images + [args.weights] if p]
  if args.output:
    check_output('--output', args.output, inputs)
  if args.plot:
    import cv2  # pylint: disable=import-outside-toplevel
    check_output('--plot', args.plot, inputs)
    if not cv2.haveImageWriter(args.plot):
      raise UsageError(f'--plot {args.plot}: not a picture format OpenCV writes (use .png or .jpg)')
  if args.output and args.plot and os.path.abspath(args.output) == os.path.abspath(args.plot):
    raise UsageError('--output and --plot name the same file')


def _matcher(args):
  """The `api.Matcher` that the shared options describe (weights, config, thresholds)."""
  from xoftr_jax import api  # pylint: disable=import-outside-toplevel
  options = {'preprocess.resize': args.resize, 'model.match_coarse.thr': args.coarse_threshold,
             'model.fine.thr': args.fine_threshold,
             'model.match_coarse.max_matches': args.max_matches}
  return api.Matcher.from_checkpoint(args.weights, args.config,
                                     {k: v for k, v in options.items() if v is not None})


def _write_matches(path: str, result) -> None:
  """The matches as an .npz at exactly `path` (written whole, then renamed into place)."""
  out = pathlib.Path(path)
  fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f'.{out.name}.', suffix='.tmp')
  try:
    with os.fdopen(fd, 'wb') as f:
      np.savez(f, keypoints0=result['keypoints0'], keypoints1=result['keypoints1'],
               confidence=result['confidence'])
    os.replace(tmp, out)
  except BaseException:
    os.unlink(tmp)
    raise


def _report(args, result, seconds: float, image0, image1, text=None) -> None:
  n = len(result['confidence'])
  print(f'{n} matches ({seconds:.2f} s including compilation)')
  if result['num_overflow']:
    print(f"warning: {int(result['num_overflow'])} coarse candidates exceeded --max-matches")
  if args.output:
    _write_matches(args.output, result)
    print(f'matches written to {args.output}')
  if args.plot:
    from xoftr_jax import visualize  # pylint: disable=import-outside-toplevel
    visualize.save_matches(args.plot, image0, image1, result['keypoints0'],
                           result['keypoints1'], result['confidence'], text=text)
    print(f'match picture written to {args.plot}')


def _match(args) -> None:
  from xoftr_jax import api  # pylint: disable=import-outside-toplevel
  image0, image1 = api.load_image(args.image0), api.load_image(args.image1)
  matcher = _matcher(args)
  t0 = time.perf_counter()
  result = matcher.match(args.image0, args.image1)
  _report(args, result, time.perf_counter() - t0, image0, image1)


def _demo(args) -> None:
  from xoftr_jax import demo  # pylint: disable=import-outside-toplevel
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
  p.add_argument('--resize', type=int_flag(0, config_utils.MAX_SIDE),
                 help="longer side for the model (default: the config's preprocess.resize, "
                 f'640 for official weights; 0: native size, a multiple of 8; at most '
                 f'{config_utils.MAX_SIDE})')
  p.add_argument('--coarse-threshold', type=unit_flag(),
                 help='coarse confidence threshold in [0, 1] (0.3)')
  p.add_argument('--fine-threshold', type=unit_flag(),
                 help='fine confidence threshold in [0, 1] (0.1)')
  p.add_argument('--max-matches', type=int_flag(1, config_utils.MAX_MATCHES),
                 help=f'coarse match slots per pair, 1 to {config_utils.MAX_MATCHES} (clamped to '
                 'the candidates an image pair can have)')
  p.add_argument('--output', help='write keypoints0, keypoints1, confidence as an .npz to '
                 'exactly this path')
  p.add_argument('--plot', help='write a match picture (.png or .jpg) here')
  p.add_argument('--debug', action='store_true', help='show the traceback of an error')


def build_parser() -> argparse.ArgumentParser:
  parser = ArgumentParser(prog='python -m xoftr_jax', description=__doc__,
                          formatter_class=argparse.RawDescriptionHelpFormatter)
  sub = parser.add_subparsers(dest='command', required=True, parser_class=ArgumentParser)
  m = sub.add_parser('match', help='match two images')
  m.add_argument('image0')
  m.add_argument('image1')
  _add_model_options(m)
  m.set_defaults(func=_match)
  d = sub.add_parser('demo', help='match a visible photo with its pseudo-thermal rendering under '
                     'a random homography and print the homography error')
  d.add_argument('--image', help="RGB photo (default: scikit-image's bundled motorcycle_left.png)")
  d.add_argument('--seed', type=int_flag(0, 2 ** 32 - 1),
                 help='pseudo-thermal rendering and homography (default: xoftr_jax.demo.SEED)')
  _add_model_options(d)
  d.set_defaults(func=_demo)
  return parser


def one_line(error: BaseException) -> str:
  """`error: ...` for an exception, on one line (multi-line listings joined by '; ')."""
  text = '; '.join(line.strip() for line in str(error).splitlines() if line.strip())
  if not isinstance(error, (UsageError, ValueError, OSError)) or not text:
    text = f'{type(error).__name__}: {text}' if text else type(error).__name__
  return f'error: {text}'


def _show_warning(message, category, filename, lineno, file=None, line=None):
  """Warnings on one line, `warning: ...` (the API's DegenerateImageWarning)."""
  print(f'warning: {message}', file=sys.stderr if file is None else file)


def run(func, args, debug: bool) -> int:
  """`func(args)`; any failure -> one line on stderr and 2 (the traceback with `debug`)."""
  try:
    func(args)
  except KeyboardInterrupt:
    print('error: interrupted', file=sys.stderr)
    return 130
  except Exception as e:  # pylint: disable=broad-except  (one line, whatever failed)
    if debug:
      traceback.print_exc()
    hint = '' if debug or isinstance(e, UsageError) else ' (--debug shows the traceback)'
    print(one_line(e) + hint, file=sys.stderr)
    return 2
  return 0


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else list(argv)
  debug = '--debug' in argv
  try:
    args = build_parser().parse_args(argv)
  except UsageError as e:
    print(one_line(e), file=sys.stderr)
    return 2
  with warnings.catch_warnings():
    warnings.showwarning = _show_warning
    def work(args):
      _check_paths(args)
      args.func(args)
    return run(work, args, debug)
