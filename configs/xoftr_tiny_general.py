"""The tiny XoFTR on a broad family of geometry (issue #14): fine-tuned or from scratch.

Stage 1 (`configs/xoftr_tiny_roadscene.py`, 7000 steps, the shipped file)
learned one geometry, the paper's centred random homography, and could not
match an image with itself (docs/model_card.md). These recipes train on:
* geometry from a mixture of families (`_geometry`): identity, near identity,
  the paper's centred family, perspective anchored at the image origin, zoom
  at any position (a narrower or wider thermal field of view), and
  translations up to 30% of the image;
* photometric changes on both images (gamma, contrast, blur, noise) and
  white-hot/black-hot inversion of the thermal side;
* negatives: a share of pairs have an unrelated or featureless image1 and no
  correspondence, with a focal negative loss on cells without a correspondence
  (`loss.coarse_unmatched_weight`, not official) so the confidence of such
  cells is trained down;
* the sources of stage 1 (RoadScene TRAIN real pairs, RoadScene TRAIN and
  METU-VisTIR visible images rendered pseudo-thermal) plus the METU-VisTIR
  thermal images against themselves. The RoadScene test split is never read.

Variants (`--config configs/xoftr_tiny_general.py:<variant>`, `VARIANTS`):
* broad, conservative: 1100 steps fine-tuned from the shipped file. Both fixed
  the self, identity and negative pairs and both lost stage 1's accuracy on the
  paper's family within 100 steps, while the same fine-tuning on stage 1's own
  data keeps it (docs/model_card.md, "Stage 2"): not shipped.
* scratch: the broad family from random weights with stage 1's schedule
  (7000 steps, lr 1e-3 at batch 4), so correspondence is learned with no
  displacement prior to unlearn;
* mim: the same from the last step of the MIM pretraining run
  (configs/xoftr_tiny_mim.py, workdir `MIM_RUN`): the paper's ablation is
  'mim' against 'scratch' at equal steps;
* mim_zoom: the next phase of 'mim', from its step 4000 (`MIM_ARM`): more and
  milder zooms, more negatives, a constant lr (3000 steps).
* small_mim: the capacity arm: 'mim' with `configs/xoftr_small.py`'s widths (4.5x the
  parameters) from the small MIM run (`configs/xoftr_tiny_mim.py:small`, workdir
  `MIM_RUN_SMALL`): the same data, schedule and steps as 'mim', so the two arms differ
  in width only (docs/model_card.md: the tiny arm's loss stopped falling and its zoomed
  view stayed at chance under twice the zoom share).
* small_hard: the shipped default fine-tuned on the cases an independent check found it
  fails (docs/model_card.md, "Known limits"): rotations up to 50 degrees, milder zooms,
  crop pairs (overlapping crops as positives, disjoint crops of one scene as hard
  negatives); 2000 steps at the shipped step's lr.

  python train.py --config configs/xoftr_tiny_general.py:scratch --workdir runs/general_scratch
  python train.py --config configs/xoftr_tiny_mim.py --workdir runs/mim_tiny
  python train.py --config configs/xoftr_tiny_general.py:mim --workdir runs/general_mim
  python train.py --config configs/xoftr_tiny_general.py:mim_zoom --workdir runs/general_zoom
  python train.py --config configs/xoftr_tiny_mim.py:small --workdir runs/mim_small
  python train.py --config configs/xoftr_tiny_general.py:small_mim --workdir runs/general_small
  python train.py --config configs/xoftr_tiny_general.py:small_hard --workdir runs/general_hard
  python tools/convert_weights.py runs/general_scratch general.npz \\
      --set preprocess.pad_square=True --set model.match_coarse.border_rm=0 \\
      --set model.fine.thr=0.05

The shipped default (xoftr_jax/weights/xoftr_small_general.npz) is 'small_mim' at
step 6000, with the inference settings chosen on the train split (docs/model_card.md):

  python tools/convert_weights.py runs/general_small xoftr_small_general.npz --step 6000 \\
      --set preprocess.pad_square=True --set model.match_coarse.border_rm=0 \\
      --set model.fine.thr=0.2 --set model.fine.pair_thr=0.5 \\
      --set model.fine.pair_min_matches=20
"""
import ml_collections

from xoftr_jax.configs import data_presets, training_common, xoftr_small, xoftr_tiny_roadscene

SHARED_DATA = xoftr_tiny_roadscene.SHARED_DATA
SIZE = xoftr_tiny_roadscene.SIZE
_NO_ROTATION = dict(rotation_deg=(0.0, 0.0))


