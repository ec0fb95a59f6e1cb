"""Reading official checkpoints without torch, key mapping errors, and the project's own format."""
import os
import pickle
import zipfile
from collections import OrderedDict

import jax
import numpy as np
import pytest

from xoftr_jax import checkpoint, config_utils, model as model_lib
from xoftr_testing.torch_pickle import View, torch_save


def test_reads_strided_views_of_shared_storages_in_a_bare_state_dict(tmp_path):
  base = np.arange(24, dtype=np.float32)
  path = tmp_path / 'bare.pth'
  torch_save(path, OrderedDict([
      ('a', View('0', 0, (2, 3), (3, 1))),       # contiguous
      ('b', View('0', 6, (3, 2), (1, 3))),       # transposed view at an offset
      ('c', View('1', 0, (), ())),               # scalar
  ]), {'0': base, '1': np.array([7.0], np.float32)}, byteorder=None)   # no byteorder member: little
  sd = checkpoint.read_torch_state_dict(path)
  np.testing.assert_array_equal(sd['a'], base[:6].reshape(2, 3))
  np.testing.assert_array_equal(sd['b'], base[6:12].reshape(2, 3).T)
  assert sd['c'].shape == () and sd['c'] == 7.0


class _Evil:
  def __reduce__(self):
    return os.system, ('touch pwned_by_checkpoint',)


