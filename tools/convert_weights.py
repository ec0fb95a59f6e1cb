"""Converts an official XoFTR checkpoint to the project's own weights file (no pickle, no torch).

    python tools/convert_weights.py weights_xoftr_640.ckpt xoftr_640.npz [--config xoftr_default]

The output `.npz` stores the Flax variables and the model config; load it with
`Matcher.from_checkpoint('xoftr_640.npz')` or `--weights xoftr_640.npz`.
"""
import argparse
import sys

import jax

from xoftr_jax import checkpoint, config_utils, model as model_lib


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('input', help='official .ckpt (torch zip format)')
  parser.add_argument('output', help='output .npz')
  parser.add_argument('--config', default='xoftr_default', help='config name in configs/ or path')
  args = parser.parse_args(argv)
  if not args.output.endswith('.npz'):
    parser.error('the output file must end in .npz')
  config = config_utils.load_config(args.config)
  try:
    variables = checkpoint.read_weights(args.input, model_lib.variable_shapes(model_lib.build(config)))
  except checkpoint.CheckpointError as e:
    print(f'error: {e}', file=sys.stderr)
    return 1
  checkpoint.save(args.output, variables, config)
  n = sum(v.size for v in jax.tree.leaves(variables))
  print(f'wrote {args.output}: {n:,} values')
  return 0


if __name__ == '__main__':
  sys.exit(main())
