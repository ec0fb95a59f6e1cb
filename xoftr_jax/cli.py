"""Command line: `xoftr-jax match IMAGE0 IMAGE1 [...]`, `xoftr-jax match --pairs PAIRS
--output-dir DIR` and `xoftr-jax demo` (or `python -m xoftr_jax ...`).

Without `--weights` the weights that ship with the package are used
(docs/model_card.md). `--pairs` matches many pairs in batches
(`Matcher.match_iter`), one .npz per pair. `demo` builds a visible /
pseudo-thermal pair with a known homography (`xoftr_jax.demo`), matches it and
prints the homography error. Compiled programs are kept in JAX's persistent
cache (`JAX_COMPILATION_CACHE_DIR`, default ~/.cache/xoftr-jax/jax; set it
empty to turn it off), so only the first run on a size waits for the compiler.

Every failure is one line `error: ...` on stderr naming the file, key or flag,
and exit status 2 (`--debug` shows the traceback instead). Flags are checked
when parsed, output paths before any work: `--output` writes exactly the path
it is given (a directory, a missing or unwritable parent, or an input file
is refused up front).
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import pathlib
import sys
import time
import traceback
import warnings

import numpy as np

import xoftr_jax
from xoftr_jax import config_utils, files, runtime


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
  longest = files.longest_name_bytes(out.name)   # the name, or the temporary one written first
  if (len(os.fsencode(out.name)) > MAX_NAME_BYTES
      or len(os.fsencode(os.path.abspath(out.parent))) + 1 + longest >= MAX_PATH_BYTES):
    raise UsageError(f'{flag} {files.shown_text(path, 300)}: a name over {MAX_NAME_BYTES} bytes '
                     f'or a path over {MAX_PATH_BYTES - 1:,}')
  if out.is_dir():
    raise UsageError(f'{flag} {path}: is a directory; give a file name')
  if out.exists() and not out.is_file():
    raise UsageError(f'{flag} {path}: exists and is not a regular file')
  parent = out.parent
  if not parent.is_dir():
    raise UsageError(f'{flag} {path}: the directory {parent} does not exist')
  if not os.access(parent, os.W_OK | os.X_OK) or (out.exists() and not os.access(out, os.W_OK)):
    raise UsageError(f'{flag} {path}: not writable')
  if any(other and same_file(out, other) for other in inputs):
    raise UsageError(f'{flag} {path}: is an input file; give another name')
  if in_package(out):
    raise UsageError(f'{flag} {path}: is in the installed xoftr-jax package (its code, configs, '
                     'shipped weights or installed files); give another place')
  return out


def _package_dirs() -> list[str]:
  """The directories of the package's files (configs/ and tools/ are installed apart)."""
  import importlib.util  # pylint: disable=import-outside-toplevel
  dirs = [os.path.dirname(os.path.realpath(xoftr_jax.__file__))]
  for name in ('xoftr_jax.configs', 'xoftr_jax.tools'):
    spec = importlib.util.find_spec(name)
    dirs += [os.path.realpath(d) for d in (spec.submodule_search_locations or [])] if spec else []
  return dirs


# pip's files for xoftr-jax outside the package, found by name on sys.path (not read from
# RECORD: a stray metadata directory on sys.path may hold a huge or unreadable one).
_INSTALLED = ('xoftr_jax-*.dist-info', 'xoftr_jax*.egg-info', 'xoftr_jax*.pth',
              '__editable__*xoftr_jax*', '__pycache__/__editable__*xoftr_jax*')


def _installed_files() -> set:
  """(device, inode) of the files and metadata directories installed for xoftr-jax beside
  its package (`_INSTALLED`: an editable install's .pth and finder, which every Python
  start reads, the metadata) and of its console script."""
  import glob  # pylint: disable=import-outside-toplevel
  import shutil  # pylint: disable=import-outside-toplevel
  import sysconfig  # pylint: disable=import-outside-toplevel
  found = [shutil.which('xoftr-jax'), os.path.join(sysconfig.get_path('scripts'), 'xoftr-jax')]
  for entry in dict.fromkeys(sys.path):
    if os.path.isdir(entry or '.'):
      found += [m for pattern in _INSTALLED
                for m in glob.glob(os.path.join(glob.escape(entry or '.'), pattern))]
  return {_file_id(f) for f in found if f} - {None}


