"""grain pipelines: sampling plans, per-process sharding, workers, batching, state.

A loader is the stream of examples, epoch after epoch:

1. Each epoch has an order, a list of source indices drawn from
   `SeedSequence(seed, spawn_key=(epoch,))`: 'sequential', 'shuffle' (a global
   permutation) or 'scene_balance' (the official `RandomConcatSampler`:
   `n_samples_per_subset` per scene, with or without replacement, shuffled,
   optionally repeated).
2. Process p of P takes positions p, p + P, p + 2P, ... of that order; in
   training each process keeps the same number of examples per epoch, a
   multiple of the batch size (the rest of the epoch is dropped), so all
   processes run the same number of steps and batches never straddle epochs.
3. The example at position k of epoch e is built with the generator
   `SeedSequence(seed, spawn_key=(e, k))`: independent of the worker that
   builds it, so 0 and N workers give identical batches.
4. grain `MapDataset` -> `batch` (inside the workers, so batches are whole) ->
   `to_iter_dataset` -> `mp_prefetch` with `worker_count` processes. The
   iterator's `get_state()` / `set_state()` resume on the exact next batch
   (restore with the same worker count).

Deliberate differences from the official Lightning/torch loaders: the official
samplers draw every epoch from one torch generator that lives across epochs
and shard scenes (not examples) over ranks; here an epoch's order is a pure
function of (seed, epoch), which is what makes random access and exact
resumption possible, and every process reads every scene's index.
"""
from __future__ import annotations

import dataclasses
import inspect
from typing import Any

import grain
import numpy as np

from xoftr_jax.data import image_folder
from xoftr_jax.data import kaist
from xoftr_jax.data import megadepth
from xoftr_jax.data import pairs
from xoftr_jax.data import sources
from xoftr_jax.data import vistir

SOURCE_KINDS = {
    'megadepth': megadepth.MegaDepth,
    'kaist': kaist.KaistPretrain,
    'vistir': vistir.VisTir,
    'aligned_pairs': pairs.AlignedPairs,
    'image_folder': image_folder.ImageFolder,
}
SAMPLER_KINDS = ('sequential', 'shuffle', 'scene_balance')


def _seed_sequence(seed: int, *key: int) -> np.random.SeedSequence:
  if not isinstance(seed, (int, np.integer)) or seed < 0:
    raise ValueError(f'the data seed must be a non-negative int, got {seed!r}')
  return np.random.SeedSequence(int(seed), spawn_key=tuple(int(k) for k in key))


def example_rng(seed: int, epoch: int, position: int) -> np.random.Generator:
  """The generator of the example at `position` of `epoch`'s order."""
  return np.random.default_rng(_seed_sequence(seed, epoch, position))


def epoch_order(sampler: dict[str, Any], subset_sizes: tuple[int, ...], seed: int,
                epoch: int) -> np.ndarray:
  """Source indices `[N]` int64 of `epoch` (subsets are consecutive index ranges)."""
  kind = sampler['kind']
  total = int(sum(subset_sizes))
  rng = np.random.default_rng(_seed_sequence(seed, epoch))
  if kind == 'sequential':
    return np.arange(total, dtype=np.int64)
  if kind == 'shuffle':
    return rng.permutation(total).astype(np.int64)
  if kind != 'scene_balance':
    raise ValueError(f'unknown sampler kind {kind!r}; expected one of {SAMPLER_KINDS}')
  n, repeat = int(sampler['n_samples_per_subset']), int(sampler['repeat'])
  if n < 1 or repeat < 1:
    raise ValueError(f'scene_balance needs n_samples_per_subset >= 1 and repeat >= 1, '
                     f'got {n} and {repeat}')
  chunks, low = [], 0
  for size in subset_sizes:
    if sampler['replacement']:
      chunk = rng.integers(low, low + size, n)
    else:  # Without replacement, padded with replacement when the subset is small.
      chunk = rng.permutation(size)[:n] + low
      chunk = np.concatenate([chunk, rng.integers(low, low + size, n - len(chunk))])
    chunks.append(chunk)
    low += size
  order = np.concatenate(chunks)
  if sampler['shuffle']:
    order = rng.permutation(order)
  copies = [order] + [rng.permutation(order) if sampler['shuffle'] else order
                      for _ in range(repeat - 1)]
  return np.concatenate(copies).astype(np.int64)


