"""The training system: train.py end to end, overfitting, 4-device equivalence, kill and resume."""
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import cv2
import jax
import numpy as np
import pytest

from xoftr_testing import programs

REPO = pathlib.Path(__file__).resolve().parents[1]


def write_pairs(root: pathlib.Path, n: int = 6, size=(96, 128)) -> pathlib.Path:
  """A RoadScene-layout folder of aligned synthetic 'visible'/'infrared' pairs."""
  rng = np.random.default_rng(0)
  for folder in ('visible', 'infrared'):
    (root / folder).mkdir(parents=True, exist_ok=True)
  for k in range(n):
    tex = cv2.GaussianBlur(rng.random(size).astype(np.float32), (0, 0), 2.0)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    cv2.imwrite(str(root / 'visible' / f'P{k:03d}.png'), tex)
    cv2.imwrite(str(root / 'infrared' / f'P{k:03d}.png'), 255 - tex)   # inverted "thermal"
  return root


def smoke_config(root, objective='matching', **overrides):
  from xoftr_jax.configs import cpu_smoke
  config = cpu_smoke.get_config(objective)
  for split in config.data.values():
    split.sources.roadscene.root = str(root)
    split.sources.roadscene.num_test = 2
    split.sources.roadscene.resize = 64
  for key, value in overrides.items():
    node = config
    *path, leaf = key.split('.')
    for p in path:
      node = node[p]
    node[leaf] = value
  return config


# The update step of the in-process runs (one_pair_config) and of train.py's runs
# (_train_cmd): one program, compiled once and read back from the session's cache. The
# schedule's constants are in it, steps_per_epoch (4) included.
STEP_OVERRIDES = {'batch_size': 1, 'optim.warmup_step': 0, 'optim.milestones': (),
                  'optim.canonical_lr': 0.064}   # lr 1e-3 at batch 1


def cli_overrides(root):
  return [f'--config.data.train.sources.roadscene.root={root}',
          '--config.data.train.sources.roadscene.num_test=2',
          '--config.data.train.sources.roadscene.resize=64',
          '--config.data.val.sources.roadscene.root=' + str(root),
          '--config.data.val.sources.roadscene.num_test=2',
          '--config.data.val.sources.roadscene.resize=64']


@pytest.fixture(scope='module')
def pairs(tmp_path_factory):
  return write_pairs(tmp_path_factory.mktemp('pairs'))


def test_optimizer_recipe():
  import ml_collections
  from xoftr_jax import optimizer
  optim = ml_collections.ConfigDict(dict(name='adamw', canonical_lr=8e-3, canonical_bs=64,
                                         weight_decay=0.1, warmup_step=10, warmup_ratio=0.1,
                                         milestones=(2, 4), gamma=0.5, gradient_clipping=0.5))
  assert optimizer.true_learning_rate(optim, 16) == pytest.approx(2e-3)
  sched = optimizer.learning_rate_schedule(optim, 2e-3, steps_per_epoch=5)
  assert float(sched(0)) == pytest.approx(2e-4)
  assert float(sched(5)) == pytest.approx(2e-4 + 0.5 * 1.8e-3)
  after = 2e-4 + 9 / 10 * 1.8e-3         # the official rate stays at the last warm-up value
  assert float(sched(10)) == pytest.approx(0.5 * after)   # epoch 2: first milestone passed
  assert float(sched(19)) == pytest.approx(0.5 * after)
  assert float(sched(20)) == pytest.approx(0.25 * after)  # epoch 4
  with pytest.raises(ValueError, match='adamw'):
    optimizer.build_optimizer(ml_collections.ConfigDict({**optim.to_dict(), 'name': 'sgd'}), 16, 5)


