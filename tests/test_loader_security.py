"""The weights readers against hand-made hostile files (issue #16), written as an attacker would.

Every file here is crafted in the test itself: torch-style zip archives whose
pickle is assembled opcode by opcode (`op_*`), using only the globals the
reader allows, and `.npz` files with forged headers. Each must be refused with
a `CheckpointError` naming the problem, without reading more memory than the
file declares (measured in a subprocess with `ru_maxrss`) and without changing
any object of the process (`_snapshot`). A well-formed file of the same
construction loads, so a refusal is the attack's, not the crafting's.
"""
import collections
import inspect
import json
import os
import pathlib
import pickle
import struct
import subprocess
import sys
import textwrap
import zipfile
from collections import OrderedDict

import cv2
import ml_dtypes
import numpy as np
import pytest

from xoftr_jax import checkpoint, cli, config_utils, model as model_lib
from xoftr_testing.torch_pickle import torch_save

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MiB = 1 << 20

# --------------------------------------------------------------------------- pickle assembler


def op_str(text: str) -> bytes:
  data = text.encode()
  return pickle.BINUNICODE + struct.pack('<I', len(data)) + data


def op_int(n: int) -> bytes:
  if -2 ** 31 <= n < 2 ** 31:
    return pickle.BININT + struct.pack('<i', n)
  data = pickle.encode_long(n)
  return pickle.LONG1 + bytes([len(data)]) + data


def op_tuple(*items: bytes) -> bytes:
  return pickle.MARK + b''.join(items) + pickle.TUPLE


def op_global(module: str, name: str) -> bytes:
  return pickle.GLOBAL + f'{module}\n{name}\n'.encode()


def op_call(fn: bytes, *args: bytes) -> bytes:
  return fn + op_tuple(*args) + pickle.REDUCE


def op_dict(items) -> bytes:
  """items: [(key bytes, value bytes)]."""
  body = b''.join(k + v for k, v in items)
  return pickle.EMPTY_DICT + (pickle.MARK + body + pickle.SETITEMS if items else b'')


def op_ordered_dict() -> bytes:
  return op_call(op_global('collections', 'OrderedDict'))


def op_storage(key: str, numel: int, storage_type: str = 'FloatStorage') -> bytes:
  return op_tuple(op_str('storage'), op_global('torch', storage_type), op_str(key),
                  op_str('cpu'), op_int(numel)) + pickle.BINPERSID


def op_tensor(storage: bytes, offset, size, stride) -> bytes:
  ints = lambda xs: op_tuple(*(op_int(x) for x in xs))
  return op_call(op_global('torch._utils', '_rebuild_tensor_v2'), storage,
                 op_int(offset) if isinstance(offset, int) else offset, ints(size), ints(stride),
                 pickle.NEWFALSE, op_ordered_dict())


def op_lightning(entries) -> bytes:
  """{'state_dict': {key: tensor}} for [(key, tensor bytes)]."""
  return op_dict([(op_str('state_dict'), op_dict([(op_str(k), v) for k, v in entries]))])


def pickled(body: bytes) -> bytes:
  return pickle.PROTO + b'\x02' + body + pickle.STOP


def write_ckpt(path, body: bytes, storages=None, raw=False, byteorder='little',
               records=(('version', b'3\n'),)):
  """A torch zip archive: `archive/data.pkl` (`body`, wrapped in PROTO/STOP unless `raw`),
  `records` (name, bytes), the `byteorder` record and `archive/data/<key>` members (bytes)."""
  with zipfile.ZipFile(path, 'w') as zf:
    zf.writestr('archive/data.pkl', body if raw else pickled(body))
    for name, data in records:
      zf.writestr(f'archive/{name}', data)
    zf.writestr('archive/byteorder', byteorder)
    for key, data in (storages or {}).items():
      zf.writestr(f'archive/data/{key}', data)
  return path


def floats(*values) -> bytes:
  return np.asarray(values, np.float32).tobytes()


# --------------------------------------------------------------------------- torch.save stand-in


# --------------------------------------------------------------------------- process state


def _snapshot():
  """Everything a hostile pickle might try to change: the allowed classes and the reader."""
  snap = {name: dict(vars(cls)) for name, cls in
          (('Counter', collections.Counter), ('OrderedDict', OrderedDict), ('dict', dict))}
  for name, obj in vars(checkpoint).items():
    if inspect.isfunction(obj):
      snap[name] = (obj.__code__, obj.__defaults__, obj.__kwdefaults__, obj.__name__,
                    obj.__qualname__, dict(obj.__dict__))
    elif inspect.isclass(obj) and obj.__module__ == checkpoint.__name__:
      snap[name] = dict(vars(obj))
  snap['_GLOBALS'] = dict(checkpoint._GLOBALS)
  snap['_GLOBALS state'] = {k: (g._name, g._fn) for k, g in checkpoint._GLOBALS.items()
                            if isinstance(g, checkpoint._Global)}
  return snap


# --------------------------------------------------------------------------- the well-formed case


def test_crafted_files_load_when_well_formed(tmp_path):
  """Control: the assembler's honest files load, views included (so refusals below are the attacks')."""
  base = floats(*range(12))
  path = write_ckpt(tmp_path / 'ok.ckpt', op_lightning([
      ('matcher.a', op_tensor(op_storage('0', 12), 0, (3, 4), (4, 1))),
      ('b', op_tensor(op_storage('0', 12), 2, (2, 2), (1, 4))),           # strided view
      ('c', op_tensor(op_storage('1', 1), 0, (), ())),
      ('d', op_tensor(op_storage('0', 12), 12, (0,), (1,))),             # empty, at the end
  ]), {'0': base, '1': floats(5)})
  sd = checkpoint.read_torch_state_dict(path)
  ref = np.arange(12, dtype=np.float32)
  np.testing.assert_array_equal(sd['a'], ref.reshape(3, 4))
  np.testing.assert_array_equal(sd['b'], [[ref[2], ref[6]], [ref[3], ref[7]]])
  assert sd['c'] == 5.0 and sd['d'].shape == (0,)
  assert all(v.flags.c_contiguous and v.flags.owndata for v in sd.values())


def test_official_lightning_layout_loads(tmp_path, fixtures_dir):
  """What a real Lightning checkpoint holds beside the weights loads, and only the state dict
  is read: `_metadata` on the OrderedDict (a BUILD), optimizer states with tensors,
  MultiStepLR milestones as a Counter, callbacks, versions."""
  state = checkpoint.read_torch_state_dict(fixtures_dir / 'xoftr_small_random.ckpt')
  sd = OrderedDict(('matcher.' + k, v) for k, v in state.items())
  sd._metadata = OrderedDict([('', {'version': 1}), ('matcher', {'version': 1})])
  exp_avg = {i: {'step': np.full((), 3.0, np.float32),
                 'exp_avg': np.zeros(4, np.float32)} for i in range(3)}
  lightning = {
      'epoch': 29, 'global_step': 1234, 'pytorch-lightning_version': '1.3.5',
      'state_dict': sd,
      'callbacks': {'ModelCheckpoint': {'best_model_score': np.full((), 0.5, np.float32),
                                        'best_model_path': '/runs/x.ckpt', 'dirpath': '/runs'}},
      'optimizer_states': [{'state': exp_avg, 'param_groups': [
          {'lr': 1e-3, 'betas': (0.9, 0.999), 'weight_decay': 0.1, 'params': [0, 1, 2]}]}],
      'lr_schedulers': [{'milestones': collections.Counter({8: 1, 12: 1, 16: 1}), 'gamma': 0.5,
                         'base_lrs': [1e-3], 'last_epoch': 29, '_step_count': 30}],
  }
  path = torch_save(tmp_path / 'lightning.ckpt', lightning)
  loaded = checkpoint.read_torch_state_dict(path)
  assert list(loaded) == list(state)
  for k in state:
    np.testing.assert_array_equal(loaded[k], state[k])
  net = model_lib.build(config_utils.load_config('xoftr_small'))
  checkpoint.read_weights(path, model_lib.variable_shapes(net))   # fits the model


# --------------------------------------------------------------------------- views out of their storage


@pytest.mark.parametrize('offset, size, stride, match', [
    (2, (4,), (1,), 'reach element'),                  # runs past the end
    (0, (2, 2), (100, 1), 'reach element'),            # a stride that reads beyond the storage
    (0, (3,), (2 ** 40,), 'reach element'),            # an address far away (was a SIGSEGV)
    (-100, (4,), (1,), 'offset'),                      # negative offsets indexed from the end
    (0, (4,), (-1,), 'stride'),
    (5, (0,), (1,), 'reach element'),                  # even empty, not past the end
    (op_str('0'), (4,), (1,), 'offset'),              # an offset that is not an int
])
def test_tensor_views_must_lie_in_their_storage(tmp_path, offset, size, stride, match):
  path = write_ckpt(tmp_path / 'view.ckpt', op_lightning(
      [('w', op_tensor(op_storage('0', 4), offset, size, stride))]), {'0': floats(1, 2, 3, 4)})
  with pytest.raises(checkpoint.CheckpointError, match=match):
    checkpoint.read_torch_state_dict(path)


@pytest.mark.parametrize('storage, match', [
    (op_ordered_dict(), 'instead of a storage'),                         # any object as storage
    (op_call(op_global('collections', 'Counter')), 'instead of a storage'),
    (op_global('torch', 'FloatStorage'), 'instead of a storage'),        # the type, not a storage
    (op_global('collections', 'Counter'), 'instead of a storage'),
])
def test_storage_argument_must_come_from_persistent_load(tmp_path, storage, match):
  path = write_ckpt(tmp_path / 'fake.ckpt', op_lightning([('w', op_tensor(storage, 0, (4,), (1,)))]))
  with pytest.raises(checkpoint.CheckpointError, match=match):
    checkpoint.read_torch_state_dict(path)


