"""Device mesh and shardings: batches split over ("data", "fsdp"), large weights split over "fsdp".

The rule for the train state (parameters and optimizer moments alike): an array with at least
`config.mesh.min_shard_size` elements is split over the "fsdp" axis along its largest dimension that the fsdp
size divides (ties: the earlier dimension); every other array (biases, norms, scalars, the optimizer step) is
replicated. Batches are split on their leading (sample) axis over all devices, so the data and fsdp axes
together form the data-parallel dimension. The same code runs on 1 device, on fake CPU devices and on a pod.
"""

from __future__ import annotations

import math
from typing import Any

import jax
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec
from ml_collections import ConfigDict

from mosvla_jax.data.batch import Batch
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.training.distributed import global_array

AXES = ("data", "fsdp")


def mesh_shape(mesh_config: ConfigDict, device_count: int) -> tuple[int, int]:
    """(data, fsdp) sizes from `mesh_config.data` / `mesh_config.fsdp`; one of them may be -1 (= the rest).

    Raises:
      InvalidInputError if the sizes are not positive, both are -1, or their product is not `device_count`.
    """
    data, fsdp = int(mesh_config.data), int(mesh_config.fsdp)
    if data == -1 and fsdp == -1:
        raise InvalidInputError("config.mesh.data and config.mesh.fsdp are both -1; at most one may be -1")
    if data == 0 or fsdp == 0 or data < -1 or fsdp < -1:
        raise InvalidInputError(f"config.mesh.data={data} and config.mesh.fsdp={fsdp} must be positive (or -1)")
    if data == -1:
        data = device_count // fsdp
    elif fsdp == -1:
        fsdp = device_count // data
    if data * fsdp != device_count or data < 1 or fsdp < 1:
        raise InvalidInputError(
            f"config.mesh.data={mesh_config.data} x config.mesh.fsdp={mesh_config.fsdp} does not match the "
            f"{device_count} devices jax sees; choose sizes whose product is {device_count} (or -1 on one axis)"
        )
    return data, fsdp


def make_mesh(config: ConfigDict) -> Mesh:
    """A Mesh of all jax devices, shaped (data, fsdp) with axis names ("data", "fsdp"), from `config.mesh`."""
    shape = mesh_shape(config.mesh, jax.device_count())
    # Auto axes: jit propagates the shardings; Explicit (the make_mesh default) would type them into every op
    return jax.make_mesh(shape, AXES, axis_types=(AxisType.Auto,) * len(AXES), devices=jax.devices())


def array_spec(shape: tuple[int, ...], fsdp_size: int, min_size: int) -> PartitionSpec:
    """PartitionSpec of one state array of `shape`: "fsdp" on its largest divisible axis, or replicated."""
    if fsdp_size <= 1 or math.prod(shape) < min_size:
        return PartitionSpec()
    divisible = [axis for axis, size in enumerate(shape) if size % fsdp_size == 0]
    if not divisible:
        return PartitionSpec()
    axis = max(divisible, key=lambda a: (shape[a], -a))
    return PartitionSpec(*(["fsdp" if a == axis else None for a in range(len(shape))]))


def state_shardings(state: Any, mesh: Mesh, min_size: int) -> Any:
    """NamedShardings for every array of `state` (an nnx.State or any pytree of arrays / ShapeDtypeStructs).

    Args:
      state: pytree whose leaves have `.shape`; mesh: from make_mesh; min_size: arrays with fewer elements
        than this are replicated.
    Returns:
      the same pytree structure with a NamedSharding per leaf.
    """
    fsdp_size = mesh.shape["fsdp"]
    return jax.tree.map(lambda x: NamedSharding(mesh, array_spec(tuple(x.shape), fsdp_size, min_size)), state)


def replicated(mesh: Mesh) -> NamedSharding:
    """The NamedSharding that keeps a full copy of an array on every device of `mesh`."""
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """NamedSharding splitting the leading axis (B, ...) over ("data", "fsdp"); other axes are not split."""
    return NamedSharding(mesh, PartitionSpec(AXES))


def shard_batch(batch: Batch, mesh: Mesh, *, process_local: bool = False) -> Batch:
    """Place a host Batch of B samples on the mesh, split along B over all devices.

    Args:
      batch: on one process, the global batch. With several processes: the global batch, held in full by every
        process (each then fills only its own devices' rows); or, with `process_local=True`, this process's
        share of B / process_count rows (a streamed batch), which becomes its devices' rows.
      mesh: from make_mesh.
    Returns:
      The Batch with every field a global jax.Array (B, ...) sharded by `batch_sharding(mesh)`.
    Raises:
      InvalidInputError if B is not divisible by the number of devices in `mesh`.
    """
    sharding = batch_sharding(mesh)
    share = jax.process_count() if process_local else 1
    if (len(batch) * share) % mesh.size:
        raise InvalidInputError(
            f"the batch has {len(batch) * share} samples, not divisible by the {mesh.size} devices of the mesh; "
            f"make config.train.batch_size a multiple of {mesh.size}"
        )
    if process_local and jax.process_count() > 1:
        return jax.tree.map(lambda v: jax.make_array_from_process_local_data(sharding, v), batch)
    return jax.tree.map(lambda v: global_array(v, sharding), batch)