def test_official_warmup_is_scaled_by_the_global_batch():
  """train.py / pretrain.py: WARMUP_STEP = floor(WARMUP_STEP / (global batch / CANONICAL_BS))."""
  from xoftr_jax import optimizer
  from xoftr_jax.configs import finetune_megadepth, finetune_pairs, pretrain_kaist
  finetune, pretrain = finetune_megadepth.get_config(), pretrain_kaist.get_config()
  assert finetune.optim.warmup_scaling == pretrain.optim.warmup_scaling == 'official'
  # The official runs: fine-tuning on 8 GPUs x 2, pretraining on 2 GPUs x 2.
  assert (finetune.batch_size, pretrain.batch_size) == (16, 4)
  assert optimizer.warmup_steps(finetune.optim, 16) == 7500
  assert optimizer.warmup_steps(pretrain.optim, 4) == 20000
  assert optimizer.warmup_steps(finetune_pairs.get_config().optim, 8) == 15000
  default = ml_collections_dict(warmup_step=4800, canonical_bs=64, warmup_scaling='official')
  assert [optimizer.warmup_steps(default, b) for b in (16, 24, 64, 128)] == [19200, 12800, 4800, 2400]
  # The schedule warms up over the scaled length: true lr 2e-3, base 2e-4.
  _, sched = optimizer.build_optimizer(finetune.optim, 16, steps_per_epoch=2300)
  assert float(sched(3750)) == pytest.approx(2e-4 + 0.5 * 1.8e-3)
  assert float(sched(7500)) == pytest.approx(2e-4 + 7499 / 7500 * 1.8e-3)
  with pytest.raises(ValueError, match='warmup_scaling'):
    optimizer.warmup_steps(ml_collections_dict(warmup_step=10, canonical_bs=64,
                                               warmup_scaling='linear'), 16)


def ml_collections_dict(**values):
  import ml_collections
  return ml_collections.ConfigDict(values)


# lr of configs/xoftr_tiny_roadscene.py (steps_per_epoch 104) as computed before
# optim.warmup_scaling existed: the shipped weights' schedule, to the bit.
ROADSCENE_LR = {
    0: 9.999999747378752e-05, 1: 0.00010599999950500205, 2: 0.00011199999426025897,
    5: 0.00013000000035390258, 50: 0.0004000000189989805, 99: 0.0006940000457689166,
    100: 0.0007000000332482159, 149: 0.000994000001810491, 150: 0.000994000001810491,
    1871: 0.000994000001810491, 1872: 0.0004970000009052455, 2184: 0.00024850000045262277,
    4368: 0.00012425000022631139, 5928: 6.212500011315569e-05, 6999: 6.212500011315569e-05}


def test_the_project_runs_keep_their_schedules():
  """Small-batch runs set their warm-up in steps ('none'): unchanged by the official scaling."""
  import importlib
  from xoftr_jax import optimizer
  from xoftr_jax.configs import cpu_smoke, xoftr_tiny_roadscene
  config = xoftr_tiny_roadscene.get_config()
  assert config.optim.warmup_scaling == 'none'
  _, sched = optimizer.build_optimizer(config.optim, config.batch_size, steps_per_epoch=104)
  assert {k: float(sched(k)) for k in ROADSCENE_LR} == ROADSCENE_LR
  others = [cpu_smoke.get_config(), cpu_smoke.get_config('pretrain')]
  if (REPO / 'configs' / 'xoftr_tiny_general.py').exists():
    others.append(importlib.import_module('xoftr_jax.configs.xoftr_tiny_general').get_config())
  for other in others:
    assert optimizer.warmup_steps(other.optim, other.batch_size) == other.optim.warmup_step


def test_pretraining_end_to_end(pairs, tmp_path):
  from xoftr_jax import training
  # 16-px patches on the 64-px images: 16 patches, 5 masked each, so 10 patches' window slots
  # per pair (the mask-sized slots of mim.py), and the picture placed by their cell ids.
  config = smoke_config(pairs, 'pretrain', total_steps=2, log_every_steps=1,
                        **{'model.pretrain_patch_size': 16,
                           'data.train.sources.roadscene.mim_patch_size': 16})
  result = training.train_and_evaluate(config, tmp_path / 'mim')
  assert result['step'] == 2 and np.isfinite(result['loss']) and result['loss0'] > 0
  assert (tmp_path / 'mim' / 'checkpoints' / '2').is_dir()
  assert list((tmp_path / 'mim' / 'tensorboard').glob('events.out.tfevents.*'))
  # Fine-tuning starts from the MIM run (init_from), merged strictly: the MIM-only and
  # matching-only variables must be named (init_dont_load); the shared ones come over,
  # placed in the state's shardings, and the matching heads keep their initialisation.
  from xoftr_jax import checkpoint, distributed, optimizer
  from xoftr_jax.configs import training_common
  config = smoke_config(pairs, init_from=str(tmp_path / 'mim'))
  net, init = training.build_model(config)
  tx, _ = optimizer.build_optimizer(config.optim, 2, 10)
  create = training.make_create_state(net, init, tx, config.seed)
  shardings = distributed.state_shardings(jax.eval_shape(create), distributed.make_mesh())
  state = jax.jit(create, out_shardings=shardings)()
  with pytest.raises(checkpoint.CheckpointError,
                     match=r'missing keys \(5\): params/coarse_matching/final_proj/bias'):
    training.place_initial_variables(config, state)
  config.init_dont_load = training_common.FROM_MIM_DONT_LOAD
  loaded = training.place_initial_variables(config, state)
  mim_params = jax.device_get(result['state'].params)
  np.testing.assert_array_equal(loaded.params['backbone']['conv1']['kernel'],
                                mim_params['backbone']['conv1']['kernel'])
  np.testing.assert_array_equal(loaded.params['fine_process']['self_attn_f']['gamma'],
                                mim_params['fine_process']['self_attn_f']['gamma'])
  assert (loaded.params['backbone']['conv1']['kernel'].sharding
          == state.params['backbone']['conv1']['kernel'].sharding)
  head = lambda s: s.params['coarse_matching']['final_proj']['kernel']
  assert head(loaded) is head(state)   # not in the MIM model: its initialisation


