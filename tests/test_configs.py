"""The configs mirror the official ones key by key."""
import json
import pathlib

import pytest

from xoftr_jax import config_utils

REPO = pathlib.Path(__file__).resolve().parents[1]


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


def test_config_variants_and_paths_with_a_colon(tmp_path):
  """`NAME:ARG` / `PATH:ARG` pass ARG to get_config; a file whose own path holds a ':'
  (a timestamped run directory) loads as it is, with or without a variant."""
  assert config_utils.load_config('xoftr_tiny_general:scratch').optim.canonical_lr == 1.6e-2
  folder = tmp_path / 'run:07'
  folder.mkdir()
  (folder / 'c.py').write_text('def get_config(arg="plain"):\n'
                               '  from xoftr_jax.configs import xoftr_tiny\n'
                               '  c = xoftr_tiny.get_config()\n  c.name = arg\n  return c\n')
  assert config_utils.load_config(str(folder / 'c.py')).name == 'plain'
  assert config_utils.load_config(f'{folder / "c.py"}:other').name == 'other'
  with pytest.raises(FileNotFoundError, match=r'run:07/none.py does not exist'):
    config_utils.load_config(f'{folder / "none.py"}:x')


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


def test_every_shipped_config_validates():
  for name in ('xoftr_default', 'xoftr_small', 'xoftr_tiny', 'xoftr_tiny_roadscene',
               'xoftr_tiny_general', 'cpu_smoke'):
    config = config_utils.load_config(name)
    assert config_utils.validate(config) is config


@pytest.mark.parametrize('overrides, message', [
    ({'model.match_coarse.thr': 1.5}, "'model.match_coarse.thr' must be a number in \\[0, 1\\]"),
    ({'model.match_coarse.thr': float('nan')}, "'model.match_coarse.thr'"),
    ({'model.fine.thr': -0.01}, "'model.fine.thr'"),
    ({'model.match_coarse.max_matches': 0}, "'model.match_coarse.max_matches'"),
    ({'model.match_coarse.max_matches': 10 ** 6}, "'model.match_coarse.max_matches'"),
    ({'model.match_coarse.max_matches': 2.5}, "'model.match_coarse.max_matches' must be an integer"),
    ({'model.match_coarse.max_matches': True}, "'model.match_coarse.max_matches' must be an integer"),
    ({'preprocess.resize': 100000}, "'preprocess.resize'"),
    ({'preprocess.resize': 8}, "'preprocess.resize' = 8 must be 0"),
    ({'preprocess.df': 0}, "'preprocess.df'"),
    ({'preprocess.bucket': 12}, "'preprocess.bucket' = 12 must be a multiple"),
    ({'model.fine_chunk': -1}, "'model.fine_chunk'"),
    ({'model.match_coarse.row_chunk': -1}, "'model.match_coarse.row_chunk'"),
    ({'model.match_coarse.match_type': 'sinkhorn'}, "'model.match_coarse.match_type'"),
    ({'model.coarse.attention': 'full'}, "'model.coarse.attention'"),
    ({'model.fine.denser': True}, "'model.fine.denser': the official fine 'denser' mode"),
    ({'model.resolution': (8, 4)}, "'model.resolution'"),
    ({'model.match_coarse.dsmax_temperature': 0}, "'model.match_coarse.dsmax_temperature'"),
    # 1e-320 is 0 in float32: the similarities overflow and every match was lost silently.
    ({'model.fine.dsmax_temperature': 1e-320}, "'model.fine.dsmax_temperature' must be a number in \\[0.001"),
    ({'model.coarse.nhead': 5}, "'model.coarse.nhead' = 5 must divide"),
    ({'model.match_coarse': 1}, "'model.match_coarse' is a group"),
    ({'loss.sub_weight': float('inf')}, "'loss.sub_weight'"),
])
def test_overrides_out_of_bounds_name_the_key(overrides, message):
  with pytest.raises(ValueError, match=message):
    config_utils.apply_overrides(config_utils.load_config('xoftr_tiny'), overrides)


@pytest.mark.parametrize('overrides, message', [
    ({'batch_size': 0}, "'batch_size' must be an integer in \\[1, 65536\\]"),
    ({'total_steps': -1}, "'total_steps'"),
    ({'optim.canonical_lr': 0.0}, "'optim.canonical_lr' must be a number in \\(0, 10\\]"),
    ({'optim.gamma': 2.0}, "'optim.gamma'"),
    ({'optim.gradient_clipping': 0.0}, "'optim.gradient_clipping'"),
    ({'optim.warmup_scaling': 'linear'}, "'optim.warmup_scaling' must be 'none' or 'official'"),
    ({'optim.milestones': (3, -1)}, "'optim.milestones'"),
    ({'log_every_steps': 0}, "'log_every_steps'"),
    ({'checkpoint_every_steps': 0}, "'checkpoint_every_steps'"),
    ({'eval.kind': 'pck'}, "'eval.kind'"),
    ({'eval.batch_size': 0}, "'eval.batch_size'"),
    ({'objective': 'mim'}, "'objective' must be 'matching' or 'pretrain'"),
    ({'optim.name': 'sgd'}, "'optim.name' must be 'adamw'"),
    ({'train_precision.compute_dtype': 'float16'}, "'train_precision.compute_dtype' must be one"),
    ({'eval.bucket': 12}, "'eval.bucket' = 12 must be a multiple of the coarse stride"),
])
def test_training_values_out_of_bounds_name_the_key(overrides, message):
  """The recipe fields are bounded too (train.py validates before any work)."""
  with pytest.raises(ValueError, match=message):
    config_utils.apply_overrides(config_utils.load_config('cpu_smoke'), overrides)


