"""Default XoFTR configuration, mirroring the official ``get_cfg_defaults(inference=True)``.

Nested by concern: ``config.model`` (architecture and matching thresholds, the
lower-cased official ``xoftr`` node), ``config.loss`` and ``config.preprocess``
(the official test-time image loading).
"""
import ml_collections


def get_config():
  config = ml_collections.ConfigDict()

  model = config.model = ml_collections.ConfigDict()
  model.resolution = (8, 2)          # coarse / fine stride w.r.t. the input image
  model.fine_window_size = 5         # window at 1/2 scale
  model.medium_window_size = 3       # window at 1/4 scale
  # Matmul precision of the jitted model ('highest' = true float32 everywhere;
  # 'default' lets GPUs/TPUs use TF32/bf16 passes).
  model.matmul_precision = 'highest'
  # Precision policy (inference): operand dtype of the dense layers and
  # attention/similarity products (matmul_dtype) and of the convolutions
  # (conv_dtype), 'float32' or 'bfloat16'. Products accumulate and come out in
  # float32; softmaxes, normalisations and reductions stay float32. XLA:CPU
  # has no bfloat16 convolution kernel (it converts back to float32, so only
  # the rounding remains): on CPU use matmul_dtype='bfloat16' alone.
  model.matmul_dtype = 'float32'
  model.conv_dtype = 'float32'
  # Inference: the fine stage runs on the used match slots only, this many
  # slots per pair at a time (a loop whose trip count follows the number of
  # coarse matches). 0: all `max_matches` slots in one batch (static cost).
  model.fine_chunk = 128

  model.resnet = ml_collections.ConfigDict()
  model.resnet.initial_dim = 128
  model.resnet.block_dims = (128, 196, 256)   # 1/2, 1/4, 1/8

  model.coarse = ml_collections.ConfigDict()
  model.coarse.d_model = 256
  # Present in the official config but unused by its model (the LoFTR MLP is
  # 2 * d_model wide); kept so the config mirrors the official one key by key.
  model.coarse.d_ffn = 256
  model.coarse.nhead = 8
  model.coarse.layer_names = ('self', 'cross') * 4
  model.coarse.attention = 'linear'

  model.match_coarse = ml_collections.ConfigDict()
  model.match_coarse.d_model = 256
  model.match_coarse.thr = 0.3
  model.match_coarse.border_rm = 2
  model.match_coarse.match_type = 'dual_softmax'
  model.match_coarse.dsmax_temperature = 0.1
  model.match_coarse.train_coarse_percent = 0.2
  model.match_coarse.train_pad_num_gt_min = 200
  # Static-shape output: coarse match slots per pair (padded, with a validity
  # mask). Candidates beyond it are dropped lowest-confidence first and counted
  # in the `num_overflow` output. With `fine_chunk` the fine stage only runs on
  # the used slots, so a larger K costs little time (512x640: 2048 vs 1024
  # +2% latency, within noise, +60 MB peak RSS); 1024 overflowed on one of six
  # METU-VisTIR pairs at 512x640 (1797 official matches), 2048 on none.
  model.match_coarse.max_matches = 2048
  # Inference: the row / column statistics of the L x S similarity are
  # computed in blocks of this many rows (a streaming pass, memory B x
  # row_chunk x S instead of B x L x S; same matches). 0: the dense matrix.
  model.match_coarse.row_chunk = 128

  model.fine = ml_collections.ConfigDict()
  model.fine.dsmax_temperature = 0.1
  model.fine.thr = 0.1
  # Per-pair gate (not in the official model; 0 = off, the official behaviour):
  # a pair keeps its final matches only if at least `pair_min_matches` of them
  # have a fine confidence over `pair_thr`; otherwise it has none. A
  # per-match threshold cannot both keep a warped pair's matches and drop an
  # unrelated pair's (docs/model_card.md); this decides per pair.
  model.fine.pair_thr = 0.5
  model.fine.pair_min_matches = 0
  model.fine.mlp_hidden_dim_coef = 2
  model.fine.nhead_fine_level = 8
  model.fine.nhead_medium_level = 7

  model.pretrain_patch_size = 64

  loss = config.loss = ml_collections.ConfigDict()
  loss.focal_alpha = 0.25
  loss.focal_gamma = 2.0
  loss.pos_weight = 1.0
  loss.neg_weight = 1.0
  loss.coarse_weight = 0.5
  loss.fine_weight = 0.3
  loss.sub_weight = 1e4
  # Not official (0 = off): focal negative loss on cells without a correspondence
  # (xoftr_jax.losses.unmatched_loss).
  loss.coarse_unmatched_weight = 0.0

  # Official test-time loading: gray, longer side resized to 640, both sides
  # floored to a multiple of `df`.
  pre = config.preprocess = ml_collections.ConfigDict()
  pre.resize = 640
  pre.df = 8
  # Size bucketing in the API: each image is zero-padded to its size rounded up
  # to a multiple of this (the padding takes no part in the matching), so a
  # stream of sizes compiles once per pair of buckets. RoadScene at resize 640:
  # 40 distinct pairs of sizes -> 8 buckets, +7.6% pixels (128: 4, +17%).
  # 0: no padding, one compilation per distinct pair of sizes.
  pre.bucket = 64
  # Weights trained on square-padded batches (the shipped ones): pad each image
  # to a square and pass its mask, as in training (xoftr_jax/api.py); bucketing
  # is then off.
  pre.pad_square = False

  return config