def in_package(path) -> bool:
  """Whether `path` lies in the package (every run reads its configs, xoftr_default.py the
  base of the others, and may read its shipped weights) or is one of its installed files:
  a directory of it or an `_installed_files` file or directory, compared by (device, inode)
  with links resolved (so case variants on a case-insensitive disk too), is `path` or above
  it. A hard link of a package file elsewhere is not; outputs are written to a new file
  and renamed (`files.write_atomic`), so it is never written through."""
  ids = ({_file_id(d) for d in _package_dirs()} | _installed_files()) - {None}
  resolved = pathlib.Path(os.path.realpath(path))
  return any(_file_id(d) in ids for d in (resolved, *resolved.parents))


def _file_id(path):
  """(device, inode) of an existing file (links resolved), else None."""
  try:
    st = os.stat(path)
  except (OSError, ValueError):
    return None
  return st.st_dev, st.st_ino


def same_file(a, b) -> bool:
  """Whether paths `a` and `b` name one file: the same (device, inode) when both exist
  (hard links, symlinks), else the same path with links resolved (outputs not yet written)."""
  ids = _file_id(a), _file_id(b)
  if None not in ids:
    return ids[0] == ids[1]
  return os.path.realpath(a) == os.path.realpath(b)


# pyproject.toml's [train] extra (import names): the training stack, which inference never imports.
TRAIN_EXTRA = ('grain', 'h5py', 'optax', 'orbax.checkpoint', 'tensorboardX')


def require_train_extra(purpose: str, modules=TRAIN_EXTRA) -> None:
  """Imports `modules`; UsageError naming the missing ones and the [train] extra."""
  import importlib  # pylint: disable=import-outside-toplevel
  missing = []
  for name in modules:
    try:
      importlib.import_module(name)
    except ImportError:
      missing.append(name)
  if missing:
    raise UsageError(f"{purpose} needs the [train] extra ({', '.join(missing)} missing): "
                     "pip install 'xoftr-jax[train]'")


def _check_input(flag: str, path) -> None:
  if path is not None and not pathlib.Path(path).is_file():
    raise UsageError(f'{flag} {path}: does not exist or is not a file')


MAX_PAIRS = 100_000              # pairs in one --pairs file (~3 s to check)
MAX_PAIRS_FILE_BYTES = 64 << 20   # its size (split larger lists)
MAX_PAIRS_LINE_BYTES = 1 << 14    # one line: two paths
MAX_PAIRS_PATH_CHARS = 1 << 26    # all their paths, joined to the file's directory
MAX_PAIRS_LINES = 10 * MAX_PAIRS  # blank and comment lines included (~1.3 s to read)
MAX_NAME_BYTES = 255              # of an output file name (ext4, XFS, APFS, NTFS)
MAX_PATH_BYTES = 4096             # Linux's PATH_MAX, its NUL included


