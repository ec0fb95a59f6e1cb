"""Reproduces the shipped weights (xoftr_jax/weights/xoftr_tiny_roadscene.npz).

Tiny XoFTR (configs/xoftr_tiny.py) trained from scratch for matching on a
2-core CPU, at 320 px (longer side, square padded), on three sources:
* the RoadScene TRAIN split (171 real visible/infrared pairs, aligned) under
  random homographies, either modality first;
* the visible side of the same train split rendered pseudo-thermal;
* the METU-VisTIR visible samples rendered pseudo-thermal (their thermal
  images, unposed, are not used).
The RoadScene test split is never read. Validation (homography AUC) runs on 24
train pairs under their own homographies: it monitors the fit, it selects
nothing; the last step is shipped. docs/model_card.md has the figures.

  python train.py --config configs/xoftr_tiny_roadscene.py --workdir runs/tiny
  python tools/convert_weights.py runs/tiny xoftr_tiny_roadscene.npz \
      --set preprocess.pad_square=True --set model.match_coarse.border_rm=0 \
      --set model.fine.thr=0.05

The `--set` values are inference settings chosen after training on the train
split (square padding as in training; docs/model_card.md).
"""
import ml_collections

from xoftr_jax.configs import data_presets, training_common, xoftr_tiny

SHARED_DATA = '../shared/data'
SIZE = 320


def get_config():
  config = xoftr_tiny.get_config()
  training_common.add_training_fields(config, objective='matching')
  config.batch_size = 4
  config.total_steps = 7000
  config.log_every_steps = 25
  config.checkpoint_every_steps = 100
  optim = config.optim
  optim.canonical_lr = 1.6e-2          # true lr 1e-3 at batch 4 (official 8e-3 at 64, longer runs)
  optim.warmup_step = 150
  optim.warmup_ratio = 0.1
  optim.milestones = (18, 21, 42, 57)  # epochs of 104 steps: halve at steps 1872, 2184, 4368, 5928

  roadscene = f'{SHARED_DATA}/roadscene'
  train = data_presets.loader_config()
  train.worker_count = 1
  train.sources.roadscene = data_presets.aligned_pairs_source('train', roadscene, 1, True)
  train.sources.roadscene_pseudo = data_presets.aligned_pairs_source('train', roadscene, 1, True)
  train.sources.roadscene_pseudo.update(pseudo_thermal=True, name='roadscene_pseudo')
  train.sources.metu_visible = data_presets.image_folder_source(
      f'{SHARED_DATA}/metu_vistir_samples', include='*/*/visible/*')
  val = data_presets.loader_config()
  val.seed = 0
  val.worker_count = 0
  val.sources.roadscene = data_presets.aligned_pairs_source('train', roadscene, 1, False)
  for split in (train, val):
    for source in split.sources.values():
      source.resize = SIZE
  config.data = ml_collections.ConfigDict({'train': train, 'val': val})
  config.eval.kind = 'homography'
  config.eval.every_steps = 400
  config.eval.max_pairs = 24
  config.eval.num_pictures = 2
  return config
