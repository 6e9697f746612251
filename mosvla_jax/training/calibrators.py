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
    buffer_or_fail,
    calibrate_table,
    calibrate_table_across_processes,
    frames_or_fail,
)
from mosvla_jax.training.sharding import batch_sharding, replicated
from mosvla_jax.training.step import make_basis_fn, make_device_calibration

Buffers = Sequence[tuple[np.ndarray, np.ndarray] | None]  # per dataset: (indices (m,), mask (m,) bool)


class Calibrator(Protocol):
    """Refits the (D, k) coefficient table of the D training datasets for the current parameters."""

    def fit(
        self, state: nnx.State, warm_start: np.ndarray | None, step: int
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Returns coefficients (D, k) float32 and diagnostics {"objective", "relative_residual"}, each (D,).
        `warm_start` is the previous table (None before the first fit); `step` selects warm-up weights."""
        ...


class HostCalibrator:
    """One process: forward every buffer (calibration.forward_batch samples at a time), solve on the host.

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

    def fit(
        self, state: nnx.State, warm_start: np.ndarray | None, step: int
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """See Calibrator.fit."""
        return calibrate_table(
            lambda batch: self.basis_fn(state, batch),
            [frames_or_fail(self.frame_sets, d) for d in range(len(self.frame_sets))],
            [buffer_or_fail(self.buffers, d) for d in range(len(self.buffers))],
            solver=self.solver,
            batch_size=self.batch_size,
            warm_start=warm_start,
            dim_weights=self.dim_weights(step),
        )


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

    def fit(
        self, state: nnx.State, warm_start: np.ndarray | None, step: int
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """See Calibrator.fit."""
        return calibrate_table_across_processes(
            lambda batch: self.basis_fn(state, batch),
            self.frame_sets,
            self.buffers,
            self.sharding,
            solver=self.solver,
            batch_size=self.batch_size,
            warm_start=warm_start,
            dim_weights=self.dim_weights(step),
        )


class DeviceCalibrator:
    """calibration.on_device: the forward over every buffer and the "irls" solve as one jitted computation on
    the mesh, from buffers copied to the devices once (the warm-up weights do not apply)."""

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
        self, state: nnx.State, warm_start: np.ndarray | None, step: int
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """See Calibrator.fit."""
        result = self.fn(state, *self.inputs, None if warm_start is None else np.asarray(warm_start))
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
    processes when there are several."""
    if config.calibration.on_device:
        return DeviceCalibrator(config, graphdef, shardings, mesh, frame_sets, buffers)
    # one process: calibration batches (calibration.forward_batch) need not divide the device count, so they are
    # replicated; several: each process forwards its own datasets' rows, split over the mesh
    sharding = replicated(mesh) if process_count == 1 else batch_sharding(mesh)
    basis_fn = make_basis_fn(graphdef, state_shardings=shardings, batch_sharding=sharding)
    if process_count == 1:
        return HostCalibrator(config, basis_fn, frame_sets, buffers)
    return ProcessSplitCalibrator(config, basis_fn, frame_sets, buffers, sharding, process_count)


class CoefficientTable:
    """The (D, k) coefficient table the train step reads, refitted by a Calibrator on the run's schedule:

    - during the first `calibration.one_hot_warmup_steps` steps, the identity (dataset d trains basis d);
    - then a fit at the first step after the warm-up, every `calibration.every` steps, at the end of the
      dimension-weighted warm-up, and at the first step of a run (of a resumed one only with
      `calibration.on_restore`: the saved table is the one in use, so resuming is exact).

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

    def before_step(self, state: nnx.State, step: int) -> dict[str, np.ndarray] | None:
        """Update the table for training step `step`; returns the fit's diagnostics when it refitted."""
        if step < self.one_hot_steps:
            self.values = np.eye(len(self.values), self.num_basis, dtype=np.float32)
            self.due = True
            return None
        if self.due or step % self.every == 0 or step == self.weighted_steps:
            self.due = False
            return self.refit(state, step)
        return None

    def refit(self, state: nnx.State, step: int) -> dict[str, np.ndarray]:
        """Fit the table to the current parameters now; returns the diagnostics."""
        self.values, diagnostics = self.calibrator.fit(state, self.values if self.fitted else None, step)
        self.fitted = True
        return diagnostics
