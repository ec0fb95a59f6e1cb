"""The XoFTR matcher: backbone -> coarse transformer -> coarse matching -> fine process -> fine matching.

`XoFTR(config.model)` is a Flax linen module; `__call__` maps an image pair to
`K = max_matches` match slots per pair with a validity mask, with static shapes
throughout, so `model.apply` is one `jax.jit`. It reads like the official
`forward`: `encode` (input checks, default masks, normalisation, backbone,
position encoding and coarse transformer; shared with `train_forward`),
`match_coarse`, `fine_windows` (the fine process over the coarse slots),
`fine_matching`, and the keypoints of `fine_matching.keypoints`. Each of these
methods can be applied on its own (`net.apply(v, ..., method=XoFTR.encode)`).

Intermediates of every stage are sown into the `'intermediates'` collection
(free unless requested with `mutable=['intermediates']`), which the parity tests
compare with the official model's. Requesting them does not change the program:
the configured path runs (with `row_chunk` the similarity matrix is never formed,
and the fine stage's per-window intermediates are not kept inside the
`fine_chunk` loop), so a capture of every stage needs the dense settings
(`row_chunk = fine_chunk = 0`), as the parity harness uses.
"""
import functools
from typing import Any, Optional

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import ml_collections

from xoftr_jax import coarse_matching as cm
from xoftr_jax import fine_matching as fm
from xoftr_jax import layers
from xoftr_jax.backbone import ResNet82, normalize_image
from xoftr_jax.coarse_transformer import LocalFeatureTransformer
from xoftr_jax.fine_matching import FineMatches, FineSubMatching, FineTrainMatches
from xoftr_jax.fine_process import FineProcess
from xoftr_jax.position_encoding import sine_position_encoding


@flax.struct.dataclass
class XoFTROutput:
  """Model outputs; `[B, K, ...]` per match slot.

  keypoints0/1 `[B, K, 2]`: final (x, y) in input pixels times `scale0/1`;
  confidence `[B, K]`: fine confidence; valid `[B, K]`: a final match.
  keypoints0_c/1_c `[B, K, 2]`: coarse keypoints (cell top-left corner x 8,
  as the official code); coarse: the coarse slots; fine: per-slot fine data.
  """
  keypoints0: jax.Array
  keypoints1: jax.Array
  confidence: jax.Array
  valid: jax.Array
  keypoints0_c: jax.Array
  keypoints1_c: jax.Array
  coarse: cm.CoarseMatches
  fine: FineMatches


