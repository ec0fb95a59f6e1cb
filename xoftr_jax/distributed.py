"""Devices and hosts: `jax.distributed`, the data-parallel mesh, global batches, host exchange.

One `jax.sharding.Mesh` over all devices with a 'data' axis (a 'model' axis can
be added later without touching the step). Batches are sharded along 'data';
parameters and optimiser state are replicated (`state_shardings`, the one place
to change for FSDP). Under `jax.jit` with these shardings XLA reduces batch
statistics over the GLOBAL batch, so BatchNorm has SyncBN semantics with no
extra code.

Every function here that talks to other processes (`barrier`,
`allgather_bytes`, `allgather_json`) is a collective: every process must call
it, in the same order.

Waiting: device collectives on CPU (gloo) give up when a peer is ~30 s late,
and processes drift apart wherever they do different work (compiling,
evaluating different pairs, writing logs). So the processes first meet at a
`barrier` of the coordination service (minutes of patience) before each
collective that follows such work, and orbax's checkpoint barriers use the
same service (`experimental_orbax_use_distributed_barrier`).
"""
from __future__ import annotations

import itertools
import json
import logging
import os
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

log = logging.getLogger(__name__)

# Environment variables of launchers that start one process per host/GPU.
_MULTI_PROCESS_ENV = ('JAX_COORDINATOR_ADDRESS', 'COORDINATOR_ADDRESS', 'SLURM_NTASKS',
                      'OMPI_COMM_WORLD_SIZE', 'TPU_WORKER_HOSTNAMES', 'MEGASCALE_COORDINATOR_ADDRESS')


def maybe_initialize(force: bool = False) -> None:
  """`jax.distributed.initialize()` when started as one of several processes.

  Detected from the usual launcher variables (SLURM, Open MPI, Cloud TPU
  multi-host, or an explicit JAX_COORDINATOR_ADDRESS with JAX_NUM_PROCESSES
  and JAX_PROCESS_ID); call before any other JAX use.

  Every process compiles its own programs (JAX writes the persistent
  compilation cache from process 0 only, and on CPU the other processes' cache
  keys differ, so they do not read it either; `jax_share_binary_between_hosts`
  then waits forever for a binary published under another key, so it is not
  used). The loop meets at a `barrier` after compiling.
  """
  wanted = force or any(os.environ.get(k) for k in _MULTI_PROCESS_ENV)
  if os.environ.get('SLURM_NTASKS') == '1' and not force:
    wanted = False
  if wanted:
    kwargs = {}
    if os.environ.get('JAX_COORDINATOR_ADDRESS'):
      kwargs = dict(coordinator_address=os.environ['JAX_COORDINATOR_ADDRESS'],
                    num_processes=int(os.environ['JAX_NUM_PROCESSES']),
                    process_id=int(os.environ['JAX_PROCESS_ID']))
    jax.distributed.initialize(**kwargs)
    _use_service_barriers_in_orbax()
    log.info('jax.distributed: process %d of %d, %d global devices', jax.process_index(),
             jax.process_count(), jax.device_count())


def _use_service_barriers_in_orbax() -> None:
  from absl import flags  # pylint: disable=g-import-not-at-top
  import orbax.checkpoint  # pylint: disable=g-import-not-at-top,unused-import  (defines the flag)
  name = 'experimental_orbax_use_distributed_barrier'
  if name in flags.FLAGS:
    flags.FLAGS[name].value = True


_BARRIERS = itertools.count()


def barrier(name: str, timeout_s: int = 1800) -> None:
  """Waits until every process gets here (the coordination service's barrier)."""
  if jax.process_count() == 1:
    return
  from jax._src import distributed as jax_distributed  # pylint: disable=g-import-not-at-top
  # The client orbax's own barriers use (there is no public accessor).
  jax_distributed.global_state.client.wait_at_barrier(f'xoftr/{name}/{next(_BARRIERS)}',
                                                      timeout_in_ms=timeout_s * 1000)


def make_mesh() -> Mesh:
  return Mesh(np.asarray(jax.devices()), ('data',))


def data_sharding(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P('data'))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def state_shardings(abstract_state: Any, mesh: Mesh) -> Any:
  """The sharding of every leaf of the train state (`jax.eval_shape` tree): replicated.

  The single place where a parameter layout over a 'model' axis (FSDP) would go.
  """
  return jax.tree.map(lambda _: replicated(mesh), abstract_state)


def place(host: np.ndarray, sharding: jax.sharding.Sharding) -> jax.Array:
  """A host array every process holds -> a global `jax.Array` with `sharding`.

  Each process places only its own devices' pieces; no cross-host transfer or check.
  """
  host = np.asarray(host)
  return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def global_batch(local: dict, mesh: Mesh) -> dict:
  """This process's batch (numpy, `[B_local, ...]`) -> global `jax.Array`s sharded on 'data'.

  Non-numeric entries (pair ids) stay on the host and are dropped here.
  """
  sharding = data_sharding(mesh)
  out = {}
  for key, value in local.items():
    value = np.asarray(value)
    if value.dtype.kind in 'biuf':
      out[key] = jax.make_array_from_process_local_data(sharding, value)
  return out


def first_local_rows(x: jax.Array) -> np.ndarray:
  """The rows of `x` (sharded on its first axis) on this process's first shard.

  Reads addressable data only; row 0 of it belongs to this process's first
  local example (process-local data is placed in order).
  """
  shard = min(x.addressable_shards, key=lambda s: s.index[0].start or 0)
  return np.asarray(shard.data)


def allgather_bytes(data: bytes) -> list[bytes]:
  """Every process's `data`, in process order (a collective, after a `barrier`)."""
  if jax.process_count() == 1:
    return [bytes(data)]
  barrier('allgather')
  sizes = np.asarray(multihost_utils.process_allgather(np.int32(len(data)))).reshape(-1)
  buf = np.zeros(int(sizes.max()), np.uint8)
  buf[:len(data)] = np.frombuffer(data, np.uint8)
  gathered = np.asarray(multihost_utils.process_allgather(buf)).reshape(len(sizes), -1)
  return [gathered[p, :int(n)].tobytes() for p, n in enumerate(sizes)]


def allgather_json(value: Any) -> list:
  """Every process's JSON-serialisable `value` (floats round-trip exactly, inf included)."""
  return [json.loads(b.decode()) for b in allgather_bytes(json.dumps(value).encode())]
