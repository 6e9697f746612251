"""orbax checkpoints of a run: model + optimizer state, coefficient table, step and the run's metadata."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx
from ml_collections import ConfigDict

from mosvla_jax.errors import CheckpointNotFoundError


def checkpoint_dir(workdir: str | Path) -> Path:
    """Where a run's checkpoints live: `workdir/checkpoints` (absolute)."""
    return (Path(workdir) / "checkpoints").absolute()


def make_manager(workdir: str | Path, train_config: ConfigDict, *, create: bool = True,
                 asynchronous: bool = True) -> ocp.CheckpointManager:
    """CheckpointManager keeping the last `train_config.keep_checkpoints` checkpoints and every
    `train_config.keep_every`-th step (0: none); asynchronous saves unless `asynchronous=False`.
    `create=False` for readers."""
    options = ocp.CheckpointManagerOptions(max_to_keep=train_config.keep_checkpoints, create=create,
                                           keep_period=train_config.keep_every or None,
                                           enable_async_checkpointing=asynchronous)
    return ocp.CheckpointManager(checkpoint_dir(workdir), options=options)


def save(manager: ocp.CheckpointManager, step: int, state: nnx.State, coefficients: np.ndarray,
         meta: dict[str, Any]) -> None:
    """Save one checkpoint (asynchronously; call `manager.wait_until_finished()` before exiting).

    meta holds JSON-serialisable facts of the run: the config, dataset names, method, step.
    """
    manager.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(state),
        coefficients=ocp.args.StandardSave({"table": np.asarray(coefficients)}),
        meta=ocp.args.JsonSave(meta),
    ))


def latest_step(workdir: str | Path) -> int | None:
    """The newest checkpoint step under `workdir`, or None if there is none."""
    folder = checkpoint_dir(workdir)
    if not folder.is_dir():
        return None
    steps = [int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit()]
    return max(steps) if steps else None


def read_meta(workdir: str | Path, step: int | None = None) -> dict[str, Any]:
    """The metadata (config, dataset names, method, step) of checkpoint `step` (default: the newest).

    Raises:
      CheckpointNotFoundError if `workdir` holds no checkpoint.
    """
    step = _require_step(workdir, step)
    return json.loads((checkpoint_dir(workdir) / str(step) / "meta" / "metadata").read_text())


def restore(manager: ocp.CheckpointManager, step: int, abstract_state: nnx.State
            ) -> tuple[nnx.State, np.ndarray, dict[str, Any]]:
    """Restore (state, coefficients (D, k), meta) of checkpoint `step` into the structure of `abstract_state`.

    Leaves of `abstract_state` (jax.ShapeDtypeStruct) that carry a sharding are restored with it; the others
    land on the first local device, whatever mesh the checkpoint was written from.
    """
    local = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    abstract_state = jax.tree.map(
        lambda x: x if getattr(x, "sharding", None) is not None else jax.ShapeDtypeStruct(x.shape, x.dtype,
                                                                                         sharding=local),
        abstract_state)
    restored = manager.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract_state),
        coefficients=ocp.args.StandardRestore(),
        meta=ocp.args.JsonRestore(),
    ))
    return restored["state"], np.asarray(restored["coefficients"]["table"]), restored["meta"]


def config_from_meta(meta: dict[str, Any]) -> ConfigDict:
    """The ConfigDict a checkpoint was trained with."""
    return ConfigDict(json.loads(meta["config"]))


def _require_step(workdir: str | Path, step: int | None) -> int:
    newest = latest_step(workdir)
    if newest is None:
        raise CheckpointNotFoundError(f"no checkpoint in {str(checkpoint_dir(workdir))!r}; train first "
                                      "(python train.py --config ... ) or pass the --workdir of a trained run")
    return newest if step is None else step