def read_pairs(path: str) -> list[tuple[str, str]]:
  """A pairs file: one `IMAGE0 IMAGE1` per line (whitespace between; blank lines and
  `#` comments skipped), UTF-8, relative paths from the file's directory; every image must
  exist (UsageError naming the line). At most `MAX_PAIRS_FILE_BYTES`, `MAX_PAIRS_LINES`
  lines and `MAX_PAIRS` pairs, read line by line (memory follows the pairs, not the file)."""
  file = pathlib.Path(path)
  _check_input('--pairs', path)
  if file.stat().st_size > MAX_PAIRS_FILE_BYTES:
    raise UsageError(f'--pairs {path}: {file.stat().st_size:,} bytes; at most '
                     f'{MAX_PAIRS_FILE_BYTES:,} are read (split the file)')
  pairs, read, chars = [], 0, 0
  with open(file, 'rb') as f:
    for n, raw in enumerate(iter(lambda: f.readline(MAX_PAIRS_LINE_BYTES + 1), b''), 1):
      read += len(raw)
      if read > MAX_PAIRS_FILE_BYTES:   # the file grew while read
        raise UsageError(f'--pairs {path}: over {MAX_PAIRS_FILE_BYTES:,} bytes')
      if n > MAX_PAIRS_LINES:   # 64 MiB of blank lines took 90 s
        raise UsageError(f'--pairs {path}: more than {MAX_PAIRS_LINES:,} lines (split the file)')
      if len(raw) > MAX_PAIRS_LINE_BYTES:   # before .split() makes a string of each field
        raise UsageError(f'--pairs {path}, line {n}: longer than {MAX_PAIRS_LINE_BYTES:,} bytes')
      try:   # a byte-order mark (Notepad's UTF-8) is dropped
        line = raw.decode('utf-8-sig' if n == 1 else 'utf-8')
      except UnicodeDecodeError:
        raise UsageError(f'--pairs {path}, line {n}: not UTF-8 text') from None
      fields = line.split('#', 1)[0].encode().split()   # ASCII whitespace only (not U+3000)
      fields = [f.decode() for f in fields]
      if not fields:
        continue
      if len(fields) != 2:
        raise UsageError(f'--pairs {path}, line {n}: expected two image paths, got '
                         f'{len(fields)} fields')
      pair = tuple(str(file.parent / f) for f in fields)
      chars += len(pair[0]) + len(pair[1])
      if chars > MAX_PAIRS_PATH_CHARS:   # a deep directory makes each field a long path
        raise UsageError(f'--pairs {path}, line {n}: the paths so far take more than '
                         f'{MAX_PAIRS_PATH_CHARS:,} characters (split the file)')
      for image in pair:
        if not pathlib.Path(image).is_file():
          raise UsageError(f'--pairs {path}, line {n}: {files.shown_text(image, 300)} does not '
                           'exist or is not a file')
      if len(pairs) == MAX_PAIRS:
        raise UsageError(f'--pairs {path}, line {n}: more than {MAX_PAIRS:,} pairs (split the '
                         'file)')
      pairs.append(pair)
  if not pairs:
    raise UsageError(f'--pairs {path}: no pairs in the file')
  return pairs


def _check_pairs_mode(args) -> None:
  """`match` takes two images or `--pairs` with `--output-dir`, not both."""
  if args.pairs is None:
    if args.image0 is None or args.image1 is None:
      raise UsageError('match needs IMAGE0 IMAGE1, or --pairs FILE --output-dir DIR')
    if args.output_dir:
      raise UsageError('--output-dir goes with --pairs (use --output for one pair)')
    return
  if args.image0 is not None:
    raise UsageError('give IMAGE0 IMAGE1 or --pairs, not both')
  if args.output is not None or args.plot is not None:
    raise UsageError('--output and --plot are for one pair; --pairs writes to --output-dir')
  if not args.output_dir:
    raise UsageError('--pairs needs --output-dir DIR (one .npz per pair)')
  out = pathlib.Path(args.output_dir)
  if out.exists() and not out.is_dir():
    raise UsageError(f'--output-dir {out}: exists and is not a directory')
  if in_package(out):
    raise UsageError(f'--output-dir {out}: is in the installed xoftr-jax package; give another '
                     'place')
  if len(os.fsencode(os.path.abspath(out))) + 1 + MAX_NAME_BYTES >= MAX_PATH_BYTES:
    raise UsageError(f'--output-dir {out}: too deep: a file in it could have a path over '
                     f'{MAX_PATH_BYTES - 1:,} bytes')
  if not out.parent.is_dir():
    raise UsageError(f'--output-dir {out}: the directory {out.parent} does not exist')
  args.pair_list = read_pairs(args.pairs)   # before the directory is made: nothing left on error
  if out.is_dir():   # no output file may replace an input (a weights file named like one)
    inputs = {p for pair in args.pair_list for p in pair} | {args.pairs, *_read_files(args)}
    ids = {_file_id(p) for p in inputs} - {None}
    for i, pair in enumerate(args.pair_list):
      target = out / pair_output_name(i, len(args.pair_list), pair)
      if _file_id(target) in ids:
        raise UsageError(f'--output-dir {out}: {target.name} would replace an input file')
  out.mkdir(exist_ok=True)
  if not os.access(out, os.W_OK | os.X_OK):
    raise UsageError(f'--output-dir {out}: not writable')


