"""A trained run restored from its checkpoint directory, ready to evaluate."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from ml_collections import ConfigDict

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
    basis: Callable[[dict], jax.Array]

    @property
    def method(self) -> str:
        """"mos_vla" or "baseline"."""
        return self.config.method


def load_trained_run(workdir: str | Path, step: int | None = None, data_dir: str | None = None) -> TrainedRun:
    """Restore checkpoint `step` (default: newest) of the run in `workdir`.

    Args:
      data_dir: overrides the data_dir the run was trained with.
    Raises:
      CheckpointNotFoundError if `workdir` holds no checkpoint.
    """
    meta = checkpoints.read_meta(workdir, step)
    config = checkpoints.config_from_meta(meta)
    if data_dir is not None:
        config.data.data_dir = data_dir
    abstract = abstract_train_state(config)
    manager = checkpoints.make_manager(workdir, config.train, create=False)
    state, coefficients, meta = checkpoints.restore(manager, int(meta["step"]), abstract.state)
    basis_fn = make_basis_fn(abstract.graphdef)
    return TrainedRun(config=config, step=int(meta["step"]), datasets=list(meta["datasets"]),
                      coefficients=coefficients, basis=lambda batch: basis_fn(state, batch))
