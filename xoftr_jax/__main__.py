import sys

from xoftr_jax import cli

sys.exit(cli.console_main())
