"""The configs mirror the official ones key by key."""
import json

import pytest

from xoftr_jax import config_utils


@pytest.mark.parametrize('name, official', [('xoftr_default', 'default_config.json'),
                                            ('xoftr_small', 'small_config.json')])
def test_config_equals_official(fixtures_dir, name, official):
  ours = config_utils.load_config(name).to_dict()
  theirs = config_utils.from_official(json.loads((fixtures_dir / official).read_text())).to_dict()
  assert ours == theirs


def test_default_values():
  c = config_utils.load_config('xoftr_default').model
  assert c.resnet.initial_dim == 128 and tuple(c.resnet.block_dims) == (128, 196, 256)
  assert (c.coarse.d_model, c.coarse.nhead, c.coarse.attention) == (256, 8, 'linear')
  assert tuple(c.coarse.layer_names) == ('self', 'cross') * 4
  assert (c.match_coarse.thr, c.match_coarse.border_rm, c.match_coarse.dsmax_temperature) == (0.3, 2, 0.1)
  assert (c.fine_window_size, c.medium_window_size, c.fine.thr, c.fine.dsmax_temperature) == (5, 3, 0.1, 0.1)
  assert (c.fine.mlp_hidden_dim_coef, c.fine.nhead_fine_level, c.fine.nhead_medium_level) == (2, 8, 7)


def test_unknown_config_is_a_clear_error(tmp_path):
  with pytest.raises(ValueError, match='unknown config'):
    config_utils.load_config('no_such_config')
  with pytest.raises(FileNotFoundError):
    config_utils.load_config(str(tmp_path / 'missing.py'))
  with pytest.raises(ValueError, match='denser'):
    config_utils.from_official({'fine': {'denser': True}})


def test_overrides_set_dotted_keys_on_a_copy():
  base = config_utils.load_config('xoftr_tiny')
  key, value = config_utils.parse_override('model.match_coarse.thr=0.5')
  changed = config_utils.apply_overrides(base, {key: value, 'preprocess.resize': 640})
  assert changed.model.match_coarse.thr == 0.5 and changed.preprocess.resize == 640
  assert base.preprocess.resize == 320 and base.model.match_coarse.thr != 0.5
  assert config_utils.parse_override('model.dtype=bfloat16') == ('model.dtype', 'bfloat16')
  assert config_utils.parse_override('m.window=(5, 5)') == ('m.window', (5, 5))


@pytest.mark.parametrize('overrides, message', [
    ({'model.no_such_key': 1}, "unknown config key 'model.no_such_key'"),
    ({'nothing.here': 1}, "no 'nothing'"),
    ({'model.match_coarse.thr.deeper': 1}, 'unknown config key'),
    ({'preprocess.resize': 'large'}, "config key 'preprocess.resize'"),
])
def test_bad_overrides_name_the_key(overrides, message):
  with pytest.raises(ValueError, match=message):
    config_utils.apply_overrides(config_utils.load_config('xoftr_tiny'), overrides)
  with pytest.raises(ValueError, match='key=value'):
    config_utils.parse_override('preprocess.resize')
