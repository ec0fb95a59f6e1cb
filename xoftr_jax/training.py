"""The training loop: MIM pretraining and fine-tuning on optax + orbax, sharded with jax.sharding.

`train_and_evaluate(config, workdir)` is the whole run, in the sections of
big_vision's train.py: logging -> mesh -> input pipeline -> model and
optimiser -> sharded state -> update step -> checkpoints (auto-resume) ->
evaluation -> loop. The same code runs on one CPU, one GPU, a multi-GPU node
or a multi-host slice: the global batch is sharded over a 'data' mesh axis,
parameters and optimiser state are replicated, and every process feeds its own
grain shard (`jax.make_array_from_process_local_data`).

Resumption is exact: a checkpoint holds parameters, batch statistics, the
optimiser state, the step, the RNG and the grain iterator state, and the
per-step key is `fold_in(rng, step)`, so a run killed after a checkpoint and
restarted produces bit-identical parameters (CPU).
"""
from __future__ import annotations

import logging
import math
import pathlib
import time
from typing import Any

import cv2
import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import orbax.checkpoint as ocp
import tqdm

from xoftr_jax import checkpoint as weights_lib
from xoftr_jax import data as data_lib
from xoftr_jax import distributed, mim, objectives, optimizer, visualize
from xoftr_jax import homography as homography_lib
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
  if config.objective == 'matching':
    return model_lib.build(config), model_lib.init_variables
  if config.objective == 'pretrain':
    return mim.build(config), mim.init_variables
  raise ValueError(f"config.objective must be 'matching' or 'pretrain', got {config.objective!r}")


def loss_fn(config, net):
  """`(params, batch_stats, batch, rng) -> (loss, (terms, new batch_stats, aux))`."""
  if config.objective == 'matching':
    return lambda p, bs, batch, rng: objectives.matching_loss(p, bs, batch, rng, net, config)
  return lambda p, bs, batch, rng: objectives.pretrain_loss(p, bs, batch, net, config)


def batch_keys(config):
  return objectives.MATCHING_KEYS if config.objective == 'matching' else objectives.PRETRAIN_KEYS


def make_train_step(config, net, tx, return_grads: bool = False):
  """The update step `(state, batch) -> (state, metrics[, grads])` (un-jitted)."""
  compute = loss_fn(config, net)

  def step(state: TrainState, batch):
    rng = jax.random.fold_in(state.rng, state.step)
    grad_fn = jax.value_and_grad(compute, has_aux=True)
    (loss, (terms, batch_stats, aux)), grads = grad_fn(state.params, state.batch_stats, batch, rng)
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


def _log_mim_picture(writer, aux, target: np.ndarray, stride: int, step: int) -> None:
  """Image0 of the first pair: masked input | reconstruction (masked cells) | target."""
  out = jax.device_get(aux['output'])
  first = np.asarray(out.b_ids) == 0
  pred = np.asarray(out.pred0)[first]
  shown = (np.asarray(out.ids_image0) & np.asarray(out.valid))[first]
  image = visualize.mim_picture(np.asarray(out.masked_image0[0]), target, pred, shown, stride)
  _add_picture(writer, 'train/mim_image0', image, step)


def _checkpoint_managers(workdir: pathlib.Path, config):
  latest = ocp.CheckpointManager(
      workdir / 'checkpoints', item_names=('state', 'data'),
      options=ocp.CheckpointManagerOptions(max_to_keep=config.keep_checkpoints, create=True))
  best = None
  if config.eval.best_metric:
    best = ocp.CheckpointManager(
        workdir / 'best', item_names=('state', 'data'),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=1, create=True, best_fn=lambda m: m[config.eval.best_metric],
            best_mode='max'))
  return latest, best


def _save(manager, step, state, iterator, metrics=None):
  manager.save(step, args=ocp.args.Composite(
      state=ocp.args.StandardSave(state),
      data=ocp.args.JsonSave(iterator.get_state())), metrics=metrics)


