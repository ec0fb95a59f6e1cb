"""Training fields shared by the run configs (train.py); official values by default."""
import ml_collections

# init_dont_load for fine-tuning from MIM pretraining (a MIM run, or the official
# XoFTR_Pretrain .ckpt): the matching heads are not in the MIM model (they keep
# their initialisation) and its mask tokens and reconstruction head are not in
# the matcher (dropped). Everything else must load, with its shape.
FROM_MIM_DONT_LOAD = ('params/coarse_matching/.*', 'params/fine_matching/.*',
                      'params/mask_token_[cmf]', 'params/out_proj/.*')


def add_training_fields(config: ml_collections.ConfigDict, objective: str) -> ml_collections.ConfigDict:
  """Adds `objective`, `optim`, the loop/checkpoint/eval settings to a model config."""
  config.objective = objective          # 'matching' (fine-tuning) | 'pretrain' (MIM)
  config.seed = 66                      # official TRAINER.SEED
  config.batch_size = 16                # GLOBAL batch (official: 2 per GPU x 8 GPUs)
  config.num_epochs = 30
  config.total_steps = 0                # > 0 stops there instead (smoke runs, benchmarks)
  config.init_from = ''                 # orbax workdir / .npz / official .ckpt to start from
  # Regular expressions of '/'-joined variable paths ('params/coarse_matching/.*')
  # that init_from does not load: kept at their initialisation (model) or dropped
  # (file). Every other variable missing, extra or mis-shaped is an error.
  config.init_dont_load = ()

  optim = config.optim = ml_collections.ConfigDict()
  optim.name = 'adamw'
  optim.canonical_lr = 6e-3             # official defaults (run configs override)
  optim.canonical_bs = 64               # lr = canonical_lr * batch_size / canonical_bs
  optim.weight_decay = 0.1
  optim.warmup_step = 4800
  # 'official': warmup_step is scaled by the batch as train.py/pretrain.py do,
  # floor(warmup_step / (batch_size / canonical_bs)) (the official-recipe
  # configs); 'none': warmup_step steps as written (this project's own
  # small-batch runs, whose schedules were set in steps, keep them exactly).
  optim.warmup_scaling = 'none'
  optim.warmup_ratio = 0.0
  optim.milestones = (3, 6, 9, 12)      # epochs
  optim.gamma = 0.5
  optim.gradient_clipping = 0.5

  # Training step precision: 'auto' (bfloat16 operands of the dense layers and
  # convolutions on GPU/TPU, float32 on CPU), 'float32' or 'bfloat16'.
  # Parameters, gradients, the optimiser, BatchNorm statistics, softmaxes and
  # the losses stay float32. The float32 products follow model.matmul_precision
  # ('highest' = true float32; 'default' lets GPUs use TF32 and TPUs bf16 passes).
  config.train_precision = ml_collections.ConfigDict()
  config.train_precision.compute_dtype = 'auto'

  config.log_every_steps = 100
  config.checkpoint_every_steps = 1000
  config.keep_checkpoints = 3           # the last N (plus the best by eval.best_metric)
  config.eval = ml_collections.ConfigDict()
  config.eval.kind = 'none'             # 'pose' | 'homography' | 'none'
  config.eval.every_steps = 0           # 0: once per epoch
  config.eval.max_pairs = 0             # 0: all
  config.eval.best_metric = ''
  config.eval.ransac_threshold = 3.0    # px for homography; pose uses the official 1.5
  config.eval.num_pictures = 2          # match pictures written to TensorBoard
  config.eval.batch_size = 4            # pairs per forward on each process (over its devices)
  config.eval.bucket = 64               # unpadded images padded to sides rounded up to this (0: none)
  return config
