"""Python API: `Matcher.from_checkpoint(path).match(image0, image1)`, and
`match_batch(pairs, batch_size)` / `match_iter` for many pairs (stacked by input
shape, equal to `match` pair by pair; `batch_indexes` concatenates them as kornia does).

`Matcher.from_checkpoint()` without a path loads the weights that ship with the
package (`xoftr_jax.pretrained`, docs/model_card.md).

Pre-processing follows the official test code: gray, longer side resized to
`config.preprocess.resize` (0 or None keeps the native size), both sides then
floored to a multiple of `config.preprocess.df` (8), `/ 255`. Keypoints come
back in the ORIGINAL image's pixels, (x, y).

Size bucketing (`config.preprocess.bucket`): each image is zero-padded at the
bottom/right to its size rounded up to a multiple of `bucket` and matched with
its valid size (`XoFTR.__call__(size0=, size1=)`, which makes the padding take
no part), so a stream of differently sized images compiles once per pair of
buckets instead of once per pair of sizes; the matches equal those of the
un-padded images up to float rounding.

Square padding (`config.preprocess.pad_square`, for weights trained on
square-padded batches such as the shipped ones): each resized image is instead
zero-padded at the bottom/right to a square and matched with its coarse mask,
exactly as `train.py` feeds it (and as the official MegaDepth loaders do). The
padding then takes part as in training (the input normalisation sees it), so
this is not the same as bucketing; bucketing is off.

What `match` returns beyond the raw model output (`XoFTR.__call__`, which keeps
official parity untouched):

* match slots are clamped to the candidates an image pair can have (at most
  one per row and one per column of the coarse similarity, L + S), so a large
  `max_matches` costs nothing on small images;
* matches with a keypoint outside its image (x outside [-0.5, w - 0.5] or y
  outside [-0.5, h - 0.5], pixel centres at integers; they come from padding
  and border windows) are dropped;
* a constant or textureless image (the model input's standard deviation below
  `MIN_STD`, or its detail, the deviation from a Gaussian blur of sigma 2, below
  `MIN_DETAIL`, measured 6 px away from the border), or one upsampled more than `MAX_UPSAMPLE` times beyond its
  native size, gives a `DegenerateImageWarning` and no matches: the model's
  per-image normalisation would otherwise turn noise into confident matches;
* a configuration whose dense paths (`row_chunk=0`, `fine_chunk=0`) would need
  more than `MAX_WORKING_BYTES` for the image sizes at hand is refused before
  compiling, naming the key.
"""
from __future__ import annotations

import collections
import logging
import os
import pathlib
import threading
import warnings
from typing import Any, Mapping, Union

import cv2
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from xoftr_jax import checkpoint, config_utils, fine_matching, model as model_lib, pretrained
from xoftr_jax import runtime
from xoftr_jax.data import io

log = logging.getLogger(__name__)
ImageLike = Union[str, os.PathLike, np.ndarray]

# Degenerate inputs (see the module docstring). Over the 592 RoadScene and METU
# images in ../shared/data at 320 px the smallest standard deviation is 0.093 and the
# smallest detail 0.016: these bounds sit 8-9x below real images.
MIN_STD = 0.01
MIN_DETAIL = 0.002
MAX_UPSAMPLE = 8.0
# Estimated working memory of the dense coarse similarity (row_chunk=0) and of
# one batch of fine windows (fine_chunk=0, or a chunk >= the slots) above which
# a match is refused.
MAX_WORKING_BYTES = 4 << 30


class DegenerateImageWarning(UserWarning):
  """An image the matcher returns no matches for: constant, textureless or far upsampled."""

WEIGHTS_HELP = (
    'Pass the official checkpoints (weights_xoftr_640.ckpt, weights_xoftr_840.ckpt, linked '
    'from the README of the official repository OnderT/XoFTR on GitHub), a file converted '
    'with tools/convert_weights.py or written by train.py, or no path for the weights that '
    'ship with xoftr-jax.')


