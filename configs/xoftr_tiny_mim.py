"""The paper's stage 1 for the tiny model (and the wider small one): MIM pretraining on
the RoadScene TRAIN pairs.

Issue #14 asks whether masked image modeling helps the shipped weights, as the
paper's ablation says it helps the official model. This is the pretraining
half of that ablation, at the scale of the shipped recipe
(`configs/xoftr_tiny_roadscene.py`: tiny model, 320 px, square padded):
* data: the 171 aligned visible/infrared pairs of the RoadScene train split
  (the test split is never read), either modality first. The official run uses
  KAIST at 640 px with 64-px patches; at 320 px, 32-px patches keep the same
  10 x 10 patch grid. Mask ratio 0.5 and margins as official;
* optimiser as the official pretrain.py, its lr and schedule scaled to this
  run: lr 2.5e-4 at batch 4 (official 4e-3 canonical at 64), warm-up 150 steps
  in steps (`warmup_scaling='none'`: the official scaling by the batch would
  give 20,000 steps), halved after the epochs listed (epochs of 42 steps).

The ablation (docs/model_card.md, "MIM pretraining"): the broad-family recipe
from this run's last step and from scratch, compared at equal steps on the
train split (configs/xoftr_tiny_general.py, variants 'mim' and 'scratch';
init_from is strict, the MIM-only variables are named by
`training_common.FROM_MIM_DONT_LOAD`):

  python train.py --config configs/xoftr_tiny_mim.py --workdir runs/mim_tiny
  python train.py --config configs/xoftr_tiny_general.py:mim --workdir runs/general_mim
  python train.py --config configs/xoftr_tiny_general.py:scratch --workdir runs/general_scratch

Variant 'small' (`--config configs/xoftr_tiny_mim.py:small`, workdir `runs/mim_small`):
the same recipe for `configs/xoftr_small.py`'s widths (4.5x the parameters), the start of
the capacity arm (`xoftr_tiny_general.py:small_mim`).
"""
from xoftr_jax.configs import (data_presets, training_common, xoftr_small, xoftr_tiny,
                               xoftr_tiny_roadscene)

SIZE = xoftr_tiny_roadscene.SIZE


MODELS = ('tiny', 'small')


def get_config(model: str = 'tiny'):
  if model not in MODELS:
    raise ValueError(f'unknown variant {model!r} of xoftr_tiny_mim; choose one of {MODELS}')
  config = xoftr_tiny.get_config()
  if model == 'small':
    xoftr_small.widen(config.model)
  training_common.add_training_fields(config, objective='pretrain')
  config.batch_size = 4
  config.total_steps = 2000
  config.log_every_steps = 25
  config.checkpoint_every_steps = 100
  optim = config.optim
  optim.canonical_lr = 4e-3                  # official pretrain.py; true lr 2.5e-4 at batch 4
  optim.warmup_step = 150
  optim.warmup_scaling = 'none'
  optim.warmup_ratio = 0.1
  optim.milestones = (12, 18, 24, 30, 36, 42)

  train = data_presets.loader_config()
  train.worker_count = 1
  train.sources.roadscene = data_presets.aligned_pairs_source(
      'train', f'{xoftr_tiny_roadscene.SHARED_DATA}/roadscene', 1, True)
  train.sources.roadscene.update(resize=SIZE, mim_patch_size=32, mim_mask_ratio=0.5)
  config.data = data_presets.ml_collections.ConfigDict({'train': train})
  config.model.pretrain_patch_size = 32      # the masks' patches (the model's reconstruction grid)
  config.eval.kind = 'none'                  # MIM: the loss and reconstructions are logged
  return config
