"""Image reading, resizing, padding and masks, as the official loaders do them.

The official `read_megadepth_gray` / `read_pretrain_gray` / `read_vistir_gray`
all share one recipe, ported here once: read (gray, or colour when an
augmentation needs it), resize the longer side to `resize` (`int(round())`),
floor both sides to a multiple of `df`, `cv2.resize` (INTER_LINEAR), zero pad
bottom-right to a square, divide by 255 in float32.
"""
from __future__ import annotations

import os
import re

import cv2
import numpy as np


# Image files are checked before OpenCV decodes them (`check_image_file`): a 1-MB PNG may
# declare 30000 x 30000 pixels, and a truncated JPEG decodes to grey with a warning only.
MAX_IMAGE_PIXELS = 1 << 26   # 67 M pixels (e.g. 8192 x 8192): 400 MB as 16-bit RGB
MAX_IMAGE_SIDE = 1 << 20      # OpenCV's own limit (CV_IO_MAX_IMAGE_WIDTH): it raises past it
MAX_TIFF_CHUNKS = 1 << 17     # strips or tiles (a 4-MB TIFF of 1 M one-row strips took 6.4 s)
# What OpenCV decodes before converting to gray: 16-bit RGB at the pixel limit. Only TIFF
# (float64, 4 x 16-bit, 4 x float32), colour PFM (3 x float32), a JPEG of 4 components whose
# coefficients libjpeg keeps whole (2 bytes each: progressive, several scans or fewer
# components in its first scan, or over 8 bits) and an animated WebP (two 4-byte canvases)
# can declare more a pixel.
MAX_DECODED_BYTES = 6 * MAX_IMAGE_PIXELS
IMAGE_FORMATS = 'PNG, JPEG, TIFF (not BigTIFF), BMP, WebP, PNM/PFM'
_HEAD_BYTES = 1 << 16


class _Refused(Exception):
  """A header a decoder would read otherwise than the walk, or that costs more than its size."""


_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}   # start-of-frame markers
# The markers the walk takes between segments (frames, tables, restarts, EOI, DNL, DRI,
# APPn, COM). libjpeg refuses the other codes there but for TEM (FF 01), and in a scan with
# restarts it skips a reserved one (0x01-0xBF) and decodes what follows, which the walk
# would have jumped over as a segment.
_JPEG_MARKERS = frozenset([*range(0xC0, 0xD8), 0xD9, 0xDA, 0xDB, 0xDC, 0xDD, *range(0xE0, 0xF0),
                           0xFE])
# libjpeg's next_marker: garbage, FF 00 and fill bytes skipped. The last FF of a run, not the
# run (`\xff+` backtracked over each FF of a long run ending in 00: quadratic, hours for 1 MiB).
_MARKER = re.compile(rb'\xff[^\x00\xff]')
_NEXT_MARKER = re.compile(rb'\xff[^\x00\xd0-\xd7\xff]')   # in a scan: not FF 00, a restart, a fill
MAX_JPEG_SCANS = 256          # a progressive JPEG has ~10; each costs a pass over the image
# Each scan costs libjpeg, per block, its components x (its spectral band Se - Ss + 1, plus
# the pass itself, about 8 coefficients' worth), even when its data is a few EOB codes: 255
# refinement scans of 63 coefficients in a 33-KB file took 16 s at 8192^2, 255 DC refinement
# scans of 4 components in 4 KB 6.4 s. A baseline colour JPEG costs 216, libjpeg's
# progressive script 559.
MAX_JPEG_SCAN_COST = 1024
_JPEG_PASS_COST = 8
MAX_IMAGE_FILE_BYTES = 1 << 30
_WINDOW_BYTES = 1 << 20
# libpng inflates every zTXt / iTXt / iCCP chunk (up to ~8 MB each, from ~8 KB): 1000 of them
# in a 64 x 64 PNG took 46 s. A real PNG has one profile and a few text chunks.
_PNG_COMPRESSED = frozenset((b'zTXt', b'iTXt', b'iCCP'))
MAX_PNG_COMPRESSED_CHUNKS = 16


