"""Multi-controller JAX set-up, the data-parallel mesh, and moving host batches onto it.

The engine is JAX's own multi-controller runtime: the same program runs in every process;
`jax.distributed.initialize` is called only when a cluster is detected (SLURM with more than one task,
a Kubernetes indexed job, or explicit JAX_COORDINATOR_ADDRESS), so one host needs nothing. The mesh is 1-D
('data'): on a 2-D mesh with the batch on one axis, depthwise-conv weight gradients were seen multiplied by
the other axis size, so the batch is always sharded over every mesh axis.

Batches go in as each process's own rows (`put_batch`) and evaluation outputs come back the same way
(`host_rows`): every process reads a disjoint share of the data, train and eval alike, and a task that
scores an eval set combines the shares with `gather_hosts`.
"""
from __future__ import annotations

import os

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"


def cluster_detected() -> bool:
  if os.environ.get("JAX_COORDINATOR_ADDRESS"):
    return True
  if int(os.environ.get("SLURM_NTASKS", "1")) > 1 and os.environ.get("SLURM_JOB_ID"):
    return True
  return bool(os.environ.get("JOB_COMPLETION_INDEX")) and int(os.environ.get("JAX_NUM_PROCESSES", "1")) > 1


def maybe_initialize(coordinator: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None) -> bool:
  """Initialises jax.distributed if asked to (arguments) or if a cluster is detected. Returns whether it did."""
  if jax.distributed.is_initialized():
    return True
  if coordinator is not None or cluster_detected():
    # CPU processes need a collectives backend for cross-process all-reduce (GPUs/TPUs bring their own).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
  if coordinator is not None:
    jax.distributed.initialize(coordinator, num_processes, process_id)
    return True
  if cluster_detected():
    address = os.environ.get("JAX_COORDINATOR_ADDRESS")
    if address:
      jax.distributed.initialize(address, int(os.environ["JAX_NUM_PROCESSES"]), int(os.environ["JAX_PROCESS_ID"]))
    else:
      jax.distributed.initialize()  # SLURM / Kubernetes auto-detection
    return True
  return False


def make_mesh(num_devices: int | None = None) -> Mesh:
  """A 1-D data mesh over `num_devices` (default: all devices of all processes), Auto axis type."""
  devices = jax.devices()
  n = len(devices) if num_devices is None else int(num_devices)
  if n > len(devices):
    raise ValueError(f"asked for a mesh of {n} devices, only {len(devices)} exist")
  return jax.make_mesh((n,), (DATA_AXIS,), axis_types=(AxisType.Auto,), devices=devices[:n])


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P(DATA_AXIS))


def replicate(tree, mesh: Mesh):
  """Every leaf as a global array replicated on every device of the mesh (all processes hold equal values)."""
  sharding = replicated(mesh)
  if jax.process_count() == 1:
    return jax.device_put(tree, sharding)

  def put(x):
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
      impl = jax.random.key_impl(x)
      return jax.random.wrap_key_data(put(jax.random.key_data(x)), impl=impl)
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

  return jax.tree.map(put, tree)


def put_batch(batch, mesh: Mesh):
  """A host batch (this process's shard, leading axis = local batch) as global arrays sharded over 'data'."""
  sharding = batch_sharding(mesh)

  def put(x):
    x = np.asarray(x)
    if jax.process_count() == 1:
      return jax.device_put(x, sharding)
    return jax.make_array_from_process_local_data(sharding, x)

  return jax.tree.map(put, batch)


def host_rows(tree, mesh: Mesh):
  """The inverse of `put_batch`: this process's rows of arrays sharded over 'data', as numpy.

  `jax.device_get` of such an array fails with several processes (most of its rows live on devices this
  process cannot address), and a replicated output would hand every process all rows where its host-side
  labels and masks hold only its own.
  """
  if jax.process_count() == 1:
    return jax.tree.map(np.asarray, jax.device_get(tree))
  local = multihost_utils.global_array_to_host_local_array(tree, mesh, P(DATA_AXIS))
  return jax.tree.map(np.asarray, local)


def gather_hosts(tree):
  """Host arrays of equal shapes from every process, concatenated along axis 0 in process order (every
  process gets all of them). Eval shares are padded to equal lengths (`valid` marks the real rows), so
  gather the padded arrays with their masks and filter afterwards."""
  if jax.process_count() == 1:
    return tree
  return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def check_batch_size(global_batch: int, mesh: Mesh) -> int:
  """Per-process batch size; the global batch must split evenly over devices and processes."""
  if global_batch % mesh.devices.size:
    raise ValueError(f"batch size {global_batch} does not divide over {mesh.devices.size} devices")
  return global_batch // jax.process_count()