def _read_files(args) -> list:
  """`--weights` and the file of `--config` (a path, or a name in configs/), which no output
  may replace (nor any file of the package: `in_package`)."""
  files = [args.weights, config_utils.config_file(args.config) if args.config else None]
  return [f for f in files if f]


def _check_paths(args) -> None:
  """All paths before any work: inputs exist, outputs can be written."""
  if args.command == 'match':
    _check_pairs_mode(args)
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
  inputs = [p for p in images if p] + _read_files(args)
  if args.output is not None:
    check_output('--output', args.output, inputs)
  if args.plot is not None:
    import cv2  # pylint: disable=import-outside-toplevel
    check_output('--plot', args.plot, inputs)
    if not cv2.haveImageWriter(args.plot):
      raise UsageError(f'--plot {args.plot}: not a picture format OpenCV writes (use .png or .jpg)')
  if args.output is not None and args.plot is not None and same_file(args.output, args.plot):
    raise UsageError('--output and --plot name the same file')


def _check_picture(args, image0, image1) -> None:
  """--plot's format can hold the picture of the decoded images (EXIF orientation applied),
  checked before the weights load and the matching."""
  if args.plot is None:
    return
  from xoftr_jax import visualize  # pylint: disable=import-outside-toplevel
  try:
    visualize.check_picture_size(args.plot, image0.shape[1::-1], image1.shape[1::-1])
  except ValueError as e:
    raise UsageError(f'--plot {args.plot}: {e}') from None


def _matcher(args):
  """The `api.Matcher` that the shared options describe (weights, config, thresholds)."""
  from xoftr_jax import api  # pylint: disable=import-outside-toplevel
  options = {'preprocess.resize': args.resize, 'model.match_coarse.thr': args.coarse_threshold,
             'model.fine.thr': args.fine_threshold,
             'model.fine.pair_min_matches': args.pair_min_matches,
             'model.fine.pair_thr': args.pair_threshold,
             'model.match_coarse.max_matches': args.max_matches}
  return api.Matcher.from_checkpoint(args.weights, args.config,
                                     {k: v for k, v in options.items() if v is not None})


def _write_matches(path, result, **extra) -> None:
  """The matches (and `extra` arrays) as an .npz at exactly `path` (`checkpoint.write_npz`:
  written whole, then renamed into place)."""
  from xoftr_jax import checkpoint  # pylint: disable=import-outside-toplevel
  checkpoint.write_npz(path, {'keypoints0': result['keypoints0'],
                              'keypoints1': result['keypoints1'],
                              'confidence': result['confidence'], **extra})


def _verify(args, result):
  """`geometry.verify` of a result with `--ransac`, else None."""
  if not args.ransac:
    return None
  from xoftr_jax import geometry  # pylint: disable=import-outside-toplevel
  return geometry.verify(result['keypoints0'], result['keypoints1'], args.ransac,
                         threshold=args.ransac_threshold)


def _report(args, result, seconds: float, image0, image1, text=None) -> None:
  n = len(result['confidence'])
  verified = _verify(args, result)
  inliers = (f", {verified['num_inliers']} inliers ({args.ransac}, {args.ransac_threshold:g} px)"
             if verified else '')
  print(f'{n} matches{inliers} ({seconds:.2f} s including compilation)')
  extra = {'inliers': verified['inliers']} if verified else {}
  if args.output is not None:
    _write_matches(args.output, result, **extra)
    print(f'matches written to {args.output}')
  if args.plot is not None:
    from xoftr_jax import visualize  # pylint: disable=import-outside-toplevel
    visualize.save_matches(args.plot, image0, image1, result['keypoints0'],
                           result['keypoints1'], result['confidence'], text=text, **extra)
    print(f'match picture written to {args.plot}')


