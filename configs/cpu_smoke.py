"""A tiny run for a laptop CPU: a few steps in minutes, both objectives.

    python train.py --config configs/cpu_smoke.py --workdir /tmp/run
    python train.py --config configs/cpu_smoke.py:pretrain --workdir /tmp/run_mim

Data: the RoadScene pairs beside the repository (../shared/data/roadscene) at
128 x 128; point `config.data.train.sources.<name>.root` elsewhere for your own.
"""
from xoftr_jax.configs import data_presets, training_common, xoftr_default

ROADSCENE = '../shared/data/roadscene'


def tiny_model(config):
  m = config.model
  m.resnet.initial_dim = 16
  m.resnet.block_dims = (16, 28, 32)      # medium width divisible by its 7 heads
  m.coarse.d_model = m.coarse.d_ffn = m.match_coarse.d_model = 32
  m.coarse.nhead = 4
  m.coarse.layer_names = ('self', 'cross') * 2
  m.fine.nhead_fine_level = 4
  m.match_coarse.train_coarse_percent = 0.3
  m.match_coarse.train_pad_num_gt_min = 16  # below int(0.3 * 256 cells * batch 2)
  m.match_coarse.max_matches = 128


def get_config(objective: str = 'matching'):
  config = xoftr_default.get_config()
  tiny_model(config)
  training_common.add_training_fields(config, objective=objective)
  config.batch_size = 2
  config.total_steps = 8
  config.log_every_steps = 2
  config.checkpoint_every_steps = 4
  config.optim.canonical_lr = 8e-3
  config.optim.warmup_step = 4
  config.optim.warmup_ratio = 0.1
  config.optim.milestones = (2, 4)

  data = data_presets.get_config('roadscene')
  for split in (data.train, data.test):
    src = split.sources.roadscene
    src.root = ROADSCENE
    src.resize = 128
    split.worker_count = 0
  if objective == 'pretrain':
    # MIM on the aligned pairs: 64-px patches on 128-px squares (4 patches).
    data.train.sources.roadscene.mim_patch_size = 64
    data.train.sources.roadscene.mim_mask_ratio = 0.5
    config.data = data_presets.ml_collections.ConfigDict({'train': data.train})
  else:
    config.data = data_presets.ml_collections.ConfigDict({'train': data.train, 'val': data.test})
    config.eval.kind = 'homography'
    config.eval.every_steps = 8
    config.eval.max_pairs = 3
    config.eval.best_metric = 'auc@10px'
  return config
