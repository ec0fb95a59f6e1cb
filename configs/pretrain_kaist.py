"""MIM pretraining on KAIST multispectral pairs (official configs/xoftr/pretrain/pretrain.py).

  python train.py --config configs/pretrain_kaist.py --workdir runs/pretrain \
      --config.data.train.sources.kaist.root=/data/kaist-cvpr15

Official run: 2 GPUs x batch 2, 15 epochs, 640 padded squares, 64-px patches at
ratio 0.5 with margins [0, 0.4, 0, 0].
"""
from xoftr_jax.configs import data_presets, training_common, xoftr_default


def get_config():
  config = xoftr_default.get_config()
  training_common.add_training_fields(config, objective='pretrain')
  config.data = data_presets.get_config('kaist_pretrain')
  # Per process (one per GPU host); the official runs use 16 torch workers per GPU.
  config.data.train.worker_count = 8
  config.batch_size = 4
  config.num_epochs = 15
  config.optim.canonical_lr = 4e-3
  config.optim.warmup_step = 1250      # 2 epochs in the official run
  config.optim.warmup_scaling = 'official'   # as train.py/pretrain.py: 1250 -> 20000 steps at batch 4
  config.optim.warmup_ratio = 0.1
  config.optim.milestones = (4, 6, 8, 10, 12, 14, 16, 18)
  config.eval.kind = 'none'            # MIM: the loss and reconstructions are logged
  return config
