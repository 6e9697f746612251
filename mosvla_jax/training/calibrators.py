"""How a run refits its coefficient table, chosen once at setup: on the host, split over the processes, or on
the device. Each is a `Calibrator`, so the training loop calls one `fit` whichever it is."""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import partial
from typing import Any, Protocol

import jax
import numpy as np
from flax import nnx
from ml_collections import ConfigDict

from mosvla_jax.data.frame_set import FrameSet
from mosvla_jax.training import distributed
from mosvla_jax.training.calibration import (
    Diagnostics,
    buffer_or_fail,
    buffer_rows,
    fit_table,
    fit_table_across_processes,
    frames_or_fail,
    process_split_rows,
)
from mosvla_jax.training.recent_pairs import RecentPairs
from mosvla_jax.training.sharding import batch_sharding, replicated
from mosvla_jax.training.step import make_basis_fn, make_device_calibration

Buffers = Sequence[tuple[np.ndarray, np.ndarray] | None]  # per dataset: (indices (m,), mask (m,) bool)


class Calibrator(Protocol):
    """Refits rows of the (D, k) coefficient table of the D training datasets for the current parameters."""

    def fit(
        self, state: nnx.State, previous: np.ndarray | None, step: int, datasets: Sequence[int]
    ) -> tuple[np.ndarray, Diagnostics]:
        """Refit the rows `datasets` (the others keep `previous`, the table in use: None before the first fit,
        which refits all). Returns the table (D, k) float32 and diagnostics {"objective", "relative_residual"},
        each (D,) and NaN for the rows not refitted; `step` selects warm-up weights and recent samples."""
        ...


class HostCalibrator:
    """One process: forward the buffers (calibration.forward_batch samples at a time), solve on the host.

    Before step `calibration.warmup_dim_weights_steps` the fit weighs action dimension d by
    `calibration.warmup_dim_weights[d]`; after it, all by one (the paper's fit).
    """

    def __init__(self, config: ConfigDict, basis_fn: Any, frame_sets: Sequence[FrameSet | None], buffers: Buffers):
        self.basis_fn, self.frame_sets, self.buffers = basis_fn, frame_sets, buffers
        self.solver = config.calibration.solver
        self.batch_size = int(config.calibration.forward_batch)
        self.weights = np.asarray(config.calibration.warmup_dim_weights, np.float32)
        self.weighted_steps = int(config.calibration.warmup_dim_weights_steps)

    def dim_weights(self, step: int) -> np.ndarray | None:
        """The per-dimension weights (d_a,) of the fit at `step`, None for the unweighted fit."""
        return self.weights if step < self.weighted_steps else None

    def fit_rows(
        self, rows_of: Any, previous: np.ndarray | None, step: int, datasets: Sequence[int]
    ) -> tuple[np.ndarray, Diagnostics]:
        """Refit `datasets` from `rows_of` (dataset -> rows, see training.calibration.RowsOf) on this host."""
        return fit_table(
            rows_of, datasets, previous, len(self.frame_sets), solver=self.solver, dim_weights=self.dim_weights(step)
        )

    def fit(
        self, state: nnx.State, previous: np.ndarray | None, step: int, datasets: Sequence[int]
    ) -> tuple[np.ndarray, Diagnostics]:
        """See Calibrator.fit."""
        rows_of = buffer_rows(lambda batch: self.basis_fn(state, batch), self.frame_sets, self.buffers, self.batch_size)
        return self.fit_rows(rows_of, previous, step, datasets)


class ProcessSplitCalibrator(HostCalibrator):
    """Several processes, as the paper: process p forwards and solves the datasets d with d % P == p (its
    forward batch is calibration.forward_batch / P), then every process gathers the whole table."""

    def __init__(
        self,
        config: ConfigDict,
        basis_fn: Any,
        frame_sets: Sequence[FrameSet | None],
        buffers: Buffers,
        sharding: Any,
        process_count: int,
    ):
        super().__init__(config, basis_fn, frame_sets, buffers)
        self.sharding = sharding
        self.batch_size = int(config.calibration.forward_batch) // process_count

    def fit_rows(
        self, rows_of: Any, previous: np.ndarray | None, step: int, datasets: Sequence[int]
    ) -> tuple[np.ndarray, Diagnostics]:
        """Refit `datasets` from `rows_of`, each process its own of them, then gather the table."""
        return fit_table_across_processes(
            rows_of, datasets, previous, len(self.frame_sets), solver=self.solver, dim_weights=self.dim_weights(step)
        )

    def fit(
        self, state: nnx.State, previous: np.ndarray | None, step: int, datasets: Sequence[int]
    ) -> tuple[np.ndarray, Diagnostics]:
        """See Calibrator.fit."""
        basis_fn = lambda batch: self.basis_fn(state, batch)  # noqa: E731 - the state is bound per fit
        rows_of = process_split_rows(basis_fn, self.frame_sets, self.buffers, self.sharding, self.batch_size)
        return self.fit_rows(rows_of, previous, step, datasets)