def one_pair_config(root, **overrides):
  config = smoke_config(root, log_every_steps=1, **{'eval.kind': 'none', 'eval.best_metric': '',
                                                    **STEP_OVERRIDES})
  src = config.data.train.sources.roadscene
  src.num_test = 2                                            # a single training pair ...
  src.homographies_per_pair = 4                               # ... 4 times an epoch (_train_cmd: 4 pairs)
  src.random_swap = False                                     # ... under one fixed homography
  src.scale_range, src.perspective_range, src.rotation_range_deg = (1.1, 1.1), (0.05, 0.05), (8.0, 8.0)
  for key, value in overrides.items():
    config[key] = value
  return config


def test_overfitting_one_pair_lowers_the_loss(tmp_path):
  from xoftr_jax import training
  config = one_pair_config(write_pairs(tmp_path / 'one', n=3), total_steps=30)
  history = training.train_and_evaluate(config, tmp_path / 'run')['history']
  losses = [row['loss'] for row in history]
  assert len(losses) == 30
  first, last = np.mean(losses[:3]), np.mean(losses[-3:])
  assert last < 0.7 * first, (first, last)


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
  from xoftr_jax import distributed, training
  config = one_pair_config(write_pairs(tmp_path / 'one', n=3), total_steps=5,
                           checkpoint_every_steps=1)
  real, calls = distributed.global_batch, []

  def poisoned(local, mesh):   # the third batch carries a NaN pixel
    calls.append(1)
    if len(calls) == 3:
      local = dict(local, image0=np.where(np.arange(local['image0'].size).reshape(
          local['image0'].shape) == 0, np.nan, local['image0']).astype(np.float32))
    return real(local, mesh)

  monkeypatch.setattr(distributed, 'global_batch', poisoned)
  with pytest.raises(training.NonFiniteLossError, match='non-finite loss .* at step 3'):
    training.train_and_evaluate(config, tmp_path / 'run')
  assert sorted(p.name for p in (tmp_path / 'run' / 'checkpoints').iterdir()) == ['1', '2']
  # Metrics are read at log and checkpoint steps only (the host does not wait for
  # each step): the NaN of step 3 is found at step 4 and named; nothing was saved.
  calls.clear()
  config = one_pair_config(tmp_path / 'one', total_steps=5, checkpoint_every_steps=4,
                           log_every_steps=4)
  with pytest.raises(training.NonFiniteLossError, match='non-finite loss .* at step 3'):
    training.train_and_evaluate(config, tmp_path / 'deferred')
  assert not list((tmp_path / 'deferred' / 'checkpoints').iterdir())


def test_masks_that_mask_more_than_the_data_recipe_are_refused_before_the_step():
  """The MIM window slots are sized by config.data.train's mask recipe: a batch whose
  masks mask more patches (windows would be dropped) is refused on the host, by name."""
  from xoftr_jax import training
  from xoftr_jax.configs import cpu_smoke
  config = cpu_smoke.get_config('pretrain')      # 32-px patches, ratio 0.5, margins (0, .4, 0, 0)
  assert training.mim_masked_patches(config, 16) == 5
  local = {'mae_mask0': np.zeros((2, 16), np.float32), 'mae_mask1': np.zeros((2, 16), np.float32)}
  local['mae_mask0'][:, :5] = local['mae_mask1'][:, 11:] = 1
  training.check_mim_masks(config, local)
  local['mae_mask1'][1, 0] = 1
  with pytest.raises(ValueError, match='mae_mask1 masks 6 of 16 patches, more than the 5'):
    training.check_mim_masks(config, local)
  del config.data                                  # no data recipe: a slot per cell, no check
  assert training.mim_masked_patches(config, 16) is None
  training.check_mim_masks(config, local)


