"""Runs the parity checks against a fixture directory of the official model's outputs.

    python tools/check_reference.py ../shared/fixtures/reference

Any directory in the same format works (other seeds, sizes, batch sizes):
every size, threshold and count is read from its files. Runs the inference
checks (`infer_*.npz`) and the training / MIM pretraining step checks
(`train_step*.npz`, `pretrain_step*.npz`) of the files present; `--suite`
selects one group. Prints one row per check (max abs error, max relative
error, pass/fail) and exits 1 on any failure. It compiles with the model's XLA
options (`runtime.compiler_options`, as the API and training) under the caller's
XLA_FLAGS: run it at XLA's default codegen. Unoptimised
(`--xla_backend_optimization_level=0`), one MIM-step gradient was measured
1.6x its tolerance off on an AMD EPYC, where the defaults give 0.16x
(xoftr_testing.reference).
"""
import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))   # xoftr_testing (not installed)
from xoftr_jax import runtime  # pylint: disable=wrong-import-position
from xoftr_testing import reference  # pylint: disable=wrong-import-position


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('fixture_dir', type=pathlib.Path)
  parser.add_argument('--suite', choices=('all', 'inference', 'training'), default='all')
  args = parser.parse_args(argv)
  if not any((args.fixture_dir / name).is_file()
             for name in ('default_config.json', 'small_config.json')):
    print(f'error: {args.fixture_dir} is not a fixture directory (no default_config.json '
          'or small_config.json)', file=sys.stderr)
    return 1
  checks = []
  options = runtime.compiler_options()   # what the API and training compile with
  if args.suite in ('all', 'inference'):
    checks += reference.inference_checks(args.fixture_dir, compiler_options=options)
  if args.suite in ('all', 'training'):
    checks += reference.training_checks(args.fixture_dir, compiler_options=options)
  if not checks:
    print(f'error: no fixture files found in {args.fixture_dir}', file=sys.stderr)
    return 1
  print(reference.format_table(checks))
  return 0 if all(c.passed for c in checks) else 1


if __name__ == '__main__':
  sys.exit(main())
