"""Tiny XoFTR (0.18 M parameters): the architecture of the shipped weights and of the CPU smoke run.

Narrower backbone and a 4-layer coarse transformer of width 32, so a training
step at 320 x 320, batch 4, takes a few seconds on a 2-core CPU
(tools/benchmark_train.py). Inference pre-processing resizes the longer side to
320, the resolution the shipped weights were trained at (docs/model_card.md).
"""
from xoftr_jax.configs import xoftr_default


def get_config():
  config = xoftr_default.get_config()
  m = config.model
  m.resnet.initial_dim = 16
  m.resnet.block_dims = (16, 28, 32)      # medium width divisible by its 7 heads
  m.coarse.d_model = m.coarse.d_ffn = m.match_coarse.d_model = 32
  m.coarse.nhead = 4
  m.coarse.layer_names = ('self', 'cross') * 2
  m.fine.nhead_fine_level = 4
  # The official configs/xoftr/outdoor/visible_thermal.py value.
  m.match_coarse.train_coarse_percent = 0.3
  config.preprocess.resize = 320
  return config
