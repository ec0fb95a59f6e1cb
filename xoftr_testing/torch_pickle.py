"""torch.save's zip format written without torch, for the tests of the torch-free reader.

`torch_save(path, obj)`: numpy arrays in `obj` stand for tensors (each on its own
storage); `View(key, offset, shape, stride)` is a tensor viewing the shared 1-D storage
`storages[key]`. A stand-in `torch` module supplies the globals the pickle names
(`torch.FloatStorage`, `torch._utils._rebuild_tensor_v2`), as torch.save writes them.
"""
import collections
import io
import pickle
import sys
import types
import zipfile
from collections import OrderedDict

import numpy as np

_STORAGE_TYPES = {np.dtype(np.float32): 'FloatStorage', np.dtype(np.int64): 'LongStorage'}


class View:
  """A tensor over `storages[key]`: element `offset`, `shape`, `stride` (elements)."""

  def __init__(self, key: str, offset: int, shape: tuple, stride: tuple):
    self.key, self.offset, self.shape, self.stride = key, offset, shape, stride


def _named(name: str, module: str):
  cls = type(name, (), {})
  cls.__module__, cls.__qualname__ = module, name
  return cls


def _rebuild_tensor_v2(*args):
  raise AssertionError('never called while writing')


# What the pickle names: torch's own globals, found in the stand-in modules while writing.
_rebuild_tensor_v2.__module__ = 'torch._utils'
_CLASSES = {dtype: _named(name, 'torch') for dtype, name in _STORAGE_TYPES.items()}


def torch_save(path, obj, storages: dict | None = None, byteorder: str | None = 'little'):
  """Writes `obj` as torch.save does (protocol 2, typed storages as persistent ids) -> path.

  byteorder: the `archive/byteorder` member; None leaves it out, as older torch versions did.
  """
  fake, fake_utils = types.ModuleType('torch'), types.ModuleType('torch._utils')
  for cls in _CLASSES.values():
    setattr(fake, cls.__qualname__, cls)
  fake_utils._rebuild_tensor_v2, fake._utils = _rebuild_tensor_v2, fake_utils
  written = {k: np.ascontiguousarray(v).reshape(-1) for k, v in (storages or {}).items()}

  class Storage:
    def __init__(self, key):
      self.key = key

  class Tensor:
    def __init__(self, storage, offset, shape, stride):
      self.args = (Storage(storage), offset, shape, stride, False, OrderedDict())

    def __reduce__(self):
      return _rebuild_tensor_v2, self.args

  def tensor(array):
    array = np.asarray(array)
    key = next(str(n) for n in range(len(written) + 1) if str(n) not in written)   # a new storage
    written[key] = np.ascontiguousarray(array).reshape(-1)
    stride = tuple(s // array.itemsize for s in np.array(array, order='C').strides)
    return Tensor(key, 0, array.shape, stride)

  def wrap(o):
    if isinstance(o, np.ndarray):
      return tensor(o)
    if isinstance(o, View):
      return Tensor(o.key, o.offset, o.shape, o.stride)
    if isinstance(o, OrderedDict):
      out = OrderedDict((k, wrap(v)) for k, v in o.items())
      out.__dict__.update(o.__dict__)
      return out
    if isinstance(o, collections.Counter):
      return o
    if isinstance(o, dict):
      return {k: wrap(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
      return type(o)(wrap(v) for v in o)
    return o

  class Pickler(pickle.Pickler):
    def persistent_id(self, o):
      if isinstance(o, Storage):
        array = written[o.key]
        return ('storage', _CLASSES[array.dtype], o.key, 'cpu', array.size)
      return None

  saved = {k: sys.modules.get(k) for k in ('torch', 'torch._utils')}
  sys.modules['torch'], sys.modules['torch._utils'] = fake, fake_utils
  try:
    buf = io.BytesIO()
    Pickler(buf, protocol=2).dump(wrap(obj))
  finally:
    for k, v in saved.items():
      if v is None:
        sys.modules.pop(k, None)
      else:
        sys.modules[k] = v
  with zipfile.ZipFile(path, 'w') as zf:
    zf.writestr('archive/data.pkl', buf.getvalue())
    zf.writestr('archive/version', '3\n')
    if byteorder is not None:
      zf.writestr('archive/byteorder', byteorder)
    for key, array in written.items():
      zf.writestr(f'archive/data/{key}', array.tobytes())
  return path
