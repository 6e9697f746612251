"""Coefficient calibration: evaluate the basis on fixed samples of each dataset and solve one L1 fit each."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import jax
import numpy as np

from mosvla_jax.data.batch import Batch
from mosvla_jax.data.frame_set import FrameSet
from mosvla_jax.skills import solve_coefficients


def evaluate_basis(
    basis_fn: Callable[[Any], jax.Array],
    frames: FrameSet,
    indices: np.ndarray,
    batch_size: int,
    place: Callable[[Batch], Batch] | None = None,
    read: Callable[[jax.Array], np.ndarray] = np.asarray,
) -> np.ndarray:
    """Basis outputs (len(indices), k, d_a) float32 of `frames[indices]`, in batches of `batch_size`.

    The last batch is padded to `batch_size` so that only one shape is ever compiled. `place` turns each host
    batch into the model's input (default: passed as it is) and `read` turns the output back into this host's
    rows (default: np.asarray); a multi-process run places process-local rows and reads them back.
    """
    outputs = []
    for start in range(0, len(indices), batch_size):
        chunk = indices[start : start + batch_size]
        padded = np.concatenate([chunk, np.full(batch_size - len(chunk), chunk[0])])
        batch = frames.batch(padded)
        outputs.append(read(basis_fn(batch if place is None else place(batch)))[: len(chunk)])
    return np.concatenate(outputs)


def weight_dimensions(
    basis: np.ndarray, targets: np.ndarray, dim_weights: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """Scale action dimension d of basis (..., k, d_a) and targets (..., d_a) by dim_weights[d] (d_a,).

    An L1 fit of the scaled arrays minimises sum_d w_d |y_d - sum_i a_i g_id|. Weights of 0 drop a dimension;
    None returns the arrays unchanged.
    """
    if dim_weights is None:
        return basis, targets
    weights = np.asarray(dim_weights, np.float32)
    return basis * weights, targets * weights


def calibrate_table(
    basis_fn: Callable[[dict], jax.Array],
    frame_sets: list[FrameSet],
    buffers: list[tuple[np.ndarray, np.ndarray]],
    *,
    solver: str,
    batch_size: int,
    warm_start: np.ndarray | None = None,
    dim_weights: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Recompute the coefficient table: one least-absolute-error fit per dataset on its buffer.

    Args:
      basis_fn: batch -> basis (B, k, d_a); frame_sets: D datasets; buffers: per dataset (indices (m,), mask (m,)).
      solver: a name in mosvla_jax.skills.SOLVERS; batch_size: samples per forward pass.
      warm_start: (D, k) previous table; the on-device "irls" solver starts from it, the others ignore it.
      dim_weights: optional (d_a,) >= 0; the fit minimises sum_d w_d |residual_d| (None: all ones, the paper's).
    Returns:
      coefficients (D, k) float32 and diagnostics (each (D,)): "objective", "relative_residual".
    """
    pairs = list(zip(frame_sets, buffers, strict=True))
    basis = np.stack([evaluate_basis(basis_fn, f, idx, batch_size) for f, (idx, _) in pairs])
    targets = np.stack([f.actions[idx] for f, (idx, _) in pairs])
    mask = np.stack([m for _, m in buffers])
    basis, targets = weight_dimensions(basis, targets, dim_weights)
    result = solve_coefficients(basis, targets, mask, solver=solver, warm_start=warm_start)
    diagnostics = {"objective": np.asarray(result.objective), "relative_residual": np.asarray(result.relative_residual)}
    return np.asarray(result.coefficients, np.float32), diagnostics


def calibrate_table_across_processes(
    basis_fn: Callable[[jax.Array], jax.Array],
    frame_sets: Sequence[FrameSet | None],
    buffers: Sequence[tuple[np.ndarray, np.ndarray] | None],
    batch_sharding: Any,
    *,
    solver: str,
    batch_size: int,
    warm_start: np.ndarray | None = None,
    dim_weights: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """`calibrate_table` split over the processes of a multi-host run, as the paper does: process p forwards
    and solves only the datasets d with d % process_count == p, then the table is gathered so that every
    process holds the same (D, k) one.

    The forward stays one SPMD computation: every call, each process contributes rows of its own datasets
    (jax.make_array_from_process_local_data over `batch_sharding`) and reads back the rows its devices
    computed. Every process makes the same number of calls (a process with fewer datasets repeats one and
    discards it). `basis_fn` takes the global batch; `batch_size` is the samples per call per process.
    """
    from mosvla_jax.training.distributed import allgather, hosted_datasets, local_rows

    count, index = jax.process_count(), jax.process_index()
    hosted = hosted_datasets(len(frame_sets), index, count)
    slots = -(-len(frame_sets) // count)
    local_devices = len(batch_sharding.mesh.local_devices)
    rows = max(local_devices, batch_size // local_devices * local_devices)
    place = partial(_process_local_batch, sharding=batch_sharding)
    basis, targets, masks = [], [], []
    for slot in range(slots):
        d = hosted[slot] if slot < len(hosted) else hosted[0]
        indices, mask = buffer_or_fail(buffers, d)
        basis.append(evaluate_basis(basis_fn, frames_or_fail(frame_sets, d), indices, rows, place, local_rows))
        targets.append(frames_or_fail(frame_sets, d).actions[indices])
        masks.append(mask)
    start_table = (
        None if warm_start is None else np.asarray(warm_start)[[hosted[min(s, len(hosted) - 1)] for s in range(slots)]]
    )
    weighted_basis, weighted_targets = weight_dimensions(np.stack(basis), np.stack(targets), dim_weights)
    result = solve_coefficients(
        weighted_basis, weighted_targets, np.stack(masks), solver=solver, warm_start=start_table
    )
    gathered = {
        name: allgather(np.asarray(value))
        for name, value in (
            ("coefficients", result.coefficients),
            ("objective", result.objective),
            ("relative_residual", result.relative_residual),
        )
    }

    def table(name: str) -> np.ndarray:
        return np.stack([gathered[name][d % count, d // count] for d in range(len(frame_sets))])

    diagnostics = {"objective": table("objective"), "relative_residual": table("relative_residual")}
    return table("coefficients").astype(np.float32), diagnostics


def _process_local_batch(batch: Batch, sharding: Any) -> Batch:
    """A global batch whose rows on this process's devices are `batch` (every process passes its own rows)."""
    return jax.tree.map(lambda v: jax.make_array_from_process_local_data(sharding, v), batch)


def buffer_or_fail(buffers: Sequence[tuple[np.ndarray, np.ndarray] | None], d: int) -> tuple[np.ndarray, np.ndarray]:
    """buffers[d] = (indices, mask), which this process must hold (it calibrates dataset d)."""
    buffer = buffers[d]
    if buffer is None:
        raise ValueError(f"this process holds no calibration buffer of dataset {d}, which it calibrates")
    return buffer


def frames_or_fail(frame_sets: Sequence[FrameSet | None], d: int) -> FrameSet:
    """frame_sets[d], which this process must hold (it calibrates dataset d)."""
    frames = frame_sets[d]
    if frames is None:
        raise ValueError(f"this process holds no calibration frames of dataset {d}, which it calibrates")
    return frames