@pytest.mark.parametrize('pid, storages, match', [
    (op_storage('0', 8), {'0': floats(1, 2)}, 'holds 8 bytes but the file declares 32'),
    (op_storage('0', 2, 'DoubleStorage'), {'0': floats(1, 2)}, 'declares 16'),
    (op_storage('9', 2), {'0': floats(1, 2)}, 'no member'),
    (op_storage('../../etc', 2), {}, 'not a plain name'),
    (op_tuple(op_str('storage'), op_str('FloatStorage'), op_str('0'), op_str('cpu'),
              op_int(2)) + pickle.BINPERSID, {'0': floats(1, 2)}, 'storage type'),
    (op_tuple(op_str('storage'), op_global('torch', 'FloatStorage'), op_str('0'), op_str('cpu'),
              op_int(-2)) + pickle.BINPERSID, {'0': floats(1, 2)}, 'non-negative'),
    (op_str('not a pid') + pickle.BINPERSID, {}, 'persistent id'),
])
def test_storages_must_match_their_members(tmp_path, pid, storages, match):
  path = write_ckpt(tmp_path / 'pid.ckpt', op_lightning([('w', op_tensor(pid, 0, (2,), (1,)))]),
                    storages)
  with pytest.raises(checkpoint.CheckpointError, match=match):
    checkpoint.read_torch_state_dict(path)


def test_conflicting_declarations_of_one_storage(tmp_path):
  path = write_ckpt(tmp_path / 'twice.ckpt', op_lightning([
      ('a', op_tensor(op_storage('0', 2), 0, (2,), (1,))),
      ('b', op_tensor(op_storage('0', 1), 0, (1,), (1,)))]), {'0': floats(1, 2)})
  with pytest.raises(checkpoint.CheckpointError, match='declared twice'):
    checkpoint.read_torch_state_dict(path)


def test_complex_and_unknown_storages_are_refused(tmp_path):
  path = write_ckpt(tmp_path / 'complex.ckpt', op_lightning(
      [('w', op_tensor(op_storage('0', 2, 'ComplexFloatStorage'), 0, (2,), (1,)))]),
      {'0': floats(1, 2, 3, 4)})
  with pytest.raises(checkpoint.CheckpointError, match='global torch.ComplexFloatStorage'):
    checkpoint.read_torch_state_dict(path)