def load_image(image: ImageLike) -> np.ndarray:
  """A gray float32 image `[H, W]` in [0, 1] from a path or an array.

  Arrays may be `[H, W]`, `[H, W, 1]` or RGB `[H, W, 3]` (RGB order, as PIL and
  imageio give them), uint8 (0..255), float (0..1) or another integer type
  (e.g. a 14/16-bit radiometric thermal frame, mapped min-max onto [0, 1] by
  `data.io.normalize_thermal`). Paths are read with OpenCV in gray, like the
  official code; 16-bit and float files keep their depth and are mapped min-max
  too (`data.io.read_gray_unit`), 8-bit files give `u8 / 255` as before.
  """
  if isinstance(image, (str, os.PathLike)):
    path = pathlib.Path(image)
    if not path.is_file():
      raise FileNotFoundError(f'image {path} does not exist')
    try:
      return io.read_gray_unit(path)
    except FileNotFoundError as e:
      raise ValueError(f'image {path} could not be read: {e}') from e
  arr = np.asarray(image)
  if arr.size == 0:
    raise ValueError(f'image array is empty (shape {arr.shape})')
  if arr.ndim == 3 and arr.shape[-1] == 1:
    arr = arr[..., 0]
  if arr.ndim == 3 and arr.shape[-1] == 3:
    arr = cv2.cvtColor(arr.astype(np.float32) if arr.dtype != np.uint8 else arr, cv2.COLOR_RGB2GRAY)
  if arr.ndim != 2:
    raise ValueError(f'image array must be [H, W], [H, W, 1] or [H, W, 3], got shape {arr.shape}')
  if arr.dtype == np.uint8:
    return arr.astype(np.float32) / 255.0
  if np.issubdtype(arr.dtype, np.integer):
    return io.normalize_thermal(arr, 'minmax', dtype=np.float32)
  if not np.issubdtype(arr.dtype, np.floating):
    raise ValueError(f'image array must be uint8, another integer type (thermal) or float, '
                     f'got dtype {arr.dtype}')
  arr = arr.astype(np.float32)
  if not np.all(np.isfinite(arr)):
    raise ValueError('image array contains NaN or inf')
  if arr.min() < 0 or arr.max() > 1:
    raise ValueError(f'float images must be in [0, 1], got range [{arr.min():.3g}, {arr.max():.3g}]')
  return arr


def resize_for_model(image: np.ndarray, resize: int | None, df: int):
  """Official test-time resize -> (image `[h, w]`, scale (w / w_new, h / h_new)).

  With `resize` falsy the native size is kept and must already be a multiple of `df`
  and at most `config_utils.MAX_SIDE`.
  """
  h, w = image.shape
  if not resize:
    if max(h, w) > config_utils.MAX_SIDE:
      raise ValueError(f'image size {h}x{w} (HxW) is over {config_utils.MAX_SIDE} pixels at '
                       'native size (resize 0); give a resize (e.g. 640)')
    if h < 2 * df or w < 2 * df:
      raise ValueError(f'image size {h}x{w} (HxW) is too small: at least {2 * df} pixels a side')
    if h % df or w % df:
      raise ValueError(f'image size {h}x{w} (HxW) is not a multiple of {df}; use a resize '
                       f'(e.g. 640) or crop/pad it')
    return image, np.ones(2, np.float32)
  s = resize / max(h, w)
  w_new, h_new = int(round(w * s)), int(round(h * s))
  w_new, h_new = w_new // df * df, h_new // df * df
  if w_new < 2 * df or h_new < 2 * df:
    raise ValueError(f'image {h}x{w} is too small or elongated for resize={resize}')
  out = cv2.resize(image, (w_new, h_new), interpolation=cv2.INTER_LINEAR)
  return out, np.array([w / w_new, h / h_new], np.float32)