class _FileWindow:
  """A file's bytes read through one window of `_WINDOW_BYTES`: a walk over a 1-GiB file
  (8 KB on disk when sparse) holds 1 MiB, not the file."""

  def __init__(self, f, size: int):
    self.f, self.size, self.start, self.data = f, size, 0, b''

  def _load(self, pos: int, n: int = 0) -> None:
    self.f.seek(pos)
    self.start, self.data = pos, self.f.read(max(n, _WINDOW_BYTES))

  def read(self, pos: int, n: int) -> bytes:
    """Bytes [pos, pos + n) (fewer at the end of the file)."""
    if not self.start <= pos <= pos + n <= self.start + len(self.data):
      self._load(pos, n)
    return self.data[pos - self.start:pos - self.start + n]

  def search(self, pattern: re.Pattern, pos: int):
    """(start, end) in the file of the first match of `pattern` at or after `pos`, or None.
    Windows overlap by one byte, which suffices for the two-byte patterns searched."""
    if not self.start <= pos < self.start + len(self.data):
      self._load(pos)
    while len(self.data) > 1:   # (a file cut while read ends the search too)
      found = pattern.search(self.data, pos - self.start)
      if found is not None:
        return found.start() + self.start, found.end() + self.start
      if self.start + len(self.data) >= self.size:
        return None
      pos = self.start + len(self.data) - 1
      self._load(pos)
    return None


def _jpeg_scan(data: _FileWindow):
  """((w, h) of the frame or None, whether the end-of-image marker is reached, bytes a
  pixel held while decoding: a progressive or lossless frame, one in several scans (or
  whose first scan holds fewer components than the frame) or of more than 8 bits keeps 2
  bytes a coefficient of every component, as if not subsampled, for the whole image),
  walking the marker segments by their lengths and the entropy-coded data after each scan
  to its next marker, as a decoder does: an FF D9 inside a comment or thumbnail does not
  count. Bytes between segments are skipped as libjpeg skips them (with its 'extraneous
  bytes' warning), so the walk reads the segments libjpeg reads."""
  pos, wh, progressive, scans, cost, components, kept = 2, None, False, 0, 0, 1, False
  result = lambda ended: (wh, ended, 2 * components if kept else 1)
  for _ in range(1 << 16):
    found = data.search(_MARKER, pos)
    if found is None:
      return result(False)
    pos = found[0]
    head = data.read(pos, 4)
    kind = head[1]
    if kind == 0xD8:
      raise _Refused(f'a second JPEG start-of-image at offset {pos:,}')
    if kind not in _JPEG_MARKERS:
      raise _Refused(f'the JPEG marker FF {kind:02X} at offset {pos:,}, which libjpeg refuses '
                     'between segments or skips in a scan (reserved, or TEM)')
    if kind == 0xD9:
      return result(True)
    if 0xD0 <= kind <= 0xD7:
      pos += 2
      continue
    length = int.from_bytes(head[2:4], 'big')
    if pos + 4 > data.size or pos + 2 + length > data.size:
      return result(False)
    if length < 2:
      raise _Refused(f'a JPEG segment of length {length} at offset {pos:,}')
    if kind in _SOF:
      if wh is not None:                                    # libjpeg refuses a second frame
        raise _Refused('a second JPEG frame')
      if length < 8:
        raise _Refused(f'a JPEG frame header of length {length} at offset {pos:,}')
      frame = data.read(pos, 10)
      wh = int.from_bytes(frame[7:9], 'big'), int.from_bytes(frame[5:7], 'big')
      progressive = kind in (0xC2, 0xC6, 0xCA, 0xCE)
      components = frame[9]
      kept = progressive or frame[4] > 8 or kind in (0xC3, 0xC7, 0xCB, 0xCF)   # or lossless
    if kind == 0xDA:   # a scan: Ns components, spectral band Ss..Se (all 64 if sequential)
      scan = data.read(pos, 2 + min(length, 14))
      ns = scan[4] if length >= 3 else 0
      if not 1 <= ns <= 4 or length != 6 + 2 * ns:   # as libjpeg's get_sos
        raise _Refused(f'a JPEG scan header of length {length} for {ns} components')
      ss, se = scan[5 + 2 * ns], scan[6 + 2 * ns]
      band = max(se, ss) - ss + 1 if progressive else 64
      scans, cost = scans + 1, cost + ns * (band + _JPEG_PASS_COST)
      # A frame in several scans, or whose first scan holds fewer components than the frame
      # (libjpeg's has_multiple_scans), is buffered whole.
      kept = kept or scans > 1 or ns < components
      if scans > MAX_JPEG_SCANS:                            # each a pass over every block
        raise _Refused(f'more than {MAX_JPEG_SCANS} JPEG scans')
      if cost > MAX_JPEG_SCAN_COST:
        raise _Refused(f'JPEG scans costing more than {MAX_JPEG_SCAN_COST} coefficient passes '
                       f'(components x (spectral band + {_JPEG_PASS_COST}), summed)')
    pos += 2 + length
    if kind == 0xDA:                                        # find the scan's next marker
      marker = data.search(_NEXT_MARKER, pos)
      if marker is None:
        return result(False)
      pos = marker[0]
  raise _Refused('more than 65,536 JPEG segments')


