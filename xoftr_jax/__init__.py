"""xoftr-jax: XoFTR cross-modal (visible/thermal) feature matching in JAX/Flax.

The names below are imported on first use, so `import xoftr_jax` (and the
command line's `--help`) does not load JAX.
"""
import importlib
import os

# OpenCV's own bound on the pixels of a decoded image (2^30 by default), read once, when cv2
# is first imported: set to the header check's limit (`data.io.MAX_IMAGE_PIXELS`), so that a
# header that the check reads otherwise than OpenCV cannot make OpenCV allocate past it. A
# value already set is kept; it has no effect if cv2 was imported before xoftr_jax.
os.environ.setdefault('OPENCV_IO_MAX_IMAGE_PIXELS', str(1 << 26))
__version__ = '0.1.0'
_LAZY = {'Matcher': 'xoftr_jax.api', 'load_image': 'xoftr_jax.api',
         'batch_indexes': 'xoftr_jax.api', 'XoFTR': 'xoftr_jax.model',
         'XoFTROutput': 'xoftr_jax.model', 'build': 'xoftr_jax.model'}
__all__ = sorted(_LAZY)


def __getattr__(name: str):
  if name in _LAZY:
    return getattr(importlib.import_module(_LAZY[name]), name)
  raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
