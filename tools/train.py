"""Trains XoFTR (MIM pretraining or matching fine-tuning).

    xoftr-jax train --config xoftr_tiny_roadscene --workdir runs/roadscene
    python train.py --config configs/cpu_smoke.py --workdir /tmp/run
    python train.py --config configs/finetune_pairs.py --workdir runs/pairs \\
        --config.batch_size=16 --config.data.train.sources.roadscene.root=/data/roadscene

`xoftr-jax train` (this module, installed as xoftr_jax.tools.train) and the
checkout's `python train.py` are the same program. `--config` takes a config
file's path or the name of a config that ships with the package (configs/,
installed as xoftr_jax.configs: cpu_smoke, xoftr_tiny_roadscene, ...), each
with an optional `:ARG` (`xoftr_tiny_general:scratch`). Training needs the
`[train]` extra (`pip install 'xoftr-jax[train]'`).

Any config value can be overridden on the command line (`--config.a.b=v`). The
run resumes by itself from the latest checkpoint in --workdir. Started as one
of several processes (SLURM, Open MPI, multi-host TPU, or JAX_COORDINATOR_ADDRESS
+ JAX_NUM_PROCESSES + JAX_PROCESS_ID), it calls `jax.distributed.initialize()`
and trains on all devices of all hosts.

Every failure (a bad flag or config value, a missing data root, a workdir that
is a file, a missing [train] extra, ...) is one line `error: ...` on stderr and
exit status 2; `--debug` shows the traceback instead.
"""
import importlib.util
import os
import pathlib
import re
import sys
import traceback

from absl import app, flags, logging
from ml_collections import config_flags

from xoftr_jax import cli, config_utils, runtime

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Run config: a .py file, or the name '
                                          'of a packaged config (xoftr_jax.configs), each with '
                                          'an optional :ARG.', lock_config=True)
_WORKDIR = flags.DEFINE_string('workdir', None, 'Directory for checkpoints and TensorBoard logs.')
_DEBUG = flags.DEFINE_bool('debug', False, 'Show the traceback of an error instead of one line.')
flags.mark_flags_as_required(['config', 'workdir'])

def _fail(error: BaseException, debug: bool):
  if debug:
    traceback.print_exc()
  hint = '' if debug or isinstance(error, cli.UsageError) else ' (--debug shows the traceback)'
  print(cli.one_line(error) + hint, file=sys.stderr)
  sys.exit(2)


def packaged_configs() -> list[str]:
  """The names of the run configs installed as xoftr_jax.configs (files with get_config)."""
  folder = pathlib.Path(importlib.util.find_spec('xoftr_jax.configs').origin).parent
  return sorted(p.stem for p in folder.glob('*.py') if 'def get_config' in p.read_text())


def resolve_config(value: str) -> str:
  """`--config` as a file path for absl: a packaged config name (`NAME[:ARG]`, no `/`, no
  `.py`) becomes its installed file; anything else is returned as given."""
  name, sep, arg = value.partition(':')
  if '/' in name or name.endswith('.py') or pathlib.Path(name).exists():
    if not pathlib.Path(name).is_file():
      raise cli.UsageError(f'--config {value}: no such config file')
    return value
  if name not in packaged_configs():
    raise cli.UsageError(f'--config {value}: not a config file nor a packaged config name '
                         f"({', '.join(packaged_configs())})")
  return importlib.util.find_spec(f'xoftr_jax.configs.{name}').origin + sep + arg


def _config_values(argv: list[str]):
  """(index in argv, prefix, value) of every `--config=VALUE` / `--config VALUE`."""
  for i, item in enumerate(argv):
    if item.startswith('--config='):
      yield i, '--config=', item[len('--config='):]
    elif item == '--config' and i + 1 < len(argv):
      yield i + 1, '', argv[i + 1]


def _resolve_config_flag(argv: list[str]) -> list[str]:
  """argv with `--config NAME` / `--config=NAME` resolved (`resolve_config`)."""
  out = list(argv)
  for i, prefix, value in _config_values(argv):
    out[i] = prefix + resolve_config(value)
  return out


