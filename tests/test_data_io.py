"""Image helpers, the batch-format checker and the pretraining normalisation."""
import os
import struct
import subprocess
import sys
import zlib

import cv2
import numpy as np
import pytest

from xoftr_jax.data import batch
from xoftr_jax.data import io
from xoftr_jax.data import kaist


def test_resized_wh_official_rounding():
  assert io.resized_wh(1000, 600, 640, 8) == (640, 384)
  assert io.resized_wh(190, 250, 192, 8) == (144, 192)    # round(145.9) = 146 -> 144
  assert io.resized_wh(641, 333, None, 8) == (640, 328)
  assert io.resized_wh(641, 333, None, None) == (641, 333)


def test_prepare_gray_pads_bottom_right():
  gray = np.random.default_rng(0).integers(1, 256, (50, 80), dtype=np.uint8)
  f = io.prepare_gray(gray, resize=64, df=8, pad=True, coarse_stride=8)
  assert f['image'].shape == (64, 64) and f['image'].dtype == np.float32
  assert f['pixel_mask'][:40].all() and not f['pixel_mask'][40:].any()
  assert f['mask'].shape == (8, 8) and f['mask'][:5].all() and not f['mask'][5:].any()
  np.testing.assert_array_equal(f['scale'], np.float32([80 / 64, 50 / 40]))
  resized = cv2.resize(gray, (64, 40))
  np.testing.assert_array_equal(f['image'][:40], resized.astype(np.float32) / 255)
  assert not f['image'][40:].any()
  unpadded = io.prepare_gray(gray, resize=64, df=8, pad=False, coarse_stride=8)
  assert unpadded['image'].shape == (40, 64) and unpadded['mask'].shape == (5, 8)
  assert unpadded['pixel_mask'].all() and unpadded['mask'].all()


def test_prepare_gray_rejects_bad_input():
  with pytest.raises(ValueError, match='uint8'):
    io.prepare_gray(np.zeros((8, 8), np.float32), resize=8, df=8, pad=True, coarse_stride=8)
  with pytest.raises(ValueError, match='cannot pad'):
    io.pad_bottom_right(np.zeros((5, 9)), 8)
  with pytest.raises(FileNotFoundError, match='nowhere.png'):
    io.read_image('/nowhere.png')


def test_pretrain_normalisation_matches_fixture(fixtures_dir):
  with np.load(fixtures_dir / 'pretrain_step.npz') as f:
    ref = dict(f)
  for i in (0, 1):
    for b in range(ref[f'image{i}'].shape[0]):
      valid = ref[f'full_mask{i}'][b]
      h, w = valid.any(1).sum(), valid.any(0).sum()
      image = ref[f'image{i}'][b, 0][:h, :w]
      np.testing.assert_array_equal(image.mean(), ref[f'image{i}_mean'][b].ravel()[0])
      np.testing.assert_array_equal(image.std(), ref[f'image{i}_std'][b].ravel()[0])
      expected = ref[f'image{i}_norm'][b, 0]
      np.testing.assert_array_equal(
          io.pad_bottom_right(io.normalize_image(image), valid.shape[0]), expected)
      np.testing.assert_array_equal(ref[f'mask{i}'][b], valid[::8, ::8])


def test_mim_mask_counts_match_fixture(fixtures_dir):
  with np.load(fixtures_dir / 'pretrain_step.npz') as f:
    ref = dict(f)
  size = ref['image0'].shape[-1]
  patch = int(ref['cfg_pretrain_patch_size'])
  margins = tuple(ref['cfg_pretrain_mae_margins'])
  side = size // patch
  bottom_rows = int(margins[1] * side)
  for seed in range(5):
    ours = kaist.mim_mask(size, patch, float(ref['cfg_pretrain_mask_ratio']), margins,
                          np.random.default_rng(seed))
    assert ours.shape == ref['mae_mask0'].shape[1:] and ours.dtype == np.float32
    for official in (ref['mae_mask0'], ref['mae_mask1']):
      for m in official:
        assert ours.sum() == m.sum()
        if bottom_rows:
          assert not m.reshape(side, side)[-bottom_rows:].any()
          assert not ours.reshape(side, side)[-bottom_rows:].any()


def test_mim_mask_official_640_setting():
  m = kaist.mim_mask(640, 64, 0.5, (0, 0.4, 0, 0), np.random.default_rng(0)).reshape(10, 10)
  assert m.sum() == 30 and not m[6:].any()   # keep int(100 * (1 - 0.5 * 0.6)) = 70
  m = kaist.mim_mask(256, 64, 0.5, (0.25, 0, 0.25, 0.25), np.random.default_rng(1)).reshape(4, 4)
  assert not m[0].any() and not m[:, 0].any() and not m[:, 3].any()


