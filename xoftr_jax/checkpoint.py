"""Weights: the official PyTorch checkpoints (read without torch) and the project's own file format.

Official `.ckpt` / `.pth` files are torch zip archives: a pickle (`data.pkl`)
that references raw tensor storages (`data/<key>`). They are read without
torch and without running code from the file, and every size is checked
before memory is given to it (the README's "Loading untrusted weights" says
what that promises and what it does not):

* the archive: its `version`, `.storage_alignment` and `constants.pkl` records as
  torch's reader checks them (`_check_torch_records`); at most `max_bytes` on disk, its
  directory walked before zipfile reads it (`_check_directory`: bounded size, at most
  `MAX_ZIP_ENTRIES` members,
  1 KiB fields), no duplicate names, no encryption, stored or deflated members only, none
  inflating more than `MAX_INFLATE_RATIO` times; every member is read in
  bounded chunks up to its declared size, which must equal what the pickle
  declares.
* the pickle: run by the reader's own pickle machine (`_Unpickler`, not
  `pickle.Unpickler`): only the opcodes torch's weights-only unpickler runs (plain
  data, memo indices in order; no protocol-4 opcode), 64-bit ints, string or int dict
  keys (no container is ever hashed), every value charged as made within a quarter of
  `max_bytes`, nothing printed whole.
  It resolves only `_rebuild_tensor_v2`, `OrderedDict`, `Counter` (a MultiStepLR's
  milestones) and the float/int/bool storage types, what a Lightning checkpoint
  needs; each to an opaque object (`_Sealed`) that takes no attributes and
  refuses BUILD, so a file cannot change any object of this process.
* tensors: the storage argument must be a storage from `persistent_load`, whose
  dtype and byte length match its zip member; offset and strides are
  non-negative integers and the tensor's last element lies inside its storage.
  Tensors are materialised only after unpickling, only those of the state
  dict, and only when their total bytes (plus the storages they view) fit in
  `max_bytes` (default `DEFAULT_MAX_BYTES`, 1 GiB, about 20x the official
  11 M-parameter checkpoint).

Conversion is one declarative table (`LEAF_TABLE`): a Flax variable path maps to
a PyTorch key by joining module names with '.', turning a trailing `_<n>` of a
Flax module name into the Sequential index `.n`, and renaming the leaf. Layouts
follow from the shapes (Conv `[O, I, kh, kw]` -> `[kh, kw, I, O]`, Linear and 1x1
convs used as Dense -> `[I, O]`). Weights that are not real numbers, or not
finite, are refused with their key named.

`.safetensors` files (the official weights as public mirrors ship them) are
parsed here too, without the `safetensors` package: the 8-byte header length
is bounded, the JSON header parsed, and every tensor's dtype, shape and byte
span checked against the file size (spans tile the data exactly: no overlap,
no hole, nothing past the end) before a byte of data is read; each tensor is
then one bounded read. The state dict goes through the same key table.

The project's own format is a plain `.npz` (no pickle) of the flattened
variables plus a JSON header with the format version and the model config. It
is read with the same archive limits; every `.npy` header is parsed and its
declared shape x itemsize checked against the member size and `max_bytes`
before any array is read; dtypes are real floats or integers; the header and
the stored config are validated against a schema (`config_utils.on_defaults`).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import pickletools
import re
import struct
import sys
import zipfile
from collections import OrderedDict
from typing import Any, Mapping

import ml_dtypes
import numpy as np
from flax import traverse_util

from xoftr_jax import config_utils, files

FORMAT_KEY = '__xoftr_jax__'
FORMAT_VERSION = 1

# Limits of the readers (see the module docstring). `max_bytes` arguments
# override DEFAULT_MAX_BYTES per call.
DEFAULT_MAX_BYTES = 1 << 30       # file size, and tensor + storage bytes materialised
MAX_ZIP_ENTRIES = 1 << 16         # the official checkpoint has 253
MAX_NPZ_MEMBERS = 1 << 12         # the project's .npz of the full model: ~500
MAX_PICKLE_BYTES = 4 << 20        # data.pkl (the official checkpoint's: 31 KB); ~2 s to run
_MAX_DIRECTORY_FIELD = 1024       # a member's name, extra field or comment (torch's: < 64, 0, 0)
MAX_INFLATE_RATIO = 100           # members over _RATIO_FREE_BYTES; torch never compresses
_RATIO_FREE_BYTES = 1 << 20
_CHUNK = 1 << 20                  # bounded reads
_MAX_NDIM = 16
_MAX_NPY_HEADER = 1024            # numpy writes ~118 bytes (padded to 64)
_MAX_JSON_HEADER = 1 << 20
_VALUE_COST = 64                  # bytes charged for each value the pickle makes
_SLOT_COST = 16                   # ... for each item a container holds (a dict entry: 4x)
_MAX_INDEX = (1 << 63) - 1        # sizes, strides, offsets: 64-bit, as torch's
COLLECTIONS = ('params', 'batch_stats')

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
# PyTorch keys with no Flax counterpart: the never-used `temperature` of the official
# model's two fine-level CrossBidirectionalAttention modules (only those keys).
IGNORED_KEYS = re.compile(r'fine_process\.cross_attn_[mf]\.cross_attn\.temperature')   # fullmatch
PREFIX = 'matcher.'

_STORAGE_DTYPES = {
    'FloatStorage': np.float32, 'DoubleStorage': np.float64, 'HalfStorage': np.float16,
    'BFloat16Storage': ml_dtypes.bfloat16, 'LongStorage': np.int64, 'IntStorage': np.int32,
    'ShortStorage': np.int16, 'CharStorage': np.int8, 'ByteStorage': np.uint8,
    'BoolStorage': np.bool_,
}


class CheckpointError(ValueError):
  """A checkpoint that cannot be read, is refused, or does not fit the model."""


def _limit(max_bytes: int | None) -> int:
  limit = DEFAULT_MAX_BYTES if max_bytes is None else max_bytes
  if type(limit) is not int or limit <= 0:
    raise ValueError(f'max_bytes must be a positive integer, got {max_bytes!r}')
  return limit


def _is_index(x) -> bool:
  """A non-negative Python int (not a bool) that fits in 63 bits."""
  return type(x) is int and 0 <= x <= _MAX_INDEX


def _check_extent(shape: tuple, itemsize: int, limit: int, what: str) -> None:
  """Refuses a shape whose non-zero sides multiply past `limit` bytes: an empty array of
  shape (0, 2**62) is as unmakeable for numpy as a full one."""
  if math.prod(max(n, 1) for n in shape) * itemsize > limit:
    raise CheckpointError(f'{what}: shape {shown(shape)} of {itemsize}-byte elements is over '
                          f'the {limit:,}-byte limit (max_bytes), its empty sides counted as 1')


def shown(value, width: int = 200) -> str:
  """`value` for an error message, built in time and memory bounded by `width`: a string
  cut, then escaped if not printable (names from a file may hold terminal escapes or be
  megabytes long); a number or a tuple of a few numbers as it is; anything else by its type
  and length (the repr of a pickled list of 40,000 references to one 1-MB string is 40 GB)."""
  if type(value) is str:
    return files.shown_text(value, width)
  if value is None or type(value) in (bool, int, float) or (
      type(value) in (tuple, list) and len(value) <= _MAX_NDIM
      and all(type(v) in (bool, int, float) for v in value)):
    text = repr(value)
  elif isinstance(value, _Sealed):
    text = repr(value)
  elif type(value) in (tuple, list, dict, bytes, _StateDict):
    text = f'<{type(value).__name__} of {len(value):,} items>'
  else:
    text = f'<{type(value).__name__}>'
  return text if len(text) <= width else text[:width] + '...'


# --------------------------------------------------------------------------- zip archives


def _file_size(path: pathlib.Path, limit: int, what: str) -> int:
  """The size of the regular file at `path`, refused over `limit` bytes."""
  if not path.is_file():
    raise CheckpointError(f'{what} {path} does not exist or is not a file')
  size = path.stat().st_size
  if size > limit:
    raise CheckpointError(f'{path}: {size:,} bytes, over the {limit:,}-byte limit (max_bytes)')
  return size


def _open_zip(path: pathlib.Path, limit: int, what: str, not_zip: str) -> zipfile.ZipFile:
  """The archive at `path`, its size and directory checked before zipfile parses it."""
  _file_size(path, limit, what)
  try:
    with open(path, 'rb') as f:
      # torch.load (and np.load) take a file for a zip archive by its first bytes, a local
      # header; zipfile finds one from the end, after any other data (e.g. a legacy pickle).
      first = f.read(4)
      # The end record zipfile itself reads: number of members and directory size.
      end = zipfile._EndRecData(f)  # pylint: disable=protected-access
  except OSError as e:
    raise CheckpointError(f'{path}: cannot be read ({e})') from e
  except Exception as e:  # BadZipFile (a multi-disk archive), struct errors of a broken record
    raise CheckpointError(f'{path}: broken zip archive ({type(e).__name__}: {e})') from e
  if end is None:
    raise CheckpointError(f'{path} {not_zip}')
  if first != zipfile.stringFileHeader:
    raise CheckpointError(f'{path} {not_zip} (it does not start with a zip member)')
  names = _check_directory(path, end, limit)
  try:
    zf = zipfile.ZipFile(path)
  except Exception as e:  # BadZipFile, struct errors, ... of a broken directory
    raise CheckpointError(f'{path}: broken zip archive ({type(e).__name__}: {e})') from e
  seen = {}
  for info, n in zip(zf.infolist(), names):
    # torch names a member by the bytes of its directory entry; zipfile may rename it (from
    # Python 3.12 a Unicode Path extra field does): every name must be the entry's own.
    if info.orig_filename != n or info.filename != n:
      zf.close()
      raise CheckpointError(f'{path}: zipfile names the member {n!r} {info.filename!r} '
                            '(torch would read another member)')
    if n.lower() in seen:   # torch looks names up ignoring case, zipfile exactly
      zf.close()
      raise CheckpointError(f'{path}: the member {n!r} appears twice in the archive' if
                            seen[n.lower()] == n else f'{path}: the members {seen[n.lower()]!r} '
                            f'and {n!r} differ only in case (torch reads names ignoring case)')
    seen[n.lower()] = n
  return zf


def _check_directory(path: pathlib.Path, end: list, limit: int) -> list[str]:
  """Walks the central directory as zipfile will, before it builds a `ZipInfo` per entry:
  the directory at most max(64 KiB, limit / 64) bytes, at most `MAX_ZIP_ENTRIES` entries
  (as many as the end record says: zipfile reads on past a smaller count), and each
  entry's name, extra field and comment at most `_MAX_DIRECTORY_FIELD` bytes (zipfile
  parses extra fields in quadratic time); no extra field that renames a member or that
  torch and zipfile read apart. -> the entries' names, in directory order."""
  # pylint: disable=protected-access
  dir_size = end[zipfile._ECD_SIZE]
  declared = end[zipfile._ECD_ENTRIES_TOTAL]
  bound = max(1 << 16, limit // 64)
  if declared > MAX_ZIP_ENTRIES or dir_size > bound:
    raise CheckpointError(f'{path}: zip directory of {declared:,} members in {dir_size:,} bytes; '
                          f'at most {MAX_ZIP_ENTRIES:,} members in {bound:,} bytes are read')
  # zipfile reads the directory just before the end records (and a zip64 record just before
  # its locator), and shifts every member by the difference from the offsets written; torch's
  # reader (miniz) reads them where the offsets (and the locator) say. A file where the two
  # differ (data prepended, two directories, two zip64 records) holds two sets of weights:
  # refused, torch.save never writes one.
  record = end[zipfile._ECD_LOCATION]
  zip64 = end[zipfile._ECD_SIGNATURE] == zipfile.stringEndArchive64
  if zip64:
    record -= zipfile.sizeEndCentDir64 + zipfile.sizeEndCentDir64Locator
  start = record - dir_size
  locator_at = end[zipfile._ECD_LOCATION] - zipfile.sizeEndCentDir64Locator
  if start < 0:
    raise CheckpointError(f'{path}: broken zip archive (the directory starts before the file)')
  if start != end[zipfile._ECD_OFFSET]:
    raise CheckpointError(f'{path}: broken zip archive (the directory offset '
                          f'{end[zipfile._ECD_OFFSET]:,} is not where the directory is, '
                          f'{start:,}: readers would find other members)')
  try:
    with open(path, 'rb') as f:
      # torch follows a zip64 locator before the end record wherever it points; zipfile
      # ignores one with no zip64 record just before it (one hidden in an entry's comment).
      f.seek(max(locator_at, 0))
      locator = f.read(zipfile.sizeEndCentDir64Locator)
      if zip64 or locator[:4] == zipfile.stringEndArchive64Locator:
        _, disk, where, disks = struct.unpack(zipfile.structEndArchive64Locator, locator)
        if not zip64 or (disk, where, disks) != (0, record, 1):
          raise CheckpointError(f'{path}: broken zip archive (its zip64 locator names the '
                                f'record at {where:,} of disk {disk} of {disks}, not one at '
                                f'{record:,} before it: readers would find other members)')
      f.seek(end[zipfile._ECD_LOCATION] + 4)
      disks = struct.unpack('<HH', f.read(4)) + (end[zipfile._ECD_DISK_NUMBER],
                                                 end[zipfile._ECD_DISK_START])
      f.seek(start)
      directory = f.read(dir_size)
  except OSError as e:
    raise CheckpointError(f'{path}: cannot be read ({e})') from e
  # torch's reader refuses a multi-disk archive (zipfile reads it), and a directory entry on
  # another disk than 0 or with a masked directory (flag 0x2000) at least sometimes: refused.
  if any(disks):
    raise CheckpointError(f'{path}: a multi-disk zip archive (its end records name disks '
                          f'{disks}); one disk only is read')
  pos = entries = 0
  names = []
  header = zipfile.sizeCentralDir
  while pos < len(directory):
    fields = directory[pos:pos + header]
    if len(fields) < header or fields[:4] != zipfile.stringCentralDir:
      raise CheckpointError(f'{path}: broken zip archive (bad directory entry at byte {pos:,})')
    record = struct.unpack(zipfile.structCentralDir, fields)
    lengths = (record[zipfile._CD_FILENAME_LENGTH], record[zipfile._CD_EXTRA_FIELD_LENGTH],
               record[zipfile._CD_COMMENT_LENGTH])
    if max(lengths) > _MAX_DIRECTORY_FIELD:
      raise CheckpointError(f'{path}: zip directory entry {entries} has a name, extra field or '
                            f'comment of {max(lengths):,} bytes; at most '
                            f'{_MAX_DIRECTORY_FIELD:,} are read')
    # zipfile ends a name at a NUL byte and decodes the rest as cp437 or UTF-8 (by a flag);
    # torch compares the bytes.
    raw = directory[pos + header:pos + header + lengths[0]]
    if b'\x00' in raw or not raw.isascii():
      raise CheckpointError(f'{path}: zip directory entry {entries} has a NUL or non-ASCII byte '
                            'in its name (zipfile and torch would name the member apart)')
    _check_extra_fields(path, entries, directory[pos + header + lengths[0]:
                                                  pos + header + lengths[0] + lengths[1]])
    names.append(raw.decode('ascii'))
    if record[zipfile._CD_DISK_NUMBER_START] or record[zipfile._CD_FLAG_BITS] & 0x2000:
      raise CheckpointError(f'{path}: zip directory entry {entries} is on disk '
                            f'{record[zipfile._CD_DISK_NUMBER_START]} or has a masked directory '
                            '(flag 0x2000), which torch.save never writes')
    pos += header + sum(lengths)
    entries += 1
    if entries > declared:
      raise CheckpointError(f'{path}: the zip directory holds more members than the '
                            f'{declared:,} its end record declares')
  if entries != declared or end[zipfile._ECD_ENTRIES_THIS_DISK] != declared:
    raise CheckpointError(f'{path}: the zip directory holds {entries:,} members, its end record '
                          f'declares {declared:,} ({end[zipfile._ECD_ENTRIES_THIS_DISK]:,} on '
                          'this disk)')
  return names


# Extra fields torch.save never writes and zipfile reads as another name (Info-ZIP Unicode
# Path, 0x7075), and the zip64 field, of which a second copy is read by zipfile and refused
# by torch's reader.
_RENAMING_EXTRA = 0x7075
_ZIP64_EXTRA = 0x0001


def _check_extra_fields(path: pathlib.Path, entry: int, extra: bytes) -> None:
  kinds = []
  pos = 0
  while pos + 4 <= len(extra):
    kind, size = struct.unpack_from('<HH', extra, pos)
    kinds.append(kind)
    pos += 4 + size
  if _RENAMING_EXTRA in kinds or kinds.count(_ZIP64_EXTRA) > 1:
    what = ('a Unicode Path field (zipfile renames the member by it from Python 3.12, torch '
            'and numpy before 3.12 do not)'
            if _RENAMING_EXTRA in kinds else 'two zip64 fields (zipfile reads the first, torch '
            "refuses the file)")
    raise CheckpointError(f'{path}: zip directory entry {entry} has {what}')


def _check_member(info: zipfile.ZipInfo, nbytes: int | None = None) -> None:
  """Refuses a member before reading it: encrypted, unknown compression, inflating
  beyond MAX_INFLATE_RATIO, or a size other than `nbytes` (what the file declares)."""
  name = info.filename
  if info.flag_bits & 0x1:
    raise CheckpointError(f'member {name!r} is encrypted')
  if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
    raise CheckpointError(f'member {name!r} uses compression method {info.compress_type} '
                          '(only stored or deflated members are read)')
  if info.compress_type == zipfile.ZIP_STORED and info.compress_size != info.file_size:
    raise CheckpointError(f'member {name!r} is stored with {info.compress_size:,} bytes but '
                          f'declares {info.file_size:,}')
  if nbytes is not None and info.file_size != nbytes:
    raise CheckpointError(f'member {name!r} holds {info.file_size:,} bytes but the file '
                          f'declares {nbytes:,}')
  if (info.file_size > _RATIO_FREE_BYTES
      and info.file_size > MAX_INFLATE_RATIO * max(info.compress_size, 1)):
    raise CheckpointError(f'member {name!r} inflates {info.compress_size:,} bytes to '
                          f'{info.file_size:,} (more than {MAX_INFLATE_RATIO}x); refused')


def _read_exact(f, nbytes: int, name: str) -> np.ndarray:
  """`nbytes` from an open member, in bounded chunks, into `uint8 [nbytes]`; the member
  must end there (which makes zipfile check its CRC)."""
  buf = np.empty(nbytes, np.uint8)
  pos = 0
  while pos < nbytes:
    chunk = f.read(min(_CHUNK, nbytes - pos))
    if not chunk:
      raise CheckpointError(f'member {name!r} is truncated ({pos:,} of {nbytes:,} bytes)')
    buf[pos:pos + len(chunk)] = np.frombuffer(chunk, np.uint8)
    pos += len(chunk)
  if f.read(1):
    raise CheckpointError(f'member {name!r} is longer than the {nbytes:,} bytes it declares')
  return buf


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, nbytes: int) -> np.ndarray:
  _check_member(info, nbytes)
  try:
    with zf.open(info) as f:
      return _read_exact(f, nbytes, info.filename)
  except CheckpointError:
    raise
  except Exception as e:  # BadZipFile (CRC), zlib.error, EOFError of a corrupt member
    raise CheckpointError(f'member {info.filename!r} is corrupt ({type(e).__name__}: {e})') from e


