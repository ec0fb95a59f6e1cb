"""`.safetensors` weights: the official layout with or without `matcher.`, and hostile files.

The files are written here with a few lines of numpy (`write_safetensors`), as
an attacker would: forged header lengths, dtypes, shapes and offsets. Each
must be refused with a `CheckpointError` naming the problem before any tensor
data is read; a well-formed file of the same construction loads.
"""
import json
import struct

import cv2
import ml_dtypes
import numpy as np
import pytest
from flax import traverse_util

from xoftr_jax import checkpoint, cli, config_utils, model as model_lib

DTYPES = {np.dtype(np.float32): 'F32', np.dtype(np.float16): 'F16', np.dtype(np.int64): 'I64',
          np.dtype(ml_dtypes.bfloat16): 'BF16', np.dtype(np.uint8): 'U8'}


def write_safetensors(path, tensors, edit=None, length=None, tail=b''):
  """`tensors` {name: array} as a .safetensors file; `edit(table)` forges the header,
  `length` the declared header length, `tail` bytes after the data."""
  table, blobs, pos = {'__metadata__': {'format': 'pt'}}, [], 0
  for name, array in tensors.items():
    blob = np.ascontiguousarray(array).tobytes()
    table[name] = {'dtype': DTYPES[array.dtype], 'shape': list(array.shape),
                   'data_offsets': [pos, pos + len(blob)]}
    blobs.append(blob)
    pos += len(blob)
  if edit is not None:
    edit(table)
  text = table if isinstance(table, bytes) else json.dumps(table).encode()
  with open(path, 'wb') as f:
    f.write(struct.pack('<Q', len(text) if length is None else length) + text)
    f.write(b''.join(blobs) + tail)
  return path


@pytest.fixture(scope='module')
def official(fixtures_dir):
  """The fixture checkpoint's state dict and its variables for configs/xoftr_small.py."""
  template = model_lib.variable_shapes(model_lib.build(config_utils.load_config('xoftr_small')))
  path = fixtures_dir / 'xoftr_small_random.ckpt'
  return checkpoint.read_torch_state_dict(path), checkpoint.read_weights(path, template), template


@pytest.mark.parametrize('prefix', ['matcher.', ''])
def test_official_layout_loads_like_the_ckpt(tmp_path, official, prefix):
  state, want, template = official
  path = write_safetensors(tmp_path / 'w.safetensors', {prefix + k: v for k, v in state.items()})
  got = checkpoint.read_weights(path, template)
  flat_want, flat_got = traverse_util.flatten_dict(want), traverse_util.flatten_dict(got)
  assert flat_got.keys() == flat_want.keys()
  for key, value in flat_want.items():
    np.testing.assert_array_equal(flat_got[key], value, err_msg='/'.join(key))


def test_dtypes_and_the_strict_key_table(tmp_path, official):
  arrays = {'a': np.arange(6, dtype=np.float16).reshape(2, 3), 'b': np.ones(3, ml_dtypes.bfloat16),
            'c': np.array([7], np.int64), 'empty': np.zeros((0, 4), np.float32)}
  got = checkpoint.read_safetensors(write_safetensors(tmp_path / 'd.safetensors', arrays))
  for name, array in arrays.items():
    assert got[name].dtype == array.dtype and got[name].shape == array.shape
    np.testing.assert_array_equal(got[name], array)
  state, _, template = official
  extra = dict(state, **{'stray.weight': np.zeros(2, np.float32)})
  with pytest.raises(checkpoint.CheckpointError, match=r'unexpected keys \(1\): stray.weight'):
    checkpoint.read_weights(write_safetensors(tmp_path / 'x.safetensors', extra), template)


def _set(name, field, value):
  def edit(table):
    table[name][field] = value
  return edit


ONE = {'w': np.arange(4, dtype=np.float32), 'v': np.ones(2, np.float32)}   # w: bytes 0-16, v: 16-24