def read_run_variables(workdir, step: int | None = None) -> tuple[dict, int]:
  """-> ({'params', 'batch_stats'} of a train.py run's checkpoint, its step).

  `workdir`: the run's directory (or its `checkpoints/`); `step`: None for the latest.
  """
  path = pathlib.Path(workdir)
  root = path / 'checkpoints' if (path / 'checkpoints').is_dir() else path
  if not root.is_dir():
    raise FileNotFoundError(f'{path} is not a train.py run directory')
  with ocp.CheckpointManager(root, item_names=('state', 'data')) as mngr:
    steps = mngr.all_steps()
    if not steps:
      raise FileNotFoundError(f'no checkpoint in {root}')
    if step is None:
      step = mngr.latest_step()
    elif step not in steps:
      raise FileNotFoundError(f'no checkpoint of step {step} in {root}; steps: {sorted(steps)}')
    state = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))['state']
  return {'params': state['params'], 'batch_stats': state['batch_stats']}, int(step)


def _source_variables(path: pathlib.Path, template) -> dict:
  """Flat {(collection, ...): array} in Flax layout from an orbax run, a `.npz` or a `.ckpt`."""
  from flax import traverse_util  # pylint: disable=g-import-not-at-top
  if path.is_dir():
    return traverse_util.flatten_dict(read_run_variables(path)[0])
  if path.suffix == '.npz':
    return traverse_util.flatten_dict(weights_lib.load(path)[0])
  state = weights_lib.read_torch_state_dict(path)
  out = {}
  for key, spec in traverse_util.flatten_dict(template).items():
    name = weights_lib.torch_key(key[0], tuple(key[1:]))
    if name in state:
      out[key] = weights_lib.to_flax_layout(np.asarray(state[name]), tuple(spec.shape))
  return out


def load_initial_variables(path, template) -> dict:
  """`template` variables with every leaf that exists, with the same shape, in `path`.

  `path`: an orbax workdir (its latest checkpoint), a project `.npz` or an
  official `.ckpt`, e.g. MIM pretraining weights for fine-tuning (the shared
  backbone, transformer and fine process; mask tokens and the MIM `out_proj`
  have no counterpart and the matching heads keep their initialisation).
  """
  from flax import traverse_util  # pylint: disable=g-import-not-at-top
  source = _source_variables(pathlib.Path(path), template)
  merged, taken = {}, 0
  for key, value in traverse_util.flatten_dict(template).items():
    if key in source and tuple(np.shape(source[key])) == tuple(np.shape(value)):
      merged[key] = jnp.asarray(source[key], value.dtype)
      taken += 1
    else:
      merged[key] = value
  if taken == 0:
    raise ValueError(f'init_from {path}: none of the model variables is there')
  log.info('init_from %s: %d of %d variables loaded', path, taken, len(merged))
  return traverse_util.unflatten_dict(merged)


# ----------------------------------------------------------------------------
# Evaluation (runs on the first process, on one local device).
# ----------------------------------------------------------------------------
def _local(tree):
  """A replicated global array tree -> arrays on this process's first device."""
  return jax.tree.map(lambda x: x.addressable_data(0) if isinstance(x, jax.Array) else x, tree)


def _content_size(pixel_mask: np.ndarray, scale: np.ndarray) -> tuple[int, int]:
  """Original (w, h) of an image from its padding mask and resize scale."""
  h = int(pixel_mask.any(axis=1).sum())
  w = int(pixel_mask.any(axis=0).sum())
  return int(round(w * scale[0])), int(round(h * scale[1]))