# --------------------------------------------------------------------------- torch checkpoints
#
# Everything the pickle can reach is below: `_GLOBALS` (what `find_class` resolves)
# and the objects their calls and `persistent_load` return. All are `_Sealed`
# (no attributes can be set, BUILD refused) except `_StateDict`, a plain ordered
# dict whose BUILD may only carry torch's `_metadata`, which is dropped.


class _Sealed:
  """An object the unpickler hands to the pickle: it takes no attributes and refuses BUILD."""
  __slots__ = ()

  def __setattr__(self, name, value):
    raise CheckpointError(f'the pickle tries to set the attribute {name!r} of {self!r}; refused')

  def __delattr__(self, name):
    raise CheckpointError(f'the pickle tries to delete the attribute {name!r} of {self!r}; refused')

  def __setstate__(self, state):
    raise CheckpointError(f'the pickle tries to BUILD (set the state of) {self!r}; refused')

  def __reduce_ex__(self, protocol):
    raise TypeError(f'{self!r} cannot be pickled')


class _Global(_Sealed):
  """An allowed global: an opaque callable, never the function or class itself."""
  __slots__ = ('_name', '_fn')

  def __init__(self, name: str, fn):
    object.__setattr__(self, '_name', name)
    object.__setattr__(self, '_fn', fn)

  def __call__(self, *args):
    return self._fn(*args)

  def __repr__(self):
    return f'<the checkpoint reader\'s {self._name}>'


