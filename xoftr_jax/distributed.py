"""Devices and hosts: `jax.distributed`, the data-parallel mesh, global batches.

One `jax.sharding.Mesh` over all devices with a 'data' axis (a 'model' axis can
be added later without touching the step). Batches are sharded along 'data';
parameters and optimiser state are replicated. Under `jax.jit` with these
shardings XLA reduces batch statistics over the GLOBAL batch, so BatchNorm has
SyncBN semantics with no extra code.
"""
from __future__ import annotations

import logging
import os

import jax
import numpy as np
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
    log.info('jax.distributed: process %d of %d, %d global devices', jax.process_index(),
             jax.process_count(), jax.device_count())


def make_mesh() -> Mesh:
  return Mesh(np.asarray(jax.devices()), ('data',))


def data_sharding(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P('data'))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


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
