"""Multi-host runs: jax.distributed start-up, and arrays assembled from what each process holds.

A run with several processes (hosts) is started with the same command on each, with `config.distributed`
(or the environment: MOSVLA_COORDINATOR_ADDRESS, MOSVLA_NUM_PROCESSES, MOSVLA_PROCESS_ID) naming the
coordinator, the process count and this process's id. num_processes = -1 lets jax detect a TPU pod or a SLURM /
Open MPI job by itself. On CPU the collectives go through gloo, so two processes on one machine can run it.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding
from ml_collections import ConfigDict

from mosvla_jax.errors import InvalidInputError


def _setting(config: ConfigDict, key: str, env: str, unset: Any) -> Any:
    """config.distributed.<key>, or the environment variable `env` while the field holds its `unset` value."""
    value = config.distributed.get(key, unset) if "distributed" in config else unset
    if value != unset:
        return value
    return type(unset)(os.environ[env]) if env in os.environ else unset


def resolve_distributed(config: ConfigDict) -> tuple[int, str, int]:
    """(num_processes, coordinator_address, process_id) of a run: each config.distributed field, or while it
    holds its unset value (0, "", -2) the environment's MOSVLA_NUM_PROCESSES, MOSVLA_COORDINATOR_ADDRESS,
    MOSVLA_PROCESS_ID. Unset everywhere: (0, "", -2), one process."""
    return (
        int(_setting(config, "num_processes", "MOSVLA_NUM_PROCESSES", 0)),
        str(_setting(config, "coordinator_address", "MOSVLA_COORDINATOR_ADDRESS", "")),
        int(_setting(config, "process_id", "MOSVLA_PROCESS_ID", -2)),
    )


def initialize(config: ConfigDict) -> tuple[int, int]:
    """Start jax.distributed when the config or environment asks for several processes (idempotent).

    Returns (process_index, process_count). Raises InvalidInputError for an incomplete setting.
    """
    count, address, process_id = resolve_distributed(config)
    if count in (0, 1) or jax.distributed.is_initialized():
        return jax.process_index(), jax.process_count()
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # only the CPU backend reads it
    if count == -1:
        jax.distributed.initialize()
    else:
        if not address or not 0 <= process_id < count:
            raise InvalidInputError(
                f"distributed run of {count} processes needs config.distributed."
                f"coordinator_address (host:port, got {address!r}) and process_id in "
                f"[0, {count}) (got {process_id}); or set MOSVLA_COORDINATOR_ADDRESS and "
                "MOSVLA_PROCESS_ID"
            )
        jax.distributed.initialize(coordinator_address=address, num_processes=count, process_id=process_id)
    return jax.process_index(), jax.process_count()


def global_array(value: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """A global jax.Array from a host array every process holds in full (each process fills only the shards
    of its own devices). On one process this is jax.device_put."""
    if jax.process_count() == 1:
        return jax.device_put(value, sharding)
    value = np.asarray(value)
    return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])


def local_rows(array: jax.Array) -> np.ndarray:
    """This process's rows of a batch-sharded array (B, ...), in global order, as numpy; for a replicated
    array, the whole of it."""
    if array.is_fully_addressable:
        return np.asarray(array)
    if array.sharding.is_fully_replicated:
        return np.asarray(array.addressable_data(0))
    shards = sorted(array.addressable_shards, key=lambda s: s.index[0].start or 0)
    unique, seen = [], set()
    for shard in shards:  # devices that replicate the same rows (other mesh axes) hold copies
        start = shard.index[0].start or 0
        if start not in seen:
            seen.add(start)
            unique.append(np.asarray(shard.data))
    return np.concatenate(unique)


def allgather(value: np.ndarray) -> np.ndarray:
    """Stack `value` (same shape on every process) from all processes: (process_count, ...)."""
    if jax.process_count() == 1:
        return np.asarray(value)[None]
    return np.asarray(multihost_utils.process_allgather(np.asarray(value), tiled=False))


def hosted_datasets(num_datasets: int, process_index: int, process_count: int) -> list[int]:
    """The datasets a process calibrates, as the paper splits them: d with d % process_count == process_index."""
    return [d for d in range(num_datasets) if d % process_count == process_index]