class _StorageType(_Sealed):
  __slots__ = ('name', 'dtype')

  def __init__(self, name: str):
    object.__setattr__(self, 'name', name)
    object.__setattr__(self, 'dtype', np.dtype(_STORAGE_DTYPES[name]))

  def __repr__(self):
    return f'<torch.{self.name}>'


class _Storage(_Sealed):
  """A storage of the archive, declared by `persistent_load` and checked against its member."""
  __slots__ = ('key', 'dtype', 'numel', 'info', 'limit')

  def __init__(self, key: str, dtype: np.dtype, numel: int, info: zipfile.ZipInfo, limit: int):
    for name, value in (('key', key), ('dtype', dtype), ('numel', numel), ('info', info),
                        ('limit', limit)):
      object.__setattr__(self, name, value)

  @property
  def nbytes(self) -> int:
    return self.numel * self.dtype.itemsize

  def __repr__(self):
    return f'<storage {self.key}>'


class _Tensor(_Sealed):
  """A validated tensor view (element offset/strides) of a `_Storage`, not yet read."""
  __slots__ = ('storage', 'offset', 'shape', 'strides')

  def __init__(self, storage: _Storage, offset: int, shape: tuple, strides: tuple):
    for name, value in (('storage', storage), ('offset', offset), ('shape', shape),
                        ('strides', strides)):
      object.__setattr__(self, name, value)

  @property
  def nbytes(self) -> int:
    return math.prod(self.shape) * self.storage.dtype.itemsize

  def materialize(self, raw: np.ndarray, big_endian: bool = False) -> np.ndarray:
    """A C-contiguous native copy out of the storage's bytes `raw` (extent checked at
    rebuild), stored little- or big-endian."""
    dtype = self.storage.dtype
    size = dtype.itemsize
    if math.prod(self.shape) == 0:
      return np.zeros(self.shape, dtype)
    # A side of 1 is never stepped along: its stride (any 63-bit int in the file) is moot.
    strides = tuple(s * size if n > 1 else 0 for n, s in zip(self.shape, self.strides))
    swap = big_endian and size > 1   # read as big-endian unsigned ints of the same size
    stored = np.dtype(f'>u{size}') if swap else np.uint8 if dtype == np.bool_ else dtype
    view = np.ndarray(self.shape, dtype=stored, buffer=raw, offset=self.offset * size,
                      strides=strides)
    if dtype == np.bool_:
      return view != 0
    return np.array(view, dtype=f'=u{size}', order='C').view(dtype) if swap else (
        np.array(view, copy=True, order='C'))

  def __repr__(self):
    return f'<tensor {self.shape} of storage {self.storage.key}>'


class _StateDict(OrderedDict):
  """What the pickle's `collections.OrderedDict()` builds (the one BUILD target, `_Unpickler`)."""


def _ordered_dict(*args):
  if not args:
    return _StateDict()
  items = args[0]
  if (len(args) == 1 and type(items) is list
      and all(type(i) is tuple and len(i) == 2 and type(i[0]) in (str, int) for i in items)):
    return _StateDict(items)
  raise CheckpointError('OrderedDict is called with arguments other than () or [(key, value)] '
                        'with string or int keys')


class _Counter(_Sealed):
  """What `collections.Counter(d)` builds: an opaque value, not a dict (a MultiStepLR's
  milestones, never read). Not a dict, so it is never taken for a checkpoint or a state
  dict, and SETITEM(S) on it is refused: torch keeps `d` (a Counter({'state_dict': A})
  with B's keys set after it is A to torch), which an empty dict here would have dropped."""
  __slots__ = ()

  def __repr__(self):
    return '<Counter>'


def _counter(*args):
  """`collections.Counter` (a MultiStepLR's milestones): `_Counter`, its argument unread."""
  if not args or (len(args) == 1 and type(args[0]) in (dict, _StateDict)):
    return _Counter()
  raise CheckpointError('Counter is called with arguments other than () or a dict')


def _rebuild_tensor(storage, offset, size, stride, requires_grad=False, backward_hooks=None,
                    metadata=None, *extra):
  """`torch._utils._rebuild_tensor_v2`: validates the view, reads nothing."""
  if type(storage) is not _Storage:
    raise CheckpointError(f'_rebuild_tensor_v2 is given {shown(storage)} instead of a storage of '
                          'the archive')
  if not _is_index(offset):
    raise CheckpointError(f'tensor of {storage!r}: offset {shown(offset)} is not a '
                          'non-negative int')
  if (type(size) is not tuple or type(stride) is not tuple or len(size) != len(stride)
      or len(size) > _MAX_NDIM or not all(_is_index(n) for n in size + stride)):
    raise CheckpointError(f'tensor of {storage!r}: size {shown(size)} / stride {shown(stride)} '
                          f'are not tuples of at most {_MAX_NDIM} non-negative ints of equal '
                          'length')
  if (type(requires_grad) is not bool or extra or type(backward_hooks) not in (dict, _StateDict)
      or backward_hooks or metadata not in (None, {})
      or requires_grad and storage.dtype.kind != 'f' and storage.dtype != ml_dtypes.bfloat16):
    raise CheckpointError(f'tensor of {storage!r}: unexpected arguments (requires_grad, '
                          'backward hooks, metadata or more)')
  _check_extent(size, storage.dtype.itemsize, storage.limit, f'tensor of {storage!r}')
  if math.prod(size) == 0:
    last = offset - 1      # no element; the offset may be the storage's end
  else:
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))
  if last >= storage.numel:
    raise CheckpointError(f'tensor of {storage!r}: offset {offset}, size {size}, stride '
                          f'{stride} reach element {last:,} of a storage of {storage.numel:,}')
  return _Tensor(storage, offset, size, stride)


_GLOBALS = {
    ('torch._utils', '_rebuild_tensor_v2'): _Global('_rebuild_tensor_v2', _rebuild_tensor),
    ('collections', 'OrderedDict'): _Global('OrderedDict', _ordered_dict),
    ('collections', 'Counter'): _Global('Counter', _counter),
    **{('torch', name): _StorageType(name) for name in _STORAGE_DTYPES},
}