def test_sigterm_saves_and_an_old_format_checkpoint_resumes_exactly(tmp_path, monkeypatch):
  """SIGTERM during step 1 saves step 1 and returns; that checkpoint, with its data item
  rewritten as checkpoints before per-process iterator states had it, resumes bit-identically."""
  from xoftr_jax import distributed, training
  config = one_pair_config(write_pairs(tmp_path / 'one', n=3), total_steps=3,
                           checkpoint_every_steps=100)
  full = training.train_and_evaluate(config, tmp_path / 'full')
  real, calls = distributed.global_batch, []

  def preempting(local, mesh):   # the 2nd batch is loaded while step 1 runs
    calls.append(1)
    if len(calls) == 2:
      os.kill(os.getpid(), signal.SIGTERM)
    return real(local, mesh)

  monkeypatch.setattr(distributed, 'global_batch', preempting)
  handler = signal.getsignal(signal.SIGTERM)
  stopped = training.train_and_evaluate(config, tmp_path / 'run')
  monkeypatch.undo()
  assert stopped['preempted'] and stopped['step'] == 1, stopped
  assert signal.getsignal(signal.SIGTERM) is handler   # training's handler is removed again
  assert [p.name for p in (tmp_path / 'run' / 'checkpoints').iterdir()] == ['1']
  data_file = tmp_path / 'run' / 'checkpoints' / '1' / 'data' / 'metadata'
  saved = json.loads(data_file.read_text())
  assert saved['process_count'] == 1 and saved['worker_count'] == 0
  assert len(saved['processes']) == 1
  data_file.write_text(json.dumps(saved['processes'][0]))   # the format of earlier checkpoints
  resumed = training.train_and_evaluate(config, tmp_path / 'run')
  assert resumed['step'] == 3
  for x, y in zip(jax.tree.leaves(jax.device_get(full['state'].params)),
                  jax.tree.leaves(jax.device_get(resumed['state'].params))):
    np.testing.assert_array_equal(x, y)
  # A finished run has nothing to do: it says so and writes no event file.
  events = sorted((tmp_path / 'run' / 'tensorboard').iterdir())
  again = training.train_and_evaluate(config, tmp_path / 'run')
  assert again['step'] == 3 and again['history'] == []
  assert sorted((tmp_path / 'run' / 'tensorboard').iterdir()) == events
  # Another worker count would not continue the data stream: refused.
  config = one_pair_config(tmp_path / 'one', total_steps=4)
  config.data.train.worker_count = 1
  with pytest.raises(ValueError, match='1 process.* with 0 data worker'):
    training.train_and_evaluate(config, tmp_path / 'run')


def test_iterator_state_is_per_process_and_checked():
  from xoftr_jax import training
  saved = training.data_state({'next_index': 3}, worker_count=2)
  assert saved == {'process_count': 1, 'worker_count': 2, 'processes': [{'next_index': 3}]}
  assert training.iterator_state_to_restore(saved, 2) == {'next_index': 3}
  with pytest.raises(ValueError, match='2 process'):
    training.iterator_state_to_restore(dict(saved, process_count=2, processes=[{}, {}]), 2)
  old = {'next_index': 7}   # written before the counts were recorded: used as it is
  assert training.iterator_state_to_restore(old, 0) is old