def pair_output_name(i: int, count: int, pair) -> str:
  """`NNNNN_STEM0_STEM1.npz`: pair `i` of `count` in a pairs file, the stems cut (whole
  characters) so that the name fits `MAX_NAME_BYTES` bytes; NNNNN keeps it unique."""
  prefix = f'{i:0{max(5, len(str(count - 1)))}d}_'
  budget = (MAX_NAME_BYTES - len(prefix) - len('_.npz')) // 2
  stems = []
  for image in pair:   # whole characters off the end, counted as the file system's bytes
    stem = pathlib.Path(image).stem[:budget]
    while len(os.fsencode(stem)) > budget:
      stem = stem[:-1]
    stems.append(stem)
  return prefix + '_'.join(stems) + '.npz'


def _match_pairs(args, matcher) -> None:
  """`--pairs`: batches through `Matcher.match_iter`, one .npz per pair in `--output-dir`
  (`NNNNN_STEM0_STEM1.npz`, NNNNN the pair's place in the file), a progress bar."""
  from tqdm import tqdm  # pylint: disable=import-outside-toplevel
  pairs, out = args.pair_list, pathlib.Path(args.output_dir)
  matches = inliers = 0
  t0 = time.perf_counter()
  with tqdm(total=len(pairs), unit='pair', file=sys.stderr, dynamic_ncols=True) as bar:
    for i, result in matcher.match_iter(pairs, args.batch_size):
      verified = _verify(args, result)
      extra = {'inliers': verified['inliers']} if verified else {}
      _write_matches(out / pair_output_name(i, len(pairs), pairs[i]), result, image0=pairs[i][0],
                     image1=pairs[i][1], **extra)
      matches += len(result['confidence'])
      inliers += verified['num_inliers'] if verified else 0
      bar.update()
  seconds = time.perf_counter() - t0
  counts = f'{matches / len(pairs):.1f} matches'
  if args.ransac:
    counts += f', {inliers / len(pairs):.1f} inliers ({args.ransac})'
  print(f'{len(pairs)} pairs, {counts} per pair on average, {seconds:.1f} s '
        f'({len(pairs) / seconds:.2f} pairs/s including compilation); written to {out}')


def _match(args) -> None:
  if args.pairs is not None:
    _match_pairs(args, _matcher(args))
    return
  from xoftr_jax import api  # pylint: disable=import-outside-toplevel
  image0, image1 = api.load_image(args.image0), api.load_image(args.image1)   # decoded once
  _check_picture(args, image0, image1)
  matcher = _matcher(args)
  t0 = time.perf_counter()
  result = matcher.match(image0, image1)
  _report(args, result, time.perf_counter() - t0, image0, image1)


def _demo(args) -> None:
  from xoftr_jax import demo  # pylint: disable=import-outside-toplevel
  rgb = demo.read_photo(args.image)
  _check_picture(args, rgb, rgb)   # the pair is the photo and its warped rendering
  matcher = _matcher(args)
  t0 = time.perf_counter()
  sample = demo.run(matcher, rgb, seed=demo.SEED if args.seed is None else args.seed)
  h, w = sample.image0.shape
  error = (f'{sample.corner_error:.2f} px' if np.isfinite(sample.corner_error)
           else 'no estimate (fewer than 4 matches)')
  lines = [f'{sample.num_matches} matches, {sample.num_inliers} RANSAC inliers (3 px)',
           f'homography mean corner error {error} ({w} x {h} image)']
  _report(args, sample.matches, time.perf_counter() - t0, sample.image0, sample.image1, lines)
  print('\n'.join(lines))


def _help_defaults() -> dict:
  """{setting: 'the shipped weights' value, official weights' value'} for the help texts,
  read from the shipped weights' stored config and configs/xoftr_default.py."""
  from xoftr_jax import pretrained  # pylint: disable=import-outside-toplevel
  official = config_utils.load_config('xoftr_default')
  try:
    shipped = pretrained.stored_config()
  except (OSError, ValueError, KeyError):   # an incomplete install: the error comes at load
    shipped = None
  keys = {'resize': ('preprocess', 'resize'), 'coarse': ('model', 'match_coarse', 'thr'),
          'fine': ('model', 'fine', 'thr'), 'max_matches': ('model', 'match_coarse', 'max_matches'),
          'pair_min': ('model', 'fine', 'pair_min_matches'),
          'pair_thr': ('model', 'fine', 'pair_thr')}
  def value(config, path):
    # A key the stored config predates reads as today's default (config_utils.on_defaults).
    for key in path:
      if key not in config:
        return value(official, path)
      config = config[key]
    return config
  return {name: (f'default: the config stored with the weights, {value(shipped, path)} for the '
                 f'shipped ones, {value(official, path)} for official .ckpt/.safetensors '
                 '(xoftr_default)' if shipped else
                 f'default: the config stored with the weights, else {value(official, path)}')
          for name, path in keys.items()}