class _Archive:
  """A torch zip archive's records, found as torch's reader finds them: under the folder of
  the archive's first member, names compared ignoring case (member names are ASCII and
  distinct ignoring case, `_open_zip`); and the storages the pickle's persistent ids declare."""

  def __init__(self, zf: zipfile.ZipFile, limit: int):
    names = zf.namelist()
    if not names:
      raise CheckpointError('the archive is empty (no data.pkl)')
    if '/' not in names[0]:
      raise CheckpointError(f'the archive\'s first member {shown(names[0])!r} is not in a '
                            'folder (torch reads the records in the folder of the first member)')
    folder = names[0].split('/')[0]
    self.zf, self.prefix, self.limit, self.storages = zf, folder + '/', limit, {}
    outside = [n for n in names if not n.startswith(self.prefix)]
    if outside:   # torch.save writes every record in one folder
      raise CheckpointError(f'the member {shown(outside[0])!r} is outside the archive\'s folder '
                            f'{shown(self.prefix)!r} (the folder of its first member)')
    self.members = {n.lower(): n for n in names}

  def record(self, name: str):
    """The ZipInfo of record `name` (e.g. 'data.pkl'), or None."""
    found = self.members.get((self.prefix + name).lower())
    return None if found is None else self.zf.getinfo(found)

  def storage(self, pid) -> _Storage:
    if not (type(pid) is tuple and len(pid) == 5 and pid[0] == 'storage'):
      raise CheckpointError(f'unsupported persistent id {shown(pid)}')
    _, storage_type, key, location, numel = pid
    if type(storage_type) is not _StorageType:
      raise CheckpointError(f'unsupported storage type {shown(storage_type)}')
    if type(key) is not str or not re.fullmatch(r'\w{1,64}', key, re.ASCII):
      raise CheckpointError(f'storage key {shown(key)} is not a plain name')
    if type(location) is not str or not _is_index(numel):
      raise CheckpointError(f'storage {key}: location {shown(location)} / size {shown(numel)} '
                            'are not a string and a non-negative int')
    if key in self.storages:
      known = self.storages[key]
      if known.dtype != storage_type.dtype or known.numel != numel:
        raise CheckpointError(f'storage {key} is declared twice with different types or sizes')
      return known
    nbytes = numel * storage_type.dtype.itemsize
    if nbytes > self.limit:
      raise CheckpointError(f'storage {key} declares {nbytes:,} bytes, over the '
                            f'{self.limit:,}-byte limit (max_bytes)')
    info = self.record(f'data/{key}')
    if info is None:
      raise CheckpointError(f'storage {key} has no member {self.prefix + "data/" + key!r} in '
                            'the archive')
    _check_member(info, nbytes)
    self.storages[key] = _Storage(key, storage_type.dtype, numel, info, self.limit)
    return self.storages[key]


# Exactly the opcodes torch.load(weights_only=True)'s unpickler runs (torch.save writes
# protocol 2), minus what a tensor state dict never needs (NEWOBJ, sets, SHORT_BINSTRING):
# plain data, containers, memo by index, GLOBAL, REDUCE/BUILD and binary persistent ids.
# Protocol-4 opcodes (STACK_GLOBAL, MEMOIZE, FRAME, SHORT_BINUNICODE, ...) torch refuses, so
# a file using them is refused here too.
_SCALARS = frozenset({'NONE', 'NEWTRUE', 'NEWFALSE', 'BININT', 'BININT1', 'BININT2', 'LONG1',
                      'BINFLOAT', 'BINUNICODE'})
_NEW_CONTAINER = {'EMPTY_TUPLE': tuple, 'EMPTY_LIST': list, 'EMPTY_DICT': dict}
_TUPLE_N = {'TUPLE1': 1, 'TUPLE2': 2, 'TUPLE3': 3}


class _Unpickler:
  """The pickle machine of the reader (`pickle.Unpickler` is not used): the opcodes above,
  the allowed globals (`_GLOBALS`) and binary persistent ids (storages of `archive`).

  Every value it makes is charged to `budget` bytes when made, so memo references, DUP and
  calls cost what they make however often they are reused (`Counter(d)` makes an opaque
  `_Counter`: its contents, a scheduler's milestones, are not read). Dict keys are strings or
  64-bit ints, so no tuple or other container is ever hashed; BUILD is accepted only to set
  the `_metadata` of an OrderedDict, and dropped; nothing of the file is ever walked whole,
  compared or printed (errors use `shown`). Time and memory are linear in the stream.
  """

  def __init__(self, data: bytes, archive: _Archive, budget: int):
    self.data, self.archive, self.budget, self.used = data, archive, budget, 0

  def _charge(self, nbytes: int) -> None:
    self.used += nbytes
    if self.used > self.budget:
      raise CheckpointError(f'the pickle would build more than {self.budget:,} bytes of '
                            'objects (a quarter of max_bytes)')

  def _set_items(self, target, items: list, pos: int) -> None:
    if type(target) not in (dict, _StateDict):
      raise CheckpointError(f'SETITEM(S) at byte {pos} on {shown(target)}, not a dict')
    if len(items) % 2:
      raise CheckpointError(f'SETITEMS at byte {pos} with an odd number of items')
    self._charge(4 * _SLOT_COST * len(items))
    for key, value in zip(items[::2], items[1::2]):
      if type(key) not in (str, int):
        raise CheckpointError(f'dict key {shown(key)} at byte {pos} is not a string or an int')
      target[key] = value

  def load(self):
    stack, marks, memo = [], [], []

    def frame() -> int:
      """Values above the last MARK: CPython gives each MARK a new, empty stack."""
      return len(stack) - (marks[-1] if marks else 0)

    def pop():
      if frame() < 1:
        raise CheckpointError('stack underflow (an opcode reaches below a MARK or the bottom)')
      return stack.pop()

    def top():
      if frame() < 1:
        raise CheckpointError('stack underflow (an opcode reaches below a MARK or the bottom)')
      return stack[-1]

    def since_mark() -> list:
      if not marks:
        raise CheckpointError('an opcode that takes the values since a MARK, with no MARK')
      start = marks.pop()
      items = stack[start:]
      del stack[start:]
      return items

    def push(value, cost: int = _VALUE_COST) -> None:
      self._charge(cost)
      stack.append(value)

    try:
      for op, arg, pos in pickletools.genops(self.data):
        name = op.name
        if name in _SCALARS:
          if name == 'LONG1' and not -_MAX_INDEX - 1 <= arg <= _MAX_INDEX:
            raise CheckpointError(f'pickle int at byte {pos} is wider than 64 bits; refused')
          value = {'NONE': None, 'NEWTRUE': True, 'NEWFALSE': False}.get(name, arg)
          push(value, _VALUE_COST + (4 * len(arg) if type(arg) in (str, bytes) else 0))
        elif name in _NEW_CONTAINER:
          push(_NEW_CONTAINER[name]())
        elif name == 'PROTO':
          if arg > 4:
            raise CheckpointError(f'pickle protocol {arg} (torch writes 2)')
        elif name == 'STOP':
          if marks or len(stack) != 1:
            raise CheckpointError(f'STOP at byte {pos} leaves {len(stack)} values and '
                                  f'{len(marks)} MARKs on the stack; one value expected')
          return stack.pop()
        elif name == 'MARK':
          self._charge(_SLOT_COST)
          marks.append(len(stack))
        elif name in ('BINPUT', 'LONG_BINPUT'):
          if arg > len(memo):
            raise CheckpointError(f'pickle memo index {arg:,} at byte {pos} is out of order')
          if arg == len(memo):
            self._charge(_SLOT_COST)
            memo.append(top())
          else:
            memo[arg] = top()
        elif name in ('BINGET', 'LONG_BINGET'):
          if arg >= len(memo):
            raise CheckpointError(f'pickle memo index {arg:,} at byte {pos} was never stored')
          push(memo[arg], _SLOT_COST)
        elif name == 'TUPLE':
          items = since_mark()
          push(tuple(items), _VALUE_COST + _SLOT_COST * len(items))
        elif name in _TUPLE_N:
          n = _TUPLE_N[name]
          if frame() < n:
            raise CheckpointError('stack underflow (an opcode reaches below a MARK or the bottom)')
          items = stack[len(stack) - n:]
          del stack[len(stack) - n:]
          push(tuple(items), _VALUE_COST + _SLOT_COST * n)
        elif name in ('APPEND', 'APPENDS'):
          items = since_mark() if name == 'APPENDS' else [pop()]
          if type(top()) is not list:
            raise CheckpointError(f'{name} at byte {pos} on {shown(top())}, not a list')
          self._charge(_SLOT_COST * len(items))
          top().extend(items)
        elif name in ('SETITEM', 'SETITEMS'):
          items = since_mark() if name == 'SETITEMS' else [pop(), pop()][::-1]
          self._set_items(top(), items, pos)
        elif name == 'GLOBAL':
          # The two lines as the file holds them, as torch reads them (pickletools' `arg`
          # decodes backslash escapes, which torch does not).
          end = self.data.index(b'\n', pos + 1)
          module = self.data[pos + 1:end].decode('utf-8')
          attr = self.data[end + 1:self.data.index(b'\n', end + 1)].decode('utf-8')
          found = _GLOBALS.get((module, attr))
          if found is None:
            plain = all(re.fullmatch(r'[\w.]{1,200}', x, re.ASCII) for x in (module, attr))
            named = f'{module}.{attr}' if plain else f'{module[:200]!r} {attr[:200]!r}'
            raise CheckpointError(
                f'refusing to unpickle the global {named}. Only '
                'tensor state dicts are read (no code from checkpoint files is executed); save '
                'the weights with torch.save({"state_dict": model.state_dict()}) or convert '
                'them with tools/convert_weights.py')
          push(found)
        elif name == 'REDUCE':
          args, fn = pop(), pop()
          if type(fn) is not _Global or type(args) is not tuple:
            raise CheckpointError(f'REDUCE at byte {pos} calls {shown(fn)} with '
                                  f'{shown(args)}; only the allowed globals are called')
          # A call may copy its arguments (OrderedDict([(k, v), ...]) does): charged so.
          push(fn(*args), _VALUE_COST + sum(4 * _SLOT_COST * len(a) for a in args
                                            if type(a) in (tuple, list, dict, _StateDict)))
        elif name == 'BUILD':
          state = pop()
          if not (type(top()) is _StateDict and type(state) in (dict, _StateDict)
                  and len(state) <= 1 and set(state) <= {'_metadata'}):
            raise CheckpointError(f'BUILD at byte {pos} sets the state of {shown(top())} '
                                  f'to {shown(state)}; only an OrderedDict\'s _metadata is '
                                  'accepted (and dropped)')
        elif name == 'BINPERSID':
          push(self.archive.storage(pop()))
        else:
          raise CheckpointError(f'pickle opcode {name} at byte {pos} is not one that '
                                'torch.load(weights_only=True) or a tensor state dict uses '
                                '(torch.save writes protocol 2); refused')
      raise CheckpointError('corrupt pickle (no STOP opcode)')
    except CheckpointError:
      raise
    except Exception as e:  # a truncated or malformed stream, a stack underflow
      raise CheckpointError(f'corrupt pickle ({type(e).__name__}: {shown(str(e))})') from e


