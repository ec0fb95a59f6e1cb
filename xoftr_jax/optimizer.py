"""The official optimisation recipe in optax: AdamW, linear warm-up, multi-step decay, clipping.

Official (train.py / pretrain.py, PL_XoFTR.configure_optimizers / optimizer_step,
src/optimizers):
* scaling = global batch size / canonical_bs (64); true lr = canonical_lr * scaling;
* the warm-up length is scaled too: `WARMUP_STEP = floor(WARMUP_STEP / scaling)`
  (the official fine-tuning, 1875 at batch 16, warms up over 7500 steps; the
  pretraining, 1250 at batch 4, over 20000). `optim.warmup_scaling` chooses:
  'official' (that rule) or 'none' (`warmup_step` steps as written, the
  project's own small-batch runs, whose schedules were set in steps);
* AdamW (betas 0.9/0.999, eps 1e-8, decoupled weight decay `adamw_decay`);
* for step < warmup: lr = base + step / warmup * (true_lr - base), with
  base = warmup_ratio * true_lr; afterwards MultiStepLR at EPOCH milestones with
  `gamma`. The official warm-up writes the rate into the optimiser and the
  (chainable) MultiStepLR only multiplies what it finds, so after warm-up the
  rate stays at the LAST warm-up value (true_lr * (1 - (1 - ratio) / warmup))
  times gamma per passed milestone; reproduced here;
* gradient-norm clipping at `gradient_clipping` (Lightning's clip_grad_norm_ adds
  1e-6 to the norm in the clip factor; optax does not — a relative difference
  below 1e-6 on clipped steps).
"""
import math
from typing import Optional

import jax.numpy as jnp
import ml_collections
import optax

from xoftr_jax import config_utils


def true_learning_rate(optim: ml_collections.ConfigDict, global_batch_size: int) -> float:
  return optim.canonical_lr * global_batch_size / optim.canonical_bs


def warmup_steps(optim: ml_collections.ConfigDict, global_batch_size: int) -> int:
  """Warm-up length in steps: `optim.warmup_step`, scaled by the batch if 'official'."""
  scaling = optim.get('warmup_scaling', 'none')
  config_utils.check_value('optim.warmup_scaling', scaling)
  if scaling == 'official':   # train.py: math.floor(WARMUP_STEP / (TRUE_BATCH_SIZE / CANONICAL_BS))
    return math.floor(optim.warmup_step / (global_batch_size / optim.canonical_bs))
  return int(optim.warmup_step)


def learning_rate_schedule(optim: ml_collections.ConfigDict, true_lr: float,
                           steps_per_epoch: int, warmup: Optional[int] = None) -> optax.Schedule:
  """lr as a function of the global step (see the module docstring).

  `warmup`: the warm-up length in steps (`warmup_steps`); None: `optim.warmup_step`.
  """
  warmup = int(optim.warmup_step) if warmup is None else int(warmup)
  base = optim.warmup_ratio * true_lr
  after = base + (warmup - 1) / warmup * (true_lr - base) if warmup > 0 else true_lr
  milestones = jnp.asarray(sorted(optim.milestones), jnp.int32)

  def schedule(step):
    step = jnp.asarray(step)
    epoch = step // steps_per_epoch
    decay = optim.gamma ** jnp.sum(milestones <= epoch)
    warm = base + step / max(warmup, 1) * (true_lr - base)
    return jnp.where(step < warmup, warm, after * decay)

  return schedule


def build_optimizer(optim: ml_collections.ConfigDict, global_batch_size: int,
                    steps_per_epoch: int):
  """-> (optax transformation, lr schedule) for `config.optim`."""
  config_utils.check_value('optim.name', optim.name)
  schedule = learning_rate_schedule(optim, true_learning_rate(optim, global_batch_size),
                                    steps_per_epoch, warmup_steps(optim, global_batch_size))
  tx = optax.chain(
      optax.clip_by_global_norm(optim.gradient_clipping),
      optax.adamw(schedule, b1=0.9, b2=0.999, eps=1e-8, weight_decay=optim.weight_decay))
  return tx, schedule