def test_training_precision_policy(pairs, shipped_steps):
  """bfloat16 operands on GPU/TPU by default, float32 on CPU; parameters, BatchNorm
  statistics and the optimiser state stay float32 under either (the bfloat16 update
  step of `shipped_steps`)."""
  from xoftr_jax import training
  config = smoke_config(pairs)
  assert config.train_precision.compute_dtype == 'auto'
  assert training.compute_dtype(config) == 'float32'                    # CPU
  assert training.compute_dtype(config, backend='gpu') == 'bfloat16'
  assert training.compute_dtype(config, backend='tpu') == 'bfloat16'
  config.train_precision.compute_dtype = 'float16'
  with pytest.raises(ValueError, match='compute_dtype'):
    training.compute_dtype(config)
  lowered = shipped_steps['lowered']['bfloat16']
  ops = [line for line in lowered.as_text().splitlines()
         if 'stablehlo.convolution' in line or 'stablehlo.dot_general' in line]
  assert any('bf16' in line for line in ops if 'convolution' in line)
  assert any('bf16' in line for line in ops if 'dot_general' in line)
  new_state, metrics, _ = lowered.out_info
  floats = [x.dtype for x in jax.tree.leaves((new_state.params, new_state.batch_stats,
                                              new_state.opt_state)) if x.dtype.kind == 'f']
  assert floats and set(floats) == {np.dtype('float32')}
  assert metrics['loss'].dtype == np.float32


# The compared update steps (bfloat16 against float32, 4 devices against 1): no predicted
# coarse match passes (thr 1), so the fine windows are the ground-truth ones in every run;
# and the sub-pixel loss weighs 1 instead of the official 1e4. That loss keeps only the
# matches within 1e-4 of their epipolar line: one keypoint moved by bfloat16 rounding across
# that cut changes the term count (3 vs 4 at step 1 at batch 4), and at weight 1e4 nearly
# the whole gradient with it (relative L2 0.99), which would test the cut rather than the
# precision. At weight 1 the term is still trained and compared (its value, its count).
STEP_COMPARED = {'model.match_coarse.thr': 1.0, 'loss.sub_weight': 1.0,
                 'train_precision.compute_dtype': 'float32'}


# The shipped weights of the smoke config's architecture (the tiny model): real matches at a
# tiny model's compile cost.
TINY_WEIGHTS = 'xoftr_tiny_roadscene'


@pytest.fixture(scope='module')
def shipped_steps(pairs):
  """The shipped weights, three batches of 4, and three float32 update steps (the step
  returns its gradients; on a 1-device mesh, STEP_COMPARED): the bfloat16 test's
  reference and, its first step, the 1-device side of the 4-device test. The float32
  and bfloat16 steps are lowered and compiled here; `run('bfloat16')` gives
  the bfloat16 steps, `lowered[dtype]` the programs (the precision-policy test reads
  the bfloat16 one)."""
  import jax.numpy as jnp
  from xoftr_jax import checkpoint, data, distributed, model as model_lib, objectives, optimizer
  from xoftr_jax import pretrained, training
  config = smoke_config(pairs, batch_size=4, **STEP_COMPARED)
  net, _ = training.build_model(config)
  variables = checkpoint.read_weights(pretrained.path(TINY_WEIGHTS), model_lib.variable_shapes(net))
  tx, _ = optimizer.build_optimizer(config.optim, 4, 10)
  start = training.TrainState(step=jnp.zeros((), jnp.int32), params=variables['params'],
                              batch_stats=variables['batch_stats'],
                              opt_state=tx.init(variables['params']), rng=jax.random.PRNGKey(0))
  loader = iter(data.build_train_loader(config.data.train, 4, process_index=0, process_count=1,
                                        worker_count=0))
  batches = [objectives.select_arrays(next(loader), training.batch_keys(config)) for _ in range(3)]
  mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:1]), ('data',))

  rep = distributed.replicated(mesh)
  placed = jax.device_put(start, rep)
  lowered = {}
  for dtype in ('float32', 'bfloat16'):
    cfg = config.copy_and_resolve_references()
    cfg.train_precision.compute_dtype = dtype
    lowered[dtype] = jax.jit(training.make_train_step(cfg, net, tx, return_grads=True),
                             in_shardings=(rep, distributed.data_sharding(mesh))).lower(
                                 placed, distributed.global_batch(batches[0], mesh))
  # One at a time: two update steps compiling at once took pytest to 4.1 GB (2.2 alone).
  steps = programs.compile_all(lowered, workers=1)

  def run(dtype, n=3):
    """`n` steps from the start -> (per-step loss terms, first gradients, state, first
    update's new state), all on the host."""
    state, losses, first = placed, [], None
    for batch in batches[:n]:
      state, metrics, grads = steps[dtype](state, distributed.global_batch(batch, mesh))
      losses.append({k: float(metrics[k]) for k in ('loss', 'loss_c', 'loss_f', 'loss_sub',
                                                    'num_sub_terms')})
      first = (grads, state) if first is None else first
    return losses, jax.device_get(first[0]), jax.device_get(state), jax.device_get(first[1])

  return dict(start=jax.device_get(start), batches=batches, f32=run('float32'), run=run,
              lowered=lowered)


