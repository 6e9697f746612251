"""A trained run restored from its checkpoint directory: config, basis forward, coefficient table, statistics."""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from ml_collections import ConfigDict

from mosvla_jax.data.batch import Batch
from mosvla_jax.errors import CheckpointError
from mosvla_jax.training import checkpoints
from mosvla_jax.training.state import abstract_train_state, create_train_state
from mosvla_jax.training.step import bind_basis_fn


@dataclasses.dataclass
class TrainedRun:
    """config: the training config; step: checkpoint step; datasets: training dataset names (rows of
    `coefficients` (D, k)); basis: batch -> basis outputs (B, k, d_a); statistics: {dataset: OpenVLA-format
    statistics} of the training datasets (actions are normalised with them when `config.data.normalize_actions`
    is on); model_id: a fingerprint of the checkpoint (see `model_fingerprint`); model_parts: (graphdef, train
    state) of the restored model, for what builds on it (growing); parent_num_basis: for a grown run (growing/),
    the k of the model it grew from, whose functions come first (0: not grown); lineage: the model ids of the
    models it grew from, oldest first; workdir: the run folder it was restored from ("" if none)."""

    config: ConfigDict
    step: int
    datasets: list[str]
    coefficients: np.ndarray
    basis: Callable[[Batch], jax.Array]
    statistics: dict[str, Any] = dataclasses.field(default_factory=dict)
    model_id: str = ""
    model_parts: tuple[Any, Any] | None = None
    parent_num_basis: int = 0
    lineage: tuple[str, ...] = ()
    workdir: str = ""

    @property
    def num_basis(self) -> int:
        """The number of basis functions (k, or k + m for a grown run)."""
        return int(self.coefficients.shape[1])

    @property
    def method(self) -> str:
        """ "mos_vla" or "baseline"."""
        return self.config.method


def model_fingerprint(meta: dict[str, Any], coefficients: np.ndarray, state: Any) -> str:
    """16 hex digits of sha256 over what tells two checkpoints apart: the training config, step and datasets
    (from `meta`), the coefficient table (D, k) and the basis head's parameters (the model's last layers, small
    enough to hash on every load, and different for any two trainings that differ at all)."""
    digest = hashlib.sha256()
    digest.update(str(meta["config"]).encode())
    digest.update(f"{int(meta['step'])}|{','.join(meta['datasets'])}".encode())
    digest.update(np.ascontiguousarray(coefficients, np.float32).tobytes())
    model_state = state[0]  # a train state is (model, optimizer)
    for path, leaf in jax.tree_util.tree_flatten_with_path(model_state["head"])[0]:
        digest.update(jax.tree_util.keystr(path).encode())
        digest.update(np.ascontiguousarray(jax.device_get(leaf)).tobytes())
    return digest.hexdigest()[:16]


def resolve_checkpoint(path: str | Path) -> tuple[Path, int | None]:
    """(workdir, step) of a run directory (step None: its newest checkpoint that restores) or of one checkpoint
    folder `<workdir>/checkpoints/<step>`."""
    path = Path(path)
    if path.name.isdigit() and path.parent.name == "checkpoints":
        return path.parent.parent, int(path.name)
    return path, None


def load_trained_run(workdir: str | Path, step: int | None = None, data_dir: str | None = None) -> TrainedRun:
    """Restore checkpoint `step` of the run in `workdir`; by default the newest one that restores (a newer one
    that does not is skipped with a warning naming its step and the reason).

    Args:
      workdir: a run directory, or one of its checkpoints (`<workdir>/checkpoints/<step>`, which sets `step`);
      data_dir: overrides the data_dir the run was trained with.
    Raises:
      CheckpointNotFoundError if `workdir` holds no checkpoint; CheckpointError if none restores.
    """
    workdir, named_step = resolve_checkpoint(workdir)
    step = named_step if step is None else step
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
    return TrainedRun(
        config=config,
        step=int(meta["step"]),
        datasets=list(meta["datasets"]),
        coefficients=coefficients,
        basis=bind_basis_fn(abstract.graphdef, state),
        statistics=dict(meta.get("dataset_statistics") or {}),
        model_id=model_fingerprint(meta, coefficients, state),
        model_parts=(abstract.graphdef, state),
        workdir=str(workdir),
    )


def untrained_run(config: ConfigDict, datasets: list[str]) -> TrainedRun:
    """A run that was never trained: the model initialised from `config.seed` and a coefficient table (D, k) drawn
    around 1/k, for timings (whose cost does not depend on the weights) and for exploring the API without a run.
    Its model_id is the fingerprint of that initial state, step 0."""
    state = create_train_state(config)
    k = int(config.model.head.num_basis)
    rng = np.random.default_rng([int(config.seed), 5])
    coefficients = (1.0 / k + 0.1 * rng.standard_normal((len(datasets), k))).astype(np.float32)
    meta = {"config": config.to_json(), "step": 0, "datasets": list(datasets)}
    return TrainedRun(
        config=config,
        step=0,
        datasets=list(datasets),
        coefficients=coefficients,
        basis=bind_basis_fn(state.graphdef, state.state),
        model_id=model_fingerprint(meta, coefficients, state.state),
        model_parts=(state.graphdef, state.state),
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
