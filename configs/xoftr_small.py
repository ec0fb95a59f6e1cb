"""Small XoFTR used by the training fixtures (``small_config.json``) and fast tests."""
from xoftr_jax.configs import xoftr_default


def get_config():
  config = xoftr_default.get_config()
  model = config.model
  model.resnet.initial_dim = 32
  model.resnet.block_dims = (32, 56, 64)
  model.coarse.d_model = 64
  model.coarse.d_ffn = 64
  model.coarse.nhead = 8
  model.match_coarse.d_model = 64
  # The official configs/xoftr/outdoor/visible_thermal.py value.
  model.match_coarse.train_coarse_percent = 0.3
  model.fine.nhead_fine_level = 8
  model.fine.nhead_medium_level = 7
  return config