def _state_dict_of(obj) -> dict:
  if not isinstance(obj, dict):
    raise CheckpointError(f'no state dict found (top-level type {type(obj).__name__})')
  state = dict.get(obj, 'state_dict', obj)
  if not isinstance(state, dict) or not state:
    raise CheckpointError(f'no state dict found (state_dict is {type(state).__name__})')
  return state


# The file format versions torch's reader accepts (caffe2 serialize: kMin/kMaxSupported...).
_TORCH_VERSIONS = range(1, 11)


def _check_torch_records(archive: _Archive) -> None:
  """The records torch's reader checks before it reads the pickle, at least as strictly (it
  also takes spellings torch.save never writes, such as '+3' or '64\\n'; they are refused
  here): a `version` (`.data/version` first) within the versions torch supports, a
  `.storage_alignment`, if any, that is an integer, and no `constants.pkl` (a TorchScript
  archive, which weights_only refuses)."""
  if archive.record('constants.pkl') is not None:
    raise CheckpointError('the archive has a constants.pkl: a TorchScript archive, which '
                          'torch.load(weights_only=True) refuses')
  info = archive.record('.data/version') or archive.record('version')
  if info is None:
    raise CheckpointError(f'the archive has no {archive.prefix}version record (torch.save '
                          'writes one; torch refuses an archive without it)')
  raw = bytes(_read_member(archive.zf, info, info.file_size)) if info.file_size <= 32 else b''
  found = re.fullmatch(rb'([0-9]{1,2})\n?', raw)
  if found is None or int(found[1]) not in _TORCH_VERSIONS:
    raise CheckpointError(f'the archive\'s {info.filename} record is '
                          f'{shown(raw.decode("latin-1"))}, not a file format version torch '
                          f'reads ({_TORCH_VERSIONS.start} to {_TORCH_VERSIONS.stop - 1}; '
                          'torch.save writes 3)')
  info = archive.record('.storage_alignment')
  if info is not None:
    raw = bytes(_read_member(archive.zf, info, info.file_size)) if info.file_size <= 20 else b''
    if not re.fullmatch(rb'[0-9]{1,20}', raw):
      raise CheckpointError('the archive\'s .storage_alignment record is '
                            f'{shown(raw.decode("latin-1"))}, not an integer (torch.save '
                            'writes 64)')