def _flat(tree) -> np.ndarray:
  return np.concatenate([np.ravel(x) for x in jax.tree.leaves(tree)]).astype(np.float64)


def _relative_l2(a, b) -> float:
  return float(np.linalg.norm(_flat(a) - _flat(b)) / np.linalg.norm(_flat(b)))


def tree_to_npz(prefix: str, tree) -> dict:
  """A pytree's leaves as .npz entries `prefix0, prefix1, ...` (`tree_from_npz` reads them)."""
  return {f'{prefix}{i}': np.asarray(x) for i, x in enumerate(jax.tree.leaves(tree))}


def tree_from_npz(npz, prefix: str, like):
  """The pytree of `like`'s structure whose leaves `tree_to_npz` wrote under `prefix`."""
  n = len(jax.tree.leaves(like))
  return jax.tree.unflatten(jax.tree.structure(like), [npz[f'{prefix}{i}'] for i in range(n)])


def test_bfloat16_steps_run_and_stay_close_to_float32(shipped_steps):
  """Three update steps from the shipped weights with bfloat16 operands (the GPU/TPU
  default) against float32 on the same batches (STEP_COMPARED): the losses, the first
  gradients and the BatchNorm statistics after three steps agree to bfloat16's rounding;
  the state stays float32. The sub-pixel loss is compared where both runs keep the same
  number of terms."""
  l32, g32, s32, _ = shipped_steps['f32']
  l16, g16, s16, _ = shipped_steps['run']('bfloat16')
  rel = _relative_l2
  print(f'bf16 vs fp32: losses {l16} vs {l32}; first gradients {rel(g16, g32):.3g}, '
        f'BatchNorm statistics after 3 steps {rel(s16.batch_stats, s32.batch_stats):.3g} '
        '(relative L2)')
  assert np.isfinite([r['loss'] for r in l16]).all()
  for key in ('loss_c', 'loss_f'):
    np.testing.assert_allclose([r[key] for r in l16], [r[key] for r in l32], rtol=0.05, err_msg=key)
  same_terms = [(a['loss_sub'], b['loss_sub']) for a, b in zip(l16, l32)
                if a['num_sub_terms'] == b['num_sub_terms'] > 0]
  assert same_terms
  # Its kept distances (under 1e-4) are differences of keypoints tens of pixels from the
  # origin: bfloat16 features move them by several percent, 5-17% at equal counts
  # depending on the codegen (17% with LLVM unoptimised, the suite's default).
  np.testing.assert_allclose(*zip(*same_terms), rtol=0.25)
  assert rel(g16, g32) < 0.1
  assert rel(s16.batch_stats, s32.batch_stats) < 1e-4
  assert {x.dtype for x in jax.tree.leaves((s16.params, s16.batch_stats, s16.opt_state))
          if x.dtype.kind == 'f'} == {np.dtype('float32')}


def test_evaluation_in_size_buckets_equals_one_pair_at_a_time(tmp_path):
  """Unpadded validation pairs of two sizes (48x64, 64x48), batched 4 at a time in one
  64x64 bucket, give the errors and match counts of one pair at a time at its own size,
  with one compile instead of one per size (the shipped weights: real matches)."""
  from xoftr_jax import checkpoint, model as model_lib, pretrained, training
  root = write_pairs(tmp_path / 'pairs', n=6)
  for k in range(1, 6, 2):                       # every other pair upright: 128 x 96
    for folder in ('visible', 'infrared'):
      f = root / folder / f'P{k:03d}.png'
      cv2.imwrite(str(f), cv2.imread(str(f), cv2.IMREAD_GRAYSCALE).T.copy())
  config = smoke_config(root, **{'eval.max_pairs': 0})
  src = config.data.val.sources.roadscene
  src.num_test, src.pad, src.homographies_per_pair = 4, False, 2
  net = model_lib.build(config)
  variables = checkpoint.read_weights(pretrained.path(TINY_WEIGHTS), model_lib.variable_shapes(net))
  runs = {}
  for name, (batch_size, bucket) in {'bucketed': (4, 64), 'one_by_one': (1, 0)}.items():
    config.eval.batch_size, config.eval.bucket = batch_size, bucket
    evaluator = training.Evaluator(config, net, config.data.val)
    runs[name] = evaluator, evaluator.local_errors(variables)
  (bucketed, (e_b, m_b, pics)), (single, (e_s, m_s, _)) = runs['bucketed'], runs['one_by_one']
  shapes = {ex['image0'].shape for _, ex in single._examples()}
  assert shapes == {(48, 64), (64, 48)}
  assert len(e_b) == 8 and m_b == m_s and sum(m_b) > 20, (m_b, m_s)
  np.testing.assert_allclose(e_b, e_s, rtol=1e-3)
  assert bucketed.forward._cache_size() == 1 and single.forward._cache_size() == 2
  assert len(pics) == config.eval.num_pictures


