"""Loading configs: by name or path, dotted-key overrides, and from the official
(lower-cased yacs) config dict; validation of every config that reaches the model.

`validate` holds the bounds of the inference settings: every value a stored
config (`on_defaults`), an override (`apply_overrides`) or a command-line flag
can set is checked here, with an error naming the key, so that a file or a
flag cannot ask for unbounded memory or for behaviour that is not implemented.
"""
from __future__ import annotations

import ast
import importlib
import importlib.util
import math
import numbers
import pathlib
from typing import Any, Callable, Mapping

import ml_collections

from xoftr_jax.configs import xoftr_default

# Official `xoftr` sub-dicts whose keys map one-to-one onto `config.model`.
_MODEL_NODES = ('resnet', 'coarse', 'match_coarse', 'fine')
# Official keys that select behaviour the official code itself switches on
# elsewhere (inference flags) or that only the official trainer reads.
_IGNORED = {'inference', 'denser'}

# The parts of a config that describe a model for inference (what a weights file stores).
INFERENCE_KEYS = ('model', 'loss', 'preprocess')
# Bounds that keep memory finite. MAX_SIDE: the model input's longer side
# (`preprocess.resize`, and native sizes at resize 0); MAX_MATCHES: coarse match
# slots per pair (32x the default; the API also clamps them to the candidates an
# image pair can have); MAX_CHUNK: row / fine chunks.
MAX_SIDE = 4096
MAX_MATCHES = 65536
MAX_CHUNK = 65536
# Keys of the official config that this implementation refuses unless off.
REFUSED = {
    'model.fine.denser': "the official fine 'denser' mode is not implemented (only its "
                         'default, False, is accepted)',
}
_PRECISIONS = ('default', 'high', 'highest', 'bfloat16', 'tensorfloat32', 'float32')
_DTYPES = ('float32', 'bfloat16')
# The training step's operand dtype ('auto': bfloat16 on GPU/TPU, float32 on CPU).
COMPUTE_DTYPES = ('auto', 'float32', 'bfloat16')


def _split_variant(name_or_path: str) -> tuple[str, str, str]:
  """(name or path, ':' or '', ARG) of `NAME:ARG` / `PATH:ARG`; a file whose own path holds
  a ':' is taken whole."""
  if pathlib.Path(name_or_path).is_file():
    return name_or_path, '', ''
  head, sep, arg = name_or_path.rpartition(':')
  return (head, sep, arg) if sep else (name_or_path, '', '')


def config_file(name_or_path: str) -> pathlib.Path | None:
  """The .py file `load_config(name_or_path)` runs (a name in configs/, a path, either
  with `:ARG`); None if there is none. A name is looked up, not run."""
  name = _split_variant(name_or_path)[0]
  if pathlib.Path(name).suffix == '.py':
    return pathlib.Path(name) if pathlib.Path(name).is_file() else None
  if '.' in name:   # find_spec would import (run) a parent module
    return None
  try:
    spec = importlib.util.find_spec(f'xoftr_jax.configs.{name}')
  except (ImportError, ValueError):
    return None
  return pathlib.Path(spec.origin) if spec and spec.origin else None


def load_config(name_or_path: str = 'xoftr_default') -> ml_collections.ConfigDict:
  """`get_config()` of `configs/<name>.py` (e.g. 'xoftr_small') or of a config file path;
  `NAME:ARG` / `PATH:ARG` calls `get_config(ARG)` (a variant, as absl's config flags do).
  A config file whose own path holds a ':' is loaded as it is."""
  given = name_or_path
  name_or_path, sep, arg = _split_variant(given)
  path = pathlib.Path(name_or_path)
  if path.suffix == '.py':
    if not path.is_file():
      raise FileNotFoundError(f'config file {path} does not exist')
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
  else:
    try:
      module = importlib.import_module(f'xoftr_jax.configs.{name_or_path}')
    except (ModuleNotFoundError, ValueError) as e:
      raise ValueError(f'unknown config {given!r}: give a name in configs/ '
                       '(xoftr_default, xoftr_small) or a path to a .py config') from e
  if not callable(getattr(module, 'get_config', None)):
    raise ValueError(f'config {given!r} has no get_config()')
  return module.get_config(arg) if sep else module.get_config()


# --------------------------------------------------------------------------- typed values


