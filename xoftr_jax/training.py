"""The training loop: MIM pretraining and fine-tuning on optax + orbax, sharded with jax.sharding.

`train_and_evaluate(config, workdir)` is the whole run, in the sections of
big_vision's train.py: logging -> mesh -> input pipeline -> model and
optimiser -> sharded state -> checkpoints (auto-resume) -> update step ->
evaluation -> loop. The same code runs on one CPU, one GPU, a multi-GPU node
or a multi-host slice: the global batch is sharded over a 'data' mesh axis,
parameters and optimiser state are replicated, and every process feeds its own
grain shard (`jax.make_array_from_process_local_data`).

Several processes: every process makes every collective call, in the same
order (the update step, the MIM picture forward, checkpoint saves, the
evaluation's gather); no process reads arrays it does not hold. The state is
created sharded (`jax.jit(create_state, out_shardings=...)` after
`jax.eval_shape`), `init_from` weights are placed shard by shard
(`jax.make_array_from_callback`). Evaluation is sharded over the processes and
its per-pair errors gathered, so every process takes the same best-checkpoint
decision.

The host never waits for a step to read its metrics: they stay on device and
are read (and checked for NaN/inf) at log, checkpoint and evaluation steps
only; the next batch is loaded and transferred while the step runs, and the
host stays at most one step ahead (so at most two batches are on device).

Resumption is exact: a checkpoint holds parameters, batch statistics, the
optimiser state, the step, the RNG and every process's grain iterator state
(with the process and worker counts, checked on resume), and the per-step key
is `fold_in(rng, step)`, so a run killed after a checkpoint and restarted
produces bit-identical parameters (CPU). SIGTERM (preemption) saves the current
step and returns.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import pathlib
import signal
import threading
import time
from typing import Any

import cv2
import flax.struct
from flax import traverse_util
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import orbax.checkpoint as ocp
import tqdm
from jax.sharding import NamedSharding, PartitionSpec as P

from xoftr_jax import checkpoint as weights_lib
from xoftr_jax import data as data_lib
from xoftr_jax import config_utils, distributed, layers, mim, objectives, optimizer, runtime
from xoftr_jax import visualize
from xoftr_jax import homography as homography_lib
from xoftr_jax.api import bucket_shape
from xoftr_jax import model as model_lib

log = logging.getLogger(__name__)



@flax.struct.dataclass
class TrainState:
  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any
  rng: jax.Array


class NonFiniteLossError(FloatingPointError):
  """The loss became NaN/inf; the run stopped without saving the bad state."""


def build_model(config):
  config_utils.check_value('objective', config.objective)
  if config.objective == 'matching':
    return model_lib.build(config), model_lib.init_variables
  return mim.build(config), mim.init_variables


def loss_fn(config, net):
  """`(params, batch_stats, batch, rng) -> (loss, (terms, new batch_stats, aux))`."""
  if config.objective == 'matching':
    return lambda p, bs, batch, rng: objectives.matching_loss(p, bs, batch, rng, net, config)
  # MIM: window slots sized by the training data's masks (mim.XoFTRPretrain).
  return lambda p, bs, batch, rng: objectives.pretrain_loss(
      p, bs, batch, net, config, mim_masked_patches(config, batch['mae_mask0'].shape[1]))


def mim_masked_patches(config, num_patches: int) -> int | None:
  """The most patches a MAE mask of `config.data.train` masks (None without a data config)."""
  train_data = config.get('data', {}).get('train')
  return None if train_data is None else data_lib.mim_masked_patches(train_data, num_patches)


def check_mim_masks(config, local: dict) -> None:
  """Raises ValueError if a MAE mask of the batch masks more patches than the data config
  declares: its union windows would not all get a slot (`mim.XoFTRPretrain`)."""
  bound = mim_masked_patches(config, np.shape(local['mae_mask0'])[1])   # both: one patch grid
  if bound is None:
    return
  for side in (0, 1):
    most = int(np.asarray(local[f'mae_mask{side}']).sum(axis=1).max())
    if most > bound:
      raise ValueError(f'mae_mask{side} masks {most} of {np.shape(local[f"mae_mask{side}"])[1]} '
                       f'patches, more than the {bound} that config.data.train\'s mask recipe '
                       'gives (data.pipeline.mim_masked_patches): MIM windows would be dropped')


def batch_keys(config):
  return objectives.MATCHING_KEYS if config.objective == 'matching' else objectives.PRETRAIN_KEYS


def compute_dtype(config, backend: str | None = None) -> str:
  """The operand dtype of the training step's dense layers and convolutions.

  `config.train_precision.compute_dtype`: 'float32', 'bfloat16', or 'auto'
  (the default: 'bfloat16' on GPU/TPU, 'float32' on CPU, where XLA has no fast
  bfloat16 convolution). Parameters, gradients, the optimiser, BatchNorm
  statistics, softmaxes, normalisations and the losses stay float32
  (`layers.precision_policy`).
  """
  node = config.get('train_precision') or {}
  name = node.get('compute_dtype', 'float32')
  config_utils.check_value('train_precision.compute_dtype', name)
  if name == 'auto':
    name = 'float32' if (backend or jax.default_backend()) == 'cpu' else 'bfloat16'
  return name


def make_train_step(config, net, tx, return_grads: bool = False):
  """The update step `(state, batch) -> (state, metrics[, grads])` (un-jitted)."""
  compute = loss_fn(config, net)
  dtype = compute_dtype(config)

  def step(state: TrainState, batch):
    rng = jax.random.fold_in(state.rng, state.step)
    grad_fn = jax.value_and_grad(compute, has_aux=True)
    with layers.precision_policy(dtype, dtype):
      (loss, (terms, batch_stats, aux)), grads = grad_fn(state.params, state.batch_stats, batch,
                                                         rng)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {k: v for k, v in terms.items() if jnp.ndim(v) == 0}
    metrics['loss'] = loss
    metrics['grad_norm'] = optax.tree.norm(grads)
    if config.objective == 'matching':
      # Fine matches of the sampled windows (predictions and ground-truth pads).
      metrics['fine_matches_per_pair'] = aux['output'].match_valid.sum() / batch['image0'].shape[0]
    new = state.replace(step=state.step + 1, params=params, batch_stats=batch_stats,
                        opt_state=opt_state)
    return (new, metrics, grads) if return_grads else (new, metrics)

  return step


def make_create_state(net, init_variables, tx, seed: int):
  """`() -> TrainState` at step 0 (fresh initialisation from `seed`), to run under `jax.jit`.

  No arguments: under `jax.jit(..., out_shardings=...)` every process computes
  its own shards, and no host value crosses processes.
  """

  def create_state():
    init_rng, state_rng = jax.random.split(jax.random.PRNGKey(seed))
    variables = init_variables(net, init_rng)
    return TrainState(step=jnp.zeros((), jnp.int32), params=variables['params'],
                      batch_stats=variables.get('batch_stats', {}),
                      opt_state=tx.init(variables['params']), rng=state_rng)

  return create_state


def _summary_writer(workdir: pathlib.Path):
  if jax.process_index() != 0:
    return None
  from tensorboardX import SummaryWriter  # pylint: disable=g-import-not-at-top
  return SummaryWriter(str(workdir / 'tensorboard'))


def _add_picture(writer, tag: str, bgr: np.ndarray, step: int) -> None:
  """A BGR uint8 picture as a TensorBoard image (PNG-encoded with OpenCV, no PIL needed)."""
  from tensorboardX.proto import summary_pb2  # pylint: disable=g-import-not-at-top
  ok, png = cv2.imencode('.png', bgr)
  if not ok:
    raise ValueError(f'could not encode the picture for {tag}')
  image = summary_pb2.Summary.Image(height=bgr.shape[0], width=bgr.shape[1], colorspace=3,
                                    encoded_image_string=png.tobytes())
  writer.file_writer.add_summary(summary_pb2.Summary(
      value=[summary_pb2.Summary.Value(tag=tag, image=image)]), step)


# ----------------------------------------------------------------------------
# MIM pictures (pretraining): built and called on every process.
# ----------------------------------------------------------------------------
def make_mim_picture_forward(config, net, state_shardings, mesh):
  """Jitted `(state, batch) -> {masked_image0 [B,H,W], pred0 [M,...], b_ids, i_ids, shown [M]}`.

  A collective (BatchNorm in training mode reduces over the global batch):
  every process calls it. Outputs are sharded on 'data', whole examples per
  device, so each process can read its own examples (`distributed.first_local_rows`).
  """
  compute = loss_fn(config, net)

  def forward(state, batch):
    out = compute(state.params, state.batch_stats, batch, state.rng)[1][2]['output']
    return {'masked_image0': out.masked_image0, 'pred0': out.pred0, 'b_ids': out.b_ids,
            'i_ids': out.i_ids, 'shown': out.ids_image0 & out.valid}

  return jax.jit(forward, in_shardings=(state_shardings, distributed.data_sharding(mesh)),
                 out_shardings=distributed.data_sharding(mesh),
                 compiler_options=runtime.compiler_options())   # as the update step


def _log_mim_picture(writer, out, target: np.ndarray, stride: int, step: int) -> None:
  """This process's first example: masked input | reconstruction (masked cells) | target.

  `out` from `make_mim_picture_forward`; only addressable shards are read.
  """
  b_ids = distributed.first_local_rows(out['b_ids'])
  first = b_ids == b_ids[0]
  rows = lambda key: distributed.first_local_rows(out[key])[first]
  masked = distributed.first_local_rows(out['masked_image0'])[0]
  _add_picture(writer, 'train/mim_image0', visualize.mim_picture(
      masked, target, rows('pred0'), rows('i_ids'), rows('shown'), stride), step)


# ----------------------------------------------------------------------------
# Checkpoints.
# ----------------------------------------------------------------------------
def _checkpoint_managers(workdir: pathlib.Path, config):
  """The latest and the best checkpoints. Both may save the same step at once: their
  barriers (several processes) need their own names."""
  barriers = lambda name: ocp.options.MultiprocessingOptions(barrier_sync_key_prefix=name)
  latest = ocp.CheckpointManager(
      workdir / 'checkpoints', item_names=('state', 'data'),
      options=ocp.CheckpointManagerOptions(max_to_keep=config.keep_checkpoints, create=True,
                                           multiprocessing_options=barriers('latest')))
  best = None
  if config.eval.best_metric:
    best = ocp.CheckpointManager(
        workdir / 'best', item_names=('state', 'data'),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=1, create=True, best_fn=lambda m: m[config.eval.best_metric],
            best_mode='max', multiprocessing_options=barriers('best')))
  return latest, best


def data_state(iterator_state: dict, worker_count: int) -> dict:
  """The checkpoint's 'data' item: every process's iterator state (a collective).

  `{'process_count', 'worker_count', 'processes': [state of process 0, ...]}`.
  """
  return {'process_count': jax.process_count(), 'worker_count': int(worker_count),
          'processes': distributed.allgather_json(iterator_state)}


def iterator_state_to_restore(saved: dict, worker_count: int) -> dict:
  """This process's iterator state from a checkpoint's 'data' item, checked.

  Checkpoints written before per-process states hold one grain state (process
  0's) and no counts. A grain state counts batches (and workers), it names no
  example, so it serves every process of the same worker count; it is used
  as it is.
  """
  if 'processes' not in saved:
    log.warning('checkpoint data state without process/worker counts (written before they '
                'were recorded); resuming every process from it')
    return saved
  have = (jax.process_count(), int(worker_count))
  stored = (int(saved['process_count']), int(saved['worker_count']))
  if have != stored:
    raise ValueError(
        f'the checkpoint was written by {stored[0]} process(es) with {stored[1]} data worker(s) '
        f'each; this run has {have[0]} process(es) with {have[1]}. The data streams would not '
        f'continue where they stopped: resume with the same counts '
        f'(config.data.train.worker_count={stored[1]}), or start a new workdir with init_from')
  return saved['processes'][jax.process_index()]


def _save(manager, step, state, data, metrics=None):
  manager.save(step, args=ocp.args.Composite(
      state=ocp.args.StandardSave(state), data=ocp.args.JsonSave(data)), metrics=metrics)


def place_initial_variables(config, state: TrainState) -> TrainState:
  """`state` (sharded) with its parameters and BatchNorm statistics from `config.init_from`.

  `init_from`: a train.py run directory (its latest checkpoint), a project
  `.npz` or an official `.ckpt`, merged strictly (`checkpoint.merge_variables`):
  every variable must be there with its shape, and nothing else, except those
  matching a `config.init_dont_load` pattern, which keep their initialisation
  (e.g. the matching heads and the MIM-only tokens when fine-tuning from MIM
  pretraining). Every process reads the file and places its own shards of each
  loaded leaf in the leaf's sharding. The optimiser state does not depend on
  parameter values (AdamW moments start at zero) and is kept.
  """
  template = {'params': state.params, 'batch_stats': state.batch_stats}
  merged = traverse_util.flatten_dict(weights_lib.read_weights(
      config.init_from, template, dont_load=tuple(config.get('init_dont_load', ()))))
  # A kept leaf is the template's own array; a loaded one is host numpy, placed.
  leaves = traverse_util.flatten_dict(template)
  kept = {k for k, leaf in leaves.items() if merged[k] is leaf}
  placed = traverse_util.unflatten_dict({
      k: leaf if k in kept else distributed.place(merged[k], leaf.sharding)
      for k, leaf in leaves.items()})
  log.info('init_from %s: %d variables loaded, %d kept at their initialisation (init_dont_load)',
           config.init_from, len(merged) - len(kept), len(kept))
  return state.replace(params=placed['params'], batch_stats=placed.get('batch_stats', {}))


# ----------------------------------------------------------------------------
# Evaluation: sharded over the processes, one jitted forward for the run.
# ----------------------------------------------------------------------------
def _local(tree):
  """A replicated global array tree -> arrays on this process's first device."""
  return jax.tree.map(lambda x: x.addressable_data(0) if isinstance(x, jax.Array) else x, tree)


def _content_size(pixel_mask: np.ndarray, scale: np.ndarray) -> tuple[int, int]:
  """Original (w, h) of an image from its padding mask and resize scale."""
  h = int(pixel_mask.any(axis=1).sum())
  w = int(pixel_mask.any(axis=0).sum())
  return int(round(w * scale[0])), int(round(h * scale[1]))


class Evaluator:
  """Validation metrics and a few match pictures, the same on every process.

  'homography': RANSAC homography from the matches vs `H_0to1` (both in
  original pixels), AUC of the mean corner error at 3/5/10 px (failures count
  as infinite error). 'pose': the official METU-VisTIR protocol (essential
  matrix, RANSAC 1.5 px), AUC at 5/10/20 degrees.

  Process p of P evaluates pairs p, p + P, ... (of the first `eval.max_pairs`)
  on its own devices, with no collective; the per-pair errors are then
  gathered (every process must call `__call__`), so every process computes the
  same metrics from the same numbers, and the pairs and metrics do not depend
  on P. The pictures are process 0's first pairs.

  Batched, in size buckets: a pair the loader padded (masks, as in training)
  keeps its shape; an unpadded pair is zero-padded at the bottom/right to its
  sides rounded up to `eval.bucket` and passed with its sizes, so the padding
  takes no part (`XoFTR.__call__`'s size0/size1). `eval.batch_size` pairs of one
  bucket (rounded up to a multiple of the local devices) go through the forward
  at once, sharded over this process's devices; a bucket's last batch is filled
  with copies of its first pair, whose results are dropped. The forward is
  jitted once for the run and compiles once per bucket.
  """

  def __init__(self, config, net, data_config):
    self.config = config
    p, n = jax.process_index(), jax.process_count()
    self.loader = data_lib.build_eval_loader(data_config, 1, process_index=p, process_count=n,
                                             worker_count=0)
    total = self.loader.examples_per_epoch
    if config.eval.max_pairs:
      total = min(total, config.eval.max_pairs)
    self.num_local = len(range(p, total, n))
    devices = jax.local_devices()
    self.mesh = jax.sharding.Mesh(np.asarray(devices), ('data',))
    wanted = max(1, min(config.eval.batch_size, self.num_local))
    self.batch_size = -(-wanted // len(devices)) * len(devices)
    self.bucket = config.eval.bucket  # a multiple of the coarse stride (config_utils.validate)
    self.forward = jax.jit(lambda variables, inputs: net.apply(variables, **inputs),
                           compiler_options=runtime.compiler_options())

  def _pair_error(self, example, k0, k1) -> float:
    config = self.config
    if config.eval.kind == 'homography':
      w0, h0 = _content_size(example['pixel_mask0'], example['scale0'])
      h_est = None
      if len(k0) >= 4:
        h_est, _ = cv2.findHomography(k0.astype(np.float64), k1.astype(np.float64), cv2.RANSAC,
                                      config.eval.ransac_threshold)
      return float(homography_lib.corner_error(h_est, np.asarray(example['H_0to1'], np.float64),
                                               w0, h0))
    from xoftr_jax.evaluation import metrics as metrics_lib  # pylint: disable=g-import-not-at-top
    res = metrics_lib.estimate_pose(k0, k1, example['K0'], example['K1'], 1.5, 0.99999)
    if res is None:
      return float('inf')
    t_err, r_err = metrics_lib.relative_pose_error(example['T_0to1'], res[0], res[1])
    return float(max(t_err, r_err))

  def model_inputs(self, example) -> dict:
    """One pair's forward inputs (no batch axis): padded images with their masks, or
    unpadded ones zero-padded to their bucket with their sizes (h, w)."""
    x = {'scale0': example['scale0'], 'scale1': example['scale1']}
    unpadded = example['pixel_mask0'].all() and example['pixel_mask1'].all()
    for i in (0, 1):
      image = example[f'image{i}']
      if self.bucket and unpadded:
        padded = np.zeros(bucket_shape(image.shape, self.bucket), np.float32)
        padded[:image.shape[0], :image.shape[1]] = image
        x[f'image{i}'], x[f'size{i}'] = padded[..., None], np.array(image.shape, np.int32)
      else:
        x[f'image{i}'], x[f'mask{i}'] = image[..., None], example[f'mask{i}']
    return x

  def _examples(self):
    """This process's pairs as (index, example without the batch axis)."""
    if self.num_local == 0:
      return
    for n, batch in enumerate(self.loader):
      yield n, {k: v[0] for k, v in batch.items() if isinstance(v, np.ndarray)}
      if n + 1 >= self.num_local:
        return

  def _batches(self):
    """(examples, stacked inputs) of `batch_size` pairs of one bucket at a time."""
    pending = {}
    for n, example in self._examples():
      x = self.model_inputs(example)
      key = tuple(sorted((k, v.shape) for k, v in x.items()))
      group = pending.setdefault(key, [])
      group.append((n, example, x))
      if len(group) == self.batch_size:
        yield self._stack(pending.pop(key))
    for group in pending.values():
      yield self._stack(group)

  def _stack(self, group):
    full = group + [group[0]] * (self.batch_size - len(group))   # one shape per bucket
    inputs = {k: np.stack([x[k] for _, _, x in full]) for k in group[0][2]}
    return [(n, example) for n, example, _ in group], inputs

  def local_errors(self, variables) -> tuple[list[float], list[int], list[np.ndarray]]:
    """This process's pairs, in their order: (errors, matches per pair, pictures)."""
    rows = {}
    variables = jax.device_put(variables, NamedSharding(self.mesh, P()))
    on_devices = NamedSharding(self.mesh, P('data'))
    for examples, inputs in self._batches():
      out = jax.device_get(self.forward(variables, jax.device_put(inputs, on_devices)))
      for b, (n, example) in enumerate(examples):
        v = out.valid[b]
        k0, k1, conf = out.keypoints0[b][v], out.keypoints1[b][v], out.confidence[b][v]
        picture = None
        if n < self.config.eval.num_pictures:
          picture = visualize.draw_matches(example['image0'], example['image1'],
                                           k0 / example['scale0'], k1 / example['scale1'], conf,
                                           order='bgr')   # _add_picture takes BGR
        rows[n] = (self._pair_error(example, k0, k1), int(len(conf)), picture)
    rows = [rows[n] for n in sorted(rows)]
    return ([r[0] for r in rows], [r[1] for r in rows],
            [r[2] for r in rows if r[2] is not None])

  def __call__(self, state: TrainState) -> tuple[dict, list[np.ndarray]]:
    from xoftr_jax.evaluation import metrics as metrics_lib  # pylint: disable=g-import-not-at-top
    variables = _local({'params': state.params, 'batch_stats': state.batch_stats})
    errors, matches, pictures = self.local_errors(variables)
    gathered = distributed.allgather_json({'errors': errors, 'matches': matches})
    errors = [e for g in gathered for e in g['errors']]
    matches = [m for g in gathered for m in g['matches']]
    if self.config.eval.kind == 'homography':
      thresholds, unit = metrics_lib.HOMOGRAPHY_AUC_THRESHOLDS, 'px'
    else:
      thresholds, unit = metrics_lib.POSE_AUC_THRESHOLDS, 'deg'
    result = {f'{k}{unit}': 100.0 * v for k, v in metrics_lib.error_auc(errors, thresholds).items()}
    result['matches_per_pair'] = float(np.mean(matches)) if matches else 0.0
    result['num_pairs'] = len(errors)
    return result, pictures


# ----------------------------------------------------------------------------
# Preemption and progress.
# ----------------------------------------------------------------------------
class _Preemption:
  """SIGTERM -> save and stop. One process: a signal handler sets a flag. Several:
  `jax.distributed`'s preemption service turns a SIGTERM on any process into a
  sync step that every process reaches (`reached_preemption_sync_point`, called
  every step)."""

  def __init__(self):
    self.multi = jax.process_count() > 1
    self.requested = False
    self.previous = None
    if not self.multi and threading.current_thread() is threading.main_thread():
      self.previous = signal.signal(signal.SIGTERM, self._handle)

  def _handle(self, signum, frame):
    del signum, frame
    self.requested = True

  def reached(self, step: int) -> bool:
    if not self.multi:
      return self.requested
    from jax.experimental import multihost_utils  # pylint: disable=g-import-not-at-top
    try:
      return multihost_utils.reached_preemption_sync_point(step)
    except RuntimeError:   # the preemption service is turned off
      return False

  def close(self):
    if self.previous is not None:
      signal.signal(signal.SIGTERM, self.previous)


@dataclasses.dataclass
class _PendingMetrics:
  """Metrics of the steps since the last read, still on device."""
  steps: list = dataclasses.field(default_factory=list)
  metrics: list = dataclasses.field(default_factory=list)

  def add(self, step: int, metrics: dict):
    self.steps.append(step)
    self.metrics.append(metrics)

  def read(self, where: str) -> dict | None:
    """Waits for those steps, raises NonFiniteLossError at the first non-finite
    loss or gradient, returns the last step's metrics as floats."""
    host = jax.device_get(self.metrics)
    for step, m in zip(self.steps, host):
      if not (math.isfinite(float(m['loss'])) and math.isfinite(float(m['grad_norm']))):
        raise NonFiniteLossError(
            f'non-finite loss {float(m["loss"])} (gradient norm {float(m["grad_norm"])}) at step '
            f'{step}: stopping; the last good checkpoint {where}')
    self.steps, self.metrics = [], []
    return {k: float(v) for k, v in host[-1].items()} if host else None


# ----------------------------------------------------------------------------
# The run.
# ----------------------------------------------------------------------------
def train_and_evaluate(config: ml_collections.ConfigDict, workdir) -> dict:
  """Trains `config` in `workdir`, resuming from its latest checkpoint if any."""
  config_utils.validate(config)  # a bad value named before any work (ValueError)
  # ---- Logging.
  workdir = pathlib.Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  first_process = jax.process_index() == 0

  # ---- Mesh.
  mesh = distributed.make_mesh()
  if config.batch_size % jax.device_count():
    raise ValueError(f'config.batch_size={config.batch_size} (global) must be divisible by the '
                     f'{jax.device_count()} devices')
  local_batch = config.batch_size // jax.process_count()

  # ---- Input pipeline (this process's shard).
  train_loader = data_lib.build_train_loader(config.data.train, local_batch)
  worker_count = config.data.train.worker_count
  steps_per_epoch = train_loader.steps_per_epoch
  total_steps = config.total_steps or config.num_epochs * steps_per_epoch
  eval_every = config.eval.every_steps or steps_per_epoch
  keys = batch_keys(config)
  if config.eval.kind != 'none' and config.objective != 'matching':
    raise ValueError(f'config.eval.kind={config.eval.kind!r} needs the matching objective')

  # ---- Model and optimiser.
  net, init_variables = build_model(config)
  tx, schedule = optimizer.build_optimizer(config.optim, config.batch_size, steps_per_epoch)

  # ---- State, created sharded.
  create_state = make_create_state(net, init_variables, tx, config.seed)
  shapes = jax.eval_shape(create_state)
  shardings = distributed.state_shardings(shapes, mesh)
  abstract = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s),
                          shapes, shardings)

  # ---- Checkpoints: resume from the latest.
  latest, best = _checkpoint_managers(workdir, config)
  start = latest.latest_step() or 0
  iterator_state = None
  if start:
    restored = latest.restore(start, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore()))
    state = restored['state']
    iterator_state = iterator_state_to_restore(restored['data'], worker_count)
    tqdm.tqdm.write(f'resumed from step {start} in {workdir}')
  else:   # runs once: compiled without LLVM's optimisations
    state = jax.jit(create_state, out_shardings=shardings).lower().compile(
        runtime.compiler_options(runs_once=True))()
    if config.init_from:
      state = place_initial_variables(config, state)
  if start >= total_steps:
    tqdm.tqdm.write(f'nothing to do: the latest checkpoint (step {start}) is at total_steps '
                    f'{total_steps}')
    latest.close()
    if best is not None:
      best.close()
    return {'step': start, 'state': state, 'history': []}
  iterator = iter(train_loader)
  if iterator_state is not None:
    iterator.set_state(iterator_state)
  writer = _summary_writer(workdir)
  if first_process:
    (workdir / 'config.json').write_text(config.to_json(indent=2))

  # ---- Update step.
  train_step = jax.jit(make_train_step(config, net, tx),
                       in_shardings=(shardings, distributed.data_sharding(mesh)),
                       out_shardings=(shardings, distributed.replicated(mesh)), donate_argnums=0)
  # MIM pictures (masked input | reconstruction | target) at every evaluation interval.
  mim_forward = None
  if config.objective == 'pretrain':
    mim_forward = make_mim_picture_forward(config, net, shardings, mesh)

  # ---- Evaluation (every process).
  evaluator = None
  if config.eval.kind != 'none' and 'val' in config.data:
    evaluator = Evaluator(config, net, config.data.val)

  # ---- Loop.
  def next_batch():
    local = next(iterator)
    if config.objective == 'pretrain':
      check_mim_masks(config, local)
    return local, distributed.global_batch({k: local[k] for k in keys if k in local}, mesh)

  preemption = _Preemption()
  pending = _PendingMetrics()
  last_metrics, history, step = {}, [], start
  where = lambda: f'(step {latest.latest_step()}) is kept in {workdir / "checkpoints"}'
  local, batch = next_batch()
  t0 = time.perf_counter()
  # The model's XLA:CPU options (Eigen convolutions; runtime.compiler_options), as inference
  # uses them: 0.89x the matching step's time, 0.94x the MIM step's (docs/performance.md).
  compiled_step = train_step.lower(state, batch).compile(runtime.compiler_options())
  compile_seconds = time.perf_counter() - t0
  runtime.release_compile_memory()   # the compile's freed heap, before the step's temporaries
  # Only process 0's programs are written to the persistent cache (docs/training.md).
  cache = jax.config.jax_compilation_cache_dir if first_process else ''
  tqdm.tqdm.write(f'compiled the update step in {compile_seconds:.1f} s'
                  + (f' (or read it back from the compilation cache {cache})' if cache else ''))
  distributed.barrier('compiled')   # the first step's collectives start together
  bar = tqdm.tqdm(total=total_steps, initial=start, desc='train', unit='step',
                  disable=not first_process, dynamic_ncols=True)
  t_log, n_log, t_other = time.perf_counter(), 0, 0.0   # t_other: evaluation time since the log
  preempted, previous = False, None
  try:
    while step < total_steps:
      state, metrics = compiled_step(state, batch)   # dispatched: runs while the host goes on
      step += 1
      pending.add(step, metrics)
      iter_state = iterator.get_state()              # after `step` batches
      step_local = local
      if step < total_steps:                         # the next batch, during the step
        local, batch = next_batch()
      if previous is not None:                       # at most this step and the next in flight
        jax.block_until_ready(previous)              # (bounds the batches held on device)
      previous = metrics['loss']
      bar.update(1)
      n_log += 1
      is_eval = step % eval_every == 0 or step == total_steps
      is_save = step % config.checkpoint_every_steps == 0 or step == total_steps
      preempted = preemption.reached(step)
      if step % config.log_every_steps == 0 or step == total_steps:
        host = pending.read(where())
        host['learning_rate'] = float(schedule(step - 1))
        host['examples_per_second'] = n_log * config.batch_size / (
            time.perf_counter() - t_log - t_other)   # training time only
        t_log, n_log, t_other = time.perf_counter(), 0, 0.0
        bar.set_postfix(loss=f"{host['loss']:.4f}")
        if writer:
          for k, v in host.items():
            writer.add_scalar(f'train/{k}', v, step)
        last_metrics = host
        history.append({'step': step, **host})
      if is_eval or is_save or preempted:
        pending.read(where())                        # never save or evaluate a bad state
      t_eval = time.perf_counter()
      if mim_forward is not None and is_eval:
        distributed.barrier('mim_picture')
        out = mim_forward(state, distributed.global_batch(
            {k: step_local[k] for k in keys if k in step_local}, mesh))
        if writer:
          _log_mim_picture(writer, out, np.asarray(step_local['image0_norm'][0]),
                           config.model.resolution[0], step)
      if evaluator is not None and is_eval:
        result, pictures = evaluator(state)
        if writer:
          for k, v in result.items():
            writer.add_scalar(f"val/{k.replace('@', '_')}", v, step)
          for n, pic in enumerate(pictures):
            _add_picture(writer, f'val/matches_{n}', pic, step)
        last_metrics.update({f'val/{k}': v for k, v in result.items()})
        if best is not None and config.eval.best_metric in result:
          _save(best, step, state, data_state(iter_state, worker_count),
                metrics={config.eval.best_metric: result[config.eval.best_metric]})
      if is_eval:   # the bar's rate and ETA count training steps only
        spent = time.perf_counter() - t_eval
        t_other += spent
        if not bar.disable:
          bar.start_t += spent
          bar.last_print_t += spent
      if is_save or preempted:
        _save(latest, step, state, data_state(iter_state, worker_count))
      if preempted:
        tqdm.tqdm.write(f'SIGTERM: saved step {step} in {workdir / "checkpoints"}, stopping')
        break
  finally:
    preemption.close()
    bar.close()
    latest.wait_until_finished()
    if best is not None:
      best.wait_until_finished()
    if writer:
      writer.flush()
  result = {'step': step, 'state': state, 'history': history, 'compile_seconds': compile_seconds,
            **last_metrics}
  if preempted:
    result['preempted'] = True
  return result
