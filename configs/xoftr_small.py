"""Small XoFTR (0.79 M parameters, 1/4 of the official width): the training fixtures'
model (``small_config.json``), fast tests, and the wider training arm of issue #14."""
import ml_collections

from xoftr_jax.configs import xoftr_default


def widen(model: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """Sets the small widths on a model config (in place): backbone 32/56/64, an
  8-layer coarse transformer of width 64 with 8 heads, fine heads 8 and 7."""
  model.resnet.initial_dim = 32
  model.resnet.block_dims = (32, 56, 64)
  model.coarse.d_model = model.coarse.d_ffn = model.match_coarse.d_model = 64
  model.coarse.nhead = 8
  model.coarse.layer_names = ('self', 'cross') * 4
  model.fine.nhead_fine_level = 8
  model.fine.nhead_medium_level = 7
  return model


def get_config():
  config = xoftr_default.get_config()
  widen(config.model)
  # The official configs/xoftr/outdoor/visible_thermal.py value.
  config.model.match_coarse.train_coarse_percent = 0.3
  return config
