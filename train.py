"""Trains XoFTR: the checkout's name for `xoftr-jax train` (tools/train.py, installed as
xoftr_jax.tools.train, has the flags and their documentation).

    python train.py --config configs/cpu_smoke.py --workdir /tmp/run
    python train.py --help
"""
import sys

from xoftr_jax import cli, runtime

if __name__ == '__main__':
  runtime.reexec_with_hugepage_malloc()
  cli.default_compilation_cache()   # a resumed run reads its update step back, not recompiles it
  from xoftr_jax.tools import train
  sys.exit(train.main(prog='python train.py'))