def _typed(key: str, reference: Any, value: Any) -> Any:
  """`value` as the type of the default `reference` (ints for floats, lists for tuples),
  or ValueError naming `key`."""
  def fail(kind):
    raise ValueError(f'config key {key!r} must be {kind}, got {value!r:.80}')

  if reference is None:
    return value
  if isinstance(reference, bool):
    if not isinstance(value, bool):
      fail('True or False')
    return value
  if isinstance(reference, numbers.Integral):
    if value is None and key == 'preprocess.resize':
      return 0
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
      fail('an integer')
    return int(value)
  if isinstance(reference, numbers.Real):
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
      fail('a number')
    return float(value)
  if isinstance(reference, str):
    if not isinstance(value, str) or len(value) > 64:
      fail('a short string')
    return value
  if isinstance(reference, (tuple, list)):
    if not isinstance(value, (tuple, list)) or not 1 <= len(value) <= 64:
      fail('a list of 1 to 64 values')
    return tuple(_typed(f'{key}[{i}]', reference[0] if reference else None, v)
                 for i, v in enumerate(value))
  fail(type(reference).__name__)


def _set_checked(node: ml_collections.ConfigDict, values: Mapping, prefix: str = '') -> None:
  """Sets `values` (a nested mapping) on `node`: known keys only, typed as the defaults."""
  for name, value in values.items():
    key = f'{prefix}{name}'
    if not isinstance(name, str):
      raise ValueError(f'config key {key!r:.80} is not a string')
    if key in REFUSED:
      if value in (False, None):
        continue
      raise ValueError(f'config key {key!r}: {REFUSED[key]}')
    if name not in node:
      raise ValueError(f'unknown config key {key!r}')
    current = node[name]
    if isinstance(current, ml_collections.ConfigDict):
      if not isinstance(value, Mapping):
        raise ValueError(f'config key {key!r} is a group of settings, got {value!r:.80}')
      _set_checked(current, value, key + '.')
    else:
      node[name] = _typed(key, current, value)


def on_defaults(stored: Mapping[str, Any]) -> ml_collections.ConfigDict:
  """A stored (partial, possibly older) config on top of today's default config, validated.

  Settings added since it was written (e.g. `preprocess.pad_square`) get their
  defaults, so they exist for overrides and read as their default. Unknown
  keys, values of the wrong type and values out of bounds (`validate`) are
  ValueErrors naming the key.
  """
  if not isinstance(stored, Mapping):
    raise ValueError(f'a stored config must be a mapping, got {type(stored).__name__}')
  config = load_config()
  _set_checked(config, stored)
  return validate(config)


def parse_value(text: str) -> Any:
  """A command-line value: the Python literal it spells (`64`, `0.3`, `(1, 2)`), else the text."""
  try:
    return ast.literal_eval(text)
  except (ValueError, SyntaxError, MemoryError, RecursionError):
    return text


def parse_override(item: str) -> tuple[str, Any]:
  """'model.fine_chunk=64' -> ('model.fine_chunk', 64)."""
  key, eq, value = item.partition('=')
  if not eq or not key:
    raise ValueError(f'config override {item!r} is not key=value')
  return key, parse_value(value)


def apply_overrides(config: ml_collections.ConfigDict,
                    overrides: Mapping[str, Any] | None) -> ml_collections.ConfigDict:
  """A validated copy of `config` with dotted keys set, e.g. `{'model.match_coarse.thr': 0.3}`.

  An unknown or refused key, a value of the wrong type or out of bounds
  raises ValueError naming the key.
  """
  config = ml_collections.ConfigDict(config.to_dict())
  for key, value in (overrides or {}).items():
    if not isinstance(key, str):
      raise ValueError(f'config key {key!r:.80} is not a string')
    if key in REFUSED:
      if value in (False, None):
        continue
      raise ValueError(f'config key {key!r}: {REFUSED[key]}')
    node = config
    *parents, leaf = key.split('.')
    for depth, name in enumerate(parents):
      if not isinstance(node, ml_collections.ConfigDict) or name not in node:
        raise ValueError(f'unknown config key {key!r}: no {".".join(parents[:depth + 1])!r}')
      node = node[name]
    if not isinstance(node, ml_collections.ConfigDict) or leaf not in node:
      raise ValueError(f'unknown config key {key!r}')
    if isinstance(node[leaf], ml_collections.ConfigDict):
      raise ValueError(f'config key {key!r} is a group of settings; set one of its keys')
    try:
      node[leaf] = _typed(key, node[leaf], value)
    except TypeError as e:
      raise ValueError(f'config key {key!r}: {e}') from e
  return validate(config)