def _add_model_options(p: argparse.ArgumentParser, defaults: dict) -> None:
  p.add_argument('--weights', help='official .ckpt, .safetensors (with or without the '
                 "'matcher.' prefix) or converted .npz weights (default: the shipped weights, "
                 'docs/model_card.md)')
  p.add_argument('--config', help='config name in configs/ or path (default: the one stored '
                 'in a .npz, else xoftr_default)')
  p.add_argument('--resize', type=int_flag(0, config_utils.MAX_SIDE),
                 help=f"longer side for the model ({defaults['resize']}; 0: native size, a "
                 f'multiple of 8; at most {config_utils.MAX_SIDE})')
  p.add_argument('--coarse-threshold', type=unit_flag(),
                 help=f"coarse confidence threshold in [0, 1] ({defaults['coarse']})")
  p.add_argument('--fine-threshold', type=unit_flag(),
                 help=f"fine confidence threshold in [0, 1] ({defaults['fine']})")
  p.add_argument('--pair-min-matches', type=int_flag(0, config_utils.MAX_MATCHES),
                 help='per-pair gate: a pair keeps its matches only if at least this many have '
                 f"a fine confidence over --pair-threshold; 0: off ({defaults['pair_min']})")
  p.add_argument('--pair-threshold', type=unit_flag(),
                 help=f"the per-pair gate's confidence in [0, 1] ({defaults['pair_thr']})")
  p.add_argument('--max-matches', type=int_flag(1, config_utils.MAX_MATCHES),
                 help=f'coarse match slots per pair, 1 to {config_utils.MAX_MATCHES}, clamped '
                 f"to the candidates an image pair can have ({defaults['max_matches']})")
  p.add_argument('--ransac', choices=('homography', 'fundamental'),
                 help='verify the matches with a MAGSAC++ homography or fundamental matrix '
                 '(xoftr_jax.geometry.verify): the summary counts inliers, --output and '
                 '--output-dir files get an inliers mask, --plot draws the inliers')
  p.add_argument('--ransac-threshold', type=_flag_type(float, lambda v: math.isfinite(v) and v > 0,
                                                       'a positive number'), default=3.0,
                 help='--ransac error threshold in pixels (default: %(default)s)')
  p.add_argument('--output', help='write keypoints0, keypoints1, confidence (and inliers) as '
                 'an .npz to exactly this path')
  p.add_argument('--plot', help='write a match picture (.png or .jpg) here')
  p.add_argument('--debug', action='store_true', help='show the traceback of an error')


