"""xoftr-jax: XoFTR cross-modal (visible/thermal) feature matching in JAX/Flax."""
from xoftr_jax.api import Matcher, load_image
from xoftr_jax.model import XoFTR, XoFTROutput, build

__all__ = ['Matcher', 'XoFTR', 'XoFTROutput', 'build', 'load_image']
__version__ = '0.1.0'