# --------------------------------------------------------------------------- validation


def _int_in(lo: int, hi: int) -> Callable[[Any], bool]:
  return lambda v: isinstance(v, numbers.Integral) and not isinstance(v, bool) and lo <= v <= hi


def _real_in(lo: float, hi: float, open_low: bool = False) -> Callable[[Any], bool]:
  def ok(v):
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
      return False
    return (lo < v if open_low else lo <= v) and v <= hi
  return ok


def _one_of(*allowed) -> Callable[[Any], bool]:
  return lambda v: isinstance(v, type(allowed[0])) and v in allowed


def _ints(n: int, lo: int, hi: int) -> Callable[[Any], bool]:
  return lambda v: (isinstance(v, (tuple, list)) and (n is None or len(v) == n)
                    and all(_int_in(lo, hi)(x) for x in v))


# A softmax temperature divides float32 similarities (official: 0.1): below 1e-3 they
# overflow to inf and every match is lost silently (1e-320 is 0 in float32).
_TEMPERATURE = 'a number in [0.001, 100]'
# key -> (check, what it must be). Keys absent from a config are skipped (older files).
_RULES = {
    'model.resolution': (lambda v: isinstance(v, (tuple, list)) and tuple(v) == (8, 2),
                         "(8, 2): the backbone's coarse 1/8 and fine 1/2 strides"),
    'model.fine_window_size': (_one_of(5), "5: the official fine window (the only one tested)"),
    'model.medium_window_size': (_one_of(3), '3: the official medium window (the only one '
                                 'tested)'),
    'model.matmul_precision': (_one_of(*_PRECISIONS), f'one of {_PRECISIONS}'),
    'model.matmul_dtype': (_one_of(*_DTYPES), f'one of {_DTYPES}'),
    'model.conv_dtype': (_one_of(*_DTYPES), f'one of {_DTYPES}'),
    'model.fine_chunk': (_int_in(0, MAX_CHUNK), f'an integer in [0, {MAX_CHUNK}]'),
    'model.resnet.initial_dim': (_int_in(1, 1024), 'an integer in [1, 1024]'),
    'model.resnet.block_dims': (_ints(3, 1, 1024), '3 integers in [1, 1024]'),
    'model.coarse.d_model': (_int_in(1, 1024), 'an integer in [1, 1024]'),
    'model.coarse.d_ffn': (_int_in(1, 4096), 'an integer in [1, 4096]'),
    'model.coarse.nhead': (_int_in(1, 64), 'an integer in [1, 64]'),
    'model.coarse.layer_names': (
        lambda v: isinstance(v, (tuple, list)) and 1 <= len(v) <= 32
        and all(x in ('self', 'cross') for x in v), "1 to 32 of 'self' / 'cross'"),
    'model.coarse.attention': (_one_of('linear'), "'linear' (the only one implemented)"),
    'model.match_coarse.d_model': (_int_in(1, 1024), 'an integer in [1, 1024]'),
    'model.match_coarse.thr': (_real_in(0, 1), 'a number in [0, 1]'),
    'model.match_coarse.border_rm': (_int_in(0, MAX_SIDE // 8), f'an integer in [0, '
                                     f'{MAX_SIDE // 8}]'),
    'model.match_coarse.match_type': (_one_of('dual_softmax'), "'dual_softmax' (the only "
                                      'one implemented)'),
    'model.match_coarse.dsmax_temperature': (_real_in(1e-3, 100), _TEMPERATURE),
    'model.match_coarse.train_coarse_percent': (_real_in(0, 1, open_low=True),
                                                'a number in (0, 1]'),
    'model.match_coarse.train_pad_num_gt_min': (_int_in(0, 1 << 20), 'an integer in '
                                                '[0, 2**20]'),
    'model.match_coarse.max_matches': (_int_in(1, MAX_MATCHES), f'an integer in [1, '
                                       f'{MAX_MATCHES}]'),
    'model.match_coarse.row_chunk': (_int_in(0, MAX_CHUNK), f'an integer in [0, {MAX_CHUNK}]'),
    'model.fine.dsmax_temperature': (_real_in(1e-3, 100), _TEMPERATURE),
    'model.fine.thr': (_real_in(0, 1), 'a number in [0, 1]'),
    'model.fine.pair_thr': (_real_in(0, 1), 'a number in [0, 1]'),
    'model.fine.pair_min_matches': (_int_in(0, MAX_MATCHES), f'an integer in [0, {MAX_MATCHES}]'),
    'model.fine.mlp_hidden_dim_coef': (_int_in(1, 16), 'an integer in [1, 16]'),
    'model.fine.nhead_fine_level': (_int_in(1, 64), 'an integer in [1, 64]'),
    'model.fine.nhead_medium_level': (_int_in(1, 64), 'an integer in [1, 64]'),
    'model.pretrain_patch_size': (_int_in(8, 1024), 'an integer in [8, 1024]'),
    'preprocess.resize': (lambda v: v is None or _int_in(0, MAX_SIDE)(v),
                          f'an integer in [0, {MAX_SIDE}] (0: native size)'),
    'preprocess.df': (_int_in(8, 256), 'an integer in [8, 256]'),
    'preprocess.bucket': (_int_in(0, MAX_SIDE), f'an integer in [0, {MAX_SIDE}]'),
    'preprocess.pad_square': (lambda v: isinstance(v, bool), 'True or False'),
}
# The training fields (configs/training_common.py), checked the same way: a bad
# value is named before any work instead of failing deep in the loop
# (batch_size 0 was a ZeroDivisionError).
_RULES.update({
    'objective': (_one_of('matching', 'pretrain'), "'matching' or 'pretrain'"),
    'seed': (_int_in(0, 2**31 - 1), 'an integer in [0, 2**31 - 1]'),
    'batch_size': (_int_in(1, 1 << 16), 'an integer in [1, 65536] (the global batch)'),
    'num_epochs': (_int_in(1, 10**6), 'an integer in [1, 10**6]'),
    'total_steps': (_int_in(0, 10**9), 'an integer in [0, 10**9] (0: num_epochs)'),
    'optim.name': (_one_of('adamw'), "'adamw' (the official recipe)"),
    'train_precision.compute_dtype': (_one_of(*COMPUTE_DTYPES), f'one of {COMPUTE_DTYPES}'),
    'optim.canonical_lr': (_real_in(0, 10, open_low=True), 'a number in (0, 10]'),
    'optim.canonical_bs': (_int_in(1, 1 << 16), 'an integer in [1, 65536]'),
    'optim.weight_decay': (_real_in(0, 10), 'a number in [0, 10]'),
    'optim.warmup_step': (_int_in(0, 10**9), 'an integer in [0, 10**9]'),
    'optim.warmup_scaling': (_one_of('none', 'official'), "'none' or 'official'"),
    'optim.warmup_ratio': (_real_in(0, 1), 'a number in [0, 1]'),
    'optim.milestones': (_ints(None, 0, 10**6), 'integers (epochs) in [0, 10**6]'),
    'optim.gamma': (_real_in(0, 1, open_low=True), 'a number in (0, 1]'),
    'optim.gradient_clipping': (_real_in(0, 1e9, open_low=True), 'a number in (0, 1e9]'),
    'log_every_steps': (_int_in(1, 10**9), 'an integer in [1, 10**9]'),
    'checkpoint_every_steps': (_int_in(1, 10**9), 'an integer in [1, 10**9]'),
    'keep_checkpoints': (_int_in(1, 10**6), 'an integer in [1, 10**6]'),
    'eval.kind': (_one_of('none', 'pose', 'homography'), "'none', 'pose' or 'homography'"),
    'eval.every_steps': (_int_in(0, 10**9), 'an integer in [0, 10**9] (0: once per epoch)'),
    'eval.max_pairs': (_int_in(0, 10**9), 'an integer in [0, 10**9] (0: all)'),
    'eval.ransac_threshold': (_real_in(0, 1e3, open_low=True), 'a number in (0, 1000]'),
    'eval.num_pictures': (_int_in(0, 1000), 'an integer in [0, 1000]'),
    'eval.batch_size': (_int_in(1, 1 << 16), 'an integer in [1, 65536]'),
    'eval.bucket': (_int_in(0, MAX_SIDE), f'an integer in [0, {MAX_SIDE}] (0: none)'),
})
_LOSS_KEYS = ('focal_alpha', 'focal_gamma', 'pos_weight', 'neg_weight', 'coarse_weight',
              'fine_weight', 'sub_weight')


def has_key(config, key: str) -> bool:
  """Whether the dotted `key` ('optim.lr') names an entry of `config`."""
  return _get(config, key) is not _MISSING


def _get(config, key: str):
  node = config
  for name in key.split('.'):
    if not isinstance(node, (Mapping, ml_collections.ConfigDict)) or name not in node:
      return _MISSING
    node = node[name]
  return node


_MISSING = object()


def check_value(key: str, value: Any) -> None:
  """ValueError naming `key` unless `value` obeys its rule in `_RULES`."""
  ok, what = _RULES[key]
  if not ok(value):
    raise ValueError(f'config key {key!r} must be {what}, got {value!r:.80}')


def validate(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """`config` if every inference setting in it is within bounds and consistent; else
  ValueError naming the key (see `_RULES`: thresholds in [0, 1], `max_matches` in
  [1, MAX_MATCHES], `resize` <= MAX_SIDE, chunks >= 0, `df` a multiple of the coarse
  stride, head counts dividing their widths, ...)."""
  for key in _RULES:
    value = _get(config, key)
    if value is not _MISSING:
      check_value(key, value)
  for name in _LOSS_KEYS:
    value = _get(config, f'loss.{name}')
    if value is not _MISSING and not _real_in(0, 1e9)(value):
      raise ValueError(f'config key {"loss." + name!r} must be a number in [0, 1e9], '
                       f'got {value!r:.80}')
  consistent = (
      ('model.coarse.d_model', 'model.resnet.block_dims', lambda d, b: d == b[2],
       'must equal model.resnet.block_dims[2] (the 1/8 feature width)'),
      ('model.match_coarse.d_model', 'model.coarse.d_model', lambda a, b: a == b,
       'must equal model.coarse.d_model'),
      ('model.coarse.nhead', 'model.coarse.d_model', lambda h, d: d % h == 0,
       'must divide model.coarse.d_model'),
      ('model.fine.nhead_fine_level', 'model.resnet.block_dims', lambda h, b: b[0] % h == 0,
       'must divide model.resnet.block_dims[0] (the 1/2 feature width)'),
      ('model.fine.nhead_medium_level', 'model.resnet.block_dims', lambda h, b: b[1] % h == 0,
       'must divide model.resnet.block_dims[1] (the 1/4 feature width)'),
      ('preprocess.df', 'model.resolution', lambda df, r: df % r[0] == 0,
       'must be a multiple of the coarse stride model.resolution[0]'),
      ('preprocess.bucket', 'preprocess.df', lambda b, df: b % df == 0,
       'must be a multiple of preprocess.df (or 0: no bucketing)'),
      ('preprocess.resize', 'preprocess.df', lambda r, df: not r or r >= 2 * df,
       'must be 0 (native size) or at least 2 x preprocess.df'),
      ('eval.bucket', 'model.resolution', lambda b, r: b % r[0] == 0,
       'must be a multiple of the coarse stride model.resolution[0] (or 0: no buckets)'),
  )
  for key, other, ok, what in consistent:
    a, b = _get(config, key), _get(config, other)
    if a is not _MISSING and b is not _MISSING and not ok(a, b):
      raise ValueError(f'config key {key!r} = {a!r:.40} {what} ({other} = {b!r:.40})')
  return config


def from_official(official: dict) -> ml_collections.ConfigDict:
  """Our config for an official lower-cased config dict (e.g. `default_config.json`).

  Accepts the full dict (with an 'xoftr' node) or the 'xoftr' node itself.
  """
  node = official.get('xoftr', official)
  config = xoftr_default.get_config()
  model = config.model
  if node.get('fine', {}).get('denser', False):
    raise ValueError("the official fine 'denser' mode is not supported (its default, False, is)")
  for key in ('resolution', 'fine_window_size', 'medium_window_size', 'pretrain_patch_size'):
    if key in node:
      model[key] = tuple(node[key]) if isinstance(node[key], list) else node[key]
  for sub in _MODEL_NODES:
    for key, value in node.get(sub, {}).items():
      if key in _IGNORED:
        continue
      if key not in model[sub]:
        raise ValueError(f'official config key {sub}.{key} has no counterpart in config.model.{sub}')
      model[sub][key] = tuple(value) if isinstance(value, list) else value
  for key, value in node.get('loss', {}).items():
    config.loss[key] = float(value)
  return config