def _geometry(paper: float, zoom: tuple[float, float], mild_zoom: float = 0.0,
              rotation: float = 0.0) -> dict:
  """The mixture of homography families: `paper` is the weight of stage 1's family;
  `mild_zoom` > 0 adds two families of that weight each: a 1.15-1.65x zoomed crop of
  image0 and its inverse (a wider view), rotated up to 12 degrees, with little perspective;
  `rotation` > 0 adds in-plane rotations up to 50 degrees about a point near the centre.
  Weights are relative (the sampler normalises them)."""
  rest = (1.0 - paper) / 0.8
  mild = dict(log_scale=True, perspective=(-0.04, 0.04), rotation_deg=(-12.0, 12.0),
              anchor0=(0.25, 0.75), anchor1=(0.3, 0.7))
  return {
      'identity': dict(weight=0.12 * rest, scale=(1.0, 1.0), perspective=(0.0, 0.0),
                       **_NO_ROTATION),
      'near_identity': dict(weight=0.12 * rest, scale=(0.93, 1.07), perspective=(-0.03, 0.03),
                            rotation_deg=(-4.0, 4.0), shift=(-0.04, 0.04)),
      'centred': dict(weight=paper),
      'origin_perspective': dict(weight=0.14 * rest, perspective_at='origin'),
      'zoom': dict(weight=0.24 * rest, scale=zoom, log_scale=True, perspective=(-0.08, 0.08),
                   anchor0=(0.2, 0.8), anchor1=(0.3, 0.7)),
      'translation': dict(weight=0.18 * rest, scale=(0.9, 1.1), perspective=(-0.05, 0.05),
                          rotation_deg=(-8.0, 8.0), shift=(-0.3, 0.3)),
      **({'zoom_in': dict(weight=mild_zoom, scale=(1.15, 1.65), **mild),
          'zoom_out': dict(weight=mild_zoom, scale=(1 / 1.65, 1 / 1.15), **mild)}
         if mild_zoom else {}),
      **({'rotation': dict(weight=rotation, scale=(0.85, 1.15), log_scale=True,
                           perspective=(-0.04, 0.04), rotation_deg=(-50.0, 50.0),
                           anchor0=(0.35, 0.65), anchor1=(0.35, 0.65))}
         if rotation else {}),
  }


# The recipes. `init`: 'stage1' (the shipped file, 1100 steps at a fine-tuning
# lr) or 'scratch' (random weights, stage 1's schedule and length).
# * broad: the first run (paper family 20%, zoom 0.5-2x, 8% negatives,
#   unmatched weight 4, lr 5e-4 at batch 4);
# * conservative: the model card's next ablations at once: paper family 40%,
#   zoom 0.7-1.4x (no one-to-four cells), 4% negatives, unmatched weight 1,
#   inversion 15%, lr 2e-4 at batch 4;
# * scratch: paper family 40%, zoom 0.5-2x, 5% negatives, unmatched weight 1,
#   inversion 30%, from random weights.
VARIANTS = {
    'broad': dict(init='stage1', paper=0.2, zoom=(0.5, 2.0), negative_prob=0.08,
                  thermal_invert_prob=0.3, unmatched_weight=4.0, canonical_lr=8e-3),
    'conservative': dict(init='stage1', paper=0.4, zoom=(0.7, 1.4), negative_prob=0.04,
                         thermal_invert_prob=0.15, unmatched_weight=1.0, canonical_lr=3.2e-3),
    'scratch': dict(init='scratch', paper=0.4, zoom=(0.5, 2.0), negative_prob=0.05,
                    thermal_invert_prob=0.3, unmatched_weight=1.0, canonical_lr=1.6e-2),
}
# The MIM arm of the paper's ablation: 'scratch' from the MIM run's last step.
VARIANTS['mim'] = dict(VARIANTS['scratch'], init='mim')
MIM_RUN = 'runs/mim_tiny'              # configs/xoftr_tiny_mim.py's workdir
# The next phase of the 'mim' arm, from its step 4000, the one kept (docs/model_card.md: at
# 4800, in a workdir since lost, the zoomed view and the negatives were still at chance):
# milder zooms added (1.15-1.65x both ways, as much again as the zoom family: the zoom share
# from 18% to 31%, the paper's family from 40% to 34%; validation draws from the same
# mixture), negatives 5% -> 12% with unmatched weight 2, and a constant lr at the arm's lr at
# step 4000 (1/4 of its peak: 2.5e-4 at batch 4) after a 100-step warm-up (the AdamW moments
# start again at zero).
VARIANTS['mim_zoom'] = dict(VARIANTS['mim'], init='mim_arm', mild_zoom=0.09,
                            negative_prob=0.12, unmatched_weight=2.0, canonical_lr=4e-3)