def _png_ends(f, size: int) -> bool:
  """Whether the chunks of a PNG, walked by their lengths, reach IEND within the file;
  refused with more than `MAX_PNG_COMPRESSED_CHUNKS` compressed text or profile chunks."""
  pos, compressed = 8, 0
  for _ in range(1 << 20):
    f.seek(pos)
    head = f.read(8)
    if len(head) < 8:
      return False
    pos += 12 + int.from_bytes(head[:4], 'big')
    if head[4:8] == b'iTXt':   # inflated only if compressed: keyword, NUL, flag 1
      _, nul, rest = f.read(81).partition(b'\x00')
      compressed += bool(nul) and rest[:1] == b'\x01'
    else:
      compressed += head[4:8] in _PNG_COMPRESSED
    if compressed > MAX_PNG_COMPRESSED_CHUNKS:
      raise _Refused(f'more than {MAX_PNG_COMPRESSED_CHUNKS} compressed PNG chunks (zTXt, '
                     'iTXt, iCCP)')
    if head[4:8] == b'IEND':
      return pos <= size
  raise _Refused('more than 2^20 PNG chunks')


# The TIFF compressions read: none, LZW, deflate (two codes), PackBits. Each strip of a JPEG
# TIFF (6, 7) is a JPEG stream of its own that the walk does not see (98 refinement scans a
# strip: 7.4 s for a 13-KB file); the others are rare in thermal or visible data.
_TIFF_COMPRESSIONS = {1: 'none', 5: 'LZW', 8: 'deflate', 32946: 'deflate', 32773: 'PackBits'}


