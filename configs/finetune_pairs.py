"""Fine-tuning on aligned visible/thermal pairs + image folders under random homographies.

For users without depth or poses: e.g. the RoadScene train split (real
thermal, homography ground truth) plus visible photos made pseudo-thermal.
Validation: homography AUC on the held-out pairs.

  python train.py --config configs/finetune_pairs.py --workdir runs/pairs \
      --config.data.train.sources.roadscene.root=/data/roadscene
"""
from xoftr_jax.configs import data_presets, training_common, xoftr_default


def get_config():
  config = xoftr_default.get_config()
  training_common.add_training_fields(config, objective='matching')
  data = data_presets.get_config('roadscene')
  config.data = data
  config.data.val = data.test          # homography AUC on the held-out split
  del config.data['test']
  config.data.val.sources.roadscene.homographies_per_pair = 1
  config.batch_size = 8
  config.num_epochs = 30
  config.optim.canonical_lr = 8e-3     # official visible_thermal.py
  config.optim.warmup_step = 1875
  config.optim.warmup_scaling = 'official'   # as train.py: 1875 -> 15000 steps at batch 8
  config.optim.warmup_ratio = 0.1
  config.optim.milestones = (8, 12, 16, 20, 24, 30, 36, 42)
  config.model.match_coarse.train_coarse_percent = 0.3
  config.eval.kind = 'homography'
  config.eval.best_metric = 'auc@10px'
  return config