def test_refuses_code_in_the_pickle(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  path = tmp_path / 'evil.ckpt'
  with zipfile.ZipFile(path, 'w') as zf:
    zf.writestr('archive/data.pkl', pickle.dumps({'state_dict': {'x': _Evil()}}, protocol=2))
    zf.writestr('archive/version', '3\n')
  with pytest.raises(checkpoint.CheckpointError, match='refusing to unpickle the global .*system'):
    checkpoint.read_torch_state_dict(path)
  assert not (tmp_path / 'pwned_by_checkpoint').exists()


def test_unreadable_files(tmp_path):
  with pytest.raises(checkpoint.CheckpointError, match='does not exist'):
    checkpoint.read_torch_state_dict(tmp_path / 'missing.ckpt')
  (tmp_path / 'legacy.ckpt').write_bytes(b'\x80\x02not a zip')
  with pytest.raises(checkpoint.CheckpointError, match='not a torch zip archive'):
    checkpoint.read_torch_state_dict(tmp_path / 'legacy.ckpt')
  (tmp_path / 'bad.npz').write_bytes(b'garbage')
  with pytest.raises(checkpoint.CheckpointError, match='not a readable'):
    checkpoint.load(tmp_path / 'bad.npz')


@pytest.fixture(scope='module')
def small(fixtures_dir):
  net = model_lib.build(config_utils.load_config('xoftr_small'))
  state = checkpoint.read_torch_state_dict(fixtures_dir / 'xoftr_small_random.ckpt')
  return net, model_lib.variable_shapes(net), state


def test_official_layouts(small):
  _, template, state = small
  v = checkpoint.from_torch_state_dict(state, template)
  p = v['params']
  np.testing.assert_array_equal(p['backbone']['conv1']['kernel'],
                                state['backbone.conv1.weight'].transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(p['fine_process']['conv_merge_1']['kernel'][:, :, 0, :],
                                state['fine_process.conv_merge.1.weight'][:, 0].transpose(1, 2, 0))
  np.testing.assert_array_equal(p['fine_process']['out_conv_m']['kernel'],
                                state['fine_process.out_conv_m.weight'][:, :, 0, 0].T)
  np.testing.assert_array_equal(p['loftr_coarse']['layers_3']['mlp_2']['kernel'],
                                state['loftr_coarse.layers.3.mlp.2.weight'].T)
  np.testing.assert_array_equal(v['batch_stats']['fine_process']['conv_merge_2']['var'],
                                state['fine_process.conv_merge.2.running_var'])
  # Every checkpoint key is used except the two never-used temperatures.
  n_leaves = len(jax.tree.leaves(v))
  assert n_leaves == len([k for k in state if not checkpoint.IGNORED_KEYS.fullmatch(k)])


def test_missing_unexpected_and_mismatched_keys_are_listed(small):
  _, template, state = small
  broken = dict(state)
  del broken['fine_matching.fine_proj.weight']
  broken['backbone.extra.weight'] = np.zeros(3, np.float32)
  broken['coarse_matching.final_proj.bias'] = np.zeros(5, np.float32)
  with pytest.raises(checkpoint.CheckpointError) as err:
    checkpoint.from_torch_state_dict(broken, template, 'broken.ckpt')
  msg = str(err.value)
  assert 'missing keys (1): fine_matching.fine_proj.weight' in msg
  assert 'unexpected keys (1): backbone.extra.weight' in msg
  assert 'coarse_matching.final_proj.bias: checkpoint (5,)' in msg
  # 4-D values that fit no layout rule reach the shape check as they are, named: a 3x3
  # kernel for a 1x1 convolution (numpy's reshape raised), a bias of the right size as
  # [2, C / 2, 1, 1] (the mask-token rule flattened it into the bias).
  d = state['coarse_matching.final_proj.weight'].shape[0]
  bias = state['backbone.bn1.bias']
  odd = {**state, 'coarse_matching.final_proj.weight': np.zeros((d, d, 3, 3), np.float32),
         'backbone.bn1.bias': bias.reshape(2, -1, 1, 1)}
  with pytest.raises(checkpoint.CheckpointError) as err:
    checkpoint.from_torch_state_dict(odd, template, 'odd.safetensors')
  assert f'coarse_matching.final_proj.weight: checkpoint ({d}, {d}, 3, 3)' in str(err.value)
  assert f'backbone.bn1.bias: checkpoint (2, {bias.size // 2}, 1, 1)' in str(err.value)
  # Other spellings of a model's variable (`_flax_key` names them the same Flax path) are
  # unexpected keys, never merged over the real one.
  for alias, real in (('coarse_matching.final_proj.kernel', 'coarse_matching.final_proj.weight'),
                      ('backbone.bn1.scale', 'backbone.bn1.weight'),
                      ('loftr_coarse.layers_3.mlp.2.weight', 'loftr_coarse.layers.3.mlp.2.weight')):
    with pytest.raises(checkpoint.CheckpointError, match=rf'unexpected keys \(1\): {alias}'):
      checkpoint.from_torch_state_dict({**state, alias: state[real]}, template, 'alias.ckpt')
  ignored = 'fine_process.cross_attn_m.cross_attn.temperature'   # only that key is ignored
  assert ignored in state
  with pytest.raises(checkpoint.CheckpointError, match=r'unexpected keys \(1\): '):
    checkpoint.from_torch_state_dict({**state, ignored + '\n': state[ignored]}, template, 'nl')


def test_other_architecture_is_named(fixtures_dir, small):
  _, template, _ = small
  with pytest.raises(checkpoint.CheckpointError, match='XoFTR_Pretrain'):
    checkpoint.read_weights(fixtures_dir / 'xoftr_small_pretrain_random.ckpt', template)
  default = model_lib.variable_shapes(model_lib.build(config_utils.load_config('xoftr_default')))
  with pytest.raises(checkpoint.CheckpointError, match='shape mismatches'):
    checkpoint.read_weights(fixtures_dir / 'xoftr_small_random.ckpt', default)


def test_merge_is_strict_but_for_dont_load():
  """One merge for every loaded file: each missing, extra or mis-shaped leaf is named
  by its Flax path unless a dont_load pattern matches it; kept leaves are the template's."""
  init = {'params': {'a': {'kernel': np.zeros((2, 3), np.float32)},
                     'head': {'kernel': np.full((3, 1), 7, np.float32)}},
          'batch_stats': {'bn': {'mean': np.zeros(3, np.float32)}}}
  loaded = {'params': {'a': {'kernel': np.ones((2, 3), np.float64)},
                       'mask_token_c': np.ones(3, np.float32)},
            'batch_stats': {'bn': {'mean': np.ones(3, np.float32)}}}
  with pytest.raises(checkpoint.CheckpointError) as err:
    checkpoint.merge_variables(loaded, init, source='run')
  msg = str(err.value)
  assert 'missing keys (1): params/head/kernel' in msg
  assert 'unexpected keys (1): params/mask_token_c' in msg and 'XoFTR_Pretrain' in msg
  merged = checkpoint.merge_variables(loaded, init, ('params/head/.*', 'params/mask_token_.'))
  assert merged['params']['head']['kernel'] is init['params']['head']['kernel']   # kept
  assert merged['params']['a']['kernel'].dtype == np.float32                      # template dtype
  np.testing.assert_array_equal(merged['batch_stats']['bn']['mean'], 1.0)
  assert 'mask_token_c' not in merged['params']                                   # dropped
  flat = {('params', 'a', 'kernel'): np.ones((3, 2), np.float32),                  # flat keys
          ('params', 'head', 'kernel'): np.ones((3, 1), np.float32),
          ('batch_stats', 'bn', 'mean'): np.ones(3, np.float32)}
  with pytest.raises(checkpoint.CheckpointError, match=r'params/a/kernel: checkpoint \(3, 2\) '
                     r'vs model \(2, 3\)'):
    checkpoint.merge_variables(flat, init)
  with pytest.raises(checkpoint.CheckpointError, match=r'match no key \(1\): params/heads/\.\*'):
    checkpoint.merge_variables(loaded, init, ('params/heads/.*', 'params/mask_token_.'))
  with pytest.raises(TypeError, match='sequence of regular expressions'):
    checkpoint.merge_variables(loaded, init, 'params/head/.*')
  nan = {**flat, ('params', 'a', 'kernel'): np.full((2, 3), np.nan, np.float32)}
  with pytest.raises(checkpoint.CheckpointError, match='params/a/kernel holds NaN'):
    checkpoint.merge_variables(nan, init)


def test_the_variables_a_file_is_cast_to_are_bounded_by_max_bytes(tmp_path):
  """int8 values are cast to the model's float32: a 72-KB file for the official model
  peaked at 3.3x a 16-MiB max_bytes, and one whose stored config describes 681 M
  parameters ran out of memory. The template's bytes are checked before any cast."""
  path = tmp_path / 'int8.npz'
  checkpoint.save(path, {'params': {'w': np.zeros((1024, 1024), np.int8)}})
  template = {'params': {'w': jax.ShapeDtypeStruct((1024, 1024), np.float32)}}
  got = checkpoint.read_weights(path, template, max_bytes=5 << 20)
  assert got['params']['w'].dtype == np.float32
  with pytest.raises(checkpoint.CheckpointError, match=r'int8.npz: the model of this '
                     r'configuration has 4,194,304 bytes of variables, over the 3,145,728'):
    checkpoint.read_weights(path, template, max_bytes=3 << 20)   # the file itself is 1 MiB
  with pytest.raises(checkpoint.CheckpointError, match='over the 3,145,728'):
    checkpoint.open_weights(path, max_bytes=3 << 20).for_model(template)   # the limit read with
  kept = {'params': {**template['params'], 'head': np.zeros((1024, 1024), np.float32)}}
  got = checkpoint.read_weights(path, kept, max_bytes=5 << 20, dont_load=('params/head',))
  assert got['params']['head'] is kept['params']['head']   # kept leaves are not made: not counted


def test_official_mim_checkpoint_into_the_matcher_needs_dont_load(fixtures_dir, small):
  """Fine-tuning from the official XoFTR_Pretrain .ckpt: strict, naming PyTorch keys, until
  the MIM-only and matching-only variables are listed (configs/training_common.py)."""
  from xoftr_jax import mim
  from xoftr_jax.configs import training_common
  _, template, _ = small
  path = fixtures_dir / 'xoftr_small_pretrain_random.ckpt'
  with pytest.raises(checkpoint.CheckpointError) as err:
    checkpoint.read_weights(path, template)
  msg = str(err.value)
  assert 'missing keys (5): coarse_matching.final_proj.bias; coarse_matching.final_proj.weight' in msg
  assert 'unexpected keys (5):' in msg and 'mask_token_c' in msg and 'out_proj.weight' in msg
  loaded = checkpoint.read_weights(path, template, dont_load=training_common.FROM_MIM_DONT_LOAD)
  assert loaded['params']['coarse_matching']['final_proj']['kernel'] is (
      template['params']['coarse_matching']['final_proj']['kernel'])
  pretrain = mim.read_weights(path, mim.build(config_utils.load_config('xoftr_small')))
  np.testing.assert_array_equal(loaded['params']['backbone']['conv1']['kernel'],
                                pretrain['params']['backbone']['conv1']['kernel'])
  np.testing.assert_array_equal(loaded['batch_stats']['fine_process']['conv_merge_2']['var'],
                                pretrain['batch_stats']['fine_process']['conv_merge_2']['var'])


def test_own_format_round_trip_and_convert_tool(fixtures_dir, small, tmp_path, load_tool):
  _, template, state = small
  v = checkpoint.from_torch_state_dict(state, template)
  mod = load_tool('convert_weights')
  out = tmp_path / 'small.npz'
  assert mod.main([str(fixtures_dir / 'xoftr_small_random.ckpt'), str(out), '--config', 'xoftr_small']) == 0
  loaded, cfg = checkpoint.load(out)
  assert cfg['model']['resnet']['initial_dim'] == 32
  for a, b in zip(jax.tree.leaves(v), jax.tree.leaves(checkpoint.read_weights(out, template))):
    np.testing.assert_array_equal(a, b)
  assert mod.main([str(fixtures_dir / 'xoftr_small_random.ckpt'), str(tmp_path / 'x.npz')]) == 2
  with np.load(out) as z:
    assert not any(z[k].dtype == object for k in z.files)   # no pickled objects


def test_convert_tool_stores_inference_settings(fixtures_dir, tmp_path, load_tool, capsys):
  """`--set` changes the stored config (what the API then uses); a bad key names itself."""
  from xoftr_jax import api
  mod = load_tool('convert_weights')
  ckpt, out = str(fixtures_dir / 'xoftr_small_random.ckpt'), tmp_path / 'set.npz'
  assert mod.main([ckpt, str(out), '--config', 'xoftr_small',
                   '--set', 'model.match_coarse.border_rm=0', '--set', 'model.fine.thr=0.05']) == 0
  _, cfg = checkpoint.load(out)
  assert (cfg['model']['match_coarse']['border_rm'], cfg['model']['fine']['thr']) == (0, 0.05)
  matcher = api.Matcher.from_checkpoint(out)
  assert matcher.config.model.match_coarse.border_rm == 0
  assert mod.main([ckpt, str(tmp_path / 'bad.npz'), '--config', 'xoftr_small',
                   '--set', 'model.match_coarse.border=0']) == 2
  assert "'model.match_coarse.border'" in capsys.readouterr().err
  assert not (tmp_path / 'bad.npz').exists()


def test_an_older_file_reads_settings_added_since_as_their_defaults(small, tmp_path):
  """A stored config without a later key (`preprocess.pad_square`) loads, and can override it."""
  import ml_collections
  from xoftr_jax import api, config_utils
  _, template, state = small
  config = config_utils.load_config('xoftr_small').to_dict()
  del config['preprocess']['pad_square']
  out = tmp_path / 'old.npz'
  checkpoint.save(out, checkpoint.from_torch_state_dict(state, template),
                  ml_collections.ConfigDict(config))
  assert 'pad_square' not in checkpoint.load(out)[1]['preprocess']
  assert not api.Matcher.from_checkpoint(out).pad_square
  assert api.Matcher.from_checkpoint(out, overrides={'preprocess.pad_square': True}).pad_square
