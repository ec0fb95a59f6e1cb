import sys

from xoftr_jax.cli import main

sys.exit(main())
