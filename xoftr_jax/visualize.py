"""Match pictures: both images side by side, the best matches or the inliers, with a legend.

OpenCV only (no matplotlib). `draw_matches` returns RGB (for notebooks and
PIL); `save_matches` writes a file.
"""
from __future__ import annotations

import pathlib

import cv2
import numpy as np

from xoftr_jax import files


LINE_HEIGHT = 22
GAP = 10                                   # white columns between the two images
GREEN, RED = (40, 200, 40), (230, 40, 40)  # RGB: inlier / outlier
ORDERS = ('rgb', 'bgr')
_BAND = 40                                 # the legend band's grey level
_BAR_WIDTH = 120                           # the confidence colour bar, pixels
# The longest side OpenCV's encoders write, by extension (others: 2^31 or more), and the
# formats it writes in gray only (the picture is colour).
MAX_PICTURE_SIDE = {'.webp': 16383, '.jpg': 65500, '.jpeg': 65500, '.jpe': 65500,
                    '.gif': 65535, '.avif': 65536}
GRAY_ONLY = ('.pgm', '.pbm')


def picture_size(size0, size1, rows: int) -> tuple[int, int]:
  """(width, height) of `draw_matches`' picture of images of (w, h) `size0` and `size1`
  under a band of `rows` text rows (none: no band)."""
  top = LINE_HEIGHT * rows + 6 if rows else 0
  return size0[0] + GAP + size1[0], top + max(size0[1], size1[1])


def check_picture_size(path, size0, size1, rows: int = 4) -> None:
  """ValueError if `path`'s encoder cannot write the picture of `picture_size` (checked
  before the work that the picture shows: two 8200-pixel-wide images are over WebP's; PGM
  and PBM take no colour)."""
  suffix = pathlib.Path(path).suffix.lower()
  if suffix in GRAY_ONLY:
    raise ValueError(f'{suffix} holds gray pictures only; the match picture is colour (use .png)')
  limit = MAX_PICTURE_SIDE.get(suffix)
  w, h = picture_size(size0, size1, rows)
  if limit is not None and max(w, h) > limit:
    raise ValueError(f'the picture would be {w} x {h} pixels; {suffix} holds at most {limit} '
                     'a side (use .png)')


def _to_rgb(image: np.ndarray) -> np.ndarray:
  """uint8 RGB copy of a gray `[H, W]` / `[H, W, 1]` or RGB `[H, W, 3]` image.

  uint8 as is; float in [0, 1] times 255; any other range (a 16-bit thermal
  frame) is stretched min-max to 0..255 for the picture.
  """
  img = np.asarray(image)
  if img.ndim == 3 and img.shape[-1] == 1:
    img = img[..., 0]
  if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[-1] != 3):
    raise ValueError(f'image must be [H, W], [H, W, 1] or [H, W, 3], got shape {img.shape}')
  if img.dtype != np.uint8:
    img = np.nan_to_num(img.astype(np.float64))
    lo, hi = (0.0, 1.0) if img.size and img.min() >= 0 and img.max() <= 1 else (
        float(img.min(initial=0)), float(img.max(initial=1)))
    img = np.clip((img - lo) / max(hi - lo, 1e-12) * 255.0 + 0.5, 0, 255).astype(np.uint8)
  return np.ascontiguousarray(np.stack([img] * 3, -1) if img.ndim == 2 else img)


def _to_bgr(image: np.ndarray) -> np.ndarray:
  """uint8 BGR copy of an image `_to_rgb` takes."""
  return np.ascontiguousarray(_to_rgb(image)[..., ::-1])


def put_lines(canvas: np.ndarray, lines, origin=(8, 18), scale: float = 0.55,
              colour=(255, 255, 255)) -> None:
  """Text lines from `origin` down, one entry per line."""
  x, y = origin
  for line in lines:
    cv2.putText(canvas, line, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)
    y += LINE_HEIGHT