MIM_ARM = 'training_state/general_mim'  # the 'mim' arm's kept checkpoint: its step 4000
# The capacity arm: 'mim' at the small widths, from the small MIM run.
VARIANTS['small_mim'] = dict(VARIANTS['mim'], model='small')
MIM_RUN_SMALL = 'runs/mim_small'       # configs/xoftr_tiny_mim.py:small's workdir
# The hard arm: the shipped default fine-tuned on what an independent check found it fails
# (docs/model_card.md, "Known limits"): rotations up to 50 degrees (family weight 0.2: 15% of
# the warped pairs), milder zooms both ways, negatives raised to 15%; and 30% of all pairs,
# drawn apart from the negatives, shown as two crops of one size at native resolution
# (sources.crop_pair): overlapping crops (a translation of up to 60% of their length) for a
# positive, and for 80% of the cropped negatives two disjoint crops of one scene (the halves
# that passed the gate), so the crop layout tells nothing of the class. A constant lr at the
# shipped step's (1.25e-4 at batch 4) after a 100-step warm-up, 2000 steps, new draws.
VARIANTS['small_hard'] = dict(VARIANTS['small_mim'], init='shipped', mild_zoom=0.05,
                              rotation=0.2, negative_prob=0.15, crop_prob=0.3,
                              same_scene_share=0.8, canonical_lr=2e-3)
SHIPPED = 'xoftr_jax/weights/xoftr_small_general.npz'


def get_config(variant: str = 'broad'):
  if variant not in VARIANTS:
    raise ValueError(f'unknown variant {variant!r} of xoftr_tiny_general; '
                     f'choose one of {sorted(VARIANTS)}')
  v = VARIANTS[variant]
  geometry = _geometry(v['paper'], v['zoom'], v.get('mild_zoom', 0.0), v.get('rotation', 0.0))
  augment = dict(geometry=geometry, photometric=True,
                 thermal_invert_prob=v['thermal_invert_prob'], negative_prob=v['negative_prob'],
                 crop_prob=v.get('crop_prob', 0.0),
                 same_scene_share=v.get('same_scene_share', 0.0))
  config = xoftr_tiny_roadscene.get_config()
  small = v.get('model') == 'small'
  if small:
    xoftr_small.widen(config.model)
  config.seed = 1
  config.loss.coarse_unmatched_weight = v['unmatched_weight']
  optim = config.optim
  optim.canonical_lr = v['canonical_lr']   # true lr = canonical * batch 4 / 64
  if v['init'] == 'stage1':
    # Stage 1's last step: the shipped file (bit-identical to runs/tiny's step 7000).
    config.init_from = 'xoftr_jax/weights/xoftr_tiny_roadscene.npz'
    config.total_steps = 1100
    optim.warmup_step = 100
    optim.milestones = (5, 8)          # epochs of 123 steps: halve at steps 615 and 984
  elif v['init'] == 'mim':
    config.init_from = MIM_RUN_SMALL if small else MIM_RUN
    config.init_dont_load = training_common.FROM_MIM_DONT_LOAD
  elif v['init'] == 'mim_arm':
    config.init_from = MIM_ARM
    config.seed, config.total_steps = 2, 3000
    optim.warmup_step, optim.milestones = 100, ()
  elif v['init'] == 'shipped':
    config.init_from = SHIPPED
    config.seed, config.total_steps = 3, 2000
    optim.warmup_step, optim.milestones = 100, ()
  # 'scratch' and 'mim' keep stage 1's length, warm-up (150 steps) and milestones (18, 21, 42, 57),
  # epochs of 123 steps here: halve at steps 2214, 2583 and 5166.

  train = config.data.train
  train.seed = {'mim_arm': 68, 'shipped': 69}.get(v['init'], 67)   # new draws for a next phase
  train.sources.metu_thermal = data_presets.image_folder_source(
      f'{SHARED_DATA}/metu_vistir_samples', include='*/*/thermal/*')
  train.sources.metu_thermal.update(augment=None, name='metu_thermal', resize=SIZE)
  for source in train.sources.values():
    source.update(augment)
  for source in config.data.val.sources.values():
    source.geometry = geometry
  return config