def _as_dict(config) -> dict[str, Any]:
  return config.to_dict() if hasattr(config, 'to_dict') else dict(config)


def build_source(data_config) -> sources.Source:
  """The source(s) of `data_config.sources` ({name: {kind, ...options}}), concatenated."""
  if not data_config.sources:
    raise ValueError('data_config.sources is empty: name at least one source')
  built = []
  for name in sorted(data_config.sources):
    options = _as_dict(data_config.sources[name])
    kind = options.pop('kind', None)
    if kind not in SOURCE_KINDS:
      raise ValueError(f'data source {name!r}: unknown kind {kind!r}; '
                       f'expected one of {sorted(SOURCE_KINDS)}')
    cls = SOURCE_KINDS[kind]
    options.setdefault('coarse_stride', data_config.coarse_stride)
    accepted = inspect.signature(cls).parameters
    unknown = sorted(set(options) - set(accepted))
    if unknown:
      raise ValueError(f'data source {name!r} ({kind}): unknown options {unknown}; '
                       f'accepted: {sorted(accepted)}')
    built.append(cls(**options))
  return built[0] if len(built) == 1 else sources.ConcatSource(built)


def mim_masked_patches(data_config, num_patches: int) -> int:
  """The most patches that a MIM source of `data_config` masks in one image of
  `num_patches` patches (`kaist.masked_patch_count`; `num_patches` if it has none).

  The pretraining model's window slots are sized by it (`mim.XoFTRPretrain`)."""
  counts = []
  for name in sorted(data_config.sources):
    options = _as_dict(data_config.sources[name])
    kind = options.get('kind')
    prefix = '' if kind == 'kaist' else 'mim_'
    if kind not in SOURCE_KINDS or (prefix and not options.get('mim_patch_size')):
      continue
    defaults = inspect.signature(SOURCE_KINDS[kind]).parameters
    ratio, margins = (options.get(prefix + key, defaults[prefix + key].default)
                      for key in ('mask_ratio', 'margins'))
    counts.append(kaist.masked_patch_count(num_patches, ratio, tuple(margins)))
  return max(counts, default=num_patches)


class _ExampleReader:
  """Maps a process-local stream index to its example (picklable for workers)."""

  def __init__(self, source: sources.Source, sampler: dict[str, Any], seed: int,
               per_process: int, process_index: int, process_count: int):
    self.source, self.sampler, self.seed = source, sampler, seed
    self.per_process = per_process
    self.process_index, self.process_count = process_index, process_count
    self._cache = (None, None)

  def order(self, epoch: int) -> np.ndarray:
    cached_epoch, order = self._cache
    if cached_epoch != epoch:
      order = epoch_order(self.sampler, self.source.subset_sizes, self.seed, epoch)
      self._cache = (epoch, order)
    return order

  def __call__(self, index: int, _) -> dict:
    epoch, k = divmod(int(index), self.per_process)
    position = k * self.process_count + self.process_index
    return self.source.load(int(self.order(epoch)[position]),
                            example_rng(self.seed, epoch, position))


@dataclasses.dataclass
class Loader:
  """A batched example stream; `iter(loader)` gives a grain iterator with get/set_state."""
  dataset: grain.IterDataset
  source: sources.Source
  batch_size: int
  steps_per_epoch: int      # batches per epoch on this process
  examples_per_epoch: int   # the epoch's order length, all processes together

  def __iter__(self):
    return iter(self.dataset)


def _process(process_index: int | None, process_count: int | None) -> tuple[int, int]:
  if process_index is None or process_count is None:
    import jax  # pylint: disable=g-import-not-at-top  (only when not passed in)
    process_index = jax.process_index() if process_index is None else process_index
    process_count = jax.process_count() if process_count is None else process_count
  if not 0 <= process_index < process_count:
    raise ValueError(f'process_index {process_index} not in [0, {process_count})')
  return process_index, process_count