def _example():
  pixel_mask = np.zeros((16, 16), bool)
  pixel_mask[:16, :8] = True
  image = np.where(pixel_mask, 0.5, 0).astype(np.float32)
  return {'image0': image, 'image1': image.copy(), 'pixel_mask0': pixel_mask,
          'pixel_mask1': pixel_mask.copy(), 'mask0': pixel_mask[::8, ::8].copy(),
          'mask1': pixel_mask[::8, ::8].copy(), 'scale0': np.ones(2, np.float32),
          'scale1': np.ones(2, np.float32), 'warp_kind': np.int32(1),
          'H_0to1': np.eye(3, dtype=np.float32), 'pair_id': 'a/b/c|d'}


def test_check_example_names_the_problem():
  batch.check_example(_example())
  for key, value, match in [('H_0to1', np.eye(3), 'H_0to1: dtype float64'),
                            ('mask1', np.ones((2, 2), bool), 'mask1'),
                            ('scale0', np.ones(3, np.float32), 'scale0: shape'),
                            ('warp_kind', np.int32(3), 'warp_kind')]:
    bad = _example()
    bad[key] = value
    with pytest.raises(ValueError, match=match):
      batch.check_example(bad)
  bad = _example()
  bad['image0'][0, 12] = 0.3
  with pytest.raises(ValueError, match='not zero where pixel_mask0'):
    batch.check_example(bad)
  bad = _example()
  bad['warp_kind'] = np.int32(0)
  with pytest.raises(ValueError, match=r"misses \['K0', 'K1', 'T_0to1', 'T_1to0'\]"):
    batch.check_example(bad)


# ----------------------------------------------------------------------------
# Thermal input: 16-bit files and normalisation.
# ----------------------------------------------------------------------------
def _thermal_frame():
  """uint16 [40, 50]: a 14-bit-like ramp around 7000 counts with a hot pixel."""
  frame = (7000 + np.arange(40 * 50).reshape(40, 50) % 1200).astype(np.uint16)
  frame[3, 4] = 65535
  return frame


@pytest.mark.parametrize('suffix', ['.png', '.tiff'])
def test_read_thermal_keeps_16_bits(tmp_path, suffix):
  frame = _thermal_frame()
  path = tmp_path / f'frame{suffix}'
  assert cv2.imwrite(str(path), frame)
  read = io.read_thermal(path)
  assert read.dtype == np.uint16
  np.testing.assert_array_equal(read, frame)
  # What the 8-bit reader makes of the same file: the 16 bits are gone.
  assert io.read_image(path).dtype == np.uint8
  unit = io.read_gray_unit(path, 'percentile')
  assert unit.dtype == np.float32 and unit.shape == frame.shape
  assert unit.min() == 0 and unit.max() == 1 and len(np.unique(unit)) > 256


def test_read_thermal_colour_16_bit_and_8_bit(tmp_path):
  frame = _thermal_frame()
  colour = np.stack([frame, frame, frame], -1)
  assert cv2.imwrite(str(tmp_path / 'c.tiff'), colour)
  read = io.read_thermal(tmp_path / 'c.tiff')
  assert read.dtype == np.uint16 and read.shape == frame.shape
  assert np.abs(read.astype(int) - frame).max() <= 1
  # 8-bit files read exactly as IMREAD_GRAYSCALE reads them.
  rgb = np.random.default_rng(0).integers(0, 256, (30, 20, 3), dtype=np.uint8)
  assert cv2.imwrite(str(tmp_path / 'c8.png'), rgb)
  np.testing.assert_array_equal(io.read_thermal(tmp_path / 'c8.png'),
                                io.read_image(tmp_path / 'c8.png'))
  np.testing.assert_array_equal(io.read_gray_unit(tmp_path / 'c8.png'),
                                io.read_image(tmp_path / 'c8.png').astype(np.float32) / 255)
  with pytest.raises(FileNotFoundError, match='nowhere.tiff'):
    io.read_thermal(tmp_path / 'nowhere.tiff')
  (tmp_path / 'junk.png').write_bytes(b'not an image')
  with pytest.raises(ValueError, match='junk.png'):
    io.read_thermal(tmp_path / 'junk.png')


def test_normalize_thermal_methods():
  frame = _thermal_frame()
  minmax = io.normalize_thermal(frame)
  assert minmax.dtype == np.uint8 and minmax.min() == 0 and minmax[3, 4] == 255
  assert minmax[frame < 65535].max() < 20   # the hot pixel squeezes everything else
  robust = io.normalize_thermal(frame, 'percentile')
  lo, hi = np.percentile(frame, [1, 99])
  expected = np.round(np.clip((frame - lo) / (hi - lo), 0, 1) * 255).astype(np.uint8)
  np.testing.assert_array_equal(robust, expected)
  assert robust[frame < 65535].max() == 255
  fixed = io.normalize_thermal(frame, 'fixed', 7000, 8200, dtype=np.float32)
  assert fixed.dtype == np.float32
  np.testing.assert_allclose(fixed[0, :3], (frame[0, :3] - 7000) / 1200, atol=1e-6)
  assert fixed[3, 4] == 1.0 and fixed.min() == 0.0
  # Float frames (temperatures), NaN pixels and constant frames.
  celsius = np.array([[20.0, np.nan], [30.0, 25.0]])
  np.testing.assert_allclose(io.normalize_thermal(celsius, dtype=float), [[0, 0], [1, 0.5]])
  assert not io.normalize_thermal(np.full((4, 4), 7000, np.uint16)).any()


