"""Weights: the official PyTorch checkpoints (read without torch) and the project's own file format.

Official `.ckpt` / `.pth` files are torch zip archives: a pickle (`data.pkl`)
that references raw tensor storages (`data/<key>`). They are read with a
RESTRICTED unpickler that resolves only the few globals a tensor state dict
needs (tensor/parameter rebuild functions, storage types, OrderedDict and a
few plain containers) and refuses everything else, so no code from the file is
ever executed and torch is not needed.

Conversion is one declarative table (`LEAF_TABLE`): a Flax variable path maps to
a PyTorch key by joining module names with '.', turning a trailing `_<n>` of a
Flax module name into the Sequential index `.n`, and renaming the leaf. Layouts
follow from the shapes (Conv `[O, I, kh, kw]` -> `[kh, kw, I, O]`, Linear and 1x1
convs used as Dense -> `[I, O]`).

The project's own format is a plain `.npz` (no pickle) of the flattened
variables plus a JSON header with the format version and the model config.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import pickle
import re
import zipfile
from collections import Counter, OrderedDict
from typing import Any, Mapping

import ml_dtypes
import numpy as np
from flax import traverse_util

FORMAT_KEY = '__xoftr_jax__'
FORMAT_VERSION = 1

# (collection, Flax leaf name) -> PyTorch leaf name.
LEAF_TABLE = {
    ('params', 'kernel'): 'weight',
    ('params', 'bias'): 'bias',
    ('params', 'scale'): 'weight',
    ('params', 'gamma'): 'gamma',
    ('batch_stats', 'mean'): 'running_mean',
    ('batch_stats', 'var'): 'running_var',
    ('batch_stats', 'num_batches_tracked'): 'num_batches_tracked',
    # XoFTR_Pretrain's learned mask tokens: top-level `[1, C, 1, 1]` -> `[C]`.
    ('params', 'mask_token_c'): 'mask_token_c',
    ('params', 'mask_token_m'): 'mask_token_m',
    ('params', 'mask_token_f'): 'mask_token_f',
}
# PyTorch keys with no Flax counterpart: the never-used `temperature` of
# CrossBidirectionalAttention.
IGNORED_KEYS = re.compile(r'.*\.cross_attn\.temperature$')
PREFIX = 'matcher.'

_STORAGE_DTYPES = {
    'FloatStorage': np.float32, 'DoubleStorage': np.float64, 'HalfStorage': np.float16,
    'BFloat16Storage': ml_dtypes.bfloat16, 'LongStorage': np.int64, 'IntStorage': np.int32,
    'ShortStorage': np.int16, 'CharStorage': np.int8, 'ByteStorage': np.uint8,
    'BoolStorage': np.bool_,
}


class CheckpointError(ValueError):
  """A checkpoint that cannot be read or does not fit the model."""


class _StorageType:
  def __init__(self, name):
    self.dtype = np.dtype(_STORAGE_DTYPES[name])


class _Archive:
  """Lazily reads the raw storages of a torch zip archive."""

  def __init__(self, zf: zipfile.ZipFile, prefix: str):
    self.zf, self.prefix, self.cache = zf, prefix, {}

  def storage(self, key: str, dtype: np.dtype) -> np.ndarray:
    if key not in self.cache:
      raw = self.zf.read(f'{self.prefix}data/{key}')
      self.cache[key] = np.frombuffer(raw, dtype=dtype)
    return self.cache[key]


def _rebuild_tensor(storage, offset, size, stride, *unused):
  del unused  # requires_grad, backward_hooks, metadata
  itemsize = storage.dtype.itemsize
  if not size:
    return np.array(storage[offset], copy=True)
  return np.lib.stride_tricks.as_strided(
      storage[offset:], shape=tuple(size), strides=tuple(s * itemsize for s in stride)).copy()


def _rebuild_parameter(data, *unused):
  del unused
  return data


class _RestrictedUnpickler(pickle.Unpickler):
  _ALLOWED = {
      ('collections', 'OrderedDict'): OrderedDict,
      ('collections', 'Counter'): Counter,
      ('torch._utils', '_rebuild_tensor_v2'): _rebuild_tensor,
      ('torch._utils', '_rebuild_parameter'): _rebuild_parameter,
      ('builtins', 'set'): set,
      ('builtins', 'frozenset'): frozenset,
      ('builtins', 'slice'): slice,
  }

  def __init__(self, file, archive: _Archive, source: str):
    super().__init__(file)
    self.archive, self.source = archive, source

  def find_class(self, module, name):
    if module == 'torch' and name in _STORAGE_DTYPES:
      return _StorageType(name)
    if (module, name) in self._ALLOWED:
      return self._ALLOWED[(module, name)]
    raise CheckpointError(
        f'{self.source}: refusing to unpickle the global {module}.{name}. Only tensor state '
        'dicts are read (no code from checkpoint files is executed); save the weights '
        'with torch.save({"state_dict": model.state_dict()}) or convert them with '
        'tools/convert_weights.py')

  def persistent_load(self, pid):
    if not (isinstance(pid, tuple) and pid and pid[0] == 'storage'):
      raise CheckpointError(f'{self.source}: unsupported persistent id {pid!r}')
    _, storage_type, key, _location, _numel = pid
    if not isinstance(storage_type, _StorageType):
      raise CheckpointError(f'{self.source}: unsupported storage type {storage_type!r}')
    return self.archive.storage(str(key), storage_type.dtype)


def read_torch_state_dict(path) -> dict[str, np.ndarray]:
  """The tensors of a torch checkpoint as numpy arrays, `matcher.` prefix stripped.

  Accepts a Lightning checkpoint (`{'state_dict': ...}`) or a bare state dict.
  """
  path = pathlib.Path(path)
  if not path.is_file():
    raise CheckpointError(f'checkpoint {path} does not exist or is not a file')
  if not zipfile.is_zipfile(path):
    raise CheckpointError(
        f'{path} is not a torch zip archive (torch >= 1.6 format). Legacy torch files are '
        'not supported; re-save it with a recent torch or convert it with tools/convert_weights.py')
  with zipfile.ZipFile(path) as zf:
    pkl = [n for n in zf.namelist() if n.endswith('data.pkl')]
    if len(pkl) != 1:
      raise CheckpointError(f'{path}: expected one data.pkl in the archive, found {pkl}')
    prefix = pkl[0][:-len('data.pkl')]
    with zf.open(pkl[0]) as f:
      try:
        obj = _RestrictedUnpickler(f, _Archive(zf, prefix), str(path)).load()
      except CheckpointError:
        raise
      except Exception as e:  # corrupt pickle stream
        raise CheckpointError(f'{path}: unreadable checkpoint ({type(e).__name__}: {e})') from e
  state = obj.get('state_dict', obj) if isinstance(obj, Mapping) else None
  if not isinstance(state, Mapping) or not state:
    raise CheckpointError(f'{path}: no state dict found (top-level type {type(obj).__name__})')
  out = {}
  for k, v in state.items():
    if not isinstance(v, np.ndarray):
      raise CheckpointError(f'{path}: state dict entry {k!r} is not a tensor ({type(v).__name__})')
    out[k[len(PREFIX):] if k.startswith(PREFIX) else k] = v
  return out


def torch_key(collection: str, path: tuple[str, ...]) -> str:
  """The PyTorch state-dict key of a Flax variable (see the module docstring)."""
  try:
    leaf = LEAF_TABLE[(collection, path[-1])]
  except KeyError:
    raise CheckpointError(f'no PyTorch name for Flax variable {collection}/{"/".join(path)}')
  modules = [re.sub(r'_(\d+)$', r'.\1', p) for p in path[:-1]]
  return '.'.join(modules + [leaf])


def to_flax_layout(value: np.ndarray, want: tuple[int, ...]) -> np.ndarray:
  if value.ndim == 4 and len(want) == 4:        # Conv [O, I, kh, kw] -> [kh, kw, I, O]
    value = value.transpose(2, 3, 1, 0)
  elif value.ndim == 4 and len(want) == 2:      # 1x1 Conv used as Dense
    value = value.reshape(value.shape[:2]).T
  elif value.ndim == 2:                         # Linear [O, I] -> [I, O]
    value = value.T
  elif value.ndim == 4 and len(want) == 1:      # mask token [1, C, 1, 1] -> [C]
    value = value.reshape(-1)
  return value


def to_torch_layout(value: np.ndarray, torch_shape: tuple[int, ...]) -> np.ndarray:
  """The inverse of the Flax layout transform, e.g. for gradients or exports."""
  value = np.asarray(value)
  if len(torch_shape) == 4 and value.ndim == 4:   # [kh, kw, I, O] -> [O, I, kh, kw]
    value = value.transpose(3, 2, 0, 1)
  elif len(torch_shape) == 4:                     # Dense as 1x1 Conv, mask tokens
    value = (value.T if value.ndim == 2 else value).reshape(torch_shape)
  elif value.ndim == 2:                           # [I, O] -> Linear [O, I]
    value = value.T
  return value


def _listing(items, limit=12) -> str:
  more = f' ... and {len(items) - limit} more' if len(items) > limit else ''
  return '; '.join(items[:limit]) + more


def from_torch_state_dict(state: Mapping[str, np.ndarray], template: Mapping[str, Any],
                          source: str = 'checkpoint') -> dict:
  """Flax variables shaped like `template` (e.g. `jax.eval_shape(model.init, ...)`).

  Fails with the full list of missing, unexpected and mis-shaped keys.
  """
  out, missing, mismatched, used = {}, [], [], set()
  for (collection, *path), spec in traverse_util.flatten_dict(dict(template)).items():
    key = torch_key(collection, tuple(path))
    if key not in state:
      missing.append(key)
      continue
    used.add(key)
    value = to_flax_layout(np.asarray(state[key]), tuple(spec.shape))
    if tuple(value.shape) != tuple(spec.shape):
      mismatched.append(f'{key}: checkpoint {tuple(state[key].shape)} vs model '
                        f'{tuple(spec.shape)} (Flax layout)')
      continue
    out[(collection, *path)] = value.astype(spec.dtype)
  unexpected = sorted(k for k in state if k not in used and not IGNORED_KEYS.match(k))
  problems = [f'{what} ({len(items)}): ' + _listing(items)
              for what, items in (('missing keys', missing), ('unexpected keys', unexpected),
                                  ('shape mismatches', mismatched)) if items]
  if any(k.startswith('mask_token') for k in unexpected):
    problems.append('the mask_token_* keys mean this is an XoFTR_Pretrain (MIM) checkpoint')
  if problems:
    raise CheckpointError(
        f'{source} does not fit this model configuration (is it another architecture or '
        'config? e.g. configs/xoftr_small.py vs configs/xoftr_default.py):\n  ' +
        '\n  '.join(problems))
  return traverse_util.unflatten_dict(out)


def save(path, variables: Mapping[str, Any], config=None) -> None:
  """Writes variables (+ the model config as JSON) to the project's `.npz` format."""
  flat = traverse_util.flatten_dict(dict(variables), sep='/')
  header = {'format_version': FORMAT_VERSION,
            'config': None if config is None else json.loads(config.to_json())}
  arrays = {k: np.asarray(v) for k, v in flat.items()}
  arrays[FORMAT_KEY] = np.array(json.dumps(header))
  with open(path, 'wb') as f:
    np.savez(f, **arrays)