def evaluate(config, net, variables, loader, max_pairs: int = 0):
  """Validation metrics and a few match pictures.

  'homography': RANSAC homography from the matches vs `H_0to1` (both in
  original pixels), AUC of the mean corner error at 3/5/10 px (failures count
  as infinite error). 'pose': the official METU-VisTIR protocol (essential
  matrix, RANSAC 1.5 px), AUC at 5/10/20 degrees.
  """
  from xoftr_jax.evaluation import metrics as metrics_lib  # pylint: disable=g-import-not-at-top
  kind = config.eval.kind
  forward = jax.jit(lambda v, a, b, m0, m1, s0, s1: net.apply(v, a, b, m0, m1, s0, s1))
  errors, matches, pictures = [], [], []
  for n, batch in enumerate(loader):
    if max_pairs and n >= max_pairs:
      break
    arr = {k: jnp.asarray(batch[k]) for k in ('image0', 'image1', 'mask0', 'mask1', 'scale0', 'scale1')}
    out = jax.device_get(forward(variables, arr['image0'][..., None], arr['image1'][..., None],
                                 arr['mask0'], arr['mask1'], arr['scale0'], arr['scale1']))
    for b in range(out.valid.shape[0]):
      v = out.valid[b]
      k0, k1, conf = out.keypoints0[b][v], out.keypoints1[b][v], out.confidence[b][v]
      matches.append(len(conf))
      if kind == 'homography':
        w0, h0 = _content_size(batch['pixel_mask0'][b], batch['scale0'][b])
        h_est = None
        if len(k0) >= 4:
          h_est, _ = cv2.findHomography(k0.astype(np.float64), k1.astype(np.float64), cv2.RANSAC,
                                        config.eval.ransac_threshold)
        errors.append(homography_lib.corner_error(h_est, np.asarray(batch['H_0to1'][b], np.float64),
                                                  w0, h0))
      elif kind == 'pose':
        res = metrics_lib.estimate_pose(k0, k1, batch['K0'][b], batch['K1'][b], 1.5, 0.99999)
        if res is None:
          errors.append(np.inf)
        else:
          t_err, r_err = metrics_lib.relative_pose_error(batch['T_0to1'][b], res[0], res[1])
          errors.append(max(t_err, r_err))
      if len(pictures) < config.eval.num_pictures:
        pictures.append(visualize.draw_matches(batch['image0'][b], batch['image1'][b],
                                               k0 / batch['scale0'][b], k1 / batch['scale1'][b], conf))
  if kind == 'homography':
    thresholds, unit = metrics_lib.HOMOGRAPHY_AUC_THRESHOLDS, 'px'
  else:
    thresholds, unit = metrics_lib.POSE_AUC_THRESHOLDS, 'deg'
  result = {f'{k}{unit}': 100.0 * v for k, v in metrics_lib.error_auc(errors, thresholds).items()}
  result['matches_per_pair'] = float(np.mean(matches)) if matches else 0.0
  result['num_pairs'] = len(errors)
  return result, pictures