def build_parser() -> argparse.ArgumentParser:
  parser = ArgumentParser(prog='xoftr-jax', description=__doc__,
                          formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--version', action='version', version=f'%(prog)s {xoftr_jax.__version__}')
  sub = parser.add_subparsers(dest='command', required=True, parser_class=ArgumentParser)
  defaults = _help_defaults()
  m = sub.add_parser('match', help='match two images, or the pairs of a pairs file')
  m.add_argument('image0', nargs='?', help='first image (e.g. visible), a path OpenCV reads; '
                 '16-bit files keep their depth')
  m.add_argument('image1', nargs='?', help='second image (e.g. thermal)')
  m.add_argument('--pairs', help='a text file of pairs, one "IMAGE0 IMAGE1" a line (relative '
                 'paths from the file\'s directory; # comments), matched in batches')
  m.add_argument('--output-dir', help='with --pairs: one .npz per pair here (created if missing)')
  m.add_argument('--batch-size', type=int_flag(1, 256), default=4,
                 help='with --pairs: pairs of one input size stacked per model call '
                 '(default: %(default)s)')
  _add_model_options(m, defaults)
  m.set_defaults(func=_match)
  d = sub.add_parser('demo', help='match a visible photo with its pseudo-thermal rendering under '
                     'a random homography and print the homography error')
  d.add_argument('--image', help="RGB photo (default: scikit-image's bundled motorcycle_left.png)")
  d.add_argument('--seed', type=int_flag(0, 2 ** 32 - 1),
                 help='pseudo-thermal rendering and homography (default: xoftr_jax.demo.SEED)')
  _add_model_options(d, defaults)
  d.set_defaults(func=_demo)
  for name, (_, text) in TOOLS.items():
    sub.add_parser(name, help=f'{text}; {name} --help for its options', add_help=False)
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


class _OneLineLog(logging.Formatter):
  """The API's log lines as `note: ...` (compiling) or `warning: ...` (overflow)."""

  def format(self, record):
    return f"{'note' if record.levelno < logging.WARNING else 'warning'}: {record.getMessage()}"


def default_compilation_cache() -> None:
  """JAX's persistent compilation cache at ~/.cache/xoftr-jax/jax unless
  JAX_COMPILATION_CACHE_DIR is set (empty: off). Before JAX is imported: the command
  line and every way of starting train.py call it."""
  if 'JAX_COMPILATION_CACHE_DIR' not in os.environ:
    base = pathlib.Path(os.environ.get('XDG_CACHE_HOME') or pathlib.Path.home() / '.cache')
    os.environ['JAX_COMPILATION_CACHE_DIR'] = str(base / 'xoftr-jax' / 'jax')


# `xoftr-jax NAME ARGS...` runs the script tools/<module>.py, installed as xoftr_jax.tools
# (`train` is also the checkout's top-level train.py).
TOOLS = {'convert': ('convert_weights', 'convert an official .ckpt / .safetensors or a train.py '
                     'run to the project .npz'),
         'eval-homography': ('eval_homography', 'the homography benchmark (tools/eval_homography.py)'),
         'eval-pose': ('eval_pose', 'the relative pose benchmark (tools/eval_pose.py)'),
         'train': ('train', 'train XoFTR (train.py; needs the [train] extra)')}


def run_tool(name: str, argv) -> int:
  """`main(argv, prog)` of the tool `name` (`TOOLS`) -> its exit status; its help and
  errors name it `xoftr-jax NAME`."""
  import importlib  # pylint: disable=import-outside-toplevel
  module = importlib.import_module(f'xoftr_jax.tools.{TOOLS[name][0]}')
  return module.main(list(argv), prog=f'xoftr-jax {name}') or 0


def console_main() -> int:
  """The `xoftr-jax` command and `python -m xoftr_jax`: `main()` with huge pages for
  the heap (`runtime.reexec_with_hugepage_malloc`)."""
  runtime.reexec_with_hugepage_malloc()
  return main()


def main(argv=None) -> int:
  """The command line; `argv=None` (the console script) also turns on the persistent
  compilation cache (`default_compilation_cache`)."""
  if argv is None:
    default_compilation_cache()
  argv = sys.argv[1:] if argv is None else list(argv)
  if argv and argv[0] in TOOLS:
    return run_tool(argv[0], argv[1:])
  debug = '--debug' in argv
  try:
    args = build_parser().parse_args(argv)
  except UsageError as e:
    print(one_line(e), file=sys.stderr)
    return 2
  handler = logging.StreamHandler(sys.stderr)
  handler.setFormatter(_OneLineLog())
  logger = logging.getLogger('xoftr_jax.api')
  level, propagate = logger.level, logger.propagate
  logger.addHandler(handler)
  logger.setLevel(logging.INFO)
  logger.propagate = False
  try:
    with warnings.catch_warnings():
      warnings.showwarning = _show_warning
      def work(args):
        _check_paths(args)
        args.func(args)
      return run(work, args, debug)
  finally:
    logger.removeHandler(handler)
    logger.setLevel(level)
    logger.propagate = propagate
