"""Runs the parity checks against a fixture directory of the official model's outputs.

    python tools/check_reference.py ../shared/fixtures/reference

Any directory in the same format works (other seeds, sizes, batch sizes):
every size, threshold and count is read from its files. Prints one row per
check (max abs error, max relative error, pass/fail) and exits 1 on any
failure.
"""
import argparse
import pathlib
import sys

from xoftr_jax import reference


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('fixture_dir', type=pathlib.Path)
  args = parser.parse_args(argv)
  if not (args.fixture_dir / 'default_config.json').is_file():
    print(f'error: {args.fixture_dir} is not a fixture directory (no default_config.json)',
          file=sys.stderr)
    return 1
  checks = reference.inference_checks(args.fixture_dir)
  if not checks:
    print(f'error: no fixture files found in {args.fixture_dir}', file=sys.stderr)
    return 1
  print(reference.format_table(checks))
  return 0 if all(c.passed for c in checks) else 1


if __name__ == '__main__':
  sys.exit(main())