def test_refused_key_off_is_accepted_and_ints_become_floats():
  config = config_utils.apply_overrides(config_utils.load_config('xoftr_tiny'), {
      'model.fine.denser': False, 'model.match_coarse.thr': 0, 'preprocess.resize': 4096})
  assert 'denser' not in config.model.fine and config.model.match_coarse.thr == 0.0
  assert isinstance(config.model.match_coarse.thr, float) and config.preprocess.resize == 4096


def test_stored_configs_are_checked_key_by_key():
  config = config_utils.on_defaults({'model': {'resolution': [8, 2], 'match_coarse': {'thr': 0}},
                                     'preprocess': {'resize': None}})
  assert config.model.resolution == (8, 2) and config.preprocess.resize == 0
  for stored, message in (({'model': {'fine': {'thr': '0.1'}}}, "'model.fine.thr' must be a number"),
                          ({'optimizer': {}}, "unknown config key 'optimizer'"),
                          ({'model': []}, "'model' is a group"),
                          ([('model', {})], 'must be a mapping')):
    with pytest.raises(ValueError, match=message):
      config_utils.on_defaults(stored)


def test_mim_zoom_recipe_starts_from_the_kept_step_4000():
  """xoftr_tiny_general:mim_zoom: the mixture, schedule and starting point its model card
  entry states (without ../shared: only the recipe)."""
  from xoftr_jax import optimizer
  from xoftr_jax.configs import xoftr_tiny_general
  config = xoftr_tiny_general.get_config('mim_zoom')
  families = config.data.train.sources.roadscene.geometry
  total = sum(f['weight'] for f in families.values())
  zoom = sum(families[k]['weight'] for k in ('zoom', 'zoom_in', 'zoom_out')) / total
  assert abs(zoom - 0.305) < 0.005 and abs(families['centred']['weight'] / total - 0.339) < 0.005
  lr = optimizer.true_learning_rate(config.optim, config.batch_size)
  assert abs(lr - 2.5e-4) < 1e-9
  schedule = optimizer.learning_rate_schedule(config.optim, lr, steps_per_epoch=123)
  rates = [float(schedule(s)) for s in (100, 1000, 2999)]
  assert max(rates) == min(rates) and abs(rates[0] - lr) < 0.01 * lr and float(schedule(0)) < lr
  # init_from is the kept 'mim' arm: its only checkpoint must stay step 4000 (a later keep of
  # general_mim would silently change this run's start).
  kept = REPO / config.init_from / 'checkpoints'
  assert sorted(p.name for p in kept.iterdir()) == ['4000']


def test_hard_recipe_fine_tunes_the_shipped_default():
  """xoftr_tiny_general:small_hard: the shipped file's widths and weights as the start, the
  hard cases of its model card in every training source, a constant lr."""
  from xoftr_jax import optimizer
  from xoftr_jax.configs import xoftr_tiny_general
  config = xoftr_tiny_general.get_config('small_hard')
  assert (REPO / config.init_from).is_file()
  assert config.init_from == 'xoftr_jax/weights/xoftr_small_general.npz'
  shipped, hard = _flat(config_utils.load_config('xoftr_tiny_general:small_mim')), _flat(config)
  assert all(hard[k] == v for k, v in shipped.items() if k.startswith('model.'))
  for source in config.data.train.sources.values():
    assert source.geometry['rotation']['rotation_deg'] == (-50.0, 50.0)
    assert (source.negative_prob, source.crop_prob, source.same_scene_share) == (0.15, 0.3, 0.8)
  lr = optimizer.true_learning_rate(config.optim, config.batch_size)
  assert abs(lr - 1.25e-4) < 1e-9
  schedule = optimizer.learning_rate_schedule(config.optim, lr, steps_per_epoch=123)
  rates = [float(schedule(s)) for s in (100, 1000, config.total_steps - 1)]
  assert max(rates) == min(rates) and abs(rates[0] - lr) < 0.01 * lr


def _flat(config, prefix=''):
  out = {}
  for key, value in config.items():
    if hasattr(value, 'items'):
      out.update(_flat(value, f'{prefix}{key}.'))
    else:
      out[prefix + key] = value
  return out


@pytest.mark.parametrize('small, tiny, start', [
    ('xoftr_tiny_mim:small', 'xoftr_tiny_mim', None),
    ('xoftr_tiny_general:small_mim', 'xoftr_tiny_general:mim', 'runs/mim_small')])
def test_small_arms_differ_from_the_tiny_ones_in_width_only(small, tiny, start):
  """The capacity arm of issue #14: the small recipes are the tiny ones with xoftr_small's
  model widths (and the small MIM run as the start), nothing else."""
  a, b = _flat(config_utils.load_config(small)), _flat(config_utils.load_config(tiny))
  differ = {k for k in a.keys() | b.keys() if a.get(k) != b.get(k)}
  assert differ - {'init_from'} == {
      'model.resnet.initial_dim', 'model.resnet.block_dims', 'model.coarse.d_model',
      'model.coarse.d_ffn', 'model.coarse.nhead', 'model.coarse.layer_names',
      'model.match_coarse.d_model', 'model.fine.nhead_fine_level'}
  widths = _flat(config_utils.load_config('xoftr_small'))
  assert all(a[k] == widths[k] for k in differ - {'init_from'})
  assert config_utils.validate(config_utils.load_config(small))
  assert ('init_from' in differ) == (start is not None)
  assert start is None or a['init_from'] == start
