import sys

from xoftr_jax import cli

sys.exit(cli.run())