@pytest.mark.parametrize('kwargs,message', [
    ({'method': 'log'}, 'method must be one of'),
    ({'method': 'minmax', 'low': 0}, 'pass no low / high'),
    ({'method': 'percentile', 'low': 50, 'high': 10}, 'percentiles'),
    ({'method': 'fixed', 'low': 10}, 'needs finite low < high'),
    ({'dtype': np.int16}, 'dtype must be'),
])
def test_normalize_thermal_rejects_bad_settings(kwargs, message):
  with pytest.raises(ValueError, match=message):
    io.normalize_thermal(_thermal_frame(), **kwargs)
  with pytest.raises(ValueError, match='non-empty'):
    io.normalize_thermal(np.zeros((0, 3), np.uint16))


@pytest.mark.parametrize('suffix', ['.png', '.jpg', '.tiff', '.bmp', '.webp', '.pgm'])
def test_image_files_declare_their_size_before_decoding(tmp_path, suffix):
  path = tmp_path / f'a{suffix}'
  assert cv2.imwrite(str(path), np.random.default_rng(0).integers(0, 256, (37, 53), np.uint8))
  assert io.check_image_file(path) == (53, 37)


def _png_header(w: int, h: int) -> bytes:
  chunk = lambda kind, data: (struct.pack('>I', len(data)) + kind + data
                              + struct.pack('>I', zlib.crc32(kind + data)))
  return (b'\x89PNG\r\n\x1a\n' + chunk(b'IHDR', struct.pack('>IIBBBBB', w, h, 8, 0, 0, 0, 0))
          + chunk(b'IEND', b''))


