"""Writes the project's own weights file (.npz: no pickle, no torch) from an official
checkpoint or from a train.py run.

    python tools/convert_weights.py weights_xoftr_640.ckpt xoftr_640.npz [--config xoftr_default]
    python tools/convert_weights.py runs/tiny tiny.npz [--step 2400] \
        [--set model.match_coarse.border_rm=0 ...]

A run directory gives its latest (or `--step`) orbax checkpoint and the model
config it was trained with (its config.json: model, loss, preprocess). The
output `.npz` stores the Flax variables and that config; load it with
`Matcher.from_checkpoint('xoftr_640.npz')` or `--weights xoftr_640.npz`. The
SHA-256 of the output is printed (the shipped weights' checksum,
xoftr_jax/pretrained.py).

`--set key=value` (repeatable) changes the stored config, for inference
settings chosen after training (e.g. the shipped weights' `border_rm`,
docs/model_card.md); a key the config lacks, or a value of the wrong type, is
an error naming the key.

Every failure is one line `error: ...` on stderr and exit status 2
(`--debug` shows the traceback); the output path is checked before anything is
read, and written whole at exactly that path.
"""
import argparse
import json
import pathlib
import sys

import jax
import ml_collections

from xoftr_jax import checkpoint, cli, config_utils, model as model_lib, pretrained

# The parts of a run's config that describe the model for inference.
MODEL_KEYS = config_utils.INFERENCE_KEYS


def run_config(workdir: pathlib.Path) -> ml_collections.ConfigDict:
  path = workdir / 'config.json'
  if not path.is_file():
    raise FileNotFoundError(f'{workdir} has no config.json: not a train.py run directory')
  if path.stat().st_size > 1 << 20:
    raise ValueError(f'{path}: over 1 MiB, not a train.py config')
  try:
    config = json.loads(path.read_text())
  except (ValueError, RecursionError) as e:
    raise ValueError(f'{path}: not JSON ({e})') from e
  if not isinstance(config, dict):
    raise ValueError(f'{path}: not a JSON object')
  try:
    return config_utils.on_defaults({k: config[k] for k in MODEL_KEYS if k in config})
  except ValueError as e:
    raise ValueError(f'{path}: {e}') from e


def _convert(args) -> None:
  source = pathlib.Path(args.input)
  if not source.exists():
    raise cli.UsageError(f'{source}: does not exist')
  cli.check_output('output', args.output, [source, args.config])
  overrides = dict(config_utils.parse_override(item) for item in args.set)
  if source.is_dir():
    if args.config:
      raise cli.UsageError('a run directory brings its own config; drop --config')
    config = config_utils.apply_overrides(run_config(source), overrides)
    cli.require_train_extra('reading a train.py run', ('orbax.checkpoint',))
    raw, step = checkpoint.read_run_variables(source, args.step)
    template = model_lib.variable_shapes(model_lib.build(config))
    variables = checkpoint.check_against(raw, template, f'{source} step {step}')
    print(f'{source}: step {step}')
  else:
    if args.step is not None:
      raise cli.UsageError('--step is for run directories')
    config = config_utils.apply_overrides(
        config_utils.load_config(args.config or 'xoftr_default'), overrides)
    variables = checkpoint.read_weights(source, model_lib.variable_shapes(model_lib.build(config)))
  checkpoint.save(args.output, variables, config)
  n = sum(v.size for v in jax.tree.leaves(variables))
  print(f'wrote {args.output}: {n:,} values, SHA-256 {pretrained.sha256(args.output)}')


def main(argv=None, prog=None) -> int:
  argv = sys.argv[1:] if argv is None else list(argv)
  parser = cli.ArgumentParser(prog=prog, description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('input', help='official .ckpt (torch zip format) or a train.py run directory')
  parser.add_argument('output', help='output .npz')
  parser.add_argument('--config', help='official .ckpt: config name in configs/ or path '
                      '(default xoftr_default); a run brings its own')
  parser.add_argument('--step', type=cli.int_flag(0, 2 ** 62),
                      help='run directory: this checkpoint step (default: latest)')
  parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                      help='store this config value with the weights (repeatable), '
                      'e.g. model.match_coarse.border_rm=0')
  parser.add_argument('--debug', action='store_true', help='show the traceback of an error')
  try:
    args = parser.parse_args(argv)
    if not args.output.endswith('.npz'):
      raise cli.UsageError(f'output {args.output}: the output file must end in .npz')
  except cli.UsageError as e:
    print(cli.one_line(e), file=sys.stderr)
    return 2
  return cli.run(_convert, args, args.debug)


if __name__ == '__main__':
  sys.exit(main())
