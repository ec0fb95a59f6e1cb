"""Trains XoFTR (MIM pretraining or matching fine-tuning).

    python train.py --config configs/cpu_smoke.py --workdir /tmp/run
    python train.py --config configs/finetune_pairs.py --workdir runs/pairs \
        --config.batch_size=16 --config.data.train.sources.roadscene.root=/data/roadscene

Any config value can be overridden on the command line (`--config.a.b=v`). The
run resumes by itself from the latest checkpoint in --workdir. Started as one
of several processes (SLURM, Open MPI, multi-host TPU, or JAX_COORDINATOR_ADDRESS
+ JAX_NUM_PROCESSES + JAX_PROCESS_ID), it calls `jax.distributed.initialize()`
and trains on all devices of all hosts.

Every failure (a bad flag or config value, a missing data root, a workdir that
is a file, ...) is one line `error: ...` on stderr and exit status 2;
`--debug` shows the traceback instead.
"""
import os
import pathlib
import sys
import traceback

from absl import app, flags, logging
from ml_collections import config_flags

from xoftr_jax import cli, distributed

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Run config file (configs/*.py).',
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string('workdir', None, 'Directory for checkpoints and TensorBoard logs.')
_DEBUG = flags.DEFINE_bool('debug', False, 'Show the traceback of an error instead of one line.')
flags.mark_flags_as_required(['config', 'workdir'])


def _fail(error: BaseException, debug: bool):
  if debug:
    traceback.print_exc()
  hint = '' if debug or isinstance(error, cli.UsageError) else ' (--debug shows the traceback)'
  print(cli.one_line(error) + hint, file=sys.stderr)
  sys.exit(2)


def _parse_flags(argv):
  """absl's flag parsing (the config file is loaded here), its errors on one line."""
  try:
    return flags.FLAGS(argv)
  except flags.Error as e:
    _fail(cli.UsageError(str(e)), '--debug' in argv)
  except Exception as e:  # pylint: disable=broad-except  (a broken config file)
    _fail(e, '--debug' in argv)


def _check_workdir(workdir: str) -> None:
  """Before any work: the workdir is a directory, or can be created as one."""
  path = pathlib.Path(workdir)
  if path.exists() and not path.is_dir():
    raise cli.UsageError(f'--workdir {workdir}: exists and is not a directory')
  existing = next(p for p in (path, *path.absolute().parents) if p.exists())
  if not existing.is_dir():
    raise cli.UsageError(f'--workdir {workdir}: {existing} is not a directory')
  if not os.access(existing, os.W_OK | os.X_OK):
    raise cli.UsageError(f'--workdir {workdir}: {existing} is not writable')


def main(argv):
  try:
    if len(argv) > 1:
      raise cli.UsageError(f'unexpected arguments: {argv[1:]}')
    _check_workdir(_WORKDIR.value)
    logging.set_verbosity(logging.WARNING)  # orbax is chatty at INFO
    distributed.maybe_initialize()
    from xoftr_jax import training  # pylint: disable=g-import-not-at-top  (after distributed init)
    # Absolute: orbax refuses a relative workdir, at the first checkpoint.
    workdir = str(pathlib.Path(_WORKDIR.value).absolute())
    result = training.train_and_evaluate(_CONFIG.value, workdir)
  except Exception as e:  # pylint: disable=broad-except  (one line, whatever failed)
    _fail(e, _DEBUG.value)
  summary = {k: v for k, v in result.items() if k not in ('state', 'history')}
  logging.info('finished: %s', summary)
  print('finished:', ', '.join(f'{k}={v:.4g}' if isinstance(v, float) else f'{k}={v}'
                              for k, v in summary.items()))


if __name__ == '__main__':
  app.run(main, flags_parser=_parse_flags)
