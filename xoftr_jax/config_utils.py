"""Loading configs: by name or path, dotted-key overrides, and from the official
(lower-cased yacs) config dict."""
from __future__ import annotations

import ast
import importlib
import importlib.util
import pathlib
from typing import Any, Mapping

import ml_collections

from xoftr_jax.configs import xoftr_default

# Official `xoftr` sub-dicts whose keys map one-to-one onto `config.model`.
_MODEL_NODES = ('resnet', 'coarse', 'match_coarse', 'fine')
# Official keys that select behaviour the official code itself switches on
# elsewhere (inference flags) or that only the official trainer reads.
_IGNORED = {'inference', 'denser'}


def load_config(name_or_path: str = 'xoftr_default') -> ml_collections.ConfigDict:
  """`get_config()` of `configs/<name>.py` (e.g. 'xoftr_small') or of a config file path."""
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
    except ModuleNotFoundError as e:
      raise ValueError(f'unknown config {name_or_path!r}: give a name in configs/ '
                       '(xoftr_default, xoftr_small) or a path to a .py config') from e
  return module.get_config()


def on_defaults(stored: Mapping[str, Any]) -> ml_collections.ConfigDict:
  """A stored (partial, possibly older) config on top of today's default config.

  Settings added since it was written (e.g. `preprocess.pad_square`) get their
  defaults, so they exist for overrides and read as their default.
  """
  config = load_config()
  config.update(dict(stored))
  return config


def parse_value(text: str) -> Any:
  """A command-line value: the Python literal it spells (`64`, `0.3`, `(1, 2)`), else the text."""
  try:
    return ast.literal_eval(text)
  except (ValueError, SyntaxError):
    return text


def parse_override(item: str) -> tuple[str, Any]:
  """'model.fine_chunk=64' -> ('model.fine_chunk', 64)."""
  key, eq, value = item.partition('=')
  if not eq or not key:
    raise ValueError(f'config override {item!r} is not key=value')
  return key, parse_value(value)


def apply_overrides(config: ml_collections.ConfigDict,
                    overrides: Mapping[str, Any] | None) -> ml_collections.ConfigDict:
  """A copy of `config` with dotted keys set, e.g. `{'model.match_coarse.thr': 0.3}`.

  An unknown key, or a value of the wrong type, raises ValueError naming the key.
  """
  config = ml_collections.ConfigDict(config.to_dict())
  for key, value in (overrides or {}).items():
    node = config
    *parents, leaf = key.split('.')
    for depth, name in enumerate(parents):
      if not isinstance(node, ml_collections.ConfigDict) or name not in node:
        raise ValueError(f'unknown config key {key!r}: no {".".join(parents[:depth + 1])!r}')
      node = node[name]
    if not isinstance(node, ml_collections.ConfigDict) or leaf not in node:
      raise ValueError(f'unknown config key {key!r}')
    try:
      node[leaf] = value
    except TypeError as e:
      raise ValueError(f'config key {key!r}: {e}') from e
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