# The 4-device side of test_four_devices_equal_one_device, in a fresh interpreter with 4
# simulated CPU devices: the first update step of `shipped_steps` (the same config, start
# state and batch, passed in an .npz) on a 4-device mesh; writes its results to an .npz.
FOUR_DEVICES = r'''
import sys
import jax, numpy as np
sys.path.insert(0, sys.argv[3])
from tests.test_training import STEP_COMPARED, smoke_config, tree_from_npz, tree_to_npz
from xoftr_jax import distributed, optimizer, training
inputs = np.load(sys.argv[1], allow_pickle=False)
config = smoke_config(inputs['root'].item(), batch_size=4, **STEP_COMPARED)
net, init = training.build_model(config)
tx, _ = optimizer.build_optimizer(config.optim, 4, 10)
start = tree_from_npz(inputs, 'state', jax.eval_shape(training.make_create_state(net, init, tx, 0)))
batch = {k[len('batch/'):]: inputs[k] for k in inputs.files if k.startswith('batch/')}
mesh = distributed.make_mesh()
rep = distributed.replicated(mesh)
step = jax.jit(training.make_train_step(config, net, tx, return_grads=True),
               in_shardings=(rep, distributed.data_sharding(mesh)))
new, metrics, grads = jax.device_get(step(jax.device_put(start, rep),
                                          distributed.global_batch(batch, mesh)))
out = {'devices': jax.device_count(), **{k: metrics[k] for k in ('loss', 'loss_sub', 'num_sub_terms')}}
for name, tree in (('grads', grads), ('params', new.params), ('batch_stats', new.batch_stats)):
  out.update(tree_to_npz(name, tree))
np.savez(sys.argv[2], **out)
'''


@pytest.mark.slow
def test_four_devices_equal_one_device(shipped_steps, pairs, tmp_path):
  """SyncBN semantics: the same global batch of 4 on 4 devices (one pair each) and on one
  device gives the same losses, gradients, BatchNorm statistics and update."""
  start, batch = shipped_steps['start'], shipped_steps['batches'][0]
  inputs = {'root': np.asarray(str(pairs)), **tree_to_npz('state', start)}
  inputs.update({f'batch/{k}': v for k, v in batch.items()})
  np.savez(tmp_path / 'inputs.npz', **inputs)
  env = dict(os.environ, XLA_FLAGS=(os.environ.get('XLA_FLAGS', '') +  # pytest's side's flags
                                    ' --xla_force_host_platform_device_count=4').strip())
  proc = subprocess.run([sys.executable, '-c', FOUR_DEVICES, str(tmp_path / 'inputs.npz'),
                         str(tmp_path / 'out.npz'), str(REPO)], env=env, cwd=REPO,
                        capture_output=True, text=True, timeout=900)
  assert proc.returncode == 0, proc.stderr[-3000:]
  four = np.load(tmp_path / 'out.npz')
  losses, grads, _, new = shipped_steps['f32']
  unflatten = lambda prefix, like: tree_from_npz(four, prefix, like)
  def worst(a, b):  # largest difference relative to the largest entry, over all tensors
    x, y = _flat(a), _flat(b)
    return float(np.abs(x - y).max() / np.abs(x).max())
  updates1 = jax.tree.map(lambda a, b: a - b, new.params, start.params)
  updates4 = jax.tree.map(lambda a, b: a - b, unflatten('params', new.params), start.params)
  r = dict(devices=int(four['devices']), loss1=losses[0]['loss'], loss4=float(four['loss']),
           grads=worst(grads, unflatten('grads', grads)), updates=worst(updates1, updates4),
           max_update=max(float(np.abs(u).max()) for u in jax.tree.leaves(updates1)),
           batch_stats=worst(new.batch_stats, unflatten('batch_stats', new.batch_stats)))
  print(r)
  assert r['devices'] == 4
  assert r['loss4'] == pytest.approx(r['loss1'], rel=1e-5)
  # The sub-pixel loss: the same terms (the fine windows of all 4 pairs), the same mean.
  assert float(four['num_sub_terms']) == losses[0]['num_sub_terms'] > 0
  assert float(four['loss_sub']) == pytest.approx(losses[0]['loss_sub'], rel=1e-4)
  # Same global batch: only the reduction order differs between 1 and 4 devices, so
  # gradients and BatchNorm statistics agree to float32 rounding (~1e-6 relative).
  assert r['grads'] < 1e-5 and r['batch_stats'] < 1e-5, r
  # Adam's first step divides by |g| + eps, which magnifies the rounding of the
  # near-zero gradient entries: the updated parameters agree to a few percent of
  # one step, i.e. to ~1e-6 in absolute terms.
  assert r['updates'] < 0.05, r
  assert r['updates'] * r['max_update'] < 5e-6, r


