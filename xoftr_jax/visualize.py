"""Match pictures: both images side by side, lines coloured by confidence (OpenCV only)."""
from __future__ import annotations

import cv2
import numpy as np


def _to_bgr(image: np.ndarray) -> np.ndarray:
  img = np.asarray(image)
  if img.dtype != np.uint8:
    img = np.clip(img * 255.0 if img.max() <= 1.0 else img, 0, 255).astype(np.uint8)
  return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()


def draw_matches(image0: np.ndarray, image1: np.ndarray, keypoints0: np.ndarray,
                 keypoints1: np.ndarray, confidence: np.ndarray | None = None,
                 text: str = '', max_lines: int = 2000) -> np.ndarray:
  """A BGR uint8 picture `[max(H0, H1), W0 + W1 + 10, 3]` of the matches.

  keypoints `[N, 2]` (x, y) in the pixels of the given images; line colour
  from the 'turbo' colormap of the confidence (blue low, red high).
  """
  a, b = _to_bgr(image0), _to_bgr(image1)
  gap = 10
  h = max(a.shape[0], b.shape[0])
  canvas = np.full((h, a.shape[1] + b.shape[1] + gap, 3), 255, np.uint8)
  canvas[:a.shape[0], :a.shape[1]] = a
  canvas[:b.shape[0], a.shape[1] + gap:] = b
  k0, k1 = np.asarray(keypoints0, np.float64), np.asarray(keypoints1, np.float64)
  conf = np.ones(len(k0)) if confidence is None else np.asarray(confidence, np.float64)
  order = np.argsort(conf)[-max_lines:]
  lo, hi = (conf.min(), conf.max()) if len(conf) else (0.0, 1.0)
  levels = np.uint8(255 * (conf - lo) / max(hi - lo, 1e-12))
  colours = cv2.applyColorMap(levels.reshape(-1, 1), cv2.COLORMAP_TURBO).reshape(-1, 3)
  shift = np.array([a.shape[1] + gap, 0.0])
  for n in order:
    p0 = tuple(int(round(v)) for v in k0[n])
    p1 = tuple(int(round(v)) for v in k1[n] + shift)
    colour = tuple(int(c) for c in colours[n])
    cv2.line(canvas, p0, p1, colour, 1, cv2.LINE_AA)
    cv2.circle(canvas, p0, 2, colour, -1, cv2.LINE_AA)
    cv2.circle(canvas, p1, 2, colour, -1, cv2.LINE_AA)
  label = f'{len(k0)} matches' + (f'  {text}' if text else '')
  cv2.putText(canvas, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
  cv2.putText(canvas, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
  return canvas


def save_matches(path, *args, **kwargs) -> None:
  """`draw_matches(...)` written to `path` (PNG/JPEG by extension)."""
  if not cv2.imwrite(str(path), draw_matches(*args, **kwargs)):
    raise OSError(f'could not write the match picture to {path}')


def _to_u8(image: np.ndarray, lo: float, hi: float) -> np.ndarray:
  return np.clip((image - lo) / max(hi - lo, 1e-6) * 255.0, 0, 255).astype(np.uint8)


def mim_picture(masked: np.ndarray, target: np.ndarray, pred: np.ndarray, masked_cells: np.ndarray,
                stride: int = 8) -> np.ndarray:
  """MIM pretraining picture: masked input | reconstruction | target (BGR uint8).

  masked, target `[H, W]` (normalised images); pred `[L, WW, s*s]` decoded
  windows of the `L` coarse cells (token (h, w) pixel (p, q) lies at
  `(stride*y - stride/2 + s*h + p, stride*x - stride/2 + s*w + q)`, the official
  patchify layout); masked_cells `[L]` bool: cells whose prediction is shown.
  """
  h, w = target.shape
  ww, ss = pred.shape[1], pred.shape[2]
  win, s = int(round(ww ** 0.5)), int(round(ss ** 0.5))
  size = win * s
  half = size // 2 - 1 if size % 2 == 0 else size // 2   # the patchify padding
  width_c = w // stride
  recon = masked.astype(np.float32).copy()
  canvas = np.pad(recon, half)
  for cell in np.nonzero(masked_cells)[0]:
    y, x = divmod(int(cell), width_c)
    block = pred[cell].reshape(win, win, s, s).transpose(0, 2, 1, 3).reshape(size, size)
    canvas[y * stride:y * stride + size, x * stride:x * stride + size] = block
  recon = canvas[half:half + h, half:half + w]
  lo, hi = float(np.percentile(target, 1)), float(np.percentile(target, 99))
  row = np.concatenate([_to_u8(a, lo, hi) for a in (masked, recon, target)], axis=1)
  return cv2.cvtColor(row, cv2.COLOR_GRAY2BGR)
