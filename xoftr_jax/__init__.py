"""xoftr-jax: XoFTR cross-modal (visible/thermal) feature matching in JAX/Flax.

The names below are imported on first use, so `import xoftr_jax` (and the
command line's `--help`) does not load JAX.
"""
import importlib

__version__ = '0.1.0'
_LAZY = {'Matcher': 'xoftr_jax.api', 'load_image': 'xoftr_jax.api',
         'batch_indexes': 'xoftr_jax.api', 'XoFTR': 'xoftr_jax.model',
         'XoFTROutput': 'xoftr_jax.model', 'build': 'xoftr_jax.model'}
__all__ = sorted(_LAZY)


def __getattr__(name: str):
  if name in _LAZY:
    return getattr(importlib.import_module(_LAZY[name]), name)
  raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