def _parse_flags(argv):
  """absl's flag parsing (the config file is loaded here), its errors on one line."""
  try:
    return flags.FLAGS(_resolve_config_flag(argv))
  except cli.UsageError as e:
    _fail(e, '--debug' in argv)
  except flags.Error as e:
    _fail(cli.UsageError(_flag_error(str(e))), '--debug' in argv)
  except (AttributeError, KeyError) as e:  # --config.a.b=v naming a key the config lacks
    _fail(_unknown_override(argv) or e, '--debug' in argv)
  except Exception as e:  # pylint: disable=broad-except  (a broken config file)
    _fail(e, '--debug' in argv)


def _unknown_override(argv: list[str]) -> cli.UsageError | None:
  """The first `--config.a.b=v` (or `-config.`, `--noconfig.`, as ml_collections accepts)
  whose key the loaded config (the last `--config`) lacks, if any. Indexed keys
  (`a[0]`) are left to ml_collections' own error."""
  values = [value for _, _, value in _config_values(argv)]
  try:
    config = config_utils.load_config(resolve_config(values[-1]))
  except Exception:  # pylint: disable=broad-except  (reported by absl's own error instead)
    return None
  for item in argv:
    override = re.match(r'-{1,2}(?:no)?config\.([^=\[]+)(=|$)', item)
    if override:
      key = override.group(1)
      if not config_utils.has_key(config, key):
        parent, _, leaf = key.rpartition('.')
        return cli.UsageError(f'--config.{key}: config{"." * bool(parent)}{parent} has no key '
                              f'{leaf!r}')
  return None


def _flag_error(message: str) -> str:
  """absl's flag error, without the traceback ml_collections embeds when a config file's
  get_config raised: 'flag --config=F: ...Traceback...ValueError: why' -> '--config F: why'."""
  lines = [line.strip() for line in message.splitlines() if line.strip()]
  if 'Traceback (most recent call last):' not in lines:
    return message
  head = lines[0].split(': ')[0].replace('flag --config=', '--config ')
  return f'{head}: {lines[-1]}'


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


def _train(argv):
  try:
    if len(argv) > 1:
      raise cli.UsageError(f'unexpected arguments: {argv[1:]}')
    cli.require_train_extra('training')
    missing = [k for k in ('objective', 'data', 'optim') if k not in _CONFIG.value]
    if missing:  # a model or data-preset config (xoftr_tiny, data_presets): no recipe to run
      raise cli.UsageError(f'--config {flags.FLAGS["config"].config_filename}: not a training '
                           f"config (it has no {', '.join(missing)}); training configs build on "
                           'training_common.add_training_fields, e.g. cpu_smoke, '
                           'xoftr_tiny_roadscene')
    _check_workdir(_WORKDIR.value)
    logging.set_verbosity(logging.WARNING)  # orbax is chatty at INFO
    from xoftr_jax import distributed  # pylint: disable=g-import-not-at-top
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


def main(argv=None, prog: str = 'xoftr-jax train') -> int:
  """Trains with the flags `argv` (default sys.argv[1:]); exits (absl's app.run). `-h` /
  `--help` print this docstring and the flags and return 0."""
  argv = sys.argv[1:] if argv is None else list(argv)
  if '-h' in argv or '--help' in argv:
    print(f'usage: {prog} --config CONFIG --workdir DIR [--config.KEY=VALUE ...] [--debug]\n')
    listing = flags.FLAGS.module_help(sys.modules[__name__]).strip().splitlines()[1:]
    print(__doc__.strip() + '\n\nflags:\n' + '\n'.join(listing))   # without the module line
    return 0
  app.run(_train, argv=[prog, *argv], flags_parser=_parse_flags)
  return 0


if __name__ == '__main__':
  runtime.reexec_with_hugepage_malloc()
  cli.default_compilation_cache()
  sys.exit(main(prog='python -m xoftr_jax.tools.train'))
