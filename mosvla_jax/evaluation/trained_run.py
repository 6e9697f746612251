"""A trained run restored from its checkpoint directory, ready to evaluate."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from ml_collections import ConfigDict

from mosvla_jax.data.batch import Batch
from mosvla_jax.errors import CheckpointError
from mosvla_jax.training import checkpoints
from mosvla_jax.training.state import abstract_train_state
from mosvla_jax.training.step import make_basis_fn


@dataclasses.dataclass
class TrainedRun:
    """config: the training config; step: checkpoint step; datasets: training dataset names (rows of
    `coefficients` (D, k)); basis: batch -> basis outputs (B, k, d_a)."""

    config: ConfigDict
    step: int
    datasets: list[str]
    coefficients: np.ndarray
    basis: Callable[[Batch], jax.Array]

    @property
    def method(self) -> str:
        """ "mos_vla" or "baseline"."""
        return self.config.method


def load_trained_run(workdir: str | Path, step: int | None = None, data_dir: str | None = None) -> TrainedRun:
    """Restore checkpoint `step` of the run in `workdir`; by default the newest one that restores (a newer one
    that does not is skipped with a warning naming its step and the reason).

    Args:
      data_dir: overrides the data_dir the run was trained with.
    Raises:
      CheckpointNotFoundError if `workdir` holds no checkpoint; CheckpointError if none restores.
    """
    if step is None:
        steps = checkpoints.checkpoint_steps(workdir)
        config = _readable_config(workdir, steps)
        abstract = abstract_train_state(config)
        restored = checkpoints.restore_newest_intact(workdir, config.train, abstract.state)
        assert restored is not None  # steps is not empty
        state, coefficients, meta = restored.state, restored.coefficients, restored.meta
    else:
        meta = checkpoints.read_meta(workdir, step)
        config = checkpoints.config_from_meta(meta)
        abstract = abstract_train_state(config)
        manager = checkpoints.make_manager(workdir, config.train, create=False)
        state, coefficients, meta = checkpoints.restore(manager, step, abstract.state)
    config = checkpoints.config_from_meta(meta)
    if data_dir is not None:
        config.data.data_dir = data_dir
    basis_fn = make_basis_fn(abstract.graphdef)
    return TrainedRun(
        config=config,
        step=int(meta["step"]),
        datasets=list(meta["datasets"]),
        coefficients=coefficients,
        basis=lambda batch: basis_fn(state, batch),
    )


def _readable_config(workdir: str | Path, steps: list[int]) -> ConfigDict:
    """The training config of the newest checkpoint whose metadata reads (the architecture to restore into)."""
    for step in steps:
        try:
            return checkpoints.config_from_meta(checkpoints.read_meta(workdir, step))
        except (OSError, ValueError):
            continue
    if not steps:
        checkpoints.read_meta(workdir)  # raises CheckpointNotFoundError with its hint
    raise CheckpointError(
        f"no checkpoint in {str(checkpoints.checkpoint_dir(workdir))!r} has readable metadata "
        f"(steps {steps}); the run cannot be evaluated"
    )
