"""Trains XoFTR (MIM pretraining or matching fine-tuning).

    python train.py --config configs/cpu_smoke.py --workdir /tmp/run
    python train.py --config configs/finetune_pairs.py --workdir runs/pairs \
        --config.batch_size=16 --config.data.train.sources.roadscene.root=/data/roadscene

Any config value can be overridden on the command line (`--config.a.b=v`). The
run resumes by itself from the latest checkpoint in --workdir. Started as one
of several processes (SLURM, Open MPI, multi-host TPU, or JAX_COORDINATOR_ADDRESS
+ JAX_NUM_PROCESSES + JAX_PROCESS_ID), it calls `jax.distributed.initialize()`
and trains on all devices of all hosts.
"""
from absl import app, flags, logging
from ml_collections import config_flags

from xoftr_jax import distributed

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Run config file (configs/*.py).',
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string('workdir', None, 'Directory for checkpoints and TensorBoard logs.')
flags.mark_flags_as_required(['config', 'workdir'])


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  logging.set_verbosity(logging.WARNING)  # orbax is chatty at INFO
  distributed.maybe_initialize()
  from xoftr_jax import training  # pylint: disable=g-import-not-at-top  (after distributed init)
  result = training.train_and_evaluate(_CONFIG.value, _WORKDIR.value)
  summary = {k: v for k, v in result.items() if k not in ('state', 'history')}
  logging.info('finished: %s', summary)
  print('finished:', ', '.join(f'{k}={v:.4g}' if isinstance(v, float) else f'{k}={v}'
                              for k, v in summary.items()))


if __name__ == '__main__':
  app.run(main)