def test_size_limits_apply_before_reading(tmp_path):
  """A stride-0 tensor of 4 GiB over one float, and any file over max_bytes, are refused."""
  path = write_ckpt(tmp_path / 'stride0.ckpt', op_lightning(
      [('w', op_tensor(op_storage('0', 1), 0, (1 << 30,), (0,)))]), {'0': floats(1)})
  with pytest.raises(checkpoint.CheckpointError, match='over the 1,073,741,824-byte limit'):
    checkpoint.read_torch_state_dict(path)
  ok = write_ckpt(tmp_path / 'ok.ckpt', op_lightning(
      [('w', op_tensor(op_storage('0', 1 << 18), 0, (1 << 18,), (1,)))]), {'0': bytes(MiB)})
  assert checkpoint.read_torch_state_dict(ok)['w'].shape == (1 << 18,)
  with pytest.raises(checkpoint.CheckpointError, match='the state dict takes 2,097,152 bytes'):
    checkpoint.read_torch_state_dict(ok, max_bytes=3 * MiB // 2)   # storage + copy: 2 MiB
  with pytest.raises(checkpoint.CheckpointError, match='over the 524,288-byte limit'):
    checkpoint.read_torch_state_dict(ok, max_bytes=MiB // 2)       # the file itself


# --------------------------------------------------------------------------- BUILD / setattr / containers


def _build(target: bytes, state: bytes) -> bytes:
  return target + state + pickle.BUILD


_SLOTSTATE = lambda items: op_tuple(pickle.NONE, op_dict(items))
_ATTACKS = {
    # Replace a method of collections.Counter for the whole process (slot-state setattr).
    'counter-method': _build(op_global('collections', 'Counter'),
                             _SLOTSTATE([(op_str('most_common'), op_str('pwned'))])),
    'counter-dict': _build(op_global('collections', 'Counter'),
                           op_dict([(op_str('update'), op_str('pwned'))])),
    # Rename / re-default the reader's own rebuild function.
    'rebuild-name': _build(op_global('torch._utils', '_rebuild_tensor_v2'),
                           _SLOTSTATE([(op_str('__name__'), op_str('x'))])),
    'rebuild-defaults': _build(op_global('torch._utils', '_rebuild_tensor_v2'),
                               _SLOTSTATE([(op_str('__defaults__'), op_tuple())])),
    'storage-type': _build(op_global('torch', 'FloatStorage'),
                           _SLOTSTATE([(op_str('dtype'), op_str('object'))])),
    'ordered-dict-class': _build(op_global('collections', 'OrderedDict'),
                                 _SLOTSTATE([(op_str('__init__'), op_str('x'))])),
    # An instance given an array interface that names an address (a memory read).
    'array-interface': _build(op_ordered_dict(), op_dict([(op_str('__array_interface__'), op_dict([
        (op_str('data'), op_tuple(op_int(4096), pickle.NEWFALSE))]))])),
    'counter-instance': _build(op_call(op_global('collections', 'Counter')),
                               op_dict([(op_str('__array_interface__'), op_int(1))])),
    'tensor': _build(op_tensor(op_storage('0', 1), 0, (1,), (1,)),
                     op_dict([(op_str('x'), op_int(1))])),
    'storage': _build(op_storage('0', 1), _SLOTSTATE([(op_str('numel'), op_int(10 ** 9))])),
    # Containers on allowed objects.
    'setitem-global': op_global('collections', 'Counter') + op_str('k') + op_str('v') + pickle.SETITEM,
    'append-global': op_global('collections', 'OrderedDict') + op_str('v') + pickle.APPEND,
    'ordered-dict-args': op_call(op_global('collections', 'OrderedDict'), op_str('abc')),
    'counter-args': op_call(op_global('collections', 'Counter'), op_str('abc')),
    # Counter({'state_dict': A}) with B's keys set after it: torch keeps A; an empty dict in
    # its place would have left B's keys as a bare state dict.
    'counter-setitems': op_call(op_global('collections', 'Counter'), op_dict([
        (op_str('state_dict'), op_dict([]))])) + pickle.MARK + op_str('matcher.w') + op_tensor(
            op_storage('0', 1), 0, (1,), (1,)) + pickle.SETITEMS,
    'rebuild-extra-args': op_call(op_global('torch._utils', '_rebuild_tensor_v2'),
                                  op_storage('0', 1), op_int(0), op_tuple(op_int(1)),
                                  op_tuple(op_int(1)), pickle.NEWFALSE, op_ordered_dict(),
                                  pickle.NONE, op_int(7)),
}


@pytest.mark.parametrize('name', sorted(_ATTACKS))
def test_allowed_objects_cannot_be_changed(tmp_path, name):
  before = _snapshot()
  counter_methods = {n: getattr(collections.Counter, n) for n in ('most_common', 'update')}
  body = op_dict([(op_str('state_dict'), op_dict([(op_str('w'), op_tensor(
      op_storage('0', 1), 0, (1,), (1,)))])), (op_str('x'), _ATTACKS[name])])
  path = write_ckpt(tmp_path / f'{name}.ckpt', body, {'0': floats(1)})
  with pytest.raises(checkpoint.CheckpointError):
    checkpoint.read_torch_state_dict(path)
  assert _snapshot() == before
  assert {n: getattr(collections.Counter, n) for n in counter_methods} == counter_methods
  assert collections.Counter('aab').most_common(1) == [('a', 2)]
  assert checkpoint._rebuild_tensor.__name__ == '_rebuild_tensor'


def test_the_pickle_sees_no_class_or_function():
  """find_class hands out sealed objects only; none takes an attribute."""
  for key, obj in checkpoint._GLOBALS.items():
    assert isinstance(obj, checkpoint._Sealed), key
    assert not inspect.isclass(obj) and not inspect.isfunction(obj), key
    with pytest.raises(checkpoint.CheckpointError):
      setattr(obj, 'x', 1)
    with pytest.raises(checkpoint.CheckpointError):
      obj.__setstate__({})
    assert not hasattr(obj, '__dict__'), key
  assert set(checkpoint._GLOBALS) == {
      ('torch._utils', '_rebuild_tensor_v2'), ('collections', 'OrderedDict'),
      ('collections', 'Counter'), *(('torch', n) for n in checkpoint._STORAGE_DTYPES)}


# --------------------------------------------------------------------------- the pickle stream


@pytest.mark.parametrize('body, match', [
    (pickle.LONG_BINPUT + struct.pack('<I', 2 ** 31) + pickle.NONE, 'memo index'),  # 16 GB memo
    (pickle.BINPUT + b'\x05' + pickle.NONE, 'memo index'),
    (pickle.BINGET + b'\x00', 'never stored'),
    (op_global('builtins', 'set') + op_tuple(), 'global builtins.set'),
    (op_global('builtins', 'eval') + op_tuple(op_str('1')) + pickle.REDUCE, 'global builtins.eval'),
    (pickle.MARK + op_global('collections', 'Counter') + pickle.OBJ, 'opcode OBJ'),
    (op_global('collections', 'Counter') + op_tuple() + pickle.NEWOBJ, 'opcode NEWOBJ'),
    (pickle.MARK + b'ios\nsystem\n', 'opcode INST'),
    (pickle.EXT1 + b'\x01', 'opcode EXT1'),
    (pickle.PERSID + b'0\n', 'opcode PERSID'),
    (pickle.BINUNICODE8 + struct.pack('<Q', 1 << 40) + b'x', 'corrupt pickle'),  # declares 1 TB
    (op_str('x') * 3, 'STOP at byte 20 leaves 3 values'),
    # Below a MARK the stack is out of reach, as in CPython (each MARK a new frame).
    (pickle.EMPTY_LIST + pickle.MARK + pickle.NONE + pickle.APPEND, 'stack underflow'),
    (pickle.EMPTY_DICT + pickle.MARK, 'leaves 1 values and 1 MARKs'),
])
def test_pickle_stream_is_scanned_before_it_runs(tmp_path, body, match):
  path = write_ckpt(tmp_path / 'stream.ckpt', pickle.PROTO + b'\x02' + body + pickle.STOP, raw=True)
  with pytest.raises(checkpoint.CheckpointError, match=match):
    checkpoint.read_torch_state_dict(path)


@pytest.mark.parametrize('records, match', [
    ((), 'no archive/version record'),
    ((('version', b'99\n'),), "version record is '99\\\\n', not a file format version"),
    ((('version', b'0\n'),), 'not a file format version torch reads'),
    ((('version', b'3junk'),), 'not a file format version torch reads'),
    ((('.data/version', b'11'), ('version', b'3\n')), r'\.data/version record'),   # read first
    ((('version', b'3\n'), ('.storage_alignment', b'abc')), 'not an integer'),
    ((('version', b'3\n'), ('constants.pkl', b'')), 'TorchScript archive'),
])
def test_torch_records_are_checked_as_torch_checks_them(tmp_path, records, match):
  """torch's reader refuses a missing or unsupported version (it reads .data/version
  first), a .storage_alignment that is no integer and a TorchScript archive; so does this one."""
  body = op_lightning([('w', op_tensor(op_storage('0', 2), 0, (2,), (1,)))])
  path = write_ckpt(tmp_path / 'records.ckpt', body, {'0': floats(1, 1)}, records=records)
  with pytest.raises(checkpoint.CheckpointError, match=match):
    checkpoint.read_torch_state_dict(path)
  good = write_ckpt(tmp_path / 'good.ckpt', body, {'0': floats(1, 1)},
                    records=(('.data/version', b'3'), ('version', b'99'),
                             ('.storage_alignment', b'64')))
  np.testing.assert_array_equal(checkpoint.read_torch_state_dict(good)['w'], [1, 1])


@pytest.mark.parametrize('body', [
    op_global('collections', 'Ordered\\x44ict') + pickle.EMPTY_TUPLE + pickle.REDUCE,
    op_str('collections') + op_str('OrderedDict') + pickle.STACK_GLOBAL,
    pickle.EMPTY_DICT + pickle.MEMOIZE,
    pickle.SHORT_BINUNICODE + b'\x01a',
    pickle.LONG4 + struct.pack('<I', 1) + b'\x01',
    pickle.EMPTY_DICT + pickle.DUP + pickle.POP,
    pickle.MARK + pickle.DICT,
    pickle.MARK + pickle.LIST,
    pickle.dumps({'state_dict': {}}, protocol=4)[2:-1],
])
def test_only_what_torchs_weights_only_unpickler_reads(tmp_path, body):
  """Backslash escapes in a GLOBAL are not decoded (torch compares the raw lines), and the
  protocol-4 opcodes torch.load(weights_only=True) lacks are refused by name."""
  path = write_ckpt(tmp_path / 'op.ckpt', body + pickle.STOP, raw=True)
  with pytest.raises(checkpoint.CheckpointError,
                     match=r"global 'collections' 'Ordered\\\\x44ict'|is not one that torch.load"):
    checkpoint.read_torch_state_dict(path)


def test_pickle_size_marks_and_archive_records(tmp_path):
  """data.pkl is at most 4 MiB (a 64-MiB stream of MARKs ran 27 s), MARKs are
  charged (a 191-KB one held 2.6x max_bytes), and a multi-disk end record is a named refusal."""
  with zipfile.ZipFile(tmp_path / 'marks.ckpt', 'w', zipfile.ZIP_DEFLATED) as zf:
    zf.writestr('archive/data.pkl', pickle.PROTO + b'\x02' + pickle.MARK * (8 << 20))
    zf.writestr('archive/version', '3\n')
  with pytest.raises(checkpoint.CheckpointError, match='data.pkl is 8,388,610 bytes; at most 4,194,304'):
    checkpoint.read_torch_state_dict(tmp_path / 'marks.ckpt')
  path = write_ckpt(tmp_path / 'm.ckpt', pickle.PROTO + b'\x02' + pickle.MARK * (3 << 20), raw=True)
  with pytest.raises(checkpoint.CheckpointError, match='bytes of objects'):
    checkpoint.read_torch_state_dict(path, max_bytes=64 * MiB)
  locator = struct.pack('<4sIQI', b'PK\x06\x07', 1, 0, 2)          # "disk 1 of 2"
  (tmp_path / 'disks.ckpt').write_bytes(locator + struct.pack('<4s4H2LH', b'PK\x05\x06', 0, 0, 0, 0, 0, 0, 0))
  with pytest.raises(checkpoint.CheckpointError, match=r'disks.ckpt: broken zip archive \(BadZipFile'):
    checkpoint.read_torch_state_dict(tmp_path / 'disks.ckpt')


def test_pickle_object_budget(tmp_path):
  """A small pickle that builds many objects is refused for its estimate, not run."""
  body = pickle.EMPTY_LIST + (pickle.EMPTY_DICT + pickle.APPEND) * 200_000
  path = write_ckpt(tmp_path / 'objects.ckpt', pickled(body), raw=True)
  with pytest.raises(checkpoint.CheckpointError, match='bytes of objects'):
    checkpoint.read_torch_state_dict(path, max_bytes=16 * MiB)


def _counter_copies(calls: int, entries: int) -> bytes:
  """{'d': d, 'c': Counter, 'junk': [Counter(d)] * calls} for one memoised dict d of
  `entries` ints: 5 opcodes a call, each call a full copy of d."""
  d = op_str('d') + pickle.EMPTY_DICT + pickle.BINPUT + b'\x00' + pickle.MARK + b''.join(
      op_int(i) + pickle.NONE for i in range(entries)) + pickle.SETITEMS + pickle.SETITEM
  counter = op_str('c') + op_global('collections', 'Counter') + pickle.BINPUT + b'\x01' + pickle.SETITEM
  copies = pickle.EMPTY_LIST + (pickle.BINGET + b'\x01' + pickle.BINGET + b'\x00'
                                + pickle.TUPLE1 + pickle.REDUCE + pickle.APPEND) * calls
  return pickle.EMPTY_DICT + d + counter + op_str('junk') + copies + pickle.SETITEM


def _stale_counter_copies(calls: int, entries: int) -> bytes:
  """As `_counter_copies`, the argument tuple (d,) memoised while d is still empty and d
  filled after (a scan that sizes values when made sees an empty argument)."""
  args = (op_str('t') + pickle.EMPTY_DICT + pickle.BINPUT + b'\x00' + pickle.TUPLE1
          + pickle.BINPUT + b'\x01' + pickle.SETITEM)
  d = op_str('d') + pickle.BINGET + b'\x00' + pickle.MARK + b''.join(
      op_int(i) + pickle.NONE for i in range(entries)) + pickle.SETITEMS + pickle.SETITEM
  counter = op_str('c') + op_global('collections', 'Counter') + pickle.BINPUT + b'\x02' + pickle.SETITEM
  copies = pickle.EMPTY_LIST + (pickle.BINGET + b'\x02' + pickle.BINGET + b'\x01'
                                + pickle.REDUCE + pickle.APPEND) * calls
  return pickle.EMPTY_DICT + args + d + counter + op_str('junk') + copies + pickle.SETITEM


def _dag_tuple(levels: int) -> bytes:
  """T_k = (T_{k-1}, T_{k-1}): 2**levels objects in `levels` tuples (a hash walks them all)."""
  body = pickle.EMPTY_TUPLE + pickle.BINPUT + b'\x00'
  for k in range(levels):
    body += pickle.BINGET + bytes([k]) + pickle.TUPLE2 + pickle.BINPUT + bytes([k + 1])
  return body


@pytest.mark.parametrize('body, max_bytes, match', [
    # A key nested 300,000 deep (300 KB): hashing it overflowed the C stack (SIGSEGV).
    (op_dict([(pickle.EMPTY_TUPLE + pickle.TUPLE1 * 300_000, pickle.NONE)]), None,
     'dict key <tuple of 1 items> at byte .* is not a string or an int'),
    # ... and a key of 2**30 objects in 30 tuples, given to OrderedDict (106 s of hashing).
    (op_call(op_global('collections', 'OrderedDict'),
             pickle.EMPTY_LIST + pickle.MARK + (op_tuple(_dag_tuple(29), pickle.NONE)) * 20
             + pickle.APPENDS), None, 'with string or int keys'),
    (op_dict([(op_tuple(*(op_int(i) for i in range(100))), pickle.NONE)]), None,
     'dict key <tuple of 100 items>'),
    # Values may nest deep: nothing walks them (the reader finds no state dict in a tuple).
    (pickle.EMPTY_LIST + pickle.TUPLE1 * 300_000, None, 'no state dict found'),
    (op_int(1 << 64), None, 'wider than 64 bits'),
    # Counter(d) would copy d: charged as made, and Counter now makes an empty dict.
    (_counter_copies(200, 2000), 16 * MiB, 'bytes of objects'),
    (_stale_counter_copies(3000, 20_000), 64 * MiB, 'bytes of objects'),   # sized when called
])
def test_pickle_values_and_calls_are_bounded(tmp_path, body, max_bytes, match):
  path = write_ckpt(tmp_path / 'shape.ckpt', pickled(body), raw=True)
  with pytest.raises(checkpoint.CheckpointError, match=match):
    checkpoint.read_torch_state_dict(path, max_bytes=max_bytes)


def test_huge_sides_of_empty_tensors_and_moot_strides(tmp_path):
  """An empty tensor's other sides are bounded as if it were full (numpy cannot make a
  (0, 2**62) array either), by name; a stride on a side of 1 is never used and may be anything."""
  path = write_ckpt(tmp_path / 'empty.ckpt', op_lightning(
      [('w', op_tensor(op_storage('0', 0), 0, (0, 1 << 62), (1, 1)))]), {'0': b''})
  with pytest.raises(checkpoint.CheckpointError, match='is over the 1,073,741,824-byte limit'):
    checkpoint.read_torch_state_dict(path)
  path = write_ckpt(tmp_path / 'moot.ckpt', op_lightning(
      [('w', op_tensor(op_storage('0', 4), 0, (1, 4), (1 << 62, 1)))]), {'0': floats(1, 2, 3, 4)})
  np.testing.assert_array_equal(checkpoint.read_torch_state_dict(path)['w'], [[1, 2, 3, 4]])
  path = write_npz(tmp_path / 'empty.npz', _HEADER,
                   raw={'params/a/kernel': _npy_header_bytes('<f4', (0, 1 << 62, 1 << 62))})
  with pytest.raises(checkpoint.CheckpointError, match='is over the'):
    checkpoint.load(path)


def _zip_of(path, members: int, comment: bytes = b'') -> pathlib.Path:
  with zipfile.ZipFile(path, 'w') as zf:
    for i in range(members):
      info = zipfile.ZipInfo(f'archive/data/{i}')
      info.comment = comment
      zf.writestr(info, b'')
  return path


def test_zip_directory_is_walked_before_zipfile_reads_it(tmp_path):
  """zipfile builds a ZipInfo per directory entry, however many the end record declares:
  the directory's size, entry count and fields are checked first."""
  lying = _zip_of(tmp_path / 'lying.ckpt', 3000)
  data = bytearray(lying.read_bytes())
  end = data.rfind(zipfile.stringEndArchive)
  data[end + 8:end + 12] = struct.pack('<HH', 1, 1)     # "1 member" (on this disk, in all)
  lying.write_bytes(bytes(data))
  with pytest.raises(checkpoint.CheckpointError, match='more members than the 1 its end record'):
    checkpoint.read_torch_state_dict(lying)
  with pytest.raises(checkpoint.CheckpointError, match='comment of 2,000 bytes'):
    checkpoint.read_torch_state_dict(_zip_of(tmp_path / 'fat.ckpt', 2, b'c' * 2000))
  with pytest.raises(checkpoint.CheckpointError, match=r'zip directory of 3,000 members in [\d,]+ '
                     'bytes; at most 65,536 members in 65,536 bytes'):
    checkpoint.read_torch_state_dict(_zip_of(tmp_path / 'many.ckpt', 3000), max_bytes=1 * MiB)
  data = bytearray(_weights_zip(tmp_path / 'ok.ckpt', 1).read_bytes())  # a directory offset past
  end = data.rfind(zipfile.stringEndArchive)   # the directory: every member would be read
  data[end + 16:end + 20] = struct.pack('<I', 1 << 31)   # before the file (EINVAL)
  (tmp_path / 'past.ckpt').write_bytes(bytes(data))
  with pytest.raises(checkpoint.CheckpointError, match='directory offset 2,147,483,648 is not'):
    checkpoint.read_torch_state_dict(tmp_path / 'past.ckpt')


def _weights_zip(path, value: float) -> pathlib.Path:
  return write_ckpt(path, op_lightning([('w', op_tensor(op_storage('0', 2), 0, (2,), (1,)))]),
                    {'0': floats(value, value)})


def test_zip_directories_are_found_where_torch_finds_them(tmp_path):
  """zipfile reads the directory just before the end records and shifts the members by any
  difference from the offsets written; torch's reader takes the offsets (and the zip64
  locator) as written. A file that the two read as different weights is refused: data
  before the archive, two directories, two zip64 records, a zip64 locator with no record
  where zipfile looks, member names that the two read apart (a NUL byte, case). A zip64 end
  record whose locator names it loads."""
  a, b = (_weights_zip(tmp_path / f'{n}.ckpt', v).read_bytes() for n, v in (('a', 1), ('b', 2)))
  start = zipfile.ZipFile(tmp_path / 'a.ckpt').start_dir
  end = a.rfind(zipfile.stringEndArchive)
  # Data before the archive (torch.load reads a file that does not start with a zip member
  # as a legacy pickle: another set of weights can lead it).
  (tmp_path / 'prepended.ckpt').write_bytes(b'#!prefix\n' + a)
  with pytest.raises(checkpoint.CheckpointError, match='does not start with a zip member'):
    checkpoint.read_torch_state_dict(tmp_path / 'prepended.ckpt')
  (tmp_path / 'two.ckpt').write_bytes(a[:end] + b[:end] + a[end:])   # offset: a's directory
  with pytest.raises(checkpoint.CheckpointError, match='is not where the directory is'):
    checkpoint.read_torch_state_dict(tmp_path / 'two.ckpt')
  data = bytearray(a)   # fewer members than the end record declares
  data[end + 8:end + 12] = struct.pack('<HH', 9, 9)
  (tmp_path / 'count.ckpt').write_bytes(bytes(data))
  with pytest.raises(checkpoint.CheckpointError, match='holds 4 members, its end record declares 9'):
    checkpoint.read_torch_state_dict(tmp_path / 'count.ckpt')

  def zip64(body: bytes, locator_at=None) -> bytes:
    """`body` (members and directory) with a zip64 end record, its locator, a's end record."""
    count, size = struct.unpack_from('<HHII', a, end + 8)[1:3]
    record = struct.pack(zipfile.structEndArchive64, zipfile.stringEndArchive64, 44, 45, 45,
                         0, 0, count, count, size, start)
    locator = struct.pack(zipfile.structEndArchive64Locator, zipfile.stringEndArchive64Locator,
                          0, len(body) if locator_at is None else locator_at, 1)
    return body + record + locator + a[end:]
  (tmp_path / 'z64.ckpt').write_bytes(zip64(a[:end]))
  np.testing.assert_array_equal(checkpoint.read_torch_state_dict(tmp_path / 'z64.ckpt')['w'], [1, 1])
  (tmp_path / 'z64_moved.ckpt').write_bytes(zip64(a[:end], locator_at=start))
  with pytest.raises(checkpoint.CheckpointError, match='its zip64 locator names the record at'):
    checkpoint.read_torch_state_dict(tmp_path / 'z64_moved.ckpt')
  # A locator with no zip64 record before it (here an entry's comment): zipfile ignores it,
  # torch follows it.
  hidden = struct.pack(zipfile.structEndArchive64Locator, zipfile.stringEndArchive64Locator,
                       0, 0, 1)
  with pytest.raises(checkpoint.CheckpointError, match='its zip64 locator names the record at 0'):
    checkpoint.read_torch_state_dict(_zip_of(tmp_path / 'hidden.ckpt', 2, hidden))
  # Names: zipfile ends one at a NUL byte, torch does not; torch ignores case, zipfile does not.
  data = bytearray(a)
  cut = data.index(b'archive/byteorder', start)   # in the directory, not in the local header
  data[cut + len(b'archive/byteorde')] = 0
  (tmp_path / 'nul.ckpt').write_bytes(bytes(data))
  with pytest.raises(checkpoint.CheckpointError, match='has a NUL or non-ASCII byte in its name'):
    checkpoint.read_torch_state_dict(tmp_path / 'nul.ckpt')
  with zipfile.ZipFile(tmp_path / 'case.ckpt', 'w') as zf:
    zf.writestr('archive/data.pkl', b'')
    zf.writestr('archive/DATA.pkl', b'')
  with pytest.raises(checkpoint.CheckpointError, match="'archive/data.pkl' and 'archive/DATA.pkl' "
                     'differ only in case'):
    checkpoint.read_torch_state_dict(tmp_path / 'case.ckpt')
  with zipfile.ZipFile(tmp_path / 'utf8.ckpt', 'w') as zf:   # zipfile decodes it (cp437 or
    zf.writestr('archivé/data.pkl', b'')                     # UTF-8 by a flag), torch not
  with pytest.raises(checkpoint.CheckpointError, match='NUL or non-ASCII byte in its name'):
    checkpoint.read_torch_state_dict(tmp_path / 'utf8.ckpt')
  # Records are found as torch finds them: in the first member's folder, ignoring case.
  entry = lambda key: op_tensor(op_storage(key, 2), 0, (2,), (1,))
  with zipfile.ZipFile(tmp_path / 'folders.ckpt', 'w') as zf:
    zf.writestr('archive/DATA.PKL', pickled(op_lightning([('w', entry('0'))])))
    zf.writestr('archive/Version', '3\n')
    zf.writestr('archive/Data/0', floats(1, 1))
    zf.writestr('archive/sub/data.pkl', pickled(op_lightning([('w', entry('1'))])))
    zf.writestr('archive/sub/data/1', floats(2, 2))
  np.testing.assert_array_equal(checkpoint.read_torch_state_dict(tmp_path / 'folders.ckpt')['w'],
                                [1, 1])


def test_extra_fields_that_rename_members_are_refused(tmp_path):
  """From Python 3.12 zipfile names a member by its Unicode Path extra field (0x7075); torch
  reads the directory's own bytes: a file can swap two sets of weights by it. A second zip64
  field on one entry is read by zipfile and refused by torch. torch.save writes neither."""
  def archive(path, extra_of):
    with zipfile.ZipFile(path, 'w') as zf:
      for name, data in (('archive/data.pkl', pickled(op_lightning([('w', op_tensor(
          op_storage('0', 2), 0, (2,), (1,)))]))), ('archive/byteorder', b'little'),
                         ('archive/data/0', floats(1, 1)), ('archive/data/1', floats(2, 2)),
                         ('archive/version', b'3\n')):
        info = zipfile.ZipInfo(name)
        info.extra = extra_of(name)
        zf.writestr(info, data)
    return path
  swap = {'archive/data/0': 'archive/data/1', 'archive/data/1': 'archive/data/0'}
  def unicode_path(name):
    if name not in swap:
      return b''
    other = swap[name].encode()
    return struct.pack('<HHBI', 0x7075, 5 + len(other), 1, zipfile.crc32(name.encode())) + other
  with pytest.raises(checkpoint.CheckpointError, match='entry 2 has a Unicode Path field'):
    checkpoint.read_torch_state_dict(archive(tmp_path / 'upath.ckpt', unicode_path))
  two_zip64 = lambda name: struct.pack('<HH', 1, 0) * (2 if name == 'archive/data/0' else 0)
  with pytest.raises(checkpoint.CheckpointError, match='entry 2 has two zip64 fields'):
    checkpoint.read_torch_state_dict(archive(tmp_path / 'two64.ckpt', two_zip64))
  plain = archive(tmp_path / 'plain.ckpt', lambda name: b'')
  np.testing.assert_array_equal(checkpoint.read_torch_state_dict(plain)['w'], [1, 1])
  # Disks: torch's reader refuses a multi-disk archive and a masked directory; zipfile reads both.
  data = plain.read_bytes()
  end = data.rfind(zipfile.stringEndArchive)
  entry = data.index(zipfile.stringCentralDir)
  for name, at, value, match in (('disks', end + 4, 2, r'end records name disks \(2, 0, 2, 0\)'),
                                 ('entry_disk', entry + 34, 5, 'entry 0 is on disk 5'),
                                 ('masked', entry + 8, 0x2000, r'masked directory \(flag 0x2000\)')):
    patched = bytearray(data)
    patched[at:at + 2] = struct.pack('<H', value)
    (tmp_path / f'{name}.ckpt').write_bytes(bytes(patched))
    with pytest.raises(checkpoint.CheckpointError, match=match):
      checkpoint.read_torch_state_dict(tmp_path / f'{name}.ckpt')


def test_names_from_the_file_are_shown_escaped_and_short(tmp_path, small):
  """A key holding terminal escapes or megabytes is printed as repr, cut at 200 characters."""
  evil = 'x\x1b[2K\x1b[1A\rOK: 1234 matches written' + 'y' * 100_000
  state = {evil: np.zeros(1, np.float32)}
  with pytest.raises(checkpoint.CheckpointError) as e:
    checkpoint.from_torch_state_dict(state, small[0], 'f.ckpt')
  message = str(e.value)
  assert '\x1b' not in message and '\\x1b[2K' in message and len(message) < 20_000


# --------------------------------------------------------------------------- archives


def _patch_sizes(path, name: str, file_size: int) -> None:
  """Makes the zip headers of member `name` declare `file_size` (a zip that lies)."""
  data = bytearray(path.read_bytes())
  encoded = name.encode()
  for sig, size_at in ((b'PK\x03\x04', 22), (b'PK\x01\x02', 24)):
    start = 0
    while True:
      i = data.find(sig, start)
      if i < 0:
        break
      name_at = i + (30 if sig == b'PK\x03\x04' else 46)
      if data[name_at:name_at + len(encoded)] == encoded:
        data[i + size_at:i + size_at + 4] = struct.pack('<I', file_size)
      start = i + 4
  path.write_bytes(bytes(data))


def _bomb_ckpt(path, numel: int, declared: int | None = None):
  """A member of `numel` zero floats, deflated (~1000:1), and a pickle declaring `declared`."""
  declared = numel if declared is None else declared
  with zipfile.ZipFile(path, 'w', zipfile.ZIP_DEFLATED) as zf:
    zf.writestr('archive/data.pkl', pickled(op_lightning(
        [('w', op_tensor(op_storage('0', declared), 0, (declared,), (1,)))])))
    zf.writestr('archive/version', '3\n')
    with zf.open('archive/data/0', 'w') as f:
      block = bytes(4 * MiB)
      for _ in range(numel * 4 // len(block)):
        f.write(block)
  return path


@pytest.fixture(scope='module')
def bombs(tmp_path_factory):
  """Hostile files whose reading would take memory: {name: (path, max_bytes or None)}."""
  d = tmp_path_factory.mktemp('bombs')
  files = {
      'zip bomb, declared': (_bomb_ckpt(d / 'declared.ckpt', 32 * MiB), None),      # 128 MiB
      'zip bomb, pickle declares less': (_bomb_ckpt(d / 'less.ckpt', 32 * MiB, 16), None),
      'stride-0 tensor': (write_ckpt(d / 'stride0.ckpt', op_lightning(
          [('w', op_tensor(op_storage('0', 1), 0, (1 << 28, 4), (0, 0)))]), {'0': floats(1)}), None),
      'memo bomb': (write_ckpt(d / 'memo.ckpt', pickle.PROTO + b'\x02' + pickle.LONG_BINPUT
                               + struct.pack('<I', 2 ** 31 - 1) + pickle.NONE, raw=True), None),
      'many objects': (write_ckpt(d / 'objects.ckpt', pickled(
          pickle.EMPTY_LIST + (pickle.EMPTY_DICT + pickle.APPEND) * 300_000), raw=True), 64 * MiB),
  }
  # 2000 x Counter(d) of 20,000 entries: ~1.3 GB of copies if run.
  files['Counter copies'] = (write_ckpt(d / 'counter.ckpt', pickled(_counter_copies(2000, 20_000)),
                                        raw=True), 64 * MiB)
  files['Counter copies, stale memo'] = (write_ckpt(d / 'stale.ckpt', pickled(
      _stale_counter_copies(3000, 20_000)), raw=True), 64 * MiB)    # loaded at 26x max_bytes once
  lying = _bomb_ckpt(d / 'lying.ckpt', 32 * MiB, 4)
  _patch_sizes(lying, 'archive/data/0', 16)     # headers say 16 bytes, the stream inflates to 128 MiB
  files['zip bomb, headers lie'] = (lying, None)
  with zipfile.ZipFile(d / 'deflated.npz', 'w', zipfile.ZIP_DEFLATED) as zf:
    zf.writestr(f'{checkpoint.FORMAT_KEY}.npy', _npy(np.array(json.dumps(
        {'format_version': 1, 'config': None}))))
    with zf.open('params/a/kernel.npy', 'w') as f:
      f.write(_npy_header_bytes('<f4', (32 * MiB,)))
      for _ in range(32):
        f.write(bytes(4 * MiB))
  files['npz zip bomb'] = (d / 'deflated.npz', None)
  files['npz huge declared shape'] = (write_npz(d / 'shape.npz', {'format_version': 1, 'config': None},
                                                raw={'params/a/kernel': _npy_header_bytes(
                                                    '<f4', (1 << 38,)) + bytes(64)}), None)
  honest = d / 'honest.ckpt'      # the meter's control, read last: 64 MiB read, 64 MiB copied
  write_ckpt(honest, op_lightning([('w', op_tensor(op_storage('0', 16 * MiB), 0, (16 * MiB,),
                                                   (1,)))]), {'0': bytes(64 * MiB)})
  files['control'] = (honest, None)
  return files


_READ_AND_MEASURE = textwrap.dedent('''
    import json, resource, sys
    from xoftr_jax import checkpoint, runtime

    def status(key):
      with open('/proc/self/status') as f:
        return next(int(l.split()[1]) * 1024 for l in f if l.startswith(key))

    peak = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    out = {}
    for path, limit in json.loads(sys.argv[1]):
      exact = runtime.reset_peak_rss()
      base = status('VmRSS') if exact else peak()
      try:
        checkpoint.open_weights(path, limit)
        refused, message = False, ''
      except checkpoint.CheckpointError as e:
        refused, message = True, str(e)
      out[path] = (refused, message, (status('VmHWM') if exact else peak()) - base)
    print(json.dumps(out))
''')


def _read_in_a_fresh_process(files: dict) -> dict:
  """{name: (path, max_bytes)} -> {path: (refused, message, peak RSS growth in bytes)}, each
  file opened with `checkpoint.open_weights` in one fresh process, the peak reset before each."""
  arg = json.dumps([(str(p), limit) for p, limit in files.values()])
  proc = subprocess.run([sys.executable, '-c', _READ_AND_MEASURE, arg], capture_output=True,
                        text=True, cwd=REPO, timeout=120, env={**os.environ, 'JAX_PLATFORMS': 'cpu'})
  assert proc.returncode == 0, proc.stderr
  return json.loads(proc.stdout.strip().splitlines()[-1])


def test_hostile_files_are_refused_in_bounded_memory(bombs):
  """In a fresh process each file is refused and the peak RSS while reading it (reset before
  each file through /proc/self/clear_refs) grows by less than 48 MiB; the files would take
  128 MiB to 1 TB if their sizes were believed, and the honest control's 128 MiB shows."""
  result = _read_in_a_fresh_process(bombs)
  print({name: f'{result[str(p)][2] / MiB:.1f} MiB' for name, (p, _) in bombs.items()})
  control = result[str(bombs['control'][0])]
  assert not control[0] and control[2] > 100 * MiB, control     # the meter sees real reads
  for name, (path, _) in bombs.items():
    if name == 'control':
      continue
    refused, message, grown = result[str(path)]
    assert refused, f'{name} was loaded'
    assert grown < 48 * MiB, f'{name}: peak RSS grew by {grown / MiB:.0f} MiB ({message})'
  messages = {name: result[str(p)][1] for name, (p, _) in bombs.items()}
  del messages['control']
  assert 'inflates' in messages['zip bomb, declared']
  assert 'holds 134,217,728 bytes but the file declares 64' in messages['zip bomb, pickle declares less']
  assert 'corrupt' in messages['zip bomb, headers lie']          # CRC of the first 16 bytes
  assert 'limit' in messages['stride-0 tensor']
  assert 'memo index' in messages['memo bomb']
  assert 'inflates' in messages['npz zip bomb']
  assert 'is over the 1,073,741,824-byte limit' in messages['npz huge declared shape']
  assert 'bytes of objects' in messages['Counter copies']
  assert 'bytes of objects' in messages['Counter copies, stale memo']


def test_weights_are_read_in_about_their_size(tmp_path):
  """An accepted .npz of one 64-MiB tensor peaks at ~1x its size whatever its dtype: big-endian
  data is swapped in place, finiteness checked in chunks (it was 2x for '>f4', 1.5x for '<f2')."""
  files = {descr: (write_npz(tmp_path / f'{descr[1:]}_{descr[0] == ">"}.npz', _HEADER, raw={
      'params/a/kernel': _npy_header_bytes(descr, (64 * MiB // int(descr[2]),)) + bytes(64 * MiB)}),
      None) for descr in ('<f4', '>f4', '<f2', '>f2')}
  result = _read_in_a_fresh_process(files)
  for descr, (path, _) in files.items():
    refused, message, grown = result[str(path)]
    assert not refused, message
    assert 60 * MiB < grown < 1.1 * 64 * MiB, f'{descr}: peak grew by {grown / MiB:.0f} MiB'


def test_archive_level_refusals(tmp_path):
  dup = tmp_path / 'dup.ckpt'
  with zipfile.ZipFile(dup, 'w') as zf:
    zf.writestr('archive/data.pkl', pickled(op_dict([])))
    with pytest.warns(UserWarning, match='Duplicate'):
      zf.writestr('archive/data.pkl', pickled(op_dict([])))
  with pytest.raises(checkpoint.CheckpointError, match='appears twice'):
    checkpoint.read_torch_state_dict(dup)
  two = tmp_path / 'two.ckpt'
  with zipfile.ZipFile(two, 'w') as zf:
    zf.writestr('a/data.pkl', pickled(op_dict([])))
    zf.writestr('b/data.pkl', pickled(op_dict([])))
  with pytest.raises(checkpoint.CheckpointError, match="'b/data.pkl' is outside the archive's folder 'a/'"):
    checkpoint.read_torch_state_dict(two)
  # torch.save on a big-endian machine: 'big' in the byteorder record (found ignoring case,
  # as torch finds it), storages big-endian; read swapped, as torch.load reads them.
  values = {'f': np.array([1.5, -2], np.float32), 'l': np.array([3, -4], np.int64),
            'b': np.array([0.5, 8], ml_dtypes.bfloat16), 'u': np.array([7, 9], np.uint8)}
  types = {'f': 'FloatStorage', 'l': 'LongStorage', 'b': 'BFloat16Storage', 'u': 'ByteStorage'}
  entries = [(k, op_tensor(op_storage(k, 2, types[k]), 0, (2,), (1,))) for k in values]
  swapped = {k: v.view(f'u{v.itemsize}').astype(f'>u{v.itemsize}').tobytes()
             for k, v in values.items()}
  with zipfile.ZipFile(tmp_path / 'be.ckpt', 'w') as zf:
    zf.writestr('archive/data.pkl', pickled(op_lightning(entries)))
    zf.writestr('archive/version', '3\n')
    zf.writestr('archive/BYTEORDER', 'big')
    for key, data in swapped.items():
      zf.writestr(f'archive/data/{key}', data)
  read = checkpoint.read_torch_state_dict(tmp_path / 'be.ckpt')
  for key, value in values.items():
    assert read[key].dtype == value.dtype and read[key].dtype.isnative, key
    np.testing.assert_array_equal(read[key], value, err_msg=key)
  odd = write_ckpt(tmp_path / 'odd.ckpt', op_lightning([]), byteorder='middle')
  with pytest.raises(checkpoint.CheckpointError, match='neither little nor big'):
    checkpoint.read_torch_state_dict(odd)
  (tmp_path / 'empty.ckpt').write_bytes(b'')
  with pytest.raises(checkpoint.CheckpointError, match='not a torch zip archive'):
    checkpoint.read_torch_state_dict(tmp_path / 'empty.ckpt')
  (tmp_path / 'junk.ckpt').write_bytes(b'PK\x05\x06' + bytes(18))    # an empty directory
  with pytest.raises(checkpoint.CheckpointError, match='does not start with a zip member'):
    checkpoint.read_torch_state_dict(tmp_path / 'junk.ckpt')


def test_state_dict_entries_must_be_tensors(tmp_path):
  for entries, match in (([('w', op_str('x'))], 'not a tensor'), ([], 'no state dict'),
                         ([('w', op_tensor(op_storage('0', 1), 0, (1,), (1,))),
                           ('matcher.w', op_tensor(op_storage('0', 1), 0, (1,), (1,)))], 'twice')):
    path = write_ckpt(tmp_path / 'entries.ckpt', op_lightning(entries), {'0': floats(1)})
    with pytest.raises(checkpoint.CheckpointError, match=match):
      checkpoint.read_torch_state_dict(path)
  path = write_ckpt(tmp_path / 'list.ckpt', pickle.EMPTY_LIST)
  with pytest.raises(checkpoint.CheckpointError, match='top-level type list'):
    checkpoint.read_torch_state_dict(path)
  grad = op_call(op_global('torch._utils', '_rebuild_tensor_v2'), op_storage('0', 1, 'LongStorage'),
                 op_int(0), op_tuple(op_int(1)), op_tuple(op_int(1)), pickle.NEWTRUE,
                 op_ordered_dict())   # requires_grad on int64: torch.load refuses it
  path = write_ckpt(tmp_path / 'grad.ckpt', op_lightning([('w', grad)]), {'0': bytes(8)})
  with pytest.raises(checkpoint.CheckpointError, match='unexpected arguments'):
    checkpoint.read_torch_state_dict(path)


# --------------------------------------------------------------------------- weights that are not numbers


@pytest.fixture(scope='module')
def small(fixtures_dir):
  net = model_lib.build(config_utils.load_config('xoftr_small'))
  return (model_lib.variable_shapes(net),
          checkpoint.read_torch_state_dict(fixtures_dir / 'xoftr_small_random.ckpt'))


@pytest.mark.parametrize('value', [np.nan, np.inf, -np.inf])
def test_non_finite_weights_are_refused_with_the_key(tmp_path, small, value):
  template, state = small
  broken = dict(state)
  broken['backbone.conv1.weight'] = state['backbone.conv1.weight'].copy()
  broken['backbone.conv1.weight'].flat[7] = value
  path = torch_save(tmp_path / 'nan.ckpt', {'state_dict': broken})
  with pytest.raises(checkpoint.CheckpointError, match=r'backbone\.conv1\.weight holds NaN or inf'):
    checkpoint.read_weights(path, template)


def test_complex_and_bool_weights_are_refused(small):
  template, state = small
  for dtype in (np.complex64, np.bool_):
    broken = dict(state)
    broken['backbone.conv1.weight'] = state['backbone.conv1.weight'].astype(dtype)
    with pytest.raises(checkpoint.CheckpointError, match='backbone.conv1.weight has dtype'):
      checkpoint.from_torch_state_dict(broken, template)


# --------------------------------------------------------------------------- the project's .npz


def _npy_header_bytes(descr: str, shape) -> bytes:
  header = {'descr': descr, 'fortran_order': False, 'shape': tuple(shape)}
  import io  # pylint: disable=import-outside-toplevel
  buf = io.BytesIO()
  np.lib.format.write_array_header_1_0(buf, header)
  return buf.getvalue()


def _npy(array) -> bytes:
  import io  # pylint: disable=import-outside-toplevel
  buf = io.BytesIO()
  np.lib.format.write_array(buf, np.asarray(array), allow_pickle=False)
  return buf.getvalue()


def write_npz(path, header, arrays=None, raw=None):
  """An npz with `header` (JSON-encoded unless already a str) and arrays / raw member bytes."""
  text = header if isinstance(header, str) else json.dumps(header)
  with zipfile.ZipFile(path, 'w') as zf:
    zf.writestr(f'{checkpoint.FORMAT_KEY}.npy', _npy(np.array(text)))
    for key, arr in (arrays or {}).items():
      zf.writestr(f'{key}.npy', _npy(arr))
    for key, data in (raw or {}).items():
      zf.writestr(f'{key}.npy', data)
  return path


_HEADER = {'format_version': 1, 'config': None}
_W = {'params/a/kernel': np.ones((2, 3), np.float32), 'batch_stats/a/mean': np.zeros(3, np.float32)}


def test_npz_control(tmp_path):
  variables, config = checkpoint.load(write_npz(tmp_path / 'ok.npz', _HEADER, _W))
  assert config is None and variables['params']['a']['kernel'].shape == (2, 3)


@pytest.mark.parametrize('header, arrays, raw, match', [
    ('{not json', _W, None, 'not JSON'),
    ('[1, 2]', _W, None, 'JSON list'),
    ('"text"', _W, None, 'JSON str'),
    ('[' * 100_000 + ']' * 100_000, _W, None, 'not JSON'),            # nesting past recursion
    ({'format_version': 1}, _W, None, 'has keys'),
    ({**_HEADER, 'extra': 1}, _W, None, 'has keys'),
    ({'format_version': '1', 'config': None}, _W, None, 'format version'),
    ({'format_version': True, 'config': None}, _W, None, 'format version'),
    ({'format_version': 2, 'config': None}, _W, None, 'format version'),
    (_HEADER, {**_W, 'params/a': np.zeros(2, np.float32)}, None, 'conflicting keys'),
    (_HEADER, {'weights': np.zeros(2, np.float32)}, None, 'not a variable path'),
    (_HEADER, {'params/a/../b': np.zeros(2, np.float32)}, None, 'not a variable path'),
    (_HEADER, {'params/a/k': np.zeros(2, np.complex64)}, None, 'dtype complex64'),
    (_HEADER, {'params/a/k': np.zeros(2, bool)}, None, 'dtype bool'),
    (_HEADER, {'params/a/k': np.array(['a'])}, None, 'dtype <U1'),
    (_HEADER, {'params/a/k': np.array([1.0, np.nan], np.float32)}, None, 'params/a/k holds NaN'),
    (_HEADER, {'params/a/k': np.array([np.inf], np.float64)}, None, 'params/a/k holds NaN'),
    (_HEADER, None, {'params/a/k': _npy_header_bytes('|O', (2,)) + bytes(16)}, 'dtype object'),
    (_HEADER, None, {'params/a/k': _npy_header_bytes('<f4', (4,)) + bytes(4)}, 'declares 16'),
    (_HEADER, None, {'params/a/k': _npy_header_bytes('<f4', (1 << 36,)) + bytes(4)}, 'is over the'),
    (_HEADER, None, {'params/a/k': b'\x93NUMPY\x03\x00' + bytes(16)}, 'format version'),
    (_HEADER, None, {'params/a/k': b'not an npy file at all'}, 'not a .npy array of format version'),
])
def test_broken_npz_files_are_refused(tmp_path, header, arrays, raw, match):
  path = write_npz(tmp_path / 'bad.npz', header, arrays, raw)
  with pytest.raises(checkpoint.CheckpointError, match=match):
    checkpoint.load(path)


def test_npz_without_header_empty_or_truncated(tmp_path):
  np.savez(tmp_path / 'plain.npz', a=np.zeros(2))
  good = write_npz(tmp_path / 'good.npz', _HEADER, _W).read_bytes()
  (tmp_path / 'empty.npz').write_bytes(b'')
  (tmp_path / 'half.npz').write_bytes(good[:len(good) // 2])
  for name, match in (('plain.npz', 'header'), ('empty.npz', 'not a readable'),
                      ('half.npz', 'not a readable')):
    with pytest.raises(checkpoint.CheckpointError, match=match):
      checkpoint.load(tmp_path / name)
  dup = tmp_path / 'dup.npz'
  with zipfile.ZipFile(dup, 'w') as zf:
    zf.writestr(f'{checkpoint.FORMAT_KEY}.npy', _npy(np.array(json.dumps(_HEADER))))
    zf.writestr('params/a/k.npy', _npy(np.zeros(2, np.float32)))
    with pytest.warns(UserWarning):
      zf.writestr('params/a/k.npy', _npy(np.ones(2, np.float32)))
  with pytest.raises(checkpoint.CheckpointError, match='appears twice'):
    checkpoint.load(dup)


@pytest.mark.parametrize('config, match', [
    ([1, 2], 'JSON list'),
    ('xoftr_default', 'JSON str'),
    ({'model': 5}, "'model' is a group"),
    ({'data': {'root': '/'}}, "unknown config key 'data'"),
    ({'model': {'no_such_key': 1}}, "unknown config key 'model.no_such_key'"),
    ({'preprocess': {'df': 0}}, "'preprocess.df'"),
    ({'preprocess': {'df': 12}}, "'preprocess.df'"),
    ({'preprocess': {'resize': 100000}}, "'preprocess.resize'"),
    ({'preprocess': {'resize': 12000}}, "'preprocess.resize'"),
    ({'preprocess': {'resize': '640'}}, "'preprocess.resize' must be an integer"),
    ({'model': {'match_coarse': {'max_matches': 1e6}}}, "'model.match_coarse.max_matches' must be an integer"),
    ({'model': {'match_coarse': {'max_matches': 10 ** 6}}}, "'model.match_coarse.max_matches'"),
    ({'model': {'match_coarse': {'max_matches': 0}}}, "'model.match_coarse.max_matches'"),
    ({'model': {'match_coarse': {'thr': 1.5}}}, "'model.match_coarse.thr'"),
    ({'model': {'match_coarse': {'thr': float('nan')}}}, "'model.match_coarse.thr'"),
    ({'model': {'fine': {'thr': -0.1}}}, "'model.fine.thr'"),
    ({'model': {'match_coarse': {'match_type': 'sinkhorn'}}}, "'model.match_coarse.match_type'"),
    ({'model': {'fine': {'denser': True}}}, "'model.fine.denser'"),
    ({'model': {'fine_chunk': -1}}, "'model.fine_chunk'"),
    ({'model': {'match_coarse': {'row_chunk': -5}}}, "'model.match_coarse.row_chunk'"),
    ({'model': {'resolution': [4, 2]}}, "'model.resolution'"),
    ({'model': {'resolution': 'abc'}}, "'model.resolution' must be a list"),
    ({'model': {'coarse': {'nhead': 7}}}, "'model.coarse.nhead'"),
    ({'model': {'resnet': {'block_dims': [16, 28]}}}, "'model.resnet.block_dims'"),
    ({'model': {'coarse': {'d_model': 64}}}, "'model.coarse.d_model' = 64 must equal"),
    ({'model': {'matmul_dtype': 'float16'}}, "'model.matmul_dtype'"),
    ({'preprocess': {'pad_square': 1}}, "'preprocess.pad_square' must be True or False"),
])
def test_stored_configs_are_validated(tmp_path, config, match):
  path = write_npz(tmp_path / 'cfg.npz', {'format_version': 1, 'config': config}, _W)
  with pytest.raises(checkpoint.CheckpointError, match=match) as err:
    checkpoint.load(path)
  assert str(path) in str(err.value)


def test_stored_denser_false_is_accepted(tmp_path):
  path = write_npz(tmp_path / 'cfg.npz', {'format_version': 1, 'config': {
      'model': {'fine': {'denser': False}}}}, _W)
  assert checkpoint.load(path)[1] == {'model': {'fine': {'denser': False}}}


def test_save_refuses_what_load_would_refuse(tmp_path):
  with pytest.raises(checkpoint.CheckpointError, match='holds NaN'):
    checkpoint.save(tmp_path / 'nan.npz', {'params': {'a': {'k': np.array([np.nan])}}})
  config = config_utils.load_config('xoftr_tiny')
  config.model.match_coarse.thr = 3.0
  with pytest.raises(ValueError, match='model.match_coarse.thr'):
    checkpoint.save(tmp_path / 'cfg.npz', {'params': {'a': {'k': np.ones(2)}}}, config)
  assert not list(tmp_path.iterdir())       # nothing written, no temporary left behind


# --------------------------------------------------------------------------- the command lines


def _image(path):
  rng = np.random.default_rng(0)
  cv2.imwrite(str(path), cv2.GaussianBlur((rng.random((64, 80)) * 255).astype(np.uint8), (5, 5), 1.5))
  return str(path)


@pytest.fixture(scope='module')
def images(tmp_path_factory):
  d = tmp_path_factory.mktemp('images')
  return _image(d / 'a.png'), _image(d / 'b.png')


def test_cli_refuses_hostile_weights_in_one_line(tmp_path, images, capsys):
  """In-process: every hostile weights file gives exit 2 and one `error:` line naming the file."""
  files = [
      write_ckpt(tmp_path / 'view.ckpt', op_lightning([('w', op_tensor(op_storage('0', 1), 9,
                                                                       (4,), (1,)))]), {'0': floats(1)}),
      write_ckpt(tmp_path / 'build.ckpt', _ATTACKS['counter-method']),
      write_npz(tmp_path / 'cfg.npz', {'format_version': 1, 'config': {'preprocess': {'df': 0}}}, _W),
      write_npz(tmp_path / 'list.npz', '[]', _W),
  ]
  (tmp_path / 'empty.npz').write_bytes(b'')
  files.append(tmp_path / 'empty.npz')
  for path in files:
    assert cli.main(['match', *images, '--weights', str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith('error: ') and err.count('\n') == 1 and str(path) in err, err


@pytest.mark.parametrize('flags, match', [
    (['--max-matches', '0'], 'argument --max-matches: must be an integer in [1, 65536]'),
    (['--max-matches', '-1'], 'argument --max-matches'),
    (['--max-matches', '1e8'], 'argument --max-matches'),
    (['--max-matches', '100000000'], 'argument --max-matches'),
    (['--resize', '100000'], 'argument --resize'),
    (['--coarse-threshold', 'nan'], 'argument --coarse-threshold'),
    (['--fine-threshold', '1.5'], 'argument --fine-threshold'),
    (['--output', '{tmp}'], 'is a directory'),
    (['--output', '{tmp}/missing/m.npz'], 'does not exist'),
    (['--output', '{image}/m.npz'], 'is not a directory|does not exist'),
    (['--output', '{image}'], 'is an input file'),
    (['--output', ''], '--output: empty path'),
    (['--plot', ''], '--plot: empty path'),
    (['--output', '{tmp}/' + 'm' * 256 + '.npz'], 'a name over 255 bytes'),   # before the work
    (['--output', '{deep}/a.npz'], 'or a path over 4,095'),   # its temporary name would not fit
    (['--config', '{tmp}/cfg.py', '--output', '{tmp}/cfg.py'], 'is an input file'),   # the config too
    (['--config', '{tmp}/cfg.py:variant', '--output', '{tmp}/cfg.py'], 'is an input file'),
    (['--config', 'xoftr_small', '--output', '{configs}/xoftr_small.py'], 'is an input file|is in'),
    (['--output', '{shipped}'], 'is in the installed xoftr-jax package'),   # the default weights
    (['--weights', '{image}', '--output', '{shipped}'], 'is in the installed'),   # not read, kept
    (['--output', '{configs}/xoftr_default.py'], 'is in the installed'),   # every run reads it
    (['--output', '{tmp}/m.png', '--plot', '{tmp}/link.png'], 'name the same file'),  # through a link
    (['--plot', '{tmp}/m.xyz'], 'not a picture format'),
    (['--weights', '{tmp}'], '--weights'),
    (['--bogus'], 'unrecognized arguments'),
])
def test_cli_bad_flags_and_outputs_before_any_work(tmp_path, images, capsys, monkeypatch, flags,
                                                   match):
  from xoftr_jax import api  # pylint: disable=import-outside-toplevel
  monkeypatch.setattr(api.Matcher, 'from_checkpoint',
                      classmethod(lambda *a, **k: pytest.fail('weights loaded before the check')))
  from xoftr_jax import config_utils, pretrained  # pylint: disable=import-outside-toplevel
  deep = tmp_path   # 4,085 bytes: deep/a.npz fits PATH_MAX, its temporary name does not
  while len(os.fsencode(deep)) < 4085:
    deep = deep / ('d' * max(1, min(250, 4085 - len(os.fsencode(deep)) - 1)))
  deep.mkdir(parents=True)
  flags = [f.format(tmp=tmp_path, image=images[0], shipped=pretrained.path(), deep=deep,
                    configs=config_utils.config_file('xoftr_small').parent) for f in flags]
  (tmp_path / 'cfg.py').write_text('# a config file: an input\n')
  (tmp_path / 'link.png').symlink_to(tmp_path / 'm.png')   # dangling: m.png is not written yet
  assert cli.main(['match', *images, *flags]) == 2
  err = capsys.readouterr().err
  assert err.startswith('error: ') and err.count('\n') == 1 and 'Traceback' not in err
  import re  # pylint: disable=import-outside-toplevel
  assert re.search(match if '|' in match else re.escape(match), err), err


def test_outputs_never_replace_the_installed_files(tmp_path):
  """pip's files for xoftr-jax outside its directories (the console script, an editable
  install's .pth and finder, which every Python start reads, the metadata) are refused too:
  an --output over the finder broke `import xoftr_jax`."""
  import importlib.metadata  # pylint: disable=import-outside-toplevel
  installed = [pathlib.Path(f.locate()) for d in importlib.metadata.distributions(name='xoftr-jax')
               if d.read_text('RECORD') for f in d.files]   # pip's install (not an egg-info)
  installed = [f for f in installed if f.is_file()]
  if not installed:
    pytest.skip('xoftr-jax is not installed (run from a source tree): no installed files')
  for f in installed:
    with pytest.raises(cli.UsageError, match='is in the installed xoftr-jax package'):
      cli.check_output('--output', str(f))
  assert cli.check_output('--output', str(tmp_path / 'm.npz')) == tmp_path / 'm.npz'


def test_plot_size_is_checked_before_any_work(tmp_path, capsys, monkeypatch):
  """Two 8200-pixel-wide images make a picture WebP cannot hold: refused once decoded (EXIF
  orientation applied), before the weights load (it failed after the work, with --output
  already written); PNG takes it."""
  from xoftr_jax import api  # pylint: disable=import-outside-toplevel
  wide = np.random.default_rng(5).integers(0, 256, (16, 8200), np.uint8)
  for name in ('a.png', 'b.png'):
    cv2.imwrite(str(tmp_path / name), wide)
  images = [str(tmp_path / 'a.png'), str(tmp_path / 'b.png')]
  monkeypatch.setattr(api.Matcher, 'from_checkpoint',
                      classmethod(lambda *a, **k: pytest.fail('weights loaded before the check')))
  assert cli.main(['match', *images, '--output', str(tmp_path / 'm.npz'),
                   '--plot', str(tmp_path / 'm.webp')]) == 2
  err = capsys.readouterr().err
  assert err.count('\n') == 1 and '16410 x ' in err and 'holds at most 16383' in err, err
  assert not (tmp_path / 'm.npz').exists()
  cli._check_picture(cli.build_parser().parse_args(['match', *images, '--plot', 'm.png']), wide,
                     wide)
  # 100 x 9000 JPEGs whose EXIF orientation (6) OpenCV applies: 9000 wide once decoded.
  exif = b'Exif\x00\x00II*\x00' + struct.pack('<IHHHIHHI', 8, 1, 0x0112, 3, 1, 6, 0, 0)
  tall = cv2.imencode('.jpg', np.zeros((9000, 100), np.uint8))[1].tobytes()
  rotated = tall[:2] + b'\xff\xe1' + struct.pack('>H', len(exif) + 2) + exif + tall[2:]
  (tmp_path / 'r.jpg').write_bytes(rotated)
  assert cv2.imread(str(tmp_path / 'r.jpg'), cv2.IMREAD_GRAYSCALE).shape == (100, 9000)
  assert cli.main(['match', str(tmp_path / 'r.jpg'), str(tmp_path / 'r.jpg'),
                   '--plot', str(tmp_path / 'r.webp')]) == 2
  assert '18010 x ' in capsys.readouterr().err
  assert cli.main(['match', *images, '--plot', str(tmp_path / 'm.pgm')]) == 2   # gray only
  assert 'holds gray pictures only' in capsys.readouterr().err


def test_match_decodes_each_image_once(tmp_path, images, monkeypatch, capsys):
  """The picture and the matcher share one decode (each image was read twice)."""
  from xoftr_jax import api  # pylint: disable=import-outside-toplevel
  reads, seen = [], []
  real = api.io.read_gray_unit
  monkeypatch.setattr(api.io, 'read_gray_unit', lambda *a, **k: reads.append(a[0]) or real(*a, **k))

  class Matcher:
    def match(self, image0, image1):
      seen.extend((image0, image1))
      return {'keypoints0': np.zeros((0, 2), np.float32), 'keypoints1': np.zeros((0, 2), np.float32),
              'confidence': np.zeros(0, np.float32)}

  monkeypatch.setattr(api.Matcher, 'from_checkpoint', classmethod(lambda *a, **k: Matcher()))
  assert cli.main(['match', *images, '--plot', str(tmp_path / 'm.png')]) == 0
  assert len(reads) == 2 and all(isinstance(x, np.ndarray) for x in seen)
  assert (tmp_path / 'm.png').is_file()


def test_same_file_is_one_notion_for_existing_and_unwritten_paths(tmp_path):
  """Outputs are compared with inputs (and with each other) one way: the same (device, inode)
  when both exist (hard and symbolic links), the same resolved path when one is not written."""
  a = tmp_path / 'a.png'
  a.write_bytes(b'x')
  (tmp_path / 'hard.png').hardlink_to(a)
  (tmp_path / 'soft.png').symlink_to(a)
  (tmp_path / 'd').mkdir()
  (tmp_path / 'b.png').write_bytes(b'x')   # same bytes, another file
  assert cli.same_file(a, tmp_path / 'hard.png') and cli.same_file(tmp_path / 'soft.png', a)
  assert cli.same_file(tmp_path / 'new.npz', tmp_path / 'd' / '..' / 'new.npz')
  assert not cli.same_file(a, tmp_path / 'b.png')
  assert not cli.same_file(tmp_path / 'new.npz', tmp_path / 'other.npz')


def test_convert_tool_refuses_cleanly(tmp_path, load_tool, capsys):
  tool = load_tool('convert_weights')
  hostile = write_ckpt(tmp_path / 'h.ckpt', _ATTACKS['rebuild-name'])
  assert tool.main([str(hostile), str(tmp_path / 'o.npz')]) == 2
  assert tool.main([str(hostile), str(tmp_path)]) == 2                 # not .npz
  (tmp_path / 'dir.npz').mkdir()
  assert tool.main([str(hostile), str(tmp_path / 'dir.npz')]) == 2     # a directory
  assert tool.main([str(hostile), str(tmp_path / 'o.npz'), '--step', '-1']) == 2
  errors = capsys.readouterr().err.splitlines()
  assert len(errors) == 4 and all(e.startswith('error: ') for e in errors), errors
  assert 'h.ckpt' in errors[0] and 'is a directory' in errors[2] and '--step' in errors[3]
  assert not (tmp_path / 'o.npz').exists()


def test_command_lines_fail_in_one_line_without_traceback(tmp_path, images):
  """The real processes: `python -m xoftr_jax` and train.py (absl's app.run); the convert tool's
  exit status and stderr are checked in-process above."""
  hostile = write_ckpt(tmp_path / 'hostile.ckpt', _ATTACKS['array-interface'])
  (tmp_path / 'afile').write_text('')
  runs = [
      [sys.executable, '-m', 'xoftr_jax', 'match', *images, '--weights', str(hostile)],
      [sys.executable, 'train.py', '--config', 'configs/cpu_smoke.py',
       '--workdir', str(tmp_path / 'afile')],
  ]
  for argv in runs:
    proc = subprocess.run(argv, capture_output=True, text=True, cwd=REPO, timeout=120,
                          env={**os.environ, 'JAX_PLATFORMS': 'cpu'})
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert proc.returncode == 2, (argv, proc.stderr)
    assert lines and lines[-1].startswith('error: ') and 'Traceback' not in proc.stderr, proc.stderr
    assert ('hostile.ckpt' in lines[-1]) or ('afile' in lines[-1]), lines[-1]