def _set_worker_threads(worker_index: int, worker_count: int) -> None:
  """Workers already run in parallel: one OpenCV thread each."""
  del worker_index, worker_count
  import cv2  # pylint: disable=g-import-not-at-top
  cv2.setNumThreads(1)


def _make_loader(data_config, source, sampler, *, batch_size, per_process, process_index,
                 process_count, num_epochs, drop_remainder, worker_count, examples_per_epoch):
  if batch_size < 1:
    raise ValueError(f'batch_size must be >= 1, got {batch_size}')
  if batch_size > 1 and source.signature.image_size is None:
    raise ValueError(f'batch_size {batch_size} needs static image shapes: set pad=True (and a '
                     f'resize) on the sources of {source.name}')
  reader = _ExampleReader(source, sampler, data_config.seed, per_process, process_index,
                          process_count)
  ds = (grain.MapDataset.range(per_process).repeat(num_epochs).map_with_index(reader)
        .batch(batch_size, drop_remainder=drop_remainder))
  iter_ds = ds.to_iter_dataset(grain.ReadOptions(
      num_threads=data_config.read_threads, prefetch_buffer_size=data_config.prefetch_buffer_size))
  worker_count = data_config.worker_count if worker_count is None else worker_count
  if worker_count > 0:
    iter_ds = iter_ds.mp_prefetch(
        grain.MultiprocessingOptions(num_workers=worker_count, per_worker_buffer_size=1),
        worker_init_fn=_set_worker_threads)
  steps = per_process // batch_size if drop_remainder else -(-per_process // batch_size)
  return Loader(iter_ds, source, batch_size, steps, examples_per_epoch)


def build_train_loader(data_config, batch_size: int, *, process_index: int | None = None,
                       process_count: int | None = None, worker_count: int | None = None,
                       num_epochs: int | None = None) -> Loader:
  """Shuffled / scene-balanced, sharded, fixed-shape training batches.

  Args:
    data_config: ConfigDict as `configs/data_presets.py` builds (`sources`,
      `sampler`, `seed`, `worker_count`, `read_threads`, `prefetch_buffer_size`,
      `coarse_stride`).
    batch_size: examples per batch on THIS process.
    process_index, process_count: this process's shard; default
      `jax.process_index()` / `jax.process_count()`.
    worker_count: overrides `data_config.worker_count` (0 = in-process).
    num_epochs: None repeats forever.
  Returns:
    A `Loader`; batches are dicts of `[batch_size, ...]` arrays.
  """
  process_index, process_count = _process(process_index, process_count)
  source = build_source(data_config)
  sampler = _as_dict(data_config.sampler)
  examples = len(epoch_order(sampler, source.subset_sizes, data_config.seed, 0))
  per_process = examples // process_count // batch_size * batch_size
  if per_process == 0:
    raise ValueError(f'{source.name}: {examples} examples per epoch are fewer than '
                     f'batch_size {batch_size} x {process_count} processes')
  return _make_loader(data_config, source, sampler, batch_size=batch_size,
                      per_process=per_process, process_index=process_index,
                      process_count=process_count, num_epochs=num_epochs, drop_remainder=True,
                      worker_count=worker_count, examples_per_epoch=examples)


def build_eval_loader(data_config, batch_size: int = 1, *, process_index: int | None = None,
                      process_count: int | None = None,
                      worker_count: int | None = None) -> Loader:
  """One pass over every example in order; process p gets examples p, p + P, ...

  Shards may differ in length by one example and the last batch may be short
  (nothing is dropped); per-example randomness (e.g. homographies) comes from
  `data_config.seed`, so every evaluation sees the same pairs.
  """
  process_index, process_count = _process(process_index, process_count)
  source = build_source(data_config)
  examples = len(source)
  per_process = len(range(process_index, examples, process_count))
  if per_process == 0:
    raise ValueError(f'{source.name}: {examples} examples leave process {process_index} '
                     f'of {process_count} nothing to evaluate')
  return _make_loader(data_config, source, {'kind': 'sequential'}, batch_size=batch_size,
                      per_process=per_process, process_index=process_index,
                      process_count=process_count, num_epochs=1, drop_remainder=False,
                      worker_count=worker_count, examples_per_epoch=examples)
