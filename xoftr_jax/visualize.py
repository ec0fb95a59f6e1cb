"""Match pictures: both images side by side, lines coloured by confidence (OpenCV only)."""
from __future__ import annotations

import cv2
import numpy as np


LINE_HEIGHT = 22


def _to_bgr(image: np.ndarray) -> np.ndarray:
  """uint8 BGR copy of a gray `[H, W]` or RGB `[H, W, 3]` image (uint8, or float in [0, 1])."""
  img = np.asarray(image)
  if img.dtype != np.uint8:
    img = np.clip(img * 255.0 if img.max() <= 1.0 else img, 0, 255).astype(np.uint8)
  return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR if img.ndim == 2 else cv2.COLOR_RGB2BGR)


def put_lines(canvas: np.ndarray, lines, origin=(8, 18), scale: float = 0.55,
              colour=(255, 255, 255)) -> None:
  """Text lines from `origin` down, one entry per line."""
  x, y = origin
  for line in lines:
    cv2.putText(canvas, line, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)
    y += LINE_HEIGHT


def draw_matches(image0: np.ndarray, image1: np.ndarray, keypoints0: np.ndarray,
                 keypoints1: np.ndarray, confidence: np.ndarray | None = None,
                 colours: np.ndarray | None = None, text=None, max_lines: int = 400) -> np.ndarray:
  """Side-by-side BGR picture `[T + max(H0, H1), W0 + 10 + W1, 3]` of the matches.

  keypoints `[N, 2]` (x, y) in the pixels of the given images. Line colours:
  `colours` `[N, 3]` BGR if given, else the 'turbo' colormap of `confidence`
  (blue low, red high); lines are drawn in that order of confidence, so the
  best end up on top. `text` lines go on a dark band of height T above the
  images (default: the number of matches). Above `max_lines` matches an evenly
  spaced subset is drawn (the text carries the full count).
  """
  a, b = _to_bgr(image0), _to_bgr(image1)
  k0, k1 = np.asarray(keypoints0, np.float64), np.asarray(keypoints1, np.float64)
  n = len(k0)
  conf = np.ones(n) if confidence is None else np.asarray(confidence, np.float64)
  if colours is None:
    lo, hi = (conf.min(), conf.max()) if n else (0.0, 1.0)
    levels = np.uint8(255 * (conf - lo) / max(hi - lo, 1e-12))
    colours = cv2.applyColorMap(levels.reshape(-1, 1), cv2.COLORMAP_TURBO).reshape(-1, 3)
  text = [f'{n} matches'] if text is None else list(text)
  gap = 10
  top = LINE_HEIGHT * len(text) + 6 if text else 0
  canvas = np.full((top + max(a.shape[0], b.shape[0]), a.shape[1] + gap + b.shape[1], 3),
                   255, np.uint8)
  canvas[:top] = 40
  canvas[top:top + a.shape[0], :a.shape[1]] = a
  canvas[top:top + b.shape[0], a.shape[1] + gap:] = b
  shift0, shift1 = np.array([0.0, top]), np.array([a.shape[1] + gap, top])
  subset = np.unique(np.linspace(0, n - 1, min(n, max_lines)).astype(int)) if n else []
  for m in sorted(subset, key=lambda m: conf[m]):
    colour = tuple(int(c) for c in colours[m])
    p0 = tuple(int(round(v)) for v in k0[m] + shift0)
    p1 = tuple(int(round(v)) for v in k1[m] + shift1)
    cv2.line(canvas, p0, p1, colour, 1, cv2.LINE_AA)
    cv2.circle(canvas, p0, 2, colour, -1, cv2.LINE_AA)
    cv2.circle(canvas, p1, 2, colour, -1, cv2.LINE_AA)
  put_lines(canvas, text)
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
