"""Stage 2 of the shipped weights: the tiny XoFTR fine-tuned on a broad family of geometry.

Stage 1 (`configs/xoftr_tiny_roadscene.py`, 7000 steps) learned one geometry,
the paper's centred random homography, and could not match an image with
itself (docs/model_card.md, "Why stage 1 failed"). This stage starts from its
run and trains on:
* geometry from a mixture of families (`GEOMETRY`): identity, near identity,
  the paper's centred family, perspective anchored at the image origin, zoom
  0.5-2x at any position (a narrower or wider thermal field of view), and
  translations up to 30% of the image;
* photometric changes on both images (gamma, contrast, blur, noise) and
  white-hot/black-hot inversion of the thermal side;
* negatives: 8% of pairs have an unrelated or featureless image1 and no
  correspondence, with a focal negative loss on cells without a correspondence
  (`loss.coarse_unmatched_weight`, not official) so the confidence of such
  cells is trained down;
* the sources of stage 1 (RoadScene TRAIN real pairs, RoadScene TRAIN and
  METU-VisTIR visible images rendered pseudo-thermal) plus the METU-VisTIR
  thermal images against themselves. The RoadScene test split is never read.

  python train.py --config configs/xoftr_tiny_general.py --workdir runs/general
  python tools/convert_weights.py runs/general general.npz \\
      --set preprocess.pad_square=True --set model.match_coarse.border_rm=0 \\
      --set model.fine.thr=0.05

Status (docs/model_card.md, "Stage 2"): run to step 1100 once; it fixed the
self, identity and negative pairs but lost most of stage 1's accuracy on the
paper's family and its confidences collapsed, so it is NOT shipped. Resume with
a larger `total_steps` only after the ablations listed there.
"""
import ml_collections

from xoftr_jax.configs import data_presets, xoftr_tiny_roadscene

SHARED_DATA = xoftr_tiny_roadscene.SHARED_DATA
SIZE = xoftr_tiny_roadscene.SIZE
_NO_ROTATION = dict(rotation_deg=(0.0, 0.0))
GEOMETRY = {
    'identity': dict(weight=0.12, scale=(1.0, 1.0), perspective=(0.0, 0.0), **_NO_ROTATION),
    'near_identity': dict(weight=0.12, scale=(0.93, 1.07), perspective=(-0.03, 0.03),
                          rotation_deg=(-4.0, 4.0), shift=(-0.04, 0.04)),
    'centred': dict(weight=0.2),
    'origin_perspective': dict(weight=0.14, perspective_at='origin'),
    'zoom': dict(weight=0.24, scale=(0.5, 2.0), log_scale=True, perspective=(-0.08, 0.08),
                 anchor0=(0.2, 0.8), anchor1=(0.3, 0.7)),
    'translation': dict(weight=0.18, scale=(0.9, 1.1), perspective=(-0.05, 0.05),
                        rotation_deg=(-8.0, 8.0), shift=(-0.3, 0.3)),
}
AUGMENT = dict(geometry=GEOMETRY, photometric=True, thermal_invert_prob=0.3, negative_prob=0.08)


def get_config():
  config = xoftr_tiny_roadscene.get_config()
  # Stage 1's last step: the shipped file (bit-identical to runs/tiny's step 7000).
  config.init_from = 'xoftr_jax/weights/xoftr_tiny_roadscene.npz'
  config.total_steps = 1100
  config.seed = 1
  config.loss.coarse_unmatched_weight = 4.0
  optim = config.optim
  optim.canonical_lr = 8e-3            # true lr 5e-4 at batch 4, half of stage 1's start
  optim.warmup_step = 100
  optim.warmup_ratio = 0.1
  optim.milestones = (5, 8)            # epochs of 123 steps: halve at steps 615 and 984

  train = config.data.train
  train.seed = 67
  train.sources.metu_thermal = data_presets.image_folder_source(
      f'{SHARED_DATA}/metu_vistir_samples', include='*/*/thermal/*')
  train.sources.metu_thermal.update(augment=None, name='metu_thermal', resize=SIZE)
  for source in train.sources.values():
    source.update(AUGMENT)
  for source in config.data.val.sources.values():
    source.geometry = GEOMETRY
  return config