def check_inputs(image0, image1, mask0, mask1, coarse_stride: int):
  """Raises ValueError naming the problem for inputs the model cannot take."""
  for name, img in (('image0', image0), ('image1', image1)):
    if img.ndim != 4 or img.shape[-1] != 1:
      raise ValueError(f'{name} must be [B, H, W, 1] (gray, NHWC), got shape {tuple(img.shape)}')
    if not jnp.issubdtype(img.dtype, jnp.floating):
      raise ValueError(f'{name} must be floating point in [0, 1], got dtype {img.dtype}')
    h, w = img.shape[1:3]
    if h % coarse_stride or w % coarse_stride:
      raise ValueError(f'{name} size {h}x{w} (HxW) is not a multiple of {coarse_stride}; '
                       'resize or pad it')
  if image0.shape[0] != image1.shape[0]:
    raise ValueError(f'batch sizes differ: image0 {image0.shape[0]}, image1 {image1.shape[0]}')
  if (mask0 is None) != (mask1 is None):
    raise ValueError('give both mask0 and mask1 or neither')
  for name, mask, img in (('mask0', mask0, image0), ('mask1', mask1, image1)):
    if mask is None:
      continue
    want = (img.shape[0], img.shape[1] // coarse_stride, img.shape[2] // coarse_stride)
    if tuple(mask.shape) != want:
      raise ValueError(f'{name} must be the coarse mask {want} [B, H/{coarse_stride}, '
                       f'W/{coarse_stride}], got {tuple(mask.shape)}')


def valid_region(image: jax.Array, size: jax.Array) -> jax.Array:
  """`[B, H, W, 1]` bool: True in the top-left `size [B, 2]` (h, w) of each image."""
  size = jnp.asarray(size)
  rows = jnp.arange(image.shape[1])[None, :, None] < size[:, 0, None, None]
  cols = jnp.arange(image.shape[2])[None, None, :] < size[:, 1, None, None]
  return (rows & cols)[..., None]


@flax.struct.dataclass
class Encoded:
  """`XoFTR.encode`: what coarse matching and the fine process need from an image pair.

  feats0/feats1: backbone maps `(feat_c [B, Hc, Wc, D2], feat_m [B, H/4, W/4, D1],
  feat_f [B, H/2, W/2, D0])` of each image (NHWC, before the position encoding);
  tokens0 `[B, L, C]`, tokens1 `[B, S, C]`: the coarse transformer outputs;
  mask0 `[B, Hc0, Wc0]`, mask1: bool coarse validity (all True without masks);
  pixel_masks: `[B, H, W, 1]` valid regions of size-bucketed inputs, or None;
  has_mask: coarse masks were given or derived from sizes (static).
  """
  feats0: tuple
  feats1: tuple
  tokens0: jax.Array
  tokens1: jax.Array
  mask0: jax.Array
  mask1: jax.Array
  pixel_masks: Optional[tuple] = None
  has_mask: bool = flax.struct.field(pytree_node=False, default=False)

  @property
  def coarse_widths(self) -> tuple[int, int]:
    return self.feats0[0].shape[2], self.feats1[0].shape[2]

  def flat_masks(self) -> tuple[jax.Array, jax.Array]:
    """`[B, L]`, `[B, S]` bool."""
    b = self.mask0.shape[0]
    return self.mask0.reshape(b, -1), self.mask1.reshape(b, -1)

  def fine_inputs(self):
    """The fine process inputs of each image: (tokens as a map, feat_c, feat_m, feat_f).

    With size bucketing the padded tokens are zeroed (unlike the backbone maps,
    they are not zero after the transformer).
    """
    map0 = self.tokens0.reshape(self.feats0[0].shape)
    map1 = self.tokens1.reshape(self.feats1[0].shape)
    if self.pixel_masks is not None:
      map0, map1 = map0 * self.mask0[..., None], map1 * self.mask1[..., None]
    return (map0,) + tuple(self.feats0), (map1,) + tuple(self.feats1)


class SharedStages(nn.Module):
  """The stages XoFTR and XoFTR_Pretrain share, under the same names (so weights
  move between them): `backbone`, `loftr_coarse`, `fine_process`; and `transform`."""
  config: Any

  def setup(self):
    c = self.config
    self.backbone = ResNet82(c.resnet.initial_dim, tuple(c.resnet.block_dims))
    self.loftr_coarse = LocalFeatureTransformer(c.coarse.d_model, c.coarse.nhead,
                                                tuple(c.coarse.layer_names), c.coarse.attention)
    self.fine_process = FineProcess(tuple(c.resnet.block_dims), c.fine_window_size,
                                    c.medium_window_size, c.fine.nhead_fine_level,
                                    c.fine.nhead_medium_level, c.fine.mlp_hidden_dim_coef)

  def transform(self, feat_c0, feat_c1, mask0, mask1):
    """Position encoding + coarse transformer: maps `[B, Hc, Wc, C]`, bool masks
    `[B, L]`, `[B, S]` -> tokens `[B, L, C]`, `[B, S, C]`."""
    d = self.config.coarse.d_model
    tokens = []
    for feat in (feat_c0, feat_c1):
      pe = sine_position_encoding(d, feat.shape[1], feat.shape[2])
      if feat is feat_c0:
        self.sow('intermediates', 'pe', jnp.asarray(pe))
      tokens.append((feat + pe).reshape(feat.shape[0], -1, d))
    f0, f1 = self.loftr_coarse(tokens[0], tokens[1], mask0.astype(tokens[0].dtype),
                               mask1.astype(tokens[1].dtype))
    self.sow('intermediates', 'feat_c0_loftr', f0)
    self.sow('intermediates', 'feat_c1_loftr', f1)
    return f0, f1


class XoFTR(SharedStages):
  """XoFTR; `config` is the `config.model` node of `configs/xoftr_default.py`."""

  def setup(self):
    super().setup()
    c = self.config
    self.coarse_matching = cm.CoarseMatching(c.match_coarse.d_model,
                                             c.match_coarse.dsmax_temperature)
    self.fine_matching = FineSubMatching(c.resnet.block_dims[0], c.fine_window_size,
                                         c.fine.dsmax_temperature, c.fine.thr)

  def extract(self, image0, image1, train: bool = False, pixel_masks=None):
    """Normalised images -> (feat_c, feat_m, feat_f) per image (NHWC).

    In training, same-size images go through ONE batched backbone (its
    BatchNorm sees both), as in the official forward. In inference (per-image
    arithmetic) every image goes through it on its own: the same result with
    half the peak activation memory.
    pixel_masks: optional `[B, H, W, 1]` valid regions of zero-padded images
    (see `__call__`'s `size0`), or None.
    """
    pm0, pm1 = pixel_masks or (None, None)
    norm0, norm1 = normalize_image(image0, mask=pm0), normalize_image(image1, mask=pm1)
    self.sow('intermediates', 'image0_norm', norm0)
    self.sow('intermediates', 'image1_norm', norm1)
    if train and image0.shape == image1.shape:
      b = image0.shape[0]
      both = None if pm0 is None else jnp.concatenate([pm0, pm1], axis=0)
      feats = self.backbone(jnp.concatenate([norm0, norm1], axis=0), train, both)
      feats0, feats1 = tuple(f[:b] for f in feats), tuple(f[b:] for f in feats)
    else:
      feats0, feats1 = self.backbone(norm0, train, pm0), self.backbone(norm1, train, pm1)
    for n, feats in ((0, feats0), (1, feats1)):
      for name, f in zip('cmf', feats):
        self.sow('intermediates', f'feat_{name}{n}', f)
    return feats0, feats1

  def encode(self, image0: jax.Array, image1: jax.Array, mask0: Optional[jax.Array] = None,
             mask1: Optional[jax.Array] = None, size0: Optional[jax.Array] = None,
             size1: Optional[jax.Array] = None, train: bool = False) -> Encoded:
    """Stages 1-2 (official forward steps 1-2): checks, normalisation, backbone,
    position encoding, coarse transformer. Inputs as `__call__`; `train`: BatchNorm
    with batch statistics (apply with `mutable=['batch_stats']`)."""
    stride_c = self.config.resolution[0]
    check_inputs(image0, image1, mask0, mask1, stride_c)
    pixel_masks = None
    if (size0 is None) != (size1 is None):
      raise ValueError('give both size0 and size1 or neither')
    if size0 is not None:
      if mask0 is not None:
        raise ValueError('give either coarse masks (mask0/1) or valid sizes (size0/1), not both')
      pixel_masks = tuple(valid_region(img, size) for img, size in ((image0, size0), (image1, size1)))
      mask0, mask1 = (pm[:, ::stride_c, ::stride_c, 0] for pm in pixel_masks)
    has_mask = mask0 is not None
    feats0, feats1 = self.extract(image0, image1, train=train, pixel_masks=pixel_masks)
    if not has_mask:
      mask0 = jnp.ones(feats0[0].shape[:3], bool)
      mask1 = jnp.ones(feats1[0].shape[:3], bool)
    mask0, mask1 = mask0.astype(bool), mask1.astype(bool)
    b = image0.shape[0]
    t0, t1 = self.transform(feats0[0], feats1[0], mask0.reshape(b, -1), mask1.reshape(b, -1))
    return Encoded(feats0, feats1, t0, t1, mask0, mask1, pixel_masks, has_mask)

  def _creating_params(self) -> bool:
    # Initialisation takes the dense path: the loops of the chunked paths
    # cannot create parameters. Nothing else switches paths.
    return self.is_mutable_collection('params')

  def match_coarse(self, tokens0: jax.Array, tokens1: jax.Array, mask0: jax.Array,
                   mask1: jax.Array, max_matches: int) -> cm.CoarseMatches:
    """Stage 3 at inference: tokens `[B, L, C]`, `[B, S, C]`, bool coarse masks
    `[B, Hc, Wc]` -> the best `max_matches` candidates per pair (`CoarseMatches`).

    With `match_coarse.row_chunk` the similarity is streamed in row blocks (never
    held whole); otherwise it is formed (and sown as `sim_matrix`).
    """
    mc = self.config.match_coarse
    b = mask0.shape[0]
    flat0, flat1 = mask0.reshape(b, -1), mask1.reshape(b, -1)
    row_chunk = mc.get('row_chunk', 0)   # absent from configs stored before it existed
    if row_chunk and not self._creating_params():
      rows, cols = self.coarse_matching(tokens0, tokens1, flat0, flat1, row_chunk=row_chunk)
    else:
      sim = self.coarse_matching(tokens0, tokens1, flat0, flat1)
      self.sow('intermediates', 'sim_matrix', sim)
      rows, cols = cm.axis_stats(sim, 2), cm.axis_stats(sim, 1)
    cand = cm.select_candidates(rows, cols, mc.thr, mc.border_rm, mask0.shape[2], mask1.shape[2],
                                cm.valid_extent(mask0), cm.valid_extent(mask1))
    return cm.keep_top_k(*cand, max_matches)

  def fine_windows(self, enc: Encoded, coarse: cm.CoarseMatches):
    """Stage 4 at inference: fine-process windows of the slots `[B, K]` -> `[B * K, WW, D0]`
    per image; with `fine_chunk`, only over the used slots, `fine_chunk` at a time."""
    c = self.config
    feats0, feats1 = enc.fine_inputs()
    b, k = coarse.i_ids.shape

    def windows(mdl, i_ids, j_ids):
      """Fine-process windows of slots `[B, n]` -> `[B * n, WW, D0]` per image."""
      b_ids = jnp.repeat(jnp.arange(b, dtype=jnp.int32), i_ids.shape[1])
      return mdl.fine_process(feats0, feats1, b_ids, i_ids.reshape(-1), j_ids.reshape(-1),
                              enc.coarse_widths)

    chunk = c.get('fine_chunk', 0)
    if chunk and chunk < k and not self._creating_params():
      fine_f0, fine_f1 = _chunked_windows(self, windows, coarse, chunk,
                                          (c.fine_window_size ** 2, c.resnet.block_dims[0]))
    else:
      fine_f0, fine_f1 = windows(self, coarse.i_ids, coarse.j_ids)
    self.sow('intermediates', 'win_f0_out', fine_f0)
    self.sow('intermediates', 'win_f1_out', fine_f1)
    return fine_f0, fine_f1

  def __call__(self, image0: jax.Array, image1: jax.Array,
               mask0: Optional[jax.Array] = None, mask1: Optional[jax.Array] = None,
               scale0: Optional[jax.Array] = None, scale1: Optional[jax.Array] = None,
               max_matches: Optional[int] = None, size0: Optional[jax.Array] = None,
               size1: Optional[jax.Array] = None) -> XoFTROutput:
    """Inference. image0 `[B, H0, W0, 1]`, image1 `[B, H1, W1, 1]` floats in [0, 1];
    mask0/1 optional coarse validity `[B, H/8, W/8]` (True = valid); scale0/1
    optional `[B, 2]` (w, h) factors applied to the keypoints.

    size0/1 (size bucketing): optional `[B, 2]` int (h, w), multiples of 8, of
    images zero-padded at the bottom/right. The padding then takes no part at
    all: normalisation over the valid pixels, zero features outside at every
    scale, coarse masks from the sizes, so the matches equal those of the
    un-padded images up to float rounding. Exclusive with mask0/1 (whose
    official semantics normalise over the padding too).
    """
    c = self.config
    k = max_matches or c.match_coarse.max_matches
    with jax.default_matmul_precision(c.matmul_precision), layers.precision_policy(
        c.get('matmul_dtype', 'float32'), c.get('conv_dtype', 'float32')):
      enc = self.encode(image0, image1, mask0, mask1, size0, size1)
      coarse = self.match_coarse(enc.tokens0, enc.tokens1, enc.mask0, enc.mask1, k)
      fine_f0, fine_f1 = self.fine_windows(enc, coarse)
      fine = self.fine_matching(fine_f0, fine_f1, coarse.valid.reshape(-1))
      fine = jax.tree.map(lambda a: a.reshape(coarse.valid.shape + a.shape[1:]), fine)
    return self._outputs(image0, enc, coarse, fine, scale0, scale1)

  def _outputs(self, image0, enc: Encoded, coarse: cm.CoarseMatches, fine: FineMatches,
               scale0, scale1) -> XoFTROutput:
    """Keypoints in input pixels times scale0/1 (the image0 ratios serve both images,
    as officially), masked to the final matches."""
    (fc0, _, ff0), w0c, w1c = enc.feats0, *enc.coarse_widths
    b = fc0.shape[0]
    ratios = fm.resolution_ratios(image0.shape[1], fc0.shape[1], ff0.shape[1])
    scale_c = image0.shape[1] / fc0.shape[1]
    ones = jnp.ones((b, 2), jnp.float32)
    s0 = (ones if scale0 is None else scale0)[:, None, :]
    s1 = (ones if scale1 is None else scale1)[:, None, :]
    window = self.config.fine_window_size
    kp0 = fm.keypoints(fine.offset0, coarse.i_ids, w0c, ratios, window, s0)
    kp1 = fm.keypoints(fine.offset1, coarse.j_ids, w1c, ratios, window, s1)
    xy0, xy1 = cm.cell_to_xy(coarse.i_ids, w0c), cm.cell_to_xy(coarse.j_ids, w1c)
    # The per-pair gate; the official fallback match (no window passed) is not a confident one.
    valid = fm.pair_gate(coarse.valid & fine.keep, jnp.where(fine.fallback, 0.0, fine.confidence),
                         self.config.fine.pair_thr, self.config.fine.pair_min_matches)
    return XoFTROutput(
        keypoints0=jnp.where(valid[..., None], kp0, 0.0),
        keypoints1=jnp.where(valid[..., None], kp1, 0.0),
        confidence=jnp.where(valid, fine.confidence, 0.0), valid=valid,
        keypoints0_c=xy0 * scale_c * s0, keypoints1_c=xy1 * scale_c * s1,
        coarse=coarse, fine=fine)

  def train_forward(self, image0: jax.Array, image1: jax.Array, conf_matrix_gt: jax.Array,
                    spv_num_ids: jax.Array, mask0: Optional[jax.Array] = None,
                    mask1: Optional[jax.Array] = None, scale0: Optional[jax.Array] = None,
                    scale1: Optional[jax.Array] = None, rng: Optional[jax.Array] = None,
                    pred_indices: Optional[jax.Array] = None,
                    gt_pad_indices: Optional[jax.Array] = None) -> 'XoFTRTrainOutput':
    """The official training forward (`self.training`, `inference=False`).

    Apply with `method=XoFTR.train_forward, mutable=['batch_stats']`: every
    BatchNorm uses batch statistics and updates its running statistics (the
    backbone once, one batch of 2B for same-size images; conv_merge once per
    image). Inputs as `__call__`, plus the coarse supervision
    (`conf_matrix_gt [B, L, S]`, `spv_num_ids`) for the GT pads, and `rng` for
    the two draws of the coarse sampling, or the draws themselves
    (`pred_indices`, `gt_pad_indices`, see `coarse_matching.sample_training_matches`).
    """
    c = self.config
    mc = c.match_coarse
    with jax.default_matmul_precision(c.matmul_precision):
      enc = self.encode(image0, image1, mask0, mask1, train=True)
      flat0, flat1 = enc.flat_masks()
      sim = self.coarse_matching(enc.tokens0, enc.tokens1, flat0, flat1)
      conf01, conf10 = jax.nn.softmax(sim, axis=2), jax.nn.softmax(sim, axis=1)
      w0c, w1c = enc.coarse_widths
      selection = cm.training_selection(conf01, conf10, mc.thr, mc.border_rm, w0c, w1c,
                                        cm.valid_extent(enc.mask0), cm.valid_extent(enc.mask1))
      b, l, s = sim.shape
      num_slots = cm.num_train_slots(b, l, s, mc.train_coarse_percent, enc.has_mask)
      num_train = (cm.num_train_matches(enc.mask0, enc.mask1, mc.train_coarse_percent)
                   if enc.has_mask else num_slots)
      coarse = cm.sample_training_matches(
          selection, conf01, conf10, conf_matrix_gt, spv_num_ids, num_train, num_slots,
          mc.train_pad_num_gt_min, rng, pred_indices, gt_pad_indices)
      feats0, feats1 = enc.fine_inputs()
      fine_f0, fine_f1 = self.fine_process(feats0, feats1, coarse.b_ids, coarse.i_ids,
                                           coarse.j_ids, (w0c, w1c), train=True)
      fine = self.fine_matching(fine_f0, fine_f1, coarse.valid, train=True)

    fc0, _, ff0 = enc.feats0
    ratios = fm.resolution_ratios(image0.shape[1], fc0.shape[1], ff0.shape[1])
    scale_c = image0.shape[1] / fc0.shape[1]
    ones = jnp.ones((b, 2), jnp.float32)
    s0 = (ones if scale0 is None else scale0)[coarse.b_ids]
    s1 = (ones if scale1 is None else scale1)[coarse.b_ids]
    win = c.fine_window_size
    tokens0 = jnp.arange(win * win)[None]
    xy0, xy1 = cm.cell_to_xy(coarse.i_ids, w0c), cm.cell_to_xy(coarse.j_ids, w1c)
    return XoFTRTrainOutput(
        conf_matrix_0_to_1=conf01, conf_matrix_1_to_0=conf10, coarse=coarse,
        keypoints0_c=xy0 * (scale_c * s0), keypoints1_c=xy1 * (scale_c * s1), fine=fine,
        keypoints0_f=fm.train_keypoints(tokens0, fine.subpixel0, coarse.i_ids, w0c, ratios, win, s0),
        keypoints1_f=fm.train_keypoints(fine.token1, fine.subpixel1, coarse.j_ids, w1c, ratios,
                                        win, s1),
        match_valid=fine.valid & coarse.valid[:, None] & (fine.confidence != 0))


@flax.struct.dataclass
class XoFTRTrainOutput:
  """`XoFTR.train_forward` outputs; M' fine slots (static), WW = window tokens.

  conf_matrix_0_to_1/1_to_0 `[B, L, S]`: the dual-softmax halves (softmax over
  S / over L); coarse: the M' fine-stage windows (`TrainingMatches`);
  keypoints0_c/1_c `[M', 2]`: their coarse keypoints in original-resolution
  pixels (the official `mkpts*_c` where `~coarse.is_gt_pad`); fine:
  `FineTrainMatches` `[M', WW]`; keypoints0_f/1_f `[M', WW, 2]`: the official
  differentiable `mkpts*_f_train` (original-resolution pixels) of match slot
  (window m, image0 token i); match_valid `[M', WW]`: that slot is a fine match
  (flattened row-major it is the official match order).
  """
  conf_matrix_0_to_1: jax.Array
  conf_matrix_1_to_0: jax.Array
  coarse: cm.TrainingMatches
  keypoints0_c: jax.Array
  keypoints1_c: jax.Array
  fine: FineTrainMatches
  keypoints0_f: jax.Array
  keypoints1_f: jax.Array
  match_valid: jax.Array


def _chunked_windows(mdl: XoFTR, windows, coarse: cm.CoarseMatches, chunk: int, shape):
  """`windows(mdl, i_ids, j_ids)` over the used slots only, `chunk` slots per pair at a time.

  Valid slots come first in every pair (`keep_top_k`), so a `while_loop` runs
  `ceil(max_b valid_b / chunk)` chunks: the fine-stage cost follows the number
  of matches, not `K`. Unused slots hold zero features (their fine outputs
  are meaningless and masked by `valid`). shape: `(WW, D0)` of one window.
  """
  b, k = coarse.i_ids.shape
  num_chunks = -(-jnp.max(jnp.sum(coarse.valid, axis=1)) // chunk)
  zeros = jnp.zeros((b, k) + tuple(shape), jnp.float32)

  def body(mdl, carry):
    n, out0, out1 = carry
    start = jnp.minimum(n * chunk, k - chunk)   # the last chunk may overlap the one before
    take = lambda a: jax.lax.dynamic_slice_in_dim(a, start, chunk, axis=1)
    put = lambda out, f: jax.lax.dynamic_update_slice_in_dim(
        out, f.reshape((b, chunk) + f.shape[1:]), start, axis=1)
    f0, f1 = windows(mdl, take(coarse.i_ids), take(coarse.j_ids))
    return n + 1, put(out0, f0), put(out1, f1)

  _, out0, out1 = nn.while_loop(lambda mdl, carry: carry[0] < num_chunks, body, mdl,
                                (jnp.int32(0), zeros, zeros))
  flat = lambda a: a.reshape((b * k,) + a.shape[2:])
  return flat(out0), flat(out1)


def build(config: ml_collections.ConfigDict) -> XoFTR:
  """The model for a full config (`configs/*.py`), or for its `model` node."""
  model_cfg = config.model if 'model' in config else config
  return XoFTR(ml_collections.FrozenConfigDict(model_cfg))


def _init(net: XoFTR, rng: jax.Array) -> dict:
  img = jnp.zeros((1, 64, 64, 1), jnp.float32)   # parameter shapes do not depend on it
  return net.init(rng, img, img, max_matches=4)


def variable_shapes(net: XoFTR) -> dict:
  """Shapes/dtypes of the model's variables (`jax.ShapeDtypeStruct` tree), no compute."""
  return jax.eval_shape(functools.partial(_init, net), jax.random.PRNGKey(0))


def init_variables(net: XoFTR, rng: jax.Array) -> dict:
  """Freshly initialised variables (`params`, `batch_stats`), jit-compiled."""
  return jax.jit(_init, static_argnums=0)(net, rng)