class RecentCalibrator:
    """calibration.samples = "recent": fit each dataset on the pairs its training batches computed over the last
    calibration.max_age steps (no forward pass), keeping its latest calibration.buffer_size of them.

    A dataset with fewer than a quarter of buffer_size such pairs (the first fit, a resumed run of another
    scheme, a dataset of small mixture weight) is fitted on its fixed buffer instead, as `buffers` does.
    """

    def __init__(self, config: ConfigDict, buffers: HostCalibrator, num_datasets: int):
        self.buffers = buffers
        self.min_pairs = max(1, int(config.calibration.buffer_size) // 4)
        self.pairs = RecentPairs(
            num_datasets,
            int(config.calibration.buffer_size),
            int(config.model.head.num_basis),
            int(config.model.action_dim),
            int(config.calibration.max_age),
        )

    def fit(
        self, state: nnx.State, previous: np.ndarray | None, step: int, datasets: Sequence[int]
    ) -> tuple[np.ndarray, Diagnostics]:
        """See Calibrator.fit."""
        counts = self.pairs.count(step)
        short = [d for d in datasets if previous is None or counts[d] < self.min_pairs]
        ready = [d for d in datasets if d not in short]
        if not ready:
            return self.buffers.fit(state, previous, step, short)
        if not short:
            return self.buffers.fit_rows(lambda d: self.pairs.rows(d, step), previous, step, ready)
        table, from_buffers = self.buffers.fit(state, previous, step, short)
        table, diagnostics = self.buffers.fit_rows(lambda d: self.pairs.rows(d, step), table, step, ready)
        return table, {k: np.where(np.isnan(v), from_buffers[k], v) for k, v in diagnostics.items()}

    def state(self) -> dict[str, np.ndarray]:
        """The recent pairs, for a checkpoint."""
        return self.pairs.state()

    def load(self, state: dict[str, np.ndarray]) -> bool:
        """Restore the recent pairs from a checkpoint (False: it holds none of this shape)."""
        return self.pairs.load(state)


class DeviceCalibrator:
    """calibration.on_device: the forward over every buffer and the "irls" solve as one jitted computation on
    the mesh, from buffers copied to the devices once (the warm-up weights and staggering do not apply)."""

    def __init__(
        self,
        config: ConfigDict,
        graphdef: Any,
        shardings: Any,
        mesh: Any,
        frame_sets: Sequence[FrameSet | None],
        buffers: Buffers,
    ):
        frames = [frames_or_fail(frame_sets, d) for d in range(len(frame_sets))]
        pairs = [buffer_or_fail(buffers, d) for d in range(len(buffers))]
        size = len(pairs[0][0])
        chunk = math.gcd(size, int(config.calibration.forward_batch))
        self.fn = make_device_calibration(graphdef, chunk, state_shardings=shardings, replicated=replicated(mesh))
        parts = [f.batch(indices, d) for d, (f, (indices, _)) in enumerate(zip(frames, pairs, strict=True))]
        stacked = jax.tree.map(lambda *fields: np.stack(fields), *parts)  # (D, m, ...) per field
        mask = np.stack([m for _, m in pairs])
        put = partial(distributed.global_array, sharding=replicated(mesh))
        self.inputs = (jax.tree.map(put, stacked), put(mask))

    def fit(
        self, state: nnx.State, previous: np.ndarray | None, step: int, datasets: Sequence[int]
    ) -> tuple[np.ndarray, Diagnostics]:
        """See Calibrator.fit (every dataset is refitted, whatever `datasets` asks)."""
        result = self.fn(state, *self.inputs, None if previous is None else np.asarray(previous))
        diagnostics = {
            "objective": distributed.local_rows(result.objective),
            "relative_residual": distributed.local_rows(result.relative_residual),
        }
        return distributed.local_rows(result.coefficients).astype(np.float32), diagnostics


def make_calibrator(
    config: ConfigDict,
    graphdef: Any,
    shardings: Any,
    mesh: Any,
    frame_sets: Sequence[FrameSet | None],
    buffers: Buffers,
    process_count: int,
) -> Calibrator:
    """The run's calibrator: on the device when `calibration.on_device`, else on the host, split over the
    processes when there are several; with `calibration.samples = "recent"`, fitted on the training steps'
    own pairs (the train loop must then `add` every step's outputs to its `pairs`)."""
    if config.calibration.on_device:
        return DeviceCalibrator(config, graphdef, shardings, mesh, frame_sets, buffers)
    # one process: calibration batches (calibration.forward_batch) need not divide the device count, so they are
    # replicated; several: each process forwards its own datasets' rows, split over the mesh
    sharding = replicated(mesh) if process_count == 1 else batch_sharding(mesh)
    basis_fn = make_basis_fn(graphdef, state_shardings=shardings, batch_sharding=sharding)
    if process_count == 1:
        host = HostCalibrator(config, basis_fn, frame_sets, buffers)
    else:
        host = ProcessSplitCalibrator(config, basis_fn, frame_sets, buffers, sharding, process_count)
    if config.calibration.samples == "recent":
        return RecentCalibrator(config, host, len(frame_sets))
    return host


def stagger_group(num_datasets: int, stagger: int, group: int) -> list[int]:
    """The datasets that staggered fit number `group` refits: the `group % stagger`-th of `stagger` contiguous
    blocks of the datasets. Processes host datasets round robin (d % process_count), so a block holds nearly as
    many of each process's datasets and every process does about the same share of each fit."""
    return [d for d in range(num_datasets) if d * stagger // num_datasets == group % stagger]


class CoefficientTable:
    """The (D, k) coefficient table the train step reads, refitted by a Calibrator on the run's schedule:

    - during the first `calibration.one_hot_warmup_steps` steps, the identity (dataset d trains basis d);
    - then a fit of every dataset at the first step after the warm-up, at the end of the dimension-weighted
      warm-up and at the first step of a run (of a resumed one only with `calibration.on_restore`: the saved
      table is the one in use, so resuming is exact);
    - and every `calibration.every` steps a fit of one in `calibration.stagger` of the datasets, in turn (all of
      them with stagger 1, the paper's schedule), chosen by the step so that a resumed run picks the same.

    `values` starts as the restored table (or ones), and a restored table warm-starts the first fit.
    """

    def __init__(self, config: ConfigDict, calibrator: Calibrator, num_datasets: int, restored: np.ndarray | None):
        self.calibrator = calibrator
        self.num_basis = int(config.model.head.num_basis)
        self.values = np.ones((num_datasets, self.num_basis), np.float32) if restored is None else restored
        self.fitted = restored is not None  # the table holds a real fit (usable as a warm start)
        self.due = restored is None or bool(config.calibration.on_restore)
        self.one_hot_steps = int(config.calibration.one_hot_warmup_steps)
        self.weighted_steps = int(config.calibration.warmup_dim_weights_steps)
        self.every = int(config.calibration.every)
        self.stagger = int(config.calibration.stagger)

    def before_step(self, state: nnx.State, step: int) -> dict[str, np.ndarray] | None:
        """Update the table for training step `step`; returns the fit's diagnostics when it refitted."""
        if step < self.one_hot_steps:
            self.values = np.eye(len(self.values), self.num_basis, dtype=np.float32)
            self.due = True
            return None
        if self.due or not self.fitted or step == self.weighted_steps:
            self.due = False
            return self.refit(state, step)
        if step % self.every == 0:
            group = stagger_group(len(self.values), self.stagger, step // self.every)
            return self.refit(state, step, group) if group else None
        return None

    def refit(
        self, state: nnx.State, step: int, datasets: Sequence[int] | None = None, calibrator: Calibrator | None = None
    ) -> dict[str, np.ndarray]:
        """Fit rows `datasets` (default: all) of the table to the current parameters now, with `calibrator`
        (default: the run's); returns the diagnostics (NaN for the rows not refitted)."""
        datasets = range(len(self.values)) if datasets is None else datasets
        self.values, diagnostics = (calibrator or self.calibrator).fit(
            state, self.values if self.fitted else None, step, list(datasets)
        )
        self.fitted = True
        return diagnostics

    def final_refit(self, state: nnx.State, step: int) -> dict[str, np.ndarray]:
        """The fit of every dataset at the end of a run, on the fixed buffers forwarded through the final
        parameters whatever the scheme: the saved table is what evaluation and adaptation start from (its rows
        span one-shot fits), and recent pairs were computed by older parameters."""
        calibrator = self.calibrator
        return self.refit(
            state, step, calibrator=calibrator.buffers if isinstance(calibrator, RecentCalibrator) else None
        )

    def add_pairs(self, step: int, basis: Any, actions: Any, dataset_id: Any) -> None:
        """Give the "recent" calibrator train step `step`'s outputs (see RecentPairs.add). Pairs of the one-hot
        warm-up are not kept: the first fit after it forwards the buffers, in a fresh run as in one resumed from
        a warm-up checkpoint, so the two fit on the same samples."""
        if step >= self.one_hot_steps and isinstance(self.calibrator, RecentCalibrator):
            self.calibrator.pairs.add(step, basis, actions, dataset_id)

    def state(self) -> dict[str, np.ndarray]:
        """What the calibrator keeps between fits (the recent pairs), for a checkpoint; {} for the others."""
        return self.calibrator.state() if isinstance(self.calibrator, RecentCalibrator) else {}

    def load(self, state: dict[str, np.ndarray]) -> bool:
        """Restore the calibrator's checkpointed state (see `state`); False when there is none to restore."""
        return self.calibrator.load(state) if isinstance(self.calibrator, RecentCalibrator) else False