def _train_cmd(workdir, root):
  return [sys.executable, str(REPO / 'train.py'), '--config', str(REPO / 'configs' / 'cpu_smoke.py'),
          '--workdir', str(workdir), '--config.total_steps=6', '--config.checkpoint_every_steps=3',
          '--config.log_every_steps=1', '--config.eval.every_steps=6', '--config.eval.max_pairs=2',
          *cli_overrides(root), *(f'--config.{k}={v}' for k, v in STEP_OVERRIDES.items())]


def _final_params(workdir):
  from xoftr_jax import checkpoint
  variables, step = checkpoint.read_run_variables(workdir)
  assert step == 6
  return variables['params']


@pytest.mark.slow
def test_train_py_end_to_end_and_bit_identical_resume_after_sigkill(pairs, tmp_path, load_tool):
  """train.py from the command line: a full 6-step run (validation, TensorBoard, last and best
  checkpoints), and a run killed with SIGKILL after its step-3 checkpoint, then resumed."""
  full, killed = tmp_path / 'full', tmp_path / 'killed'
  env = dict(os.environ)  # conftest's XLA cache: the update step is read back (STEP_OVERRIDES)
  run = lambda wd: subprocess.run(_train_cmd(wd, pairs), check=True, cwd=REPO, env=env,
                                  capture_output=True, timeout=900)
  out = run(full).stdout.decode()
  assert 'finished: step=6' in out and 'val/auc@10px=' in out, out[-2000:]
  assert sorted(p.name for p in (full / 'checkpoints').iterdir()) == ['3', '6']
  assert [p.name for p in (full / 'best').iterdir()] == ['6']
  events = list((full / 'tensorboard').glob('events.out.tfevents.*'))
  assert events and events[0].stat().st_size > 1000      # scalars and match pictures
  proc = subprocess.Popen(_train_cmd(killed, pairs), cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
  deadline = time.time() + 900
  while not (killed / 'checkpoints' / '3').is_dir():
    assert proc.poll() is None and time.time() < deadline, 'run ended before its step-3 checkpoint'
    time.sleep(0.02)
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  assert not (killed / 'checkpoints' / '6').exists(), 'the run finished before it was killed'
  run(killed)
  a, b = _final_params(full), _final_params(killed)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(x, y)
  _check_run_export(load_tool('convert_weights'), full, a, tmp_path)


def _check_run_export(tool, workdir, params, tmp_path):
  """tools/convert_weights.py turns the run into a .npz with its model config, which the API loads."""
  from xoftr_jax import api, checkpoint
  out = tmp_path / 'run.npz'
  assert tool.main([str(workdir), str(out), '--step', '3']) == 0
  # As the README gives it: a run directory relative to the working directory (orbax itself
  # refuses relative paths).
  assert tool.main([os.path.relpath(workdir), str(out)]) == 0
  assert tool.main([str(workdir), str(tmp_path / 'x.npz'), '--step', '4']) == 2  # no such step
  variables, stored = checkpoint.load(out)
  assert sorted(stored) == ['loss', 'model', 'preprocess']
  for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(variables['params'])):
    np.testing.assert_array_equal(x, y)
  matcher = api.Matcher.from_checkpoint(out)
  assert tuple(matcher.config.model.resnet.block_dims) == (16, 28, 32)