def _turbo(levels: np.ndarray) -> np.ndarray:
  """RGB `[N, 3]` uint8 'turbo' colours of levels in [0, 1] (blue low, red high)."""
  u8 = np.uint8(np.clip(np.asarray(levels, np.float64), 0, 1) * 255 + 0.5).reshape(-1, 1)
  return cv2.applyColorMap(u8, cv2.COLORMAP_TURBO).reshape(-1, 3)[:, ::-1]


def _inside(points: np.ndarray, shape) -> np.ndarray:
  """`[N]` bool: (x, y) within the pixel area [-0.5, w - 0.5] x [-0.5, h - 0.5]."""
  h, w = shape[:2]
  return ((points[:, 0] >= -0.5) & (points[:, 0] <= w - 0.5) &
          (points[:, 1] >= -0.5) & (points[:, 1] <= h - 0.5) & np.isfinite(points).all(1))


def draw_matches(image0: np.ndarray, image1: np.ndarray, keypoints0: np.ndarray,
                 keypoints1: np.ndarray, confidence: np.ndarray | None = None,
                 colours: np.ndarray | None = None, text=None, max_lines: int | None = None,
                 *, inliers: np.ndarray | None = None, top_n: int | None = 200,
                 show_outliers: bool = False, legend: bool = True, alpha: float = 0.7,
                 order: str = 'rgb') -> np.ndarray:
  """Side-by-side picture `[T + max(H0, H1), W0 + 10 + W1, 3]` uint8 of the matches, RGB.

  keypoints `[N, 2]` (x, y) in the pixels of the given images (gray or RGB,
  uint8, float in [0, 1], or any other range, stretched). What is drawn:

  * with `inliers` (`[N]` bool, e.g. `geometry.verify(...)['inliers']`): the
    inliers in green, and with `show_outliers` the outliers in red under them;
  * else the matches coloured by `confidence` on the 'turbo' scale (blue low,
    red high), or by `colours` (`[N, 3]`, in `order`) if given.

  At most `top_n` lines (None: all), the most confident first (per colour with
  `inliers`); `max_lines` instead draws an evenly spaced subset of at most that
  many (the evaluation pictures, where a confidence ranking would bias the
  colours). Higher confidence is drawn on top. Matches with a keypoint outside
  its image are not drawn, and nothing is drawn outside the two images and the
  gap between them: lines are clipped there. Lines have opacity `alpha` so the
  images stay visible under them; endpoints are opaque.

  The dark band of height T above the images holds the `text` lines and, with
  `legend`, the counts (lines drawn / matches, inliers) and the colour key
  (the confidence scale with its range, or the inlier / outlier swatches).
  No band when there is nothing to write. `order='bgr'` gives OpenCV order
  (for `write_picture`; `save_matches` does that).
  """
  if order not in ORDERS:
    raise ValueError(f'order must be one of {ORDERS}, got {order!r}')
  if not 0 < alpha <= 1:
    raise ValueError(f'alpha must be in (0, 1], got {alpha}')
  a, b = _to_rgb(image0), _to_rgb(image1)
  k0, k1 = np.asarray(keypoints0, np.float64), np.asarray(keypoints1, np.float64)
  if k0.ndim != 2 or k0.shape[1] != 2 or k1.shape != k0.shape:
    raise ValueError(f'keypoints0 and keypoints1 must both be [N, 2], got {k0.shape} and {k1.shape}')
  n = len(k0)
  conf = np.ones(n) if confidence is None else np.asarray(confidence, np.float64).reshape(-1)
  if conf.shape != (n,):
    raise ValueError(f'confidence must be [N] = [{n}], got shape {np.shape(confidence)}')
  mask = None if inliers is None else np.asarray(inliers, bool).reshape(-1)
  if mask is not None and mask.shape != (n,):
    raise ValueError(f'inliers must be [N] = [{n}] bool, got shape {np.shape(inliers)}')
  if colours is not None:
    colours = np.asarray(colours).reshape(n, 3)
    colours = colours[:, ::-1] if order == 'bgr' else colours   # to RGB

  # Which matches are drawn, in drawing order (last on top).
  drawable = _inside(k0, a.shape) & _inside(k1, b.shape)
  groups = [np.nonzero(drawable)[0]] if mask is None else (
      [np.nonzero(drawable & ~mask)[0]] if show_outliers else []) + [np.nonzero(drawable & mask)[0]]
  budgets = [top_n] * len(groups)
  if top_n is not None and len(groups) == 2 and len(groups[0]) + len(groups[1]) > top_n:
    # Outliers and inliers share the budget in proportion to their counts.
    budgets[0] = int(round(top_n * len(groups[0]) / (len(groups[0]) + len(groups[1]))))
    budgets[1] = top_n - budgets[0]
  chosen = []
  for g, budget in zip(groups, budgets):
    g = g[np.argsort(-conf[g], kind='stable')]
    if max_lines is not None:
      g = np.sort(g)[np.unique(np.linspace(0, len(g) - 1, min(len(g), max_lines)).astype(int))] \
          if len(g) else g
      g = g[np.argsort(-conf[g], kind='stable')]
    elif budget is not None:
      g = g[:budget]
    chosen.append(g[::-1])   # least confident first, so the best end up on top
  chosen = np.concatenate(chosen).astype(int) if chosen else np.zeros(0, int)

  lo, hi = (conf[chosen].min(), conf[chosen].max()) if len(chosen) else (0.0, 1.0)
  if mask is not None:
    line_colours = np.where(mask[:, None], np.array(GREEN), np.array(RED))
  elif colours is not None:
    line_colours = colours
  else:
    line_colours = _turbo((conf - lo) / max(hi - lo, 1e-12))

  lines = [] if text is None else list(text)
  key = None
  if legend:
    counts = f'{len(chosen)} of {n} matches drawn'
    if mask is not None:
      counts += f', inliers {int(mask.sum())}/{n}'
      key = 'inliers'
    elif colours is None and confidence is not None:
      key = 'confidence'
    if max_lines is None and top_n is not None and len(chosen) < len(np.concatenate(groups)):
      counts += ' (the most confident)'
    lines.append(counts)
  ha, wa = a.shape[:2]
  hb, wb = b.shape[:2]
  width, height = picture_size((wa, ha), (wb, hb), len(lines) + (1 if key else 0))
  top = height - max(ha, hb)   # the band's height
  canvas = np.full((height, width, 3), 255, np.uint8)
  canvas[:top] = _BAND
  canvas[top:top + ha, :wa] = a
  canvas[top:top + hb, wa + GAP:] = b

  thickness = max(1, int(round(max(ha, hb, wa, wb) / 800)))
  radius = thickness + 1
  shift0, shift1 = np.array([0.0, top]), np.array([wa + GAP, top])
  ends = [(tuple(int(c) for c in line_colours[m]),
           tuple(int(round(v)) for v in k0[m] + shift0),
           tuple(int(round(v)) for v in k1[m] + shift1)) for m in chosen]
  layer = canvas.copy()
  for colour, p0, p1 in ends:
    cv2.line(layer, p0, p1, colour, thickness, cv2.LINE_AA)
  layer = cv2.addWeighted(layer, alpha, canvas, 1.0 - alpha, 0)
  for colour, p0, p1 in ends:
    cv2.circle(layer, p0, radius, colour, -1, cv2.LINE_AA)
    cv2.circle(layer, p1, radius, colour, -1, cv2.LINE_AA)
  region = np.zeros((height, width), bool)   # the images and the gap between them
  region[top:top + ha, :wa] = True
  region[top:top + hb, wa + GAP:] = True
  region[top:top + max(ha, hb), wa:wa + GAP] = True
  canvas[region] = layer[region]

  put_lines(canvas, lines)
  if key:
    y = LINE_HEIGHT * len(lines) + 4    # the key's row: its text baseline is y + 14
    if key == 'confidence':
      x = 8
      cv2.putText(canvas, f'confidence {lo:.2f}', (x, y + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                  (255, 255, 255), 1, cv2.LINE_AA)
      x += cv2.getTextSize(f'confidence {lo:.2f}', cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)[0][0] + 6
      bar = _turbo(np.linspace(0, 1, _BAR_WIDTH))
      canvas[y + 3:y + 15, x:x + _BAR_WIDTH] = bar[None, :min(_BAR_WIDTH, max(width - x, 0))]
      cv2.putText(canvas, f'{hi:.2f}', (x + _BAR_WIDTH + 6, y + 14), cv2.FONT_HERSHEY_SIMPLEX,
                  0.5, (255, 255, 255), 1, cv2.LINE_AA)
    else:
      x = 8
      entries = [(GREEN, 'inlier')] + ([(RED, 'outlier')] if show_outliers else [])
      for colour, name in entries:
        canvas[y + 3:y + 15, x:x + 24] = colour
        cv2.putText(canvas, name, (x + 30, y + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (255, 255, 255), 1, cv2.LINE_AA)
        x += 30 + cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)[0][0] + 16
  return np.ascontiguousarray(canvas[..., ::-1]) if order == 'bgr' else canvas


def write_picture(path, image: np.ndarray) -> None:
  """A BGR `image` encoded by `path`'s extension (PNG, JPEG, ...) and written whole, then
  renamed into place (`files.write_atomic`)."""
  ok, data = cv2.imencode(pathlib.Path(path).suffix or '.png', image)
  if not ok:
    raise OSError(f'could not encode the picture {path}')
  files.write_atomic(path, lambda f: f.write(data.tobytes()))


def save_matches(path, *args, **kwargs) -> None:
  """`draw_matches(...)` written to `path` (PNG/JPEG by extension; converted to BGR for OpenCV)."""
  kwargs['order'] = 'bgr'
  write_picture(path, draw_matches(*args, **kwargs))


def _to_u8(image: np.ndarray, lo: float, hi: float) -> np.ndarray:
  return np.clip((image - lo) / max(hi - lo, 1e-6) * 255.0, 0, 255).astype(np.uint8)


def mim_picture(masked: np.ndarray, target: np.ndarray, pred: np.ndarray, cells: np.ndarray,
                shown: np.ndarray, stride: int = 8) -> np.ndarray:
  """MIM pretraining picture: masked input | reconstruction | target (BGR uint8).

  masked, target `[H, W]` (normalised images); pred `[M, WW, s*s]` decoded
  windows, row k at coarse cell `cells[k]` (`[M]` int, row-major; token (h, w)
  pixel (p, q) lies at `(stride*y - stride/2 + s*h + p, stride*x - stride/2 +
  s*w + q)`, the official patchify layout); shown `[M]` bool: rows drawn.
  """
  h, w = target.shape
  ww, ss = pred.shape[1], pred.shape[2]
  win, s = int(round(ww ** 0.5)), int(round(ss ** 0.5))
  size = win * s
  half = size // 2 - 1 if size % 2 == 0 else size // 2   # the patchify padding
  width_c = w // stride
  recon = masked.astype(np.float32).copy()
  canvas = np.pad(recon, half)
  for row in np.nonzero(shown)[0]:
    y, x = divmod(int(cells[row]), width_c)
    block = pred[row].reshape(win, win, s, s).transpose(0, 2, 1, 3).reshape(size, size)
    canvas[y * stride:y * stride + size, x * stride:x * stride + size] = block
  recon = canvas[half:half + h, half:half + w]
  lo, hi = float(np.percentile(target, 1)), float(np.percentile(target, 99))
  row = np.concatenate([_to_u8(a, lo, hi) for a in (masked, recon, target)], axis=1)
  return cv2.cvtColor(row, cv2.COLOR_GRAY2BGR)