def _tiff_size(f, head: bytes):
  """((w, h), bytes a pixel decoded) of the first image of a TIFF, None if a size tag is
  missing; refused if a tag is given twice (libtiff keeps the first, a reader of the last
  would be fooled) or, but bits per sample, with several values, with more than 4 samples a
  pixel, more than `MAX_TIFF_CHUNKS` strips or tiles, a compression not in
  `_TIFF_COMPRESSIONS`, or a tile far larger than the image (libtiff decodes whole tiles)."""
  order = 'little' if head[:2] == b'II' else 'big'
  f.seek(int.from_bytes(head[4:8], order))
  count = int.from_bytes(f.read(2), order)
  found = {}
  for _ in range(min(count, 4096)):
    entry = f.read(12)
    if len(entry) < 12:
      return None
    tag, kind = int.from_bytes(entry[:2], order), int.from_bytes(entry[2:4], order)
    if tag in (273, 324) and int.from_bytes(entry[4:8], order) > MAX_TIFF_CHUNKS:
      raise _Refused(f'more than {MAX_TIFF_CHUNKS:,} TIFF strips or tiles')
    # width, length, samples per pixel, tile width, length, compression, bits per sample
    if tag in (256, 257, 277, 322, 323, 259, 258):
      if tag in found or kind not in (3, 4):
        raise _Refused(f'TIFF tag {tag} given twice or not an integer')
      n, width = int.from_bytes(entry[4:8], order), 2 if kind == 3 else 4
      if tag != 258 and n != 1:   # else stored apart: libtiff reads a per-sample list
        raise _Refused(f'TIFF tag {tag} with other than one value')
      n = min(n, 4)   # bits per sample: one value a sample, stored apart when over 4 bytes
      values = entry[8:8 + n * width]
      if n * width > 4:
        here = f.tell()
        f.seek(int.from_bytes(entry[8:12], order))
        values = f.read(n * width)
        f.seek(here)
      found[tag] = max((int.from_bytes(values[i:i + width], order)
                        for i in range(0, len(values) - width + 1, width)), default=8)
  if found.get(277, 1) > 4:
    raise _Refused('more than 4 TIFF samples a pixel')
  compression = found.get(259, 1)
  if compression not in _TIFF_COMPRESSIONS:
    raise _Refused(f'TIFF compression {compression} (read: '
                   f'{", ".join(sorted(set(_TIFF_COMPRESSIONS.values())))}; convert it to PNG)')
  if 256 not in found or 257 not in found:
    return None
  w, h = found[256], found[257]
  tile = found.get(322, 0) * found.get(323, 0)   # libtiff fills a whole tile, whatever the image
  if (322 in found) != (323 in found) or tile > max(w * h, 1 << 20):
    raise _Refused('a TIFF tile larger than the image')
  return (w, h), found.get(277, 1) * -(-max(found.get(258, 1), 1) // 8)


_PNM_SPACE = frozenset(b' \t\n\r\x0b\x0c')   # C's isspace, OpenCV's separators


def _pnm_size(head: bytes):
  """(w, h) of a PNM / PFM header (`head`: the file's first bytes), read as OpenCV's
  `ReadNumber` reads it: before each number whitespace and `#` comments (to a LF or CR),
  then its digits. OpenCV drops the byte after a number unread, whatever it is (`32768#32767`
  is 32768 then 32767, not a comment), so a number must end at whitespace here. None when
  a comment ends at a lone CR (other readers end it at the LF only), when a number is not
  ended within `head` (its digits could go on past the bytes read), or on anything else."""
  pos, size = 2, []
  while len(size) < 2:
    while pos < len(head) and not 0x30 <= head[pos] <= 0x39:
      if head[pos] == 0x23:                                      # '#': a comment
        end = min((k for k in (head.find(b'\n', pos), head.find(b'\r', pos)) if k >= 0),
                  default=None)
        if end is None or head[end] == 0x0D and head[end + 1:end + 2] != b'\n':
          return None
        pos = end + 1
      elif head[pos] in _PNM_SPACE:
        pos += 1
      else:
        return None
    start = pos
    while pos < len(head) and 0x30 <= head[pos] <= 0x39:
      pos += 1
    if pos >= len(head) or head[pos] not in _PNM_SPACE or pos - start > 10:
      return None
    size.append(int(head[start:pos]))
    pos += 1
  return size[0], size[1]


def check_image_file(path: str | os.PathLike) -> tuple[int, int]:
  """The (width, height) an image file's header declares, read before any decoding;
  ValueError naming the file if the header is not one of `IMAGE_FORMATS`, declares more
  than `MAX_IMAGE_PIXELS` pixels, or a PNG / JPEG is cut short (its chunks / marker
  segments and scans, walked as a decoder does, end before IEND / the end-of-image marker),
  or the walk finds what a decoder would read otherwise or pay for beyond the file's size
  (`_Refused`: JPEG marker codes libjpeg refuses or skips, a second frame or start-of-image,
  short frame or scan headers, scans past their count or cost, too many compressed PNG
  chunks, TIFF tags twice or with several values, huge tiles, more than `MAX_TIFF_CHUNKS`
  strips or tiles, more than 4 samples a pixel, a TIFF compression other than none / LZW /
  deflate / PackBits), a side over `MAX_IMAGE_SIDE`, or more than `MAX_DECODED_BYTES`
  decoded. A JPEG is walked through a 1-MiB window, so memory does not follow the file's
  size."""
  name = os.fspath(path)
  if not os.path.isfile(name):
    raise FileNotFoundError(f'cannot read image {name!r} (missing or not a file)')
  size = os.path.getsize(name)
  if size > MAX_IMAGE_FILE_BYTES:
    raise ValueError(f'image {name!r}: {size:,} bytes, over the limit of {MAX_IMAGE_FILE_BYTES:,}')
  try:
    with open(name, 'rb') as f:
      head = f.read(_HEAD_BYTES)
      wh, ended, pixel_bytes = None, True, 1
      if head.startswith(b'\x89PNG\r\n\x1a\n') and head[12:16] == b'IHDR':
        wh = int.from_bytes(head[16:20], 'big'), int.from_bytes(head[20:24], 'big')
        ended = _png_ends(f, size)
      elif head.startswith(b'\xff\xd8'):
        wh, ended, pixel_bytes = _jpeg_scan(_FileWindow(f, size))
      elif head[:4] in (b'II*\x00', b'MM\x00*'):
        wh, pixel_bytes = _tiff_size(f, head) or (None, 1)
      elif head[:2] == b'BM' and len(head) >= 26:
        header = int.from_bytes(head[14:18], 'little')
        wh = ((int.from_bytes(head[18:20], 'little'), int.from_bytes(head[20:22], 'little'))
              if header == 12 else (abs(int.from_bytes(head[18:22], 'little', signed=True)),
                                    abs(int.from_bytes(head[22:26], 'little', signed=True))))
      elif head[:4] == b'RIFF' and head[8:12] == b'WEBP':
        chunk, b = head[12:16], head
        le = lambda i, j: int.from_bytes(b[i:j], 'little')
        if chunk == b'VP8X':
          wh = 1 + le(24, 27), 1 + le(27, 30)
          pixel_bytes = 8 if b[20:21] and b[20] & 0x02 else 1   # animated: canvas + frame, RGBA
        elif chunk == b'VP8L' and len(b) >= 25:
          wh = (1 + (b[21] | (b[22] & 0x3F) << 8),
                1 + (b[22] >> 6 | b[23] << 2 | (b[24] & 0x0F) << 10))
        elif chunk == b'VP8 ' and len(b) >= 30:
          wh = le(26, 28) & 0x3FFF, le(28, 30) & 0x3FFF
      elif head[:1] == b'P' and head[1:2] in b'123456fF' and len(head) > 2:
        wh = _pnm_size(head)
        pixel_bytes = 12 if head[1:2] == b'F' else 1   # colour PFM: 3 float32 (at most 6 else)
      else:
        raise ValueError(f'image {name!r}: not a format this reader takes ({IMAGE_FORMATS})')
  except _Refused as e:
    raise ValueError(f'image {name!r}: refused header ({e})') from None
  if wh is None and not ended:
    raise ValueError(f'image {name!r} is truncated (it ends before its image size)')
  if wh is None or min(wh) < 1:
    raise ValueError(f'image {name!r}: broken header (no image size, a side of 0, or a PNM '
                     'header read two ways: a number not ended by whitespace, a comment '
                     'ending at a lone CR)')
  if max(wh) > MAX_IMAGE_SIDE:
    raise ValueError(f'image {name!r} is {wh[0]} x {wh[1]} pixels, a side over the limit of '
                     f'{MAX_IMAGE_SIDE:,}')
  if wh[0] * wh[1] > MAX_IMAGE_PIXELS:
    raise ValueError(f'image {name!r} is {wh[0]} x {wh[1]} pixels, over the limit of '
                     f'{MAX_IMAGE_PIXELS:,} (resize it first)')
  if wh[0] * wh[1] * pixel_bytes > MAX_DECODED_BYTES:
    raise ValueError(f'image {name!r} is {wh[0]} x {wh[1]} pixels of {pixel_bytes} bytes, '
                     f'over the limit of {MAX_DECODED_BYTES:,} bytes decoded (resize it or '
                     'reduce its depth first)')
  if not ended:
    raise ValueError(f'image {name!r} is truncated (its structure ends before the end '
                     'marker): the file was cut short')
  return wh


def read_image(path: str | os.PathLike, color: bool = False) -> np.ndarray:
  """Reads `path` as uint8 gray `[H, W]` (IMREAD_GRAYSCALE) or RGB `[H, W, 3]`, after
  `check_image_file`."""
  image = _decode(path, cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE)
  if image is None:
    raise FileNotFoundError(f'cannot read image {os.fspath(path)!r} (missing or not an image)')
  return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if color else image


def _decode(path, flag: int):
  """`cv2.imread(path, flag)` after `check_image_file` (None if OpenCV reads nothing); an
  OpenCV exception, or an image of another size than its header declared (turned by its
  EXIF orientation or not), becomes a ValueError naming the file."""
  wh = check_image_file(path)
  try:
    image = cv2.imread(os.fspath(path), flag)
  except cv2.error as e:
    raise ValueError(f'image {os.fspath(path)!r} could not be decoded by OpenCV '
                     f'({str(e).strip().splitlines()[-1][:200]})') from None
  if image is not None and (image.shape[1], image.shape[0]) not in (wh, wh[::-1]):
    raise ValueError(f'image {os.fspath(path)!r} decoded as {image.shape[1]} x '
                     f'{image.shape[0]} pixels, not the {wh[0]} x {wh[1]} its header declares')
  return image


def rgb_to_gray(rgb: np.ndarray) -> np.ndarray:
  """uint8 RGB `[H, W, 3]` -> uint8 gray `[H, W]` (cv2 RGB2GRAY)."""
  return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def resized_wh(w: int, h: int, resize: int | None, df: int | None) -> tuple[int, int]:
  """Official `get_resized_wh` then `get_divisible_wh`: (w_new, h_new)."""
  if resize is not None:
    scale = resize / max(h, w)
    w, h = int(round(w * scale)), int(round(h * scale))
  if df is not None:
    w, h = int(w // df * df), int(h // df * df)
  return w, h


def pad_bottom_right(array: np.ndarray, size: int) -> np.ndarray:
  """Zero pads a 2-D `array` `[h, w]` to `[size, size]`, content top-left."""
  if array.ndim != 2:
    raise ValueError(f'pad_bottom_right expects a 2-D array, got shape {array.shape}')
  if size < max(array.shape):
    raise ValueError(f'cannot pad an array of shape {array.shape} to {size}x{size}')
  padded = np.zeros((size, size), array.dtype)
  padded[:array.shape[0], :array.shape[1]] = array
  return padded


def normalize_image(image: np.ndarray) -> np.ndarray:
  """Official `read_pretrain_gray` normalisation of an UNPADDED float32 image.

  `(x - mean) / (std + 1e-6)` with numpy's biased std (ddof 0), float32.
  """
  return (image - image.mean()) / (image.std() + 1e-6)


def prepare_gray(gray: np.ndarray, *, resize: int | None, df: int | None, pad: bool,
                 coarse_stride: int, with_norm: bool = False) -> dict[str, np.ndarray]:
  """Resizes / pads one uint8 gray image `[h, w]` into the batch fields.

  Returns `image` float32 `[H, W]` (u8/255, zero padded), `pixel_mask` bool
  `[H, W]`, `mask` bool `[H/s, W/s]` (`pixel_mask[::s, ::s]`, the official
  nearest 1/8 interpolation), `scale` float32 `[2]` = (w/w_new, h/h_new) and,
  with `with_norm`, `image_norm` float32 `[H, W]` (normalised before padding).
  Without `pad`, `[H, W]` is the resized size and the masks are all True.
  """
  if gray.ndim != 2 or gray.dtype != np.uint8:
    raise ValueError(f'prepare_gray expects uint8 [h, w], got {gray.dtype} {gray.shape}')
  h, w = gray.shape
  w_new, h_new = resized_wh(w, h, resize, df)
  if w_new <= 0 or h_new <= 0:
    raise ValueError(f'image of size {w}x{h} resizes to an empty {w_new}x{h_new}')
  gray = cv2.resize(gray, (w_new, h_new))
  image = gray.astype(np.float32) / 255
  fields = {'scale': np.array([w / w_new, h / h_new], np.float32)}
  pixel_mask = np.ones((h_new, w_new), bool)
  norm = normalize_image(image) if with_norm else None
  if pad:
    size = max(h_new, w_new)
    image, pixel_mask = pad_bottom_right(image, size), pad_bottom_right(pixel_mask, size)
    norm = pad_bottom_right(norm, size) if with_norm else None
  fields.update(image=image, pixel_mask=pixel_mask,
                mask=np.ascontiguousarray(pixel_mask[::coarse_stride, ::coarse_stride]))
  if with_norm:
    fields['image_norm'] = norm
  return fields


def pair_fields(fields0: dict[str, np.ndarray], fields1: dict[str, np.ndarray]) -> dict:
  """Merges two `prepare_gray` results: `image` -> `image0`, `image_norm` -> `image0_norm`."""
  def name(key, i):
    return f'image{i}_norm' if key == 'image_norm' else f'{key}{i}'
  out = {name(k, 0): v for k, v in fields0.items()}
  out.update({name(k, 1): v for k, v in fields1.items()})
  return out


# ----------------------------------------------------------------------------
# Thermal input: 14/16-bit (or float) radiometric frames.
# ----------------------------------------------------------------------------
THERMAL_METHODS = ('minmax', 'percentile', 'fixed')


def read_thermal(path: str | os.PathLike) -> np.ndarray:
  """Reads `path` in gray at its native depth: uint8, uint16 or float32 `[H, W]`.

  `cv2.IMREAD_ANYDEPTH` (no colour flag): a 16-bit PNG or TIFF stays 16-bit
  (`IMREAD_GRAYSCALE`, what `read_image` and the official loaders use, drops it
  to 8 bits), a float TIFF stays float; colour files are converted to gray by
  OpenCV as `IMREAD_GRAYSCALE` does, and an 8-bit file reads exactly as there.
  Feed the result to `normalize_thermal` for a uint8 or [0, 1] image.
  """
  name = os.fspath(path)
  image = _decode(name, cv2.IMREAD_ANYDEPTH)   # FileNotFoundError if missing, ValueError if refused
  if image is None:
    raise ValueError(f'image {name!r} could not be decoded by OpenCV (a variant of its format '
                     'OpenCV does not read, or damaged data)')
  if image.ndim == 3:   # OpenCV builds that keep the channels of some TIFFs
    image = cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2GRAY)
  return image


def normalize_thermal(array: np.ndarray, method: str = 'minmax', low: float | None = None,
                      high: float | None = None, dtype=np.uint8) -> np.ndarray:
  """Maps a thermal frame (any integer or float dtype) linearly onto 8 bits or [0, 1].

  `[low, high]` goes to `[0, 255]` (dtype uint8, rounded) or `[0, 1]` (a float
  dtype), values outside are clipped; NaN / inf pixels are ignored for the
  range and map to 0. The range per `method`:

  * `'minmax'`: the frame's own minimum and maximum (`low` / `high` not allowed);
  * `'percentile'`: percentiles `low` and `high` of the frame (default 1 and 99),
    robust to a few hot or dead pixels;
  * `'fixed'`: `low` and `high` in the frame's raw units (required), e.g. the
    camera's counts for a scene's temperature span, so every frame of a
    sequence gets the same mapping.

  A constant frame (high == low) maps to 0 everywhere.
  """
  if method not in THERMAL_METHODS:
    raise ValueError(f'method must be one of {THERMAL_METHODS}, got {method!r}')
  arr = np.asarray(array)
  if arr.size == 0 or arr.dtype.kind not in 'uif':
    raise ValueError(f'array must be a non-empty integer or float image, got {arr.dtype} '
                     f'{arr.shape}')
  dtype = np.dtype(dtype)
  if dtype != np.uint8 and dtype.kind != 'f':
    raise ValueError(f'dtype must be uint8 or a float dtype, got {dtype}')
  if arr.dtype.kind == 'f':
    finite = np.isfinite(arr)
    valid = arr[finite] if not finite.all() else arr.reshape(-1)
  else:
    finite, valid = None, arr.reshape(-1)   # integers: all finite, no copy
  if method == 'minmax':
    if low is not None or high is not None:
      raise ValueError("method='minmax' takes its range from the frame: pass no low / high")
    lo, hi = (float(valid.min()), float(valid.max())) if valid.size else (0.0, 0.0)
  elif method == 'percentile':
    p_lo, p_hi = 1.0 if low is None else float(low), 99.0 if high is None else float(high)
    if not 0 <= p_lo < p_hi <= 100:
      raise ValueError(f'percentiles must satisfy 0 <= low < high <= 100, got {p_lo}, {p_hi}')
    lo, hi = ((float(v) for v in np.percentile(valid, [p_lo, p_hi])) if valid.size
              else (0.0, 0.0))
  else:
    if low is None or high is None or not np.isfinite([low, high]).all() or not low < high:
      raise ValueError(f"method='fixed' needs finite low < high, got {low}, {high}")
    lo, hi = float(low), float(high)
  del valid
  # float64 maths in row blocks, written into the result: memory ~ the result, not 4x it.
  out = np.zeros(arr.shape, dtype)
  if hi > lo:
    rows = max(1, (1 << 20) // max(1, int(np.prod(arr.shape[1:]))))
    for r in range(0, arr.shape[0], rows):
      # Halves (exact): a float64 frame spanning -1e308..1e308 overflowed hi - lo to inf.
      half = arr[r:r + rows].astype(np.float64) / 2
      unit = np.clip((half - lo / 2) / (hi / 2 - lo / 2), 0.0, 1.0)
      if finite is not None:
        unit[~finite[r:r + rows]] = 0.0
      out[r:r + rows] = np.round(unit * 255.0) if dtype == np.uint8 else unit
  return out


def read_gray_unit(path: str | os.PathLike, method: str = 'minmax', low: float | None = None,
                   high: float | None = None) -> np.ndarray:
  """float32 gray `[H, W]` in [0, 1] from any file: 8-bit as `u8 / 255` (what reading
  with `IMREAD_GRAYSCALE` gives), 16-bit or float files through `normalize_thermal`."""
  image = read_thermal(path)
  if image.dtype == np.uint8:   # one float32 result, the values of astype(float32) / 255
    return np.divide(image, np.float32(255), dtype=np.float32)
  return normalize_thermal(image, method, low, high, dtype=np.float32)
