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
"""
import argparse
import json
import pathlib
import sys

import jax
import ml_collections

from xoftr_jax import checkpoint, config_utils, model as model_lib, pretrained, training

# The parts of a run's config that describe the model for inference.
MODEL_KEYS = ('model', 'loss', 'preprocess')


def run_config(workdir: pathlib.Path) -> ml_collections.ConfigDict:
  path = workdir / 'config.json'
  if not path.is_file():
    raise FileNotFoundError(f'{workdir} has no config.json: not a train.py run directory')
  config = json.loads(path.read_text())
  return config_utils.on_defaults({k: config[k] for k in MODEL_KEYS if k in config})


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('input', help='official .ckpt (torch zip format) or a train.py run directory')
  parser.add_argument('output', help='output .npz')
  parser.add_argument('--config', help='official .ckpt: config name in configs/ or path '
                      '(default xoftr_default); a run brings its own')
  parser.add_argument('--step', type=int, help='run directory: this checkpoint step (default: latest)')
  parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                      help='store this config value with the weights (repeatable), '
                      'e.g. model.match_coarse.border_rm=0')
  args = parser.parse_args(argv)
  if not args.output.endswith('.npz'):
    parser.error('the output file must end in .npz')
  source = pathlib.Path(args.input)
  try:
    overrides = dict(config_utils.parse_override(item) for item in args.set)
  except ValueError as e:
    parser.error(str(e))
  try:
    if source.is_dir():
      if args.config:
        parser.error('a run directory brings its own config; drop --config')
      config = config_utils.apply_overrides(run_config(source), overrides)
      raw, step = training.read_run_variables(source, args.step)
      template = model_lib.variable_shapes(model_lib.build(config))
      variables = checkpoint.check_against(raw, template, f'{source} step {step}')
      print(f'{source}: step {step}')
    else:
      config = config_utils.apply_overrides(
          config_utils.load_config(args.config or 'xoftr_default'), overrides)
      variables = checkpoint.read_weights(source, model_lib.variable_shapes(model_lib.build(config)))
  except (checkpoint.CheckpointError, FileNotFoundError, ValueError) as e:
    print(f'error: {e}', file=sys.stderr)
    return 1
  checkpoint.save(args.output, variables, config)
  n = sum(v.size for v in jax.tree.leaves(variables))
  print(f'wrote {args.output}: {n:,} values, SHA-256 {pretrained.sha256(args.output)}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