def _read_torch(zf: zipfile.ZipFile, limit: int) -> dict[str, np.ndarray]:
  archive = _Archive(zf, limit)
  info = archive.record('data.pkl')
  if info is None:
    raise CheckpointError(f'the archive has no {archive.prefix}data.pkl')
  _check_torch_records(archive)
  record = archive.record('byteorder')   # torch: 'little' or 'big'; little when absent
  order = b'little' if record is None else (
      bytes(_read_member(zf, record, record.file_size)) if record.file_size <= 16 else None)
  if order not in (b'little', b'big'):
    raise CheckpointError('the byteorder record is neither little nor big (' + (
        shown(order.decode('latin-1')) if order else f'{record.file_size:,} bytes') + ')')
  if sys.byteorder != 'little':
    raise CheckpointError('torch checkpoints are read on little-endian machines only')
  most = min(limit // 16, MAX_PICKLE_BYTES)
  if info.file_size > most:
    raise CheckpointError(f'data.pkl is {info.file_size:,} bytes; at most {most:,} are read '
                          '(the official checkpoint\'s is 31 KB)')
  data = _read_member(zf, info, info.file_size).tobytes()
  obj = _Unpickler(data, archive, limit // 4).load()
  del data
  entries = _state_dict_of(obj)
  for key, value in entries.items():
    if type(key) is not str:
      raise CheckpointError(f'state dict key {shown(key)} is not a string')
    if type(value) is not _Tensor:
      raise CheckpointError(f'state dict entry {shown(key)} is not a tensor ({shown(value)})')
  tensors = _unprefixed(entries)
  del obj, entries
  views: dict[str, list] = {}   # storage key -> the names of the tensors it holds
  for name, t in tensors.items():
    views.setdefault(t.storage.key, []).append(name)
  storages = {key: tensors[names[0]].storage for key, names in views.items()}
  total = sum(t.nbytes for t in tensors.values()) + sum(s.nbytes for s in storages.values())
  if total > limit:
    raise CheckpointError(f'the state dict takes {total:,} bytes (tensors and their '
                          f'storages), over the {limit:,}-byte limit (max_bytes)')
  out = {}
  for key, storage in storages.items():
    raw = _read_member(zf, storage.info, storage.nbytes)
    for name in views[key]:
      out[name] = tensors[name].materialize(raw, big_endian=order == b'big')
    del raw
  return {name: out[name] for name in tensors}


def read_torch_state_dict(path, max_bytes: int | None = None) -> dict[str, np.ndarray]:
  """The tensors of a torch checkpoint as numpy arrays, `matcher.` prefix stripped.

  Accepts a Lightning checkpoint (`{'state_dict': ...}`) or a bare state dict;
  only the state dict's tensors are read. `max_bytes` (default
  `DEFAULT_MAX_BYTES`) bounds the file and the bytes materialised.
  """
  path, limit = pathlib.Path(path), _limit(max_bytes)
  zf = _open_zip(path, limit, 'checkpoint', (
      'is not a torch zip archive (torch >= 1.6 format). Legacy torch files are not '
      'supported; load it with torch and save it again (torch.save writes the zip format)'))
  with zf:
    try:
      return _read_torch(zf, limit)
    except CheckpointError as e:
      raise CheckpointError(f"{path}: {e}") from e


def _unprefixed(entries: Mapping[str, Any]) -> dict:
  """A state dict with the Lightning `matcher.` prefix stripped; a key present with and
  without it is refused."""
  out = {}
  for key, value in entries.items():
    name = key[len(PREFIX):] if key.startswith(PREFIX) else key
    if name in out:
      raise CheckpointError(f'state dict holds {name!r} twice (with and without {PREFIX!r})')
    out[name] = value
  return out


# --------------------------------------------------------------------------- safetensors

_SAFETENSORS_DTYPES = {
    'F64': np.float64, 'F32': np.float32, 'F16': np.float16, 'BF16': ml_dtypes.bfloat16,
    'I64': np.int64, 'I32': np.int32, 'I16': np.int16, 'I8': np.int8, 'U8': np.uint8,
    'BOOL': np.bool_,
}


def _unique_keys(pairs):
  out = {}
  for key, value in pairs:
    if key in out:
      raise CheckpointError(f'the header names {key!r:.100} twice')
    out[key] = value
  return out


def _safetensors_entries(header: bytes, data_size: int, limit: int) -> dict:
  """The header's tensors -> {name: (dtype, shape, begin, end)}, every field checked and the
  spans tiling `[0, data_size)` exactly."""
  try:
    table = json.loads(header.decode('utf-8'), object_pairs_hook=_unique_keys)
  except CheckpointError:
    raise
  except (ValueError, RecursionError) as e:   # UnicodeDecodeError, JSONDecodeError
    raise CheckpointError(f'the header is not JSON ({type(e).__name__}: {e})') from e
  if not isinstance(table, dict):
    raise CheckpointError(f'the header is a JSON {type(table).__name__}, not an object')
  metadata = table.pop('__metadata__', {})
  if not isinstance(metadata, dict) or not all(type(v) is str for v in metadata.values()):
    raise CheckpointError('__metadata__ is not a map of strings to strings (as the format says)')
  entries = {}
  for name, info in table.items():
    if not isinstance(info, dict) or set(info) != {'dtype', 'shape', 'data_offsets'}:
      raise CheckpointError(f'{name!r:.100}: expected dtype, shape and data_offsets')
    dtype, shape, span = info['dtype'], info['shape'], info['data_offsets']
    if dtype not in _SAFETENSORS_DTYPES:
      raise CheckpointError(f'{name!r:.100}: dtype {dtype!r:.20} is not one of '
                            f'{sorted(_SAFETENSORS_DTYPES)}')
    if (not isinstance(shape, list) or len(shape) > _MAX_NDIM
        or not all(_is_index(n) for n in shape)):
      raise CheckpointError(f'{name!r:.100}: shape {shape!r:.100} is not a list of at most '
                            f'{_MAX_NDIM} non-negative integers')
    if (not isinstance(span, list) or len(span) != 2 or not all(_is_index(n) for n in span)
        or span[0] > span[1]):
      raise CheckpointError(f'{name!r:.100}: data_offsets {span!r:.100} are not [begin, end] '
                            'with 0 <= begin <= end')
    itemsize = np.dtype(_SAFETENSORS_DTYPES[dtype]).itemsize
    _check_extent(shape, itemsize, limit, repr(name)[:100])
    nbytes = math.prod(shape) * itemsize
    if span[1] - span[0] != nbytes:
      raise CheckpointError(f'{name!r:.100}: shape {shape} of {dtype} takes {nbytes:,} bytes '
                            f'but data_offsets span {span[1] - span[0]:,}')
    entries[name] = (_SAFETENSORS_DTYPES[dtype], tuple(shape), span[0], span[1])
  end = 0
  for name, (_, _, begin, stop) in sorted(entries.items(), key=lambda e: e[1][2:]):
    if begin != end:
      raise CheckpointError(f'{name!r:.100}: data_offsets start at {begin:,}, expected {end:,} '
                            '(tensors must tile the data without overlap or hole)')
    end = stop
  if end != data_size:
    raise CheckpointError(f'the tensors end at byte {end:,} of the data, which has '
                          f'{data_size:,} (beyond the file, or bytes no tensor covers)')
  return entries


def read_safetensors(path, max_bytes: int | None = None) -> dict[str, np.ndarray]:
  """The tensors of a `.safetensors` file as numpy arrays, `matcher.` prefix stripped.

  Torch-free and without the `safetensors` package (module docstring): the file
  is at most `max_bytes` (default `DEFAULT_MAX_BYTES`), the header at most
  `_MAX_JSON_HEADER` bytes, and every span is checked before any data is read.
  """
  path, limit = pathlib.Path(path), _limit(max_bytes)
  size = _file_size(path, limit, 'checkpoint')
  try:
    with open(path, 'rb') as f:
      head = f.read(8)
      if len(head) < 8:
        raise CheckpointError('shorter than the 8-byte header length; not a .safetensors file')
      nheader = int.from_bytes(head, 'little')
      if nheader > min(_MAX_JSON_HEADER, size - 8):
        raise CheckpointError(f'declares a {nheader:,}-byte header; the file has {size - 8:,} '
                              f'bytes after the length and at most {_MAX_JSON_HEADER:,} are read')
      entries = _safetensors_entries(f.read(nheader), size - 8 - nheader, limit)
      if sys.byteorder != 'little':
        raise CheckpointError('.safetensors files are read on little-endian machines only')
      out = {}
      for name, (dtype, shape, begin, end) in entries.items():
        f.seek(8 + nheader + begin)
        data = f.read(end - begin)   # at most the file size, checked above
        if len(data) != end - begin:
          raise CheckpointError(f'{name!r:.100} is truncated (the file changed while read)')
        out[name] = np.frombuffer(data, dtype).reshape(shape)
      return _unprefixed(out)
  except CheckpointError as e:
    raise CheckpointError(f'{path}: {e}') from e
  except OSError as e:
    raise CheckpointError(f'{path}: cannot be read ({e})') from e


def torch_key(collection: str, path: tuple[str, ...]) -> str:
  """The PyTorch state-dict key of a Flax variable (see the module docstring)."""
  try:
    leaf = LEAF_TABLE[(collection, path[-1])]
  except KeyError:
    raise CheckpointError(f'no PyTorch name for Flax variable {collection}/{"/".join(path)}')
  modules = [re.sub(r'_(\d+)$', r'.\1', p) for p in path[:-1]]
  return '.'.join(modules + [leaf])


def to_flax_layout(value: np.ndarray, want: tuple[int, ...]) -> np.ndarray:
  """A PyTorch tensor in the Flax layout of a variable of shape `want`; a value whose
  shape fits no rule is returned as it is, for the merge to refuse it by name."""
  if value.ndim == 4 and len(want) == 4:        # Conv [O, I, kh, kw] -> [kh, kw, I, O]
    value = value.transpose(2, 3, 1, 0)
  elif value.ndim == 4 and len(want) == 2 and value.shape[2:] == (1, 1):   # 1x1 Conv as Dense
    value = value.reshape(value.shape[:2]).T
  elif value.ndim == 2:                         # Linear [O, I] -> [I, O]
    value = value.T
  elif value.ndim == 4 and len(want) == 1 and value.shape[:1] + value.shape[2:] == (1, 1, 1):
    value = value.reshape(-1)                   # mask token [1, C, 1, 1] -> [C]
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
  return '; '.join(shown(i, 400) for i in items[:limit]) + more


def _all_finite(value: np.ndarray) -> bool:
  """No NaN or inf in `value` (true for integers), checked in bounded chunks (a whole
  `isfinite` mask of a large float16 tensor is half its size again)."""
  if value.dtype.kind not in 'fc' and value.dtype != ml_dtypes.bfloat16:
    return True
  flat = value.reshape(-1, order='A')
  return all(np.isfinite(flat[i:i + _CHUNK]).all() for i in range(0, flat.size, _CHUNK))


def _checked(name: str, value, dtype, source: str) -> np.ndarray:
  """`value` as `dtype`, refused with its key named unless it is real and finite."""
  value = np.asarray(value)
  is_float = value.dtype.kind == 'f' or value.dtype == ml_dtypes.bfloat16
  if not (is_float or value.dtype.kind in 'iu'):
    raise CheckpointError(f'{source}: {name} has dtype {value.dtype}; weights must be real '
                          'floats or integers')
  out = value.astype(dtype, copy=False)
  if not _all_finite(value) or (out is not value and not _all_finite(out)):
    raise CheckpointError(f'{source}: {name} holds NaN or inf (non-finite weights are refused)')
  return out


def _flax_key(name: str, value: np.ndarray) -> tuple[str, ...]:
  """The Flax variable path of a PyTorch key the model does not have (the inverse of
  `torch_key`, for naming it and matching `dont_load`): a Sequential index joins its
  module (`layers.3` -> `layers_3`), the leaf is renamed by `LEAF_TABLE` (`weight`:
  `kernel`, or `scale` when 1-D)."""
  *modules, leaf = name.split('.')
  path: list[str] = []
  for m in modules:
    if m.isdigit() and path:
      path[-1] += f'_{m}'
    else:
      path.append(m)
  if leaf == 'weight':
    return ('params', *path, 'kernel' if np.ndim(value) >= 2 else 'scale')
  for (collection, flax_leaf), torch_leaf in LEAF_TABLE.items():
    if torch_leaf == leaf:
      return (collection, *path, flax_leaf)
  return ('params', *path, leaf)


def from_torch_state_dict(state: Mapping[str, np.ndarray], template: Mapping[str, Any],
                          source: str = 'checkpoint', dont_load=(),
                          max_bytes: int | None = None) -> dict:
  """Flax variables shaped like `template` (e.g. `jax.eval_shape(model.init, ...)`).

  Every key is renamed (`torch_key`) and put in the Flax layout, then merged into
  `template` by `merge_variables` (strict but for `dont_load`, Flax paths); errors
  name the PyTorch keys.
  """
  want = traverse_util.flatten_dict(dict(template))
  index = {torch_key(k[0], k[1:]): k for k in want}
  loaded, names = {}, {}
  for name, value in state.items():
    if IGNORED_KEYS.fullmatch(name):
      continue
    key = index.get(name)
    if key is None:
      key = _flax_key(name, value)
      if key in want or key in loaded:   # another spelling of a model key (`X.kernel` for
        key = ('unexpected', name)       # `X.weight`, `a_0.b` for `a.0.b`): never merged
    names[key] = name
    loaded[key] = to_flax_layout(np.asarray(value), tuple(want[key].shape) if key in want else ())
  names.update({k: n for n, k in index.items() if k not in names})
  return merge_variables(loaded, template, dont_load, source, names=names.get,
                         max_bytes=max_bytes)


# --------------------------------------------------------------------------- own .npz format


def _check_variable_keys(keys, source: str) -> None:
  """Flat '/'-joined variable paths: plain names under a known collection, no path both
  a leaf and a module (which would make one overwrite the other), and what the archive
  limits of `load` allow (so `save` refuses what `load` would): at most
  `MAX_NPZ_MEMBERS` - 1 keys of at most `_MAX_DIRECTORY_FIELD` - 4 characters."""
  keys = set(keys)
  if len(keys) >= MAX_NPZ_MEMBERS:
    raise CheckpointError(f'{source}: {len(keys):,} variables; at most {MAX_NPZ_MEMBERS - 1:,}')
  for key in sorted(keys):
    if len(key) > _MAX_DIRECTORY_FIELD - len('.npy'):
      raise CheckpointError(f'{source}: {shown(key)} is longer than '
                            f'{_MAX_DIRECTORY_FIELD - len(".npy")} characters')
    parts = key.split('/')
    if (len(parts) < 2 or len(parts) > _MAX_NDIM or parts[0] not in COLLECTIONS
        or not all(re.fullmatch(r'\w{1,128}', p, re.ASCII) for p in parts)):
      raise CheckpointError(f'{source}: {key!r:.200} is not a variable path '
                            f'({"|".join(COLLECTIONS)}/module/.../leaf)')
    for i in range(2, len(parts)):
      if '/'.join(parts[:i]) in keys:
        raise CheckpointError(f'{source}: conflicting keys {"/".join(parts[:i])!r} and {key!r}')


def save(path, variables: Mapping[str, Any], config=None) -> None:
  """Writes variables (+ the inference part of the config: model, loss, preprocess) to the
  project's `.npz` format, at exactly `path` (written whole, then renamed into place).

  Refuses what `load` would refuse: non-finite or non-real values, a config
  that fails validation.
  """
  path = pathlib.Path(path)
  flat = traverse_util.flatten_dict(dict(variables), sep='/')
  _check_variable_keys(flat, str(path))
  arrays = {k: _checked(k, v, np.asarray(v).dtype, 'variables') for k, v in flat.items()}
  stored = None
  if config is not None:
    full = json.loads(config.to_json())
    stored = {k: full[k] for k in config_utils.INFERENCE_KEYS if k in full}
    config_utils.on_defaults(stored)   # ValueError naming the key: what load() would refuse
  arrays[FORMAT_KEY] = np.array(json.dumps({'format_version': FORMAT_VERSION, 'config': stored}))
  write_npz(path, arrays)


def write_npz(path, arrays) -> None:
  """`arrays` ({name: array}) as an .npz at exactly `path` (`files.write_atomic`)."""
  files.write_atomic(path, lambda f: np.savez(f, **arrays))


# The header numpy writes (`np.lib.format`), matched exactly: numpy's own reader evaluates a
# 10,000-character Python literal per member, re-tokenised when it fails, which a file of
# 4,096 members with duplicate keys made take 70 s.
_NPY_HEADER = re.compile(r"\{'descr': '([<>|=]?[a-zA-Z]\d{0,8})', 'fortran_order': (True|False), "
                         r"'shape': \(((?:\d{1,19}, ?)*\d{0,19})\), \} *\n")


def _npy_header(f, name: str):
  """(shape, fortran_order, dtype) of an open `.npy` member: magic, version 1 or 2, and a
  header of at most `_MAX_NPY_HEADER` bytes in the exact form numpy writes."""
  magic = f.read(8)
  if magic[:6] != b'\x93NUMPY' or magic[6:] not in (b'\x01\x00', b'\x02\x00'):
    raise CheckpointError(f'member {name!r}: not a .npy array of format version 1 or 2')
  size = int.from_bytes(f.read(2 if magic[6] == 1 else 4), 'little')
  if size > _MAX_NPY_HEADER:
    raise CheckpointError(f'member {name!r}: a {size:,}-byte .npy header; at most '
                          f'{_MAX_NPY_HEADER:,} are read')
  match = _NPY_HEADER.fullmatch(f.read(size).decode('latin-1'))
  if match is None:
    raise CheckpointError(f'member {name!r}: the .npy header is not in the form numpy writes')
  descr, fortran, sides = match.groups()
  shape = tuple(int(n) for n in sides.replace(' ', '').split(',') if n)
  if len(shape) > _MAX_NDIM or not all(_is_index(n) for n in shape):
    raise CheckpointError(f'member {name!r}: shape {shown(shape)} is not a tuple of at most '
                          f'{_MAX_NDIM} non-negative 63-bit ints')
  try:
    dtype = np.dtype(descr)
  except TypeError as e:
    raise CheckpointError(f'member {name!r}: unknown dtype {descr!r}') from e
  return shape, fortran == 'True', dtype


def _npz_members(zf: zipfile.ZipFile, limit: int) -> dict:
  """{key: (info, shape, fortran, dtype)} from every member's header, each declared
  size checked against the member and `limit` before any array is read."""
  infos = zf.infolist()
  if len(infos) > MAX_NPZ_MEMBERS:
    raise CheckpointError(f'{len(infos):,} members; a weights file has at most '
                          f'{MAX_NPZ_MEMBERS:,} (the full model: ~500)')
  for info in infos:   # names first: a header is parsed only in a plausible weights file
    if not info.filename.endswith('.npy'):
      raise CheckpointError(f'member {info.filename!r:.200} is not a .npy array')
  keys = [info.filename[:-len('.npy')] for info in infos]
  if FORMAT_KEY not in keys:
    raise CheckpointError(f'npz without the {FORMAT_KEY} header; not an xoftr-jax weights file')
  _check_variable_keys([k for k in keys if k != FORMAT_KEY], 'weights')
  members, total = {}, 0
  for info in infos:
    name = info.filename
    _check_member(info)
    try:
      with zf.open(info) as f:
        shape, fortran, dtype = _npy_header(f, name)
        data_bytes = info.file_size - f.tell()
    except CheckpointError:
      raise
    except Exception as e:  # bad magic or header, corrupt member
      raise CheckpointError(f'member {name!r}: unreadable .npy header '
                            f'({type(e).__name__}: {e})') from e
    key = name[:-len('.npy')]
    if key == FORMAT_KEY:
      ok = dtype.kind == 'U' and shape == () and dtype.itemsize <= _MAX_JSON_HEADER
    else:
      ok = (dtype.kind in 'fiu' and dtype.names is None and dtype.subdtype is None
            and not dtype.hasobject)
    if not ok:
      raise CheckpointError(f'{key!r:.200}: dtype {dtype} shape {shape} is not allowed '
                            '(weights are real floats or integers; the header one string)')
    _check_extent(shape, dtype.itemsize, limit, repr(key)[:200])
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes != data_bytes:
      raise CheckpointError(f'{key!r:.200}: shape {shape} of {dtype} declares {nbytes:,} '
                            f'bytes but the member holds {data_bytes:,}')
    total += nbytes
    if total > limit:
      raise CheckpointError(f'the arrays declare more than {limit:,} bytes (max_bytes)')
    members[key] = (info, shape, fortran, dtype)
  return members


def _npz_array(zf: zipfile.ZipFile, info, shape, fortran, dtype) -> np.ndarray:
  try:
    with zf.open(info) as f:
      _npy_header(f, info.filename)
      raw = _read_exact(f, math.prod(shape) * dtype.itemsize, info.filename)
  except CheckpointError:
    raise
  except Exception as e:
    raise CheckpointError(f'member {info.filename!r} is corrupt ({type(e).__name__}: {e})') from e
  arr = np.ndarray(shape, dtype=dtype, buffer=raw, order='F' if fortran else 'C')
  if not dtype.isnative:   # swapped in place: `raw` is this array's own buffer
    arr = arr.byteswap(inplace=True).view(dtype.newbyteorder('='))
  return arr


def _read_header(zf, members) -> dict | None:
  try:   # members holds FORMAT_KEY (_npz_members)
    text = str(_npz_array(zf, *members[FORMAT_KEY])[()])
    header = json.loads(text)
  except CheckpointError:
    raise
  except (ValueError, RecursionError) as e:
    raise CheckpointError(f'the {FORMAT_KEY} header is not JSON ({type(e).__name__}: {e})') from e
  if not isinstance(header, dict):
    raise CheckpointError(f'the {FORMAT_KEY} header is a JSON {type(header).__name__}, '
                          'not an object')
  if set(header) != {'format_version', 'config'}:
    raise CheckpointError(f'the {FORMAT_KEY} header has keys {sorted(header)!r:.200}; '
                          "expected ['config', 'format_version']")
  version = header['format_version']
  if type(version) is not int or version != FORMAT_VERSION:
    raise CheckpointError(f'unsupported format version {version!r:.50} (this reader: '
                          f'{FORMAT_VERSION})')
  config = header['config']
  if config is not None:
    if not isinstance(config, dict):
      raise CheckpointError(f'the stored config is a JSON {type(config).__name__}, not an object')
    try:
      config_utils.on_defaults(config)
    except ValueError as e:
      raise CheckpointError(f'stored config: {e}') from e
  return config


def load(path, max_bytes: int | None = None) -> tuple[dict, dict | None]:
  """Reads the project's `.npz` format -> (variables, stored config dict or None).

  Refuses (CheckpointError naming the file and the member or key) anything
  but real, finite arrays under known collections and a valid header; sizes
  are checked against `max_bytes` (default `DEFAULT_MAX_BYTES`) before reading.
  """
  path, limit = pathlib.Path(path), _limit(max_bytes)
  zf = _open_zip(path, limit, 'weights file', 'is not a readable xoftr-jax weights file '
                 '(not an .npz archive)')
  with zf:
    try:
      members = _npz_members(zf, limit)
      config = _read_header(zf, members)
      keys = [k for k in members if k != FORMAT_KEY]   # their names checked in _npz_members
      arrays = {}
      for key in keys:
        arrays[key] = _npz_array(zf, *members[key])
        if not _all_finite(arrays[key]):
          raise CheckpointError(f'{key} holds NaN or inf (non-finite weights are refused)')
    except CheckpointError as e:
      raise CheckpointError(f'{path}: {e}') from e
  return traverse_util.unflatten_dict(arrays, sep='/'), config


def _dont_load_patterns(dont_load) -> list[re.Pattern]:
  if isinstance(dont_load, str):
    raise TypeError(f'dont_load is a sequence of regular expressions, got the string '
                    f'{dont_load!r}; write ({dont_load!r},)')
  try:
    return [re.compile(p) for p in dont_load]
  except (re.error, TypeError) as e:
    raise ValueError(f'dont_load: {list(dont_load)!r} are not regular expressions ({e})') from e


def merge_variables(loaded: Mapping, template: Mapping[str, Any], dont_load=(),
                    source: str = 'checkpoint', names=None, max_bytes: int | None = None) -> dict:
  """`template` ({'params', 'batch_stats'} nested, arrays or `jax.ShapeDtypeStruct`s)
  with every leaf taken from `loaded` (nested, or flat with tuple keys), strictly.

  The one merge of loaded weights into a model's variables (big_vision's
  `merge_params`): a template leaf missing from `loaded`, a loaded leaf the
  template does not have, or a shape mismatch is an error listing every such
  key, unless the key ('/'-joined Flax path, e.g.
  'params/coarse_matching/final_proj/kernel') fully matches one of the
  `dont_load` regular expressions. A `dont_load` template leaf keeps its
  template value (the very object: e.g. the initialiser's array); a `dont_load`
  loaded leaf is dropped. A pattern that matches no key is an error too (a
  typo would load silently otherwise). Loaded values are refused with their key
  named unless real and finite, and cast to the template's dtype (numpy).
  `names(key)`: how an error names a key (None: the Flax path). The variables made
  (the leaves not in `dont_load`) are at most `max_bytes` (default `DEFAULT_MAX_BYTES`),
  checked before any cast: a small int8 file whose stored config describes a huge model
  is refused, not cast to float32.
  """
  patterns = _dont_load_patterns(dont_load)
  have = dict(loaded) if loaded and isinstance(next(iter(loaded)), tuple) else (
      traverse_util.flatten_dict(dict(loaded)))
  want = traverse_util.flatten_dict(dict(template))
  path = lambda k: '/'.join(k)
  name = lambda k: shown((names and names(k)) or path(k))
  skip = lambda k: any(p.fullmatch(path(k)) for p in patterns)
  unused = [p.pattern for p in patterns if not any(p.fullmatch(path(k)) for k in {*have, *want})]
  missing = [name(k) for k in want if k not in have and not skip(k)]
  unexpected = [name(k) for k in have if k not in want and not skip(k)]
  mismatched = [f'{name(k)}: checkpoint {tuple(np.shape(have[k]))} vs model '
                f'{tuple(want[k].shape)} (Flax layout)'
                for k in want if k in have and not skip(k)
                and tuple(np.shape(have[k])) != tuple(want[k].shape)]
  problems = [f'{what} ({len(items)}): ' + _listing(items)
              for what, items in (('missing keys', missing), ('unexpected keys', unexpected),
                                  ('shape mismatches', mismatched),
                                  ('dont_load patterns that match no key', unused)) if items]
  if any('mask_token' in k for k in unexpected):
    problems.append('the mask_token_* keys mean this is an XoFTR_Pretrain (MIM) checkpoint')
  limit = _limit(max_bytes)
  need = sum(math.prod(spec.shape) * np.dtype(spec.dtype).itemsize
             for k, spec in want.items() if not skip(k))
  if need > limit:
    raise CheckpointError(f'{source}: the model of this configuration has {need:,} bytes of '
                          f'variables, over the {limit:,}-byte limit (max_bytes)')
  if problems:
    raise CheckpointError(
        f'{source} does not fit this model configuration (is it another architecture or '
        'config? e.g. configs/xoftr_small.py vs configs/xoftr_default.py; variables to keep '
        'at their initial values go in dont_load):\n  ' + '\n  '.join(problems))
  return traverse_util.unflatten_dict(
      {k: spec if skip(k) else _checked(name(k), have[k], spec.dtype, source)
       for k, spec in want.items()})


def check_against(variables: Mapping[str, Any], template: Mapping[str, Any], source: str) -> dict:
  """Already-Flax variables checked against `template`: `merge_variables`, no `dont_load`."""
  return merge_variables(variables, template, (), source)


def read_run_variables(workdir, step: int | None = None) -> tuple[dict, int]:
  """-> ({'params', 'batch_stats'} of a train.py run's checkpoint as numpy, its step).

  `workdir`: the run's directory (or its `checkpoints/`); `step`: None for the
  latest. Read on the host, whatever the devices or processes that wrote it.
  """
  import jax  # pylint: disable=g-import-not-at-top
  import orbax.checkpoint as ocp  # pylint: disable=g-import-not-at-top (training only)
  path = pathlib.Path(workdir)
  root = path / 'checkpoints' if (path / 'checkpoints').is_dir() else path
  if not root.is_dir():
    raise FileNotFoundError(f'{path} is not a train.py run directory')
  root = root.absolute()                       # orbax refuses relative paths
  # 'data' (the loader's position, JSON) only so that orbax does not warn it cannot read it.
  handlers = {'state': ocp.PyTreeCheckpointHandler(), 'data': ocp.JsonCheckpointHandler()}
  with ocp.CheckpointManager(root, item_handlers=handlers) as mngr:
    steps = mngr.all_steps()
    if not steps:
      raise FileNotFoundError(f'no checkpoint in {root}')
    if step is None:
      step = mngr.latest_step()
    elif step not in steps:
      raise FileNotFoundError(f'no checkpoint of step {step} in {root}; steps: {sorted(steps)}')
    tree = mngr.item_metadata(step)['state']
    tree = {k: v for k, v in getattr(tree, 'tree', tree).items() if k in COLLECTIONS}
    as_numpy = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
    state = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
        item=tree, restore_args=as_numpy, partial_restore=True)))['state']
  return {'params': state['params'], 'batch_stats': state.get('batch_stats', {})}, int(step)