def bucket_shape(shape, multiple: int) -> tuple[int, int]:
  """The padded (H, W) of an `(h, w)` image: both sides rounded up to `multiple`."""
  return tuple(-(-n // multiple) * multiple for n in shape[:2])


def degenerate(gray: np.ndarray, model_input: np.ndarray) -> str | None:
  """Why an image gives no trustworthy matches, or None (module docstring; `MIN_STD`,
  `MIN_DETAIL`, `MAX_UPSAMPLE`). gray `[H, W]` original, model_input `[h, w]` resized."""
  upsample = max(model_input.shape) / max(gray.shape)
  if upsample > MAX_UPSAMPLE:
    return (f'{gray.shape[0]}x{gray.shape[1]} is upsampled {upsample:.1f}x (more than '
            f'{MAX_UPSAMPLE:g}x) to {model_input.shape[0]}x{model_input.shape[1]}: too little '
            'detail to match; give a larger image or a smaller preprocess.resize')
  std = float(model_input.std())
  # Away from the border, where the blur's reflection would make a kink of a smooth ramp.
  detail = float((model_input - cv2.GaussianBlur(model_input, (0, 0), 2.0))[6:-6, 6:-6].std())
  if std < MIN_STD or detail < MIN_DETAIL:
    return (f'is constant or textureless (standard deviation {std:.4f}, detail {detail:.4f}; '
            f'at least {MIN_STD} and {MIN_DETAIL} are needed)')
  return None


def inside(keypoints: np.ndarray, shape) -> np.ndarray:
  """`[N]` bool: (x, y) keypoints `[N, 2]` within the pixel area of an `(H, W)` image."""
  h, w = shape[:2]
  x, y = keypoints[:, 0], keypoints[:, 1]
  return (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)


def _empty_result() -> dict[str, np.ndarray]:
  return {'keypoints0': np.zeros((0, 2), np.float32), 'keypoints1': np.zeros((0, 2), np.float32),
          'confidence': np.zeros((0,), np.float32), 'num_overflow': np.int64(0)}


def batch_indexes(results) -> dict[str, np.ndarray]:
  """Per-pair results (`Matcher.match_batch`) as one kornia-style output.

  -> `keypoints0 [M, 2]`, `keypoints1 [M, 2]`, `confidence [M]` concatenated
  over the pairs, and `batch_indexes [M]` int64, the pair each match belongs
  to (what kornia's `LoFTR` returns as `batch_indexes`).
  """
  results = list(results)
  cat = lambda key, shape: (np.concatenate([r[key] for r in results]) if results
                            else np.zeros(shape, np.float32))
  return {'keypoints0': cat('keypoints0', (0, 2)), 'keypoints1': cat('keypoints1', (0, 2)),
          'confidence': cat('confidence', (0,)),
          'batch_indexes': np.repeat(np.arange(len(results), dtype=np.int64),
                                     [len(r['confidence']) for r in results])}


def resolve_device(device) -> jax.Device:
  """A `jax.Device` from a device, a platform name ('cpu', 'gpu', 'cuda', 'tpu', with an
  optional ':N' index) or None (JAX's default device); ValueError naming what exists."""
  if device is None:
    return jax.devices()[0]
  if isinstance(device, jax.Device):
    return device
  text = str(device)
  platform, _, index = text.partition(':')
  try:
    devices = jax.devices({'cuda': 'gpu'}.get(platform, platform))
    return devices[int(index or 0)]
  except (RuntimeError, ValueError, IndexError) as e:
    known = ', '.join(f'{d.platform}:{d.id}' for d in jax.devices())
    raise ValueError(f'device {text!r} is not available (JAX sees {known})') from e


class _Prepared:
  """One pair ready for the model: padded inputs `[H, W]`, scales `[2]`, valid sizes
  `[2]` (bucketing) or coarse masks `[H/8, W/8]` (square padding), original shapes."""

  def __init__(self, index: int, inputs, scales, shapes):
    (self.x0, self.size0, self.mask0), (self.x1, self.size1, self.mask1) = inputs
    self.index, (self.scale0, self.scale1), self.shapes = index, scales, shapes

  @property
  def key(self):
    return self.x0.shape, self.x1.shape


class Matcher:
  """A jit-compiled XoFTR matcher with loaded weights.

  One compilation per batch size and distinct pair of (bucketed) input shapes;
  `compiled_shapes` lists them, `warmup` compiles ahead. Compilation is
  serialised by a lock, so threads calling `match` on a new shape at once
  compile it once. The config is validated (`config_utils.validate`): a bad
  value is a ValueError naming the key.
  """

  def __init__(self, variables, config: ml_collections.ConfigDict, device=None):
    self.config = config_utils.validate(config)
    self.net = model_lib.build(config)
    self.device = resolve_device(device)
    self.variables = jax.device_put(variables, self.device)
    self.pad_square = bool(config.preprocess.get('pad_square', False))
    self.bucket = 0 if self.pad_square else config.preprocess.get('bucket', 0)
    self._forward = jax.jit(
        lambda v, a, b, s0, s1, n0, n1, m0, m1, k: self.net.apply(
            v, a, b, m0, m1, scale0=s0, scale1=s1, size0=n0, size1=n1, max_matches=k),
        static_argnums=9, compiler_options=runtime.compiler_options(self.device.platform))
    self._compiled = {}
    self._lock = threading.Lock()
    self._overflow_warned = False

  @property
  def compiled_shapes(self) -> list:
    """The (image0, image1) input shapes `[B, H, W, 1]` compiled so far (one executable each)."""
    return list(self._compiled)

  def slots(self, shape0, shape1) -> int:
    """Coarse match slots for inputs of these (H, W): `max_matches`, clamped to the
    L + S candidates the pair can have."""
    stride = self.config.model.resolution[0]
    cells = lambda hw: (hw[0] // stride) * (hw[1] // stride)
    return max(1, min(self.config.model.match_coarse.max_matches, cells(shape0) + cells(shape1)))

  def check_memory(self, shape0, shape1, k: int, batch: int = 1) -> None:
    """Refuses dense paths whose working memory for `batch` pairs of inputs of these
    (H, W) would exceed `MAX_WORKING_BYTES` (an estimate: the similarity and its two
    softmaxes; fine windows of both images at both levels with their attention
    intermediates)."""
    m = self.config.model
    stride = m.resolution[0]
    cells = lambda hw: (hw[0] // stride) * (hw[1] // stride)
    gib = lambda n: f'{n / (1 << 30):.1f} GiB'
    dense = 3 * 4 * cells(shape0) * cells(shape1) * batch
    if not m.match_coarse.get('row_chunk', 0) and dense > MAX_WORKING_BYTES:
      raise ValueError(f'model.match_coarse.row_chunk=0 (the dense similarity) needs about '
                       f'{gib(dense)} for {batch} pair(s) of inputs {shape0} and {shape1}, over '
                       f'{gib(MAX_WORKING_BYTES)}; set a row_chunk (e.g. 128), a smaller '
                       'preprocess.resize or batch_size')
    chunk = m.get('fine_chunk', 0)
    at_once = batch * k if not chunk or chunk >= batch * k else chunk
    d0, d1 = m.resnet.block_dims[:2]
    per_slot = 2 * 4 * 16 * (m.fine_window_size ** 2 * d0 + m.medium_window_size ** 2 * d1)
    if at_once * per_slot > MAX_WORKING_BYTES:
      raise ValueError(f'{at_once} fine windows at once (model.fine_chunk={chunk}, '
                       f'model.match_coarse.max_matches={m.match_coarse.max_matches}) need '
                       f'about {gib(at_once * per_slot)}, over {gib(MAX_WORKING_BYTES)}; set '
                       'model.fine_chunk (e.g. 128) or fewer max_matches')

  def _specs(self, batch: int, shape0, shape1):
    """Abstract model arguments (image0, image1, scale0, scale1, size0, size1, mask0, mask1)."""
    sharding = jax.sharding.SingleDeviceSharding(self.device)
    spec = lambda shape, dtype: jax.ShapeDtypeStruct((batch, *shape), dtype, sharding=sharding)
    stride = self.config.model.resolution[0]
    sizes = masks = (None, None)
    if self.bucket:
      sizes = (spec((2,), jnp.int32),) * 2
    if self.pad_square:
      masks = tuple(spec((s[0] // stride, s[1] // stride), jnp.bool_) for s in (shape0, shape1))
    return (spec((*shape0, 1), jnp.float32), spec((*shape1, 1), jnp.float32),
            spec((2,), jnp.float32), spec((2,), jnp.float32), *sizes, *masks)

  def _executable(self, batch: int, shape0, shape1):
    """The compiled forward for `batch` pairs of padded inputs of these (H, W); compiled
    once, under the lock."""
    key = ((batch, *shape0, 1), (batch, *shape1, 1))
    with self._lock:
      if key not in self._compiled:
        k = self.slots(shape0, shape1)
        self.check_memory(shape0, shape1, k, batch)
        # Said before the work, so it cannot tell a compile from a persistent-cache hit.
        cached = (', or loading it from the persistent compilation cache'
                  if jax.config.jax_compilation_cache_dir else '')
        log.info('compiling XoFTR for %d pair(s) of %dx%d and %dx%d inputs%s (once per batch '
                 'size and input size; compiling takes tens of seconds on a CPU)',
                 batch, *shape0, *shape1, cached)
        specs = self._specs(batch, shape0, shape1)
        self._compiled[key] = self._forward.lower(self.variables, *specs, k).compile()
        runtime.release_compile_memory()
      return self._compiled[key]

  @classmethod
  def from_checkpoint(cls, path=None, config: ml_collections.ConfigDict | str | None = None,
                      overrides: Mapping[str, Any] | None = None,
                      max_bytes: int | None = None, device=None) -> 'Matcher':
    """Loads an official `.ckpt`, a `.safetensors` or a project `.npz`; None: the shipped weights.

    `config`: a ConfigDict, a config name/path, or None (the config stored in a
    project file, else `configs/xoftr_default.py`). `overrides`: dotted keys set
    on top of it, e.g. `{'preprocess.resize': 640, 'model.match_coarse.thr': 0.3}`.
    `device`: where the weights live and the model runs (`resolve_device`: a
    `jax.Device`, 'cpu', 'gpu:1', ...; default JAX's default device). The file is
    read once, within `max_bytes` (`checkpoint.DEFAULT_MAX_BYTES`). Bad files are
    `checkpoint.CheckpointError`s, bad settings ValueErrors, each naming the file
    or the key.
    """
    path = pretrained.path() if path is None else pathlib.Path(path)
    if not path.is_file():
      raise FileNotFoundError(f'weights file {path} does not exist. {WEIGHTS_HELP}')
    if isinstance(config, str):
      config = config_utils.load_config(config)
    weights = checkpoint.open_weights(path, max_bytes)
    if config is None:
      config = config_utils.on_defaults(weights.config or {})
    config = config_utils.apply_overrides(config, overrides)
    return cls(weights.for_model(model_lib.variable_shapes(model_lib.build(config))), config,
               device)

  def prepare(self, image: ImageLike):
    """-> (model input `[1, h, w, 1]`, scale `[1, 2]`, the original gray image)."""
    gray = load_image(image)
    resized, scale = resize_for_model(gray, self.config.preprocess.resize, self.config.preprocess.df)
    return resized[None, :, :, None], scale[None], gray

  def _padded(self, x: np.ndarray):
    """Resized input `[h, w]` -> (model input `[H, W]`, valid size `[2]` or None, coarse
    mask `[H/8, W/8]` or None), by square padding or bucketing (module docstring)."""
    if self.pad_square:
      # The training data's padding (data.io, as io.prepare_gray pads) and coarse masks.
      stride, side = self.config.model.resolution[0], max(x.shape)
      mask = io.pad_bottom_right(np.ones(x.shape, bool), side)[::stride, ::stride]
      return io.pad_bottom_right(x, side), None, mask
    if self.bucket:
      h, w = bucket_shape(x.shape, self.bucket)
      return np.pad(x, ((0, h - x.shape[0]), (0, w - x.shape[1]))), np.array(x.shape, np.int32), None
    return x, None, None

  def _prepare_pair(self, index: int, image0: ImageLike, image1: ImageLike):
    """A `_Prepared` pair, or None after a `DegenerateImageWarning` (module docstring)."""
    inputs, scales, shapes, problems = [], [], [], []
    for n, image in enumerate((image0, image1)):
      x, scale, gray = self.prepare(image)
      why = degenerate(gray, x[0, ..., 0])
      if why:
        name = f'image{n} {image}' if isinstance(image, (str, os.PathLike)) else f'image{n}'
        problems.append(f'{name} {why}')
      inputs.append(self._padded(x[0, ..., 0]))
      scales.append(scale[0])
      shapes.append(gray.shape)
    for why in problems:
      warnings.warn(f'{why}; no matches returned', DegenerateImageWarning, stacklevel=4)
    return None if problems else _Prepared(index, inputs, scales, shapes)

  def _dispatch(self, group: list, batch: int):
    """Starts the model on `group` (one input shape, at most `batch` pairs; padded to
    `batch` with copies of its last pair) -> (the pairs, device outputs)."""
    full = group + [group[-1]] * (batch - len(group))
    put = lambda name: (None if getattr(full[0], name) is None else
                        jax.device_put(np.stack([getattr(p, name) for p in full]), self.device))
    images = [jax.device_put(np.stack([getattr(p, n) for p in full])[..., None], self.device)
              for n in ('x0', 'x1')]
    run = self._executable(batch, *group[0].key)
    out = run(self.variables, *images, put('scale0'), put('scale1'), put('size0'), put('size1'),
              put('mask0'), put('mask1'))
    return group, (out.keypoints0, out.keypoints1, out.confidence, out.valid,
                   out.coarse.num_overflow)

  def _results(self, group: list, outputs):
    """Host results of a dispatched group: `(index, result)` per pair (see `match`)."""
    kp0s, kp1s, confs, valids, overflows = jax.device_get(outputs)
    for b, pair in enumerate(group):
      valid, overflow = valids[b], int(overflows[b])
      if overflow:
        (log.warning if not self._overflow_warned else log.debug)(
            '%d coarse candidates did not fit in max_matches=%d slots and were dropped '
            '(lowest confidence first); raise config.model.match_coarse.max_matches (shown '
            'once per Matcher; each result has num_overflow)',
            overflow, self.config.model.match_coarse.max_matches)
        self._overflow_warned = True
      kp0, kp1, conf = kp0s[b][valid], kp1s[b][valid], confs[b][valid]
      keep = inside(kp0, pair.shapes[0]) & inside(kp1, pair.shapes[1])
      if not keep.all():
        log.debug('%d matches with a keypoint outside its image dropped', int((~keep).sum()))
      # The model gated on its matches before this drop; the pair's result must pass too.
      fine = self.config.model.fine
      gated = fine_matching.pair_gate(keep, conf, fine.pair_thr, fine.pair_min_matches, xp=np)
      if keep.any() and not gated.any():
        log.debug('a pair gated out: fewer than pair_min_matches confident matches in its image')
      yield pair.index, {'keypoints0': kp0[gated], 'keypoints1': kp1[gated],
                         'confidence': conf[gated], 'num_overflow': np.int64(overflow)}

  def match_iter(self, pairs, batch_size: int = 8):
    """Matches `(image0, image1)` pairs (paths or arrays) -> yields `(index, result)` as
    batches finish, in no fixed order; each result is what `match` gives for that pair.

    Pairs are read one at a time and grouped by model input shape (after resize
    and padding, so one group per pair of buckets); a group of `batch_size`
    pairs is stacked and run on the device while the next pairs are read, at
    most two batches in flight. A group left at the end runs at the smallest
    power of two that holds it (at most `batch_size`), so a stream compiles at
    most log2(batch_size) + 1 batch sizes per input shape.
    """
    if type(batch_size) is not int or batch_size < 1:
      raise ValueError(f'batch_size must be a positive integer, got {batch_size!r}')
    groups, pending = {}, collections.deque()
    for index, pair in enumerate(pairs):
      if not isinstance(pair, (tuple, list)) or len(pair) != 2:
        raise ValueError(f'pair {index} must be (image0, image1), got {type(pair).__name__}')
      prepared = self._prepare_pair(index, *pair)
      if prepared is None:
        yield index, _empty_result()
        continue
      group = groups.setdefault(prepared.key, [])
      group.append(prepared)
      if len(group) == batch_size:
        pending.append(self._dispatch(groups.pop(prepared.key), batch_size))
      while len(pending) > 1:
        yield from self._results(*pending.popleft())
    for group in groups.values():
      pending.append(self._dispatch(group, min(batch_size, 1 << (len(group) - 1).bit_length())))
      while len(pending) > 1:
        yield from self._results(*pending.popleft())
    while pending:
      yield from self._results(*pending.popleft())

  def match_batch(self, pairs, batch_size: int = 8) -> list[dict[str, np.ndarray]]:
    """`match` for each `(image0, image1)` pair, batched (`match_iter`) -> results in the
    order of `pairs`. `batch_indexes(results)` gives one kornia-style output."""
    results = dict(self.match_iter(pairs, batch_size))
    return [results[i] for i in range(len(results))]

  def warmup(self, shapes, batch_size: int = 1) -> None:
    """Compiles ahead for pairs of ORIGINAL image sizes `[((h0, w0), (h1, w1)), ...]`,
    batches of `batch_size` (as `match_batch` runs full batches), so the first
    `match` on them does not wait for the compiler."""
    df, resize = self.config.preprocess.df, self.config.preprocess.resize
    for pair in shapes:
      inputs = [self._padded(resize_for_model(np.zeros(tuple(hw), np.float32), resize, df)[0])[0]
                for hw in pair]
      self._executable(batch_size, inputs[0].shape, inputs[1].shape)

  def match(self, image0: ImageLike, image1: ImageLike) -> dict[str, np.ndarray]:
    """Matches two images -> `keypoints0 [N, 2]`, `keypoints1 [N, 2]` (x, y, original
    pixels, inside the images), `confidence [N]` (only valid matches), plus
    `num_overflow` (coarse candidates that did not fit in `max_matches` slots; 0
    normally). A degenerate image (module docstring) gives a
    `DegenerateImageWarning` and no matches."""
    return self.match_batch([(image0, image1)], batch_size=1)[0]