def test_hostile_image_files_are_refused_before_decoding(tmp_path):
  """A 57-byte PNG declaring 30000 x 30000 pixels (OpenCV would allocate 900 MB, and the
  float conversion 8x that), a file cut short (OpenCV decodes the rest as grey with a
  warning), and a format the reader does not know: ValueError naming the file."""
  (tmp_path / 'huge.png').write_bytes(_png_header(30_000, 30_000))
  with pytest.raises(ValueError, match=r"huge.png' is 30000 x 30000 pixels, over the limit"):
    io.read_thermal(tmp_path / 'huge.png')
  image = np.random.default_rng(0).integers(0, 256, (64, 64), np.uint8)
  for suffix in ('.png', '.jpg'):
    assert cv2.imwrite(str(tmp_path / f'whole{suffix}'), image)
    data = (tmp_path / f'whole{suffix}').read_bytes()
    (tmp_path / f'cut{suffix}').write_bytes(data[:len(data) // 2])
    with pytest.raises(ValueError, match=f"cut{suffix}' is truncated"):
      io.read_image(tmp_path / f'cut{suffix}')
  (tmp_path / 'a.gif').write_bytes(b'GIF89a' + bytes(64))
  with pytest.raises(ValueError, match="a.gif': not a format this reader takes"):
    io.read_gray_unit(tmp_path / 'a.gif')


def test_image_headers_that_lie_are_read_as_decoders_read_them(tmp_path):
  """An FF D9 in a JPEG comment does not end the file (the marker walk
  skips segments by length), a TIFF size tag given twice is refused (libtiff keeps the first),
  a PNM comment ends at LF only, never at \\x85 (str.splitlines would)."""
  image = np.random.default_rng(1).integers(0, 256, (64, 64), np.uint8)
  data = cv2.imencode('.jpg', image)[1].tobytes()
  comment = b'\xff\xfe\x00\x04\xff\xd9'
  (tmp_path / 'com.jpg').write_bytes(data[:2] + comment + data[2:len(data) // 3])
  with pytest.raises(ValueError, match="com.jpg' is truncated"):
    io.check_image_file(tmp_path / 'com.jpg')
  (tmp_path / 'whole.jpg').write_bytes(data[:2] + comment + data[2:])
  assert io.check_image_file(tmp_path / 'whole.jpg') == (64, 64)
  tag = lambda t, v: struct.pack('<HHII', t, 3, 1, v)
  (tmp_path / 'dup.tif').write_bytes(b'II*\x00' + struct.pack('<IH', 8, 3) + tag(256, 16384)
                                     + tag(257, 16384) + tag(256, 1) + bytes(4))
  with pytest.raises(ValueError, match='dup.tif.: refused header .TIFF tag 256 given twice'):
    io.check_image_file(tmp_path / 'dup.tif')
  (tmp_path / 'c.pgm').write_bytes(b'P5\n#\x85 1 1\n16384 16384\n255\n')
  with pytest.raises(ValueError, match='is 16384 x 16384 pixels'):
    io.check_image_file(tmp_path / 'c.pgm')


def test_tiff_tiles_and_jpeg_scans_are_bounded(tmp_path):
  """A TIFF whose one tile is 16384 x 16368 for a 1 x 1 image (libtiff fills the
  whole tile: 1 GB), and a JPEG of 3,000 scans (23 s of decoding for 434 KB)."""
  tag = lambda t, v: struct.pack('<HHII', t, 3, 1, v)
  (tmp_path / 'tile.tif').write_bytes(b'II*\x00' + struct.pack('<IH', 8, 4) + tag(256, 1)
                                      + tag(257, 1) + tag(322, 16384) + tag(323, 16368) + bytes(4))
  with pytest.raises(ValueError, match='tile.tif.: refused header .a TIFF tile larger'):
    io.check_image_file(tmp_path / 'tile.tif')
  (tmp_path / 'tile4.tif').write_bytes(b'II*\x00' + struct.pack('<IH', 8, 4) + tag(256, 4096)
                                       + tag(257, 4096) + tag(322, 8192) + tag(323, 8192) + bytes(4))
  with pytest.raises(ValueError, match='tile4.tif.: refused header .a TIFF tile'):   # 4x the image
    io.check_image_file(tmp_path / 'tile4.tif')
  data = cv2.imencode('.jpg', np.zeros((16, 16), np.uint8))[1].tobytes()
  sos = data.index(b'\xff\xda')
  end = data.index(b'\xff\xd9', sos)
  (tmp_path / 'scans.jpg').write_bytes(data[:sos] + data[sos:end] * 300 + b'\xff\xd9')
  with pytest.raises(ValueError, match='scans.jpg.: refused header .JPEG scans costing more'):
    io.check_image_file(tmp_path / 'scans.jpg')
  # Each scan costs its components x (its band + 8): 14 full gray scans are 14 x 72 = 1008
  # coefficient passes, under the limit of 1024, 15 over it (255 refinement scans of 63
  # coefficients took 16 s at 8192^2, 255 DC refinements of 4 components 6.4 s).
  (tmp_path / 'cost.jpg').write_bytes(data[:sos] + data[sos:end] * 14 + b'\xff\xd9')
  assert io.check_image_file(tmp_path / 'cost.jpg') == (16, 16)
  (tmp_path / 'cost.jpg').write_bytes(data[:sos] + data[sos:end] * 15 + b'\xff\xd9')
  with pytest.raises(ValueError, match='costing more than 1024 coefficient passes'):
    io.check_image_file(tmp_path / 'cost.jpg')
  progressive = cv2.imencode('.jpg', np.zeros((64, 48, 3), np.uint8), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
  (tmp_path / 'p.jpg').write_bytes(progressive[1].tobytes())
  assert io.check_image_file(tmp_path / 'p.jpg') == (48, 64)


def test_jpeg_bytes_between_segments_are_skipped_as_libjpeg_skips_them(tmp_path):
  """libjpeg skips stray bytes and an FF 00 between segments and reads on (a walk that read
  `FF 00 LL LL` as a segment saw an 8 x 8 frame where libjpeg decoded a hidden 16384 x
  16384 one); the walk now reaches the marker libjpeg reaches. libpng inflates every zTXt
  chunk (1000 in a 64 x 64 PNG: 46 s)."""
  data = cv2.imencode('.jpg', np.zeros((8, 8), np.uint8))[1].tobytes()
  dqt = data.index(b'\xff\xdb')
  for stray in (b'\xff\x00\x00\x04', b'\x00\x00', b'\x12\xff\x00\xff'):
    assert _checked_bytes(data[:dqt] + stray + data[dqt:], tmp_path) == (8, 8)
  sof = bytes.fromhex('ffc0000b08400040000101110000')   # a 16384 x 16384 frame, one component
  (tmp_path / 'hidden.jpg').write_bytes(data[:2] + b'\xff\x00\x00\x10' + sof + data[2:])
  with pytest.raises(ValueError, match='a second JPEG frame'):   # the hidden one is read first
    io.check_image_file(tmp_path / 'hidden.jpg')
  (tmp_path / 'hidden.jpg').write_bytes(data[:2] + b'\xff\x00\x00\x10' + sof + b'\xff\xd9')
  with pytest.raises(ValueError, match='16384 x 16384 pixels, over the limit'):
    io.check_image_file(tmp_path / 'hidden.jpg')
  png = cv2.imencode('.png', np.zeros((8, 8), np.uint8))[1].tobytes()
  ztxt = b'k\x00\x00' + zlib.compress(b'\x00' * 4096)
  chunk = (struct.pack('>I', len(ztxt)) + b'zTXt' + ztxt
           + struct.pack('>I', zlib.crc32(b'zTXt' + ztxt)))
  body = png.index(b'IDAT') - 4
  (tmp_path / 'few.png').write_bytes(png[:body] + chunk * io.MAX_PNG_COMPRESSED_CHUNKS + png[body:])
  assert io.check_image_file(tmp_path / 'few.png') == (8, 8)
  assert io.read_image(tmp_path / 'few.png').shape == (8, 8)
  (tmp_path / 'many.png').write_bytes(png[:body] + chunk * (io.MAX_PNG_COMPRESSED_CHUNKS + 1)
                                      + png[body:])
  with pytest.raises(ValueError, match=r"many.png': refused header \(more than 16 compressed"):
    io.check_image_file(tmp_path / 'many.png')
  itxt = b'k\x00\x00\x00\x00\x00' + b'plain text'   # flag 0: libpng inflates nothing
  chunk = (struct.pack('>I', len(itxt)) + b'iTXt' + itxt
           + struct.pack('>I', zlib.crc32(b'iTXt' + itxt)))
  (tmp_path / 'itxt.png').write_bytes(png[:body] + chunk * 40 + png[body:])
  assert io.check_image_file(tmp_path / 'itxt.png') == (8, 8)


def _checked_bytes(data: bytes, tmp_path):
  (tmp_path / 'ok.jpg').write_bytes(data)
  shape = cv2.imread(str(tmp_path / 'ok.jpg'), cv2.IMREAD_GRAYSCALE).shape
  assert io.check_image_file(tmp_path / 'ok.jpg') == shape[::-1]
  return shape[::-1]


def test_jpeg_marker_codes_libjpeg_refuses_are_refused(tmp_path):
  """The walk refuses the marker codes it does not take (reserved, TEM, JPGn) wherever it
  meets them: in a scan with restarts libjpeg skips a reserved one and decodes the scans
  behind it, which a walk that read it as a segment had jumped over (2,000 hidden scans in
  a 20-KB file: 54 s). Restart markers, a short segment and a second SOI are checked too."""
  image = np.random.default_rng(2).integers(0, 256, (64, 64), np.uint8)
  rst = cv2.imencode('.jpg', image, [cv2.IMWRITE_JPEG_RST_INTERVAL, 1])[1].tobytes()
  assert b'\xff\xdd' in rst and _checked_bytes(rst, tmp_path) == (64, 64)
  end = rst.rindex(b'\xff\xd9')
  for code in (0x01, 0x02, 0x7F, 0xBF, 0xF0):
    hidden = rst[:end] + bytes([0xFF, code, 0x00, 0x04, 0xAB, 0xCD]) + rst[end:]
    (tmp_path / 'r.jpg').write_bytes(hidden)
    with pytest.raises(ValueError, match=f'JPEG marker FF {code:02X} at offset'):
      io.check_image_file(tmp_path / 'r.jpg')
  for garbage, why in ((b'\xff\xd8', 'a second JPEG start-of-image'),
                       (b'\xff\xfe\x00\x01', 'a JPEG segment of length 1'),
                       (b'\xff\xda\x00\x02', 'a JPEG scan header of length 2')):
    (tmp_path / 'g.jpg').write_bytes(rst[:2] + garbage + rst[2:])
    with pytest.raises(ValueError, match=why):
      io.check_image_file(tmp_path / 'g.jpg')


def test_jpeg_scan_data_is_searched_not_stepped(tmp_path):
  """Stuffed FF 00 pairs and restart markers in a scan are skipped by one
  search (stepping over 10 M of them took 6 s), and a scan still ends at its real marker."""
  data = cv2.imencode('.jpg', np.zeros((8, 8), np.uint8))[1].tobytes()
  end = data.rindex(b'\xff\xd9')
  (tmp_path / 'stuffed.jpg').write_bytes(data[:end] + b'\xff\x00\xff\xd3' * 500_000 + data[end:])
  assert io.check_image_file(tmp_path / 'stuffed.jpg') == (8, 8)
  (tmp_path / 'cut.jpg').write_bytes(data[:end] + b'\xff\x00' * 500_000)
  with pytest.raises(ValueError, match="cut.jpg' is truncated"):
    io.check_image_file(tmp_path / 'cut.jpg')


def test_jpeg_walk_holds_a_window_not_the_file(tmp_path, monkeypatch):
  """The walk reads through a 1-MiB window (a sparse 1-GiB JPEG, 8 KB on disk, took 1.09 GB
  when read whole), and gives the same answers whatever the window: markers split across
  windows, stuffing, restarts and fill bytes included."""
  import tracemalloc
  data = cv2.imencode('.jpg', np.zeros((8, 8), np.uint8))[1].tobytes()
  end = data.rindex(b'\xff\xd9')
  with open(tmp_path / 'sparse.jpg', 'wb') as f:
    f.write(data[:end])
    f.seek(64 << 20)   # 64 MiB of zeros in the scan, a hole on disk
    f.write(b'\xff\xd9')
  tracemalloc.start()
  assert io.check_image_file(tmp_path / 'sparse.jpg') == (8, 8)
  peak = tracemalloc.get_traced_memory()[1]
  tracemalloc.stop()
  assert peak < 4 << 20, peak
  image = np.random.default_rng(3).integers(0, 256, (40, 56, 3), np.uint8)
  cases = {
      'rst.jpg': cv2.imencode('.jpg', image, [cv2.IMWRITE_JPEG_RST_INTERVAL, 1])[1].tobytes(),
      'prog.jpg': cv2.imencode('.jpg', image, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes(),
  }
  dqt = data.index(b'\xff\xdb')
  cases['fill.jpg'] = data[:dqt] + b'\x12\xff\x00' + b'\xff' * 9 + data[dqt:]
  cases['cut.jpg'] = data[:end] + b'\xff'
  cases['second.jpg'] = data[:2] + b'\xff\xff\xff\xd8' + data[2:]
  expected = {}
  for name, content in cases.items():
    (tmp_path / name).write_bytes(content)
    try:
      expected[name] = io.check_image_file(tmp_path / name)
    except ValueError as e:
      expected[name] = str(e)
  assert expected['rst.jpg'] == expected['prog.jpg'] == (56, 40)
  assert expected['fill.jpg'] == (8, 8) and 'truncated' in expected['cut.jpg']
  assert 'second JPEG start-of-image' in expected['second.jpg']
  for window in (2, 3, 5, 64):
    monkeypatch.setattr(io, '_WINDOW_BYTES', window)
    for name in cases:
      try:
        got = io.check_image_file(tmp_path / name)
      except ValueError as e:
        got = str(e)
      assert got == expected[name], (window, name)


def _tiff(entries, order='<'):
  """A TIFF header: one directory of (tag, type, count, value) entries, then 64 bytes."""
  body = b''.join(struct.pack(order + 'HHII', *e) if e[1] == 4 or e[2] != 1
                  else struct.pack(order + 'HHIHH', *e, 0) for e in entries)
  return ((b'II*\x00' if order == '<' else b'MM\x00*') + struct.pack(order + 'IH', 8, len(entries))
          + body + bytes(4) + bytes(64))


def test_tiff_compression_and_decoded_bytes_are_bounded(tmp_path):
  """A JPEG TIFF's strips are JPEG streams the walk does not see (98 refinement scans in a
  13-KB strip took 7.4 s), so only none / LZW / deflate / PackBits are read; and a 4-KB
  float64 TIFF (or a colour PFM) at the pixel limit decodes to more than 16-bit RGB would."""
  image = np.random.default_rng(4).integers(0, 256, (24, 32), np.uint8)
  for code in (1, 5, 8, 32773):
    ok, data = cv2.imencode('.tiff', image, [cv2.IMWRITE_TIFF_COMPRESSION, code])
    (tmp_path / f'c{code}.tif').write_bytes(data.tobytes())
    assert io.check_image_file(tmp_path / f'c{code}.tif') == (32, 24)
    np.testing.assert_array_equal(io.read_image(tmp_path / f'c{code}.tif'), image)
  size = [(256, 3, 1, 8192), (257, 3, 1, 8192)]
  for compression in (6, 7, 34712, 50001):
    (tmp_path / 'j.tif').write_bytes(_tiff(size + [(259, 3, 1, compression)]))
    with pytest.raises(ValueError, match=f'refused header .TIFF compression {compression} '):
      io.check_image_file(tmp_path / 'j.tif')
  (tmp_path / 'f64.tif').write_bytes(_tiff(size + [(258, 3, 1, 64)], '>'))
  with pytest.raises(ValueError, match='8192 x 8192 pixels of 8 bytes, over the limit'):
    io.check_image_file(tmp_path / 'f64.tif')
  (tmp_path / 'f64.tif').write_bytes(_tiff([(256, 3, 1, 4096), (257, 3, 1, 4096),
                                            (258, 3, 1, 64)]))
  assert io.check_image_file(tmp_path / 'f64.tif') == (4096, 4096)
  # Four 16-bit samples: their BitsPerSample values are stored apart (after the directory).
  rgba = size + [(277, 3, 1, 4), (258, 3, 4, 8 + 2 + 12 * 4 + 4)]
  data = bytearray(_tiff(rgba))
  at = 8 + 2 + 12 * 4 + 4
  data[at:at + 8] = struct.pack('<4H', 16, 16, 16, 16)
  (tmp_path / 'rgba.tif').write_bytes(bytes(data))
  with pytest.raises(ValueError, match='pixels of 8 bytes'):
    io.check_image_file(tmp_path / 'rgba.tif')
  (tmp_path / 'big.pfm').write_bytes(b'PF\n8192 8192\n-1.0\n' + bytes(64))
  with pytest.raises(ValueError, match='pixels of 12 bytes'):
    io.check_image_file(tmp_path / 'big.pfm')
  (tmp_path / 'gray.pfm').write_bytes(b'Pf\n8192 8192\n-1.0\n' + bytes(64))
  assert io.check_image_file(tmp_path / 'gray.pfm') == (8192, 8192)


def test_lying_tiff_tags_long_ff_runs_and_coefficient_memory(tmp_path):
  """A compression given as three values (stored apart, so its low bytes read as 8, deflate,
  while libtiff decoded JPEG strips) is refused; a 100,000-FF run ending in 00 is skipped in
  one pass (the search backtracked over every FF of it: quadratic); a progressive JPEG
  keeps 2 bytes a coefficient of each component, so 4 of them at 8192^2 are over the
  decoded-bytes limit, 3 not."""
  size = [(256, 3, 1, 64), (257, 3, 1, 64)]
  (tmp_path / 'c3.tif').write_bytes(_tiff(size + [(259, 3, 3, 8)]))
  with pytest.raises(ValueError, match='TIFF tag 259 with other than one value'):
    io.check_image_file(tmp_path / 'c3.tif')
  data = cv2.imencode('.jpg', np.zeros((8, 8), np.uint8))[1].tobytes()
  dqt = data.index(b'\xff\xdb')
  assert _checked_bytes(data[:dqt] + b'\xff' * 100_000 + b'\x00' + data[dqt:], tmp_path) == (8, 8)

  def frame(components):
    sof = bytes([0xFF, 0xC2, 0, 8 + 3 * components, 8, 0x20, 0, 0x20, 0, components])
    return b'\xff\xd8' + sof + b''.join(bytes([i, 0x11, 0]) for i in range(components)) + b'\xff\xd9'
  (tmp_path / 'p4.jpg').write_bytes(frame(4))
  with pytest.raises(ValueError, match='8192 x 8192 pixels of 8 bytes'):
    io.check_image_file(tmp_path / 'p4.jpg')
  (tmp_path / 'p3.jpg').write_bytes(frame(3))
  assert io.check_image_file(tmp_path / 'p3.jpg') == (8192, 8192)


def test_normalize_thermal_spans_the_whole_float64_range():
  """A float64 frame from -1e308 to 1e308 (hi - lo overflows to inf) maps onto [0, 1]: it
  gave zeros and a NaN, which reached the model."""
  frame = np.array([[-1e308, 0.0], [1e308, 5e307]])
  unit = io.normalize_thermal(frame, dtype=np.float32)
  np.testing.assert_allclose(unit, [[0, 0.5], [1, 0.75]], atol=1e-7)
  frame16 = np.random.default_rng(6).integers(0, 65536, (16, 16)).astype(np.uint16)
  lo, hi = float(frame16.min()), float(frame16.max())   # the halves change no bit elsewhere
  expected = ((frame16.astype(np.float64) - lo) / (hi - lo)).astype(np.float32)
  np.testing.assert_array_equal(io.normalize_thermal(frame16, dtype=np.float32), expected)


def test_decoders_whole_buffers_and_opencv_limits_are_checked_first(tmp_path):
  """What OpenCV would raise on (a side over 2^20: a 17-byte PGM) or hold whole (a JPEG of 4
  components in several scans, or in one scan of fewer, or over 8 bits keeps every
  coefficient; an animated WebP a
  canvas and a frame) is refused from the header, as are a million TIFF strips (6.4 s for
  4 MB); one-scan and 3-component frames, and still WebPs, pass."""
  (tmp_path / 'side.pgm').write_bytes(b'P5\n1 2000000\n255\n')
  with pytest.raises(ValueError, match='a side over the limit of 1,048,576'):
    io.check_image_file(tmp_path / 'side.pgm')

  def jpeg(components, per_scan=None, sof=0xC0, bits=8):
    """An 8192^2 JPEG header of `components` in scans of `per_scan`'s components (one of all)."""
    frame = bytes([0xFF, sof, 0, 8 + 3 * components, bits, 0x20, 0, 0x20, 0, components])
    frame += b''.join(bytes([i, 0x11, 0]) for i in range(components))
    per_scan = per_scan or [list(range(components))]
    body = b''.join(bytes([0xFF, 0xDA, 0, 6 + 2 * len(ids), len(ids)])
                    + b''.join(bytes([i, 0]) for i in ids) + bytes([0, 63, 0]) for ids in per_scan)
    return b'\xff\xd8' + frame + body + b'\xff\xd9'

  # one4: a single scan of one of 4 components (libjpeg buffers a frame whose first scan
  # holds fewer components than it has).
  for name, data, ok in (('seq4.jpg', jpeg(4), True),
                         ('multi4.jpg', jpeg(4, [[0], [1], [2], [3]]), False),
                         ('one4.jpg', jpeg(4, [[0]]), False),
                         ('multi3.jpg', jpeg(3, [[0], [1], [2]]), True),
                         ('b12.jpg', jpeg(4, None, 0xC1, 12), False),
                         ('lossless.jpg', jpeg(4, None, 0xC3), False)):
    (tmp_path / name).write_bytes(data)
    if ok:
      assert io.check_image_file(tmp_path / name) == (8192, 8192), name
    else:
      with pytest.raises(ValueError, match='8192 x 8192 pixels of 8 bytes'):
        io.check_image_file(tmp_path / name)
  for flags, ok in ((0x02, False), (0x10, True)):   # animation; alpha only
    vp8x = b'VP8X' + struct.pack('<IB3x', 10, flags) + (8191).to_bytes(3, 'little') * 2
    (tmp_path / 'w.webp').write_bytes(b'RIFF' + struct.pack('<I', 4 + len(vp8x)) + b'WEBP' + vp8x)
    if ok:
      assert io.check_image_file(tmp_path / 'w.webp') == (8192, 8192)
    else:
      with pytest.raises(ValueError, match='pixels of 8 bytes'):
        io.check_image_file(tmp_path / 'w.webp')
  strips = [(256, 3, 1, 16), (257, 4, 1, 1 << 20), (273, 4, io.MAX_TIFF_CHUNKS + 1, 4096)]
  (tmp_path / 's.tif').write_bytes(_tiff(strips))
  with pytest.raises(ValueError, match='more than 131,072 TIFF strips or tiles'):
    io.check_image_file(tmp_path / 's.tif')


def test_pnm_numbers_are_read_to_their_end_as_opencv_reads_them(tmp_path):
  """A PNM header padded so that its height straddles byte 1024 is read whole (a fixed
  1024-byte window once read 100 x 1 where OpenCV decoded 100 x 10000); a height that runs
  to the end of the bytes the check reads, or a number not ended by whitespace, is refused;
  whatever passes the check decodes at the size it declared, or the file is refused naming
  it; and OpenCV's own pixel limit is the check's in a process that imports xoftr_jax first."""
  def pgm(pad, w, h):
    return b'P5\n' + b' ' * pad + f'{w} {h}\n255\n'.encode() + bytes(w * h)
  pad = 1023 - len(b'P5\n') - len(b'100 ')   # the height's first digit at byte 1023
  (tmp_path / 'cut.pgm').write_bytes(pgm(pad, 100, 10000))
  assert io.check_image_file(tmp_path / 'cut.pgm') == (100, 10000)
  assert io.read_thermal(tmp_path / 'cut.pgm').shape == (10000, 100)
  (tmp_path / 'big.pgm').write_bytes(pgm(pad, 16384, 16384)[:4096])
  with pytest.raises(ValueError, match='is 16384 x 16384 pixels, over the limit'):
    io.check_image_file(tmp_path / 'big.pgm')
  window = 1 << 16
  (tmp_path / 'edge.pgm').write_bytes(pgm(window - len(b'P5\n100 1'), 100, 10000))
  with pytest.raises(ValueError, match="edge.pgm': broken header"):
    io.check_image_file(tmp_path / 'edge.pgm')
  # OpenCV drops the byte after a number unread: '100#10000' is 100 then 10000, no comment.
  (tmp_path / 'hash.pgm').write_bytes(b'P5\n100#10000\n1 255\n' + bytes(100 * 10000))
  with pytest.raises(ValueError, match="hash.pgm': broken header"):
    io.check_image_file(tmp_path / 'hash.pgm')
  (tmp_path / 'ok.pgm').write_bytes(pgm(0, 8, 6))
  with pytest.MonkeyPatch.context() as patch:   # a header check that read it otherwise
    patch.setattr(io, 'check_image_file', lambda path: (6, 8))
    assert io.read_image(tmp_path / 'ok.pgm').shape == (6, 8)   # turned (EXIF): accepted
    patch.setattr(io, 'check_image_file', lambda path: (8, 5))
    with pytest.raises(ValueError, match="ok.pgm' decoded as 8 x 6 pixels, not the 8 x 5"):
      io.read_thermal(tmp_path / 'ok.pgm')
  side = int(io.MAX_IMAGE_PIXELS ** 0.5)   # OpenCV's limit: at it (no data) and one row past
  for name, h in (('at.pgm', side), ('past.pgm', side + 1)):
    (tmp_path / name).write_bytes(f'P5\n{side} {h}\n255\n'.encode())
  code = ('import sys, xoftr_jax, cv2\nfor f in sys.argv[1:]:\n  try:\n    cv2.imread(f)\n'
          '  except cv2.error as e:\n    print(f, e)')
  out = subprocess.run([sys.executable, '-c', code, str(tmp_path / 'at.pgm'),
                        str(tmp_path / 'past.pgm')], check=True, capture_output=True, text=True,
                       env={k: v for k, v in os.environ.items() if k != 'OPENCV_IO_MAX_IMAGE_PIXELS'})
  assert [line.split()[0] for line in out.stdout.splitlines()
          if 'CV_IO_MAX_IMAGE_PIXELS' in line] == [str(tmp_path / 'past.pgm')]