@dataclasses.dataclass(frozen=True)
class WeightsFile:
  """Weights read once: a stored config (if any) and variables for any model."""
  path: pathlib.Path
  config: dict | None             # a project `.npz`'s stored config; None otherwise
  variables: dict | None          # a project `.npz` or a train.py run: Flax variables as stored
  state_dict: dict | None         # an official checkpoint: the PyTorch state dict

  max_bytes: int | None = None    # the limit it was read with; its variables' too

  def for_model(self, template: Mapping[str, Any], dont_load=()) -> dict:
    """Variables for `template` (`merge_variables`: strict but for `dont_load`, the
    variables cast to at most `max_bytes`), with missing/unexpected/mismatched keys listed
    on error."""
    if self.variables is not None:
      return merge_variables(self.variables, template, dont_load, str(self.path),
                             max_bytes=self.max_bytes)
    return from_torch_state_dict(self.state_dict, template, str(self.path), dont_load,
                                 self.max_bytes)


def open_weights(path, max_bytes: int | None = None) -> WeightsFile:
  """Reads an official torch checkpoint, a project `.npz` (chosen by suffix) or a
  train.py run directory (its latest checkpoint's parameters and statistics)."""
  path = pathlib.Path(path)
  if path.is_dir():
    return WeightsFile(path, None, read_run_variables(path)[0], None, max_bytes)
  if path.suffix == '.npz':
    variables, config = load(path, max_bytes)
    return WeightsFile(path, config, variables, None, max_bytes)
  read = read_safetensors if path.suffix == '.safetensors' else read_torch_state_dict
  return WeightsFile(path, None, None, read(path, max_bytes), max_bytes)


def read_weights(path, template: Mapping[str, Any], max_bytes: int | None = None,
                 dont_load=()) -> dict:
  """Variables for `template` from an official torch checkpoint, a project `.npz` or a
  train.py run directory (`open_weights`, `WeightsFile.for_model`)."""
  return open_weights(path, max_bytes).for_model(template, dont_load)
