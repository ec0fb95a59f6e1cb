"""A tiny run for a laptop CPU: a few steps in minutes, both objectives.

    python train.py --config configs/cpu_smoke.py --workdir /tmp/run
    python train.py --config configs/cpu_smoke.py:pretrain --workdir /tmp/run_mim

Data: the RoadScene pairs beside the repository (../shared/data/roadscene) at
128 x 128; point `config.data.train.sources.<name>.root` elsewhere for your own.
"""
from xoftr_jax.configs import data_presets, training_common, xoftr_tiny

ROADSCENE = '../shared/data/roadscene'


def get_config(objective: str = 'matching'):
  config = xoftr_tiny.get_config()
  config.model.match_coarse.train_pad_num_gt_min = 16  # below int(0.3 * 256 cells * batch 2)
  config.model.match_coarse.max_matches = 128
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
    # MIM on the aligned pairs: 32-px patches on 128-px squares (16 patches, 5 masked per
    # image, so each pair gets 10 patches' window slots: mim.py's mask-sized slots).
    config.model.pretrain_patch_size = 32
    data.train.sources.roadscene.mim_patch_size = 32
    data.train.sources.roadscene.mim_mask_ratio = 0.5
    config.data = data_presets.ml_collections.ConfigDict({'train': data.train})
  else:
    config.data = data_presets.ml_collections.ConfigDict({'train': data.train, 'val': data.test})
    config.eval.kind = 'homography'
    config.eval.every_steps = 8
    config.eval.max_pairs = 3
    config.eval.best_metric = 'auc@10px'
  return config