# ----------------------------------------------------------------------------
# The run.
# ----------------------------------------------------------------------------
def train_and_evaluate(config: ml_collections.ConfigDict, workdir) -> dict:
  """Trains `config` in `workdir`, resuming from its latest checkpoint if any."""
  # ---- Logging.
  workdir = pathlib.Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  writer = _summary_writer(workdir)
  if jax.process_index() == 0:
    (workdir / 'config.json').write_text(config.to_json(indent=2))

  # ---- Mesh.
  mesh = distributed.make_mesh()
  if config.batch_size % jax.device_count():
    raise ValueError(f'config.batch_size={config.batch_size} (global) must be divisible by the '
                     f'{jax.device_count()} devices')
  local_batch = config.batch_size // jax.process_count()

  # ---- Input pipeline (this process's shard).
  train_loader = data_lib.build_train_loader(config.data.train, local_batch)
  steps_per_epoch = train_loader.steps_per_epoch
  total_steps = config.total_steps or config.num_epochs * steps_per_epoch
  eval_every = config.eval.every_steps or steps_per_epoch
  keys = batch_keys(config)

  # ---- Model and optimiser.
  net, init_variables = build_model(config)
  tx, schedule = optimizer.build_optimizer(config.optim, config.batch_size, steps_per_epoch)
  rng = jax.random.PRNGKey(config.seed)
  init_rng, state_rng = jax.random.split(rng)

  # ---- State, created replicated.
  replicated = distributed.replicated(mesh)

  variables = init_variables(net, init_rng)
  if config.init_from:
    variables = load_initial_variables(config.init_from, variables)
  state = TrainState(step=jnp.zeros((), jnp.int32), params=variables['params'],
                     batch_stats=variables.get('batch_stats', {}),
                     opt_state=tx.init(variables['params']), rng=state_rng)
  state = jax.device_put(state, replicated)

  # ---- Update step.
  train_step = jax.jit(make_train_step(config, net, tx),
                       in_shardings=(replicated, distributed.data_sharding(mesh)),
                       out_shardings=(replicated, replicated), donate_argnums=0)

  # MIM pictures (masked input | reconstruction | target) at every evaluation interval.
  mim_forward = None
  if config.objective == 'pretrain' and writer is not None:
    compute = loss_fn(config, net)
    mim_forward = jax.jit(lambda st, b: compute(st.params, st.batch_stats, b, st.rng)[1][2])

  # ---- Checkpoints: resume from the latest.
  latest, best = _checkpoint_managers(workdir, config)
  iterator = iter(train_loader)
  start = 0
  if latest.latest_step() is not None:
    start = latest.latest_step()
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding),
                            state)
    restored = latest.restore(start, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore()))
    state = restored['state']
    iterator.set_state(restored['data'])
    tqdm.tqdm.write(f'resumed from step {start} in {workdir}')

  # ---- Evaluation data.
  eval_loader = None
  if config.eval.kind != 'none' and config.objective != 'matching':
    raise ValueError(f'config.eval.kind={config.eval.kind!r} needs the matching objective')
  if config.eval.kind != 'none' and 'val' in config.data and jax.process_index() == 0:
    eval_loader = data_lib.build_eval_loader(config.data.val, 1, process_index=0, process_count=1,
                                             worker_count=0)

  # ---- Loop.
  last_metrics, history, t_log, n_log = {}, [], time.perf_counter(), 0
  bar = tqdm.tqdm(total=total_steps, initial=start, desc='train', unit='step',
                  disable=jax.process_index() != 0, dynamic_ncols=True)
  step = start
  try:
    while step < total_steps:
      local = next(iterator)
      state, metrics = train_step(state, distributed.global_batch(
          {k: local[k] for k in keys if k in local}, mesh))
      step += 1
      loss = float(metrics['loss'])
      if not math.isfinite(loss):
        raise NonFiniteLossError(
            f'non-finite loss {loss} at step {step}: stopping; the last good checkpoint '
            f'(step {latest.latest_step()}) is kept in {workdir / "checkpoints"}')
      bar.update(1)
      n_log += 1
      if step % config.log_every_steps == 0 or step == total_steps:
        host = {k: float(v) for k, v in jax.device_get(metrics).items()}
        host['learning_rate'] = float(schedule(step - 1))
        host['examples_per_second'] = n_log * config.batch_size / (time.perf_counter() - t_log)
        t_log, n_log = time.perf_counter(), 0
        bar.set_postfix(loss=f"{host['loss']:.4f}")
        if writer:
          for k, v in host.items():
            writer.add_scalar(f'train/{k}', v, step)
        last_metrics = host
        history.append({'step': step, **host})
      save = step % config.checkpoint_every_steps == 0 or step == total_steps
      if mim_forward is not None and (step % eval_every == 0 or step == total_steps):
        aux = mim_forward(state, distributed.global_batch({k: local[k] for k in keys if k in local},
                                                          mesh))
        _log_mim_picture(writer, aux, np.asarray(local['image0_norm'][0]),
                         config.model.resolution[0], step)
      if eval_loader is not None and (step % eval_every == 0 or step == total_steps):
        variables = _local({'params': state.params, 'batch_stats': state.batch_stats})
        result, pictures = evaluate(config, net, variables, eval_loader,
                                    config.eval.max_pairs)
        if writer:
          for k, v in result.items():
            writer.add_scalar(f"val/{k.replace('@', '_')}", v, step)
          for n, pic in enumerate(pictures):
            _add_picture(writer, f'val/matches_{n}', pic, step)
        last_metrics.update({f'val/{k}': v for k, v in result.items()})
        if best is not None and config.eval.best_metric in result:
          _save(best, step, state, iterator, metrics={config.eval.best_metric: result[config.eval.best_metric]})
      if save:
        _save(latest, step, state, iterator)
  finally:
    bar.close()
    latest.wait_until_finished()
    if best is not None:
      best.wait_until_finished()
    if writer:
      writer.flush()
  return {'step': step, 'state': state, 'history': history, **last_metrics}

