"""Sinusoidal 2-D position encoding of the coarse features (LoFTR's original variant)."""
import math

import numpy as np


def sine_position_encoding(d_model: int, height: int, width: int) -> np.ndarray:
  """The official `PositionEncodingSine` buffer for any size: `[height, width, d_model]` float32.

  Positions start at 1 (`ones.cumsum`), `div_term = exp(arange(0, C/2, 2) *
  -ln(1e4) / (C/2))`, channels `4k, 4k+1, 4k+2, 4k+3` = sin(x d_k), cos(x d_k),
  sin(y d_k), cos(y d_k). Computed in float32 like the official buffer, but for
  any size (the official one stops at 256 x 256 coarse cells). Shapes are static,
  so this is a compile-time constant.
  """
  if d_model % 4:
    raise ValueError(f'position encoding needs d_model divisible by 4, got {d_model}')
  y = np.cumsum(np.ones((height, width), np.float32), axis=0, dtype=np.float32)
  x = np.cumsum(np.ones((height, width), np.float32), axis=1, dtype=np.float32)
  div = np.exp(np.arange(0, d_model // 2, 2, dtype=np.float32) *
               np.float32(-math.log(10000.0) / (d_model // 2))).astype(np.float32)
  pe = np.zeros((height, width, d_model), np.float32)
  xd = x[..., None] * div
  yd = y[..., None] * div
  pe[..., 0::4] = np.sin(xd)
  pe[..., 1::4] = np.cos(xd)
  pe[..., 2::4] = np.sin(yd)
  pe[..., 3::4] = np.cos(yd)
  return pe