@pytest.mark.parametrize('kwargs, match', [
    ({'length': 2 ** 63}, 'declares a 9,223,372,036,854,775,808-byte header'),
    ({'length': (1 << 20) + 1, 'tail': b' ' * (1 << 20)}, 'at most 1,048,576'),
    ({'edit': lambda t: t.clear() or t.update({'w': [1, 2]})}, 'expected dtype, shape and data_offsets'),
    ({'edit': _set('w', 'dtype', 'F8_E4M3')}, "dtype 'F8_E4M3' is not one of"),
    ({'edit': _set('w', 'dtype', 'F64')}, 'takes 32 bytes but data_offsets span 16'),
    ({'edit': _set('w', 'shape', [-4])}, 'is not a list of at most 16 non-negative'),
    ({'edit': _set('w', 'shape', [1] * 17)}, 'is not a list of at most 16'),
    ({'edit': _set('w', 'shape', [True, 4])}, 'non-negative integers'),
    ({'edit': _set('w', 'shape', [2 ** 40, 2 ** 40])}, 'elements is over the 1,073,741,824-byte limit'),
    ({'edit': _set('w', 'shape', [8])}, 'takes 32 bytes but data_offsets span 16'),
    ({'edit': _set('w', 'data_offsets', [-16, 0])}, r'are not \[begin, end\]'),
    ({'edit': _set('w', 'data_offsets', [16, 0])}, r'are not \[begin, end\]'),
    ({'edit': _set('v', 'data_offsets', [8, 16])}, 'start at 8, expected 16'),          # overlap
    ({'edit': _set('v', 'data_offsets', [1 << 40, (1 << 40) + 8])}, 'expected 16'),   # beyond the file
    ({'tail': b'\0' * 8}, 'the tensors end at byte 24 of the data, which has 32'),    # a hole
    ({'edit': lambda t: t.pop('v')}, 'the tensors end at byte 16 of the data, which has 24'),
    ({'length': 3}, 'the header is not JSON'),
])
def test_hostile_files_are_refused_before_reading(tmp_path, kwargs, match):
  path = write_safetensors(tmp_path / 'h.safetensors', ONE, **kwargs)
  with pytest.raises(checkpoint.CheckpointError, match=match):
    checkpoint.read_safetensors(path)


def test_header_forms_are_refused(tmp_path):
  cases = [(b'[1, 2]', 'a JSON list, not an object'), (b'{"w": 1, "w": 2}', "names 'w' twice"),
           (b'\xff\xfe', 'not JSON'), (b'[' * 100000 + b']' * 100000, 'not JSON'),
           (b'{"__metadata__": {"format": 1}}', '__metadata__ is not a map of strings'),
           (b'{"__metadata__": [1]}', '__metadata__ is not a map of strings')]
  for header, match in cases:
    path = tmp_path / 'f.safetensors'
    path.write_bytes(struct.pack('<Q', len(header)) + header)
    with pytest.raises(checkpoint.CheckpointError, match=match):
      checkpoint.read_safetensors(path)
  (tmp_path / 's.safetensors').write_bytes(b'\x01\x02')
  with pytest.raises(checkpoint.CheckpointError, match='shorter than the 8-byte'):
    checkpoint.read_safetensors(tmp_path / 's.safetensors')
  both = {'matcher.w': ONE['w'], 'w': ONE['w']}
  with pytest.raises(checkpoint.CheckpointError, match="holds 'w' twice"):
    checkpoint.read_safetensors(write_safetensors(tmp_path / 'p.safetensors', both))
  with pytest.raises(checkpoint.CheckpointError, match='over the 64-byte limit'):
    checkpoint.read_safetensors(write_safetensors(tmp_path / 'big.safetensors', ONE), max_bytes=64)


def test_cli_hostile_safetensors_is_one_line_and_exit_2(tmp_path, capsys):
  image = str(tmp_path / 'a.png')
  cv2.imwrite(image, np.zeros((32, 32), np.uint8))
  weights = write_safetensors(tmp_path / 'h.safetensors', ONE, edit=_set('w', 'shape', [8]))
  assert cli.main(['match', image, image, '--weights', str(weights)]) == 2
  err = capsys.readouterr().err.strip()
  assert '\n' not in err and err.startswith('error: ') and 'data_offsets span 16' in err


def test_a_long_header_with_one_name_twice_is_refused_in_one_pass(tmp_path):
  """The duplicate-name check is linear (it was quadratic: a 1-MB header took minutes)."""
  entry = '"{}":{{"dtype":"F32","shape":[0],"data_offsets":[0,0]}}'
  names = [f'{i:x}' for i in range(15_000)]
  header = ('{' + ','.join(entry.format(n) for n in names + names[-1:]) + '}').encode()
  path = tmp_path / 'dup.safetensors'
  path.write_bytes(struct.pack('<Q', len(header)) + header)
  with pytest.raises(checkpoint.CheckpointError, match="names '3a97' twice"):
    checkpoint.read_safetensors(path)