def load(path) -> tuple[dict, dict | None]:
  """Reads the project's `.npz` format -> (variables, config dict or None)."""
  path = pathlib.Path(path)
  try:
    with np.load(path, allow_pickle=False) as z:
      arrays = {k: z[k] for k in z.files}
  except (OSError, ValueError) as e:
    raise CheckpointError(f'{path}: not a readable xoftr-jax weights file ({e})') from e
  if FORMAT_KEY not in arrays:
    raise CheckpointError(f'{path}: npz without the {FORMAT_KEY} header; not an xoftr-jax weights file')
  header = json.loads(str(arrays.pop(FORMAT_KEY)))
  if header.get('format_version') != FORMAT_VERSION:
    raise CheckpointError(f'{path}: unsupported format version {header.get("format_version")}')
  return traverse_util.unflatten_dict(arrays, sep='/'), header.get('config')


def check_against(variables: Mapping[str, Any], template: Mapping[str, Any], source: str) -> dict:
  """Validates already-Flax variables against `template` with the same listing as above."""
  have = traverse_util.flatten_dict(dict(variables))
  want = traverse_util.flatten_dict(dict(template))
  name = lambda k: '/'.join(k)
  missing = [name(k) for k in want if k not in have]
  unexpected = [name(k) for k in have if k not in want]
  mismatched = [f'{name(k)}: file {tuple(have[k].shape)} vs model {tuple(s.shape)}'
                for k, s in want.items() if k in have and tuple(have[k].shape) != tuple(s.shape)]
  if missing or unexpected or mismatched:
    raise CheckpointError(
        f'{source} does not fit this model configuration:\n  missing ({len(missing)}): '
        f'{_listing(missing)}\n  unexpected ({len(unexpected)}): {_listing(unexpected)}\n  '
        f'shape mismatches ({len(mismatched)}): {_listing(mismatched)}')
  return traverse_util.unflatten_dict({k: np.asarray(v).astype(want[k].dtype) for k, v in have.items()})


@dataclasses.dataclass(frozen=True)
class WeightsFile:
  """A weights file read once: its stored config and its variables for any model."""
  path: pathlib.Path
  config: dict | None             # a project `.npz`'s stored config; None for official files
  variables: dict | None          # a project `.npz`: Flax variables as stored
  state_dict: dict | None         # an official checkpoint: the PyTorch state dict

  def for_model(self, template: Mapping[str, Any]) -> dict:
    """Variables for `template`, with missing/unexpected/mismatched keys listed on error."""
    if self.variables is not None:
      return check_against(self.variables, template, str(self.path))
    return from_torch_state_dict(self.state_dict, template, str(self.path))


def open_weights(path) -> WeightsFile:
  """Reads an official torch checkpoint or a project `.npz` (chosen by suffix)."""
  path = pathlib.Path(path)
  if path.suffix == '.npz':
    variables, config = load(path)
    return WeightsFile(path, config, variables, None)
  return WeightsFile(path, None, None, read_torch_state_dict(path))


def read_weights(path, template: Mapping[str, Any]) -> dict:
  """Variables for `template` from an official torch checkpoint or a project `.npz`."""
  return open_weights(path).for_model(template)
