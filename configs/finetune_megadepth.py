"""Official visible/thermal fine-tuning (configs/xoftr/outdoor/visible_thermal.py).

MegaDepth pairs at 640 (padded squares, depth padded to 2000) with the
pseudo-thermal augmentation on one image, scene balanced, validated by relative
pose on METU-VisTIR, initialised from MIM pretraining:

  python train.py --config configs/finetune_megadepth.py --workdir runs/vt \
      --config.init_from=runs/pretrain \
      --config.data.train.sources.megadepth.root=/data/megadepth/train ...

Official run: 8 GPUs x batch 2 (global 16), 30 epochs.
"""
from xoftr_jax.configs import data_presets, training_common, xoftr_default


def get_config():
  config = xoftr_default.get_config()
  training_common.add_training_fields(config, objective='matching')
  config.data = data_presets.get_config('megadepth_vistir')
  # Per process (one per GPU host); the official runs use 16 torch workers per GPU.
  config.data.train.worker_count = 8
  config.batch_size = 16
  config.num_epochs = 30
  config.optim.canonical_lr = 8e-3
  config.optim.warmup_step = 1875      # 3 epochs in the official run
  config.optim.warmup_scaling = 'official'   # as train.py/pretrain.py: 1875 -> 7500 steps at batch 16
  config.optim.warmup_ratio = 0.1
  config.optim.milestones = (8, 12, 16, 20, 24, 30, 36, 42)
  config.model.match_coarse.train_coarse_percent = 0.3
  config.init_from = 'runs/pretrain'   # a MIM run dir, project .npz or official .ckpt
  config.init_dont_load = training_common.FROM_MIM_DONT_LOAD
  config.eval.kind = 'pose'
  config.eval.best_metric = 'auc@10deg'
  return config
