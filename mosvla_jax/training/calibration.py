"""Coefficient calibration: the basis outputs of each dataset's calibration samples, and one L1 fit each.

A fit reads its samples through a `RowsOf` function, dataset index -> (basis (m, k, d_a), targets (m, d_a),
mask (m,)): `buffer_rows` forwards the dataset's fixed buffer (the paper's scheme); the "recent" scheme reads the
pairs the training steps computed (training/recent_pairs.py). `fit_table` and `fit_table_across_processes` refit
some or all rows of the table from them.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import jax
import numpy as np

from mosvla_jax.data.batch import Batch
from mosvla_jax.data.frame_set import FrameSet
from mosvla_jax.errors import InvalidInputError, SolverError
from mosvla_jax.skills import solve_coefficients

Rows = tuple[np.ndarray, np.ndarray, np.ndarray]  # basis (m, k, d_a), targets (m, d_a), mask (m,) bool
RowsOf = Callable[[int], Rows]  # dataset index -> its calibration rows
Diagnostics = dict[str, np.ndarray]  # "objective", "relative_residual": (D,) each, NaN for rows not refitted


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


def buffer_rows(
    basis_fn: Callable[[Any], jax.Array],
    frame_sets: Sequence[FrameSet | None],
    buffers: Sequence[tuple[np.ndarray, np.ndarray] | None],
    batch_size: int,
    place: Callable[[Batch], Batch] | None = None,
    read: Callable[[jax.Array], np.ndarray] = np.asarray,
) -> RowsOf:
    """The paper's calibration rows: dataset d's fixed buffer (indices, mask) forwarded through `basis_fn`
    `batch_size` samples at a time (see evaluate_basis for `place` and `read`), with its actions as targets."""

    def rows(d: int) -> Rows:
        indices, mask = buffer_or_fail(buffers, d)
        frames = frames_or_fail(frame_sets, d)
        return evaluate_basis(basis_fn, frames, indices, batch_size, place, read), frames.actions[indices], mask

    return rows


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


def _solve(
    rows: list[Rows],
    *,
    solver: str,
    warm_start: np.ndarray | None,
    dim_weights: np.ndarray | None,
    table_rows: Sequence[int],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One fit per entry of `rows` (same m each), entry i being the coefficient table's row `table_rows[i]`:
    (coefficients (n, k) float32, objective (n,), relative residual (n,)). A solver's error names the table row."""
    basis, targets = weight_dimensions(np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows]), dim_weights)
    try:
        result = solve_coefficients(
            basis, targets, np.stack([r[2] for r in rows]), solver=solver, warm_start=warm_start
        )
    except (InvalidInputError, SolverError) as error:
        # the solver numbers the fits it was given 0..n-1; a partial or split fit gives it a subset of the rows
        message = re.sub(r"\bdataset (\d+)", lambda m: f"dataset {table_rows[int(m.group(1))]}", str(error))
        raise type(error)(message) from None
    return (
        np.asarray(result.coefficients, np.float32),
        np.asarray(result.objective),
        np.asarray(result.relative_residual),
    )


def _start(previous: np.ndarray | None, datasets: Sequence[int], num_datasets: int) -> np.ndarray | None:
    """The previous table, checked: a fit of only some of the datasets keeps the others' rows from it."""
    if previous is None and sorted(datasets) != list(range(num_datasets)):
        raise ValueError(f"refitting only datasets {list(datasets)} of {num_datasets} needs the previous table")
    return None if previous is None else np.asarray(previous, np.float32)


def _merged(
    previous: np.ndarray | None, num_datasets: int, fitted: dict[int, tuple[np.ndarray, float, float]]
) -> tuple[np.ndarray, Diagnostics]:
    """The table with the rows in `fitted` ({d: (coefficients (k,), objective, residual)}) replaced."""
    k = len(next(iter(fitted.values()))[0])
    table = np.zeros((num_datasets, k), np.float32) if previous is None else previous.copy()
    objective, residual = np.full(num_datasets, np.nan), np.full(num_datasets, np.nan)
    for d, (alpha, obj, rel) in fitted.items():
        table[d], objective[d], residual[d] = alpha, obj, rel
    return table, {"objective": objective, "relative_residual": residual}


def fit_table(
    rows_of: RowsOf,
    datasets: Sequence[int],
    previous: np.ndarray | None,
    num_datasets: int,
    *,
    solver: str,
    dim_weights: np.ndarray | None = None,
) -> tuple[np.ndarray, Diagnostics]:
    """Refit the rows `datasets` of the (num_datasets, k) coefficient table, one least-absolute-error fit each.

    Args:
      rows_of: dataset -> its calibration rows (basis (m, k, d_a), targets (m, d_a), mask (m,)), same m for all.
      datasets: the rows to refit; every other row keeps `previous` (which may be None only when all are refit).
      previous: (num_datasets, k) table in use; the on-device "irls" solver warm-starts from it.
      solver: a name in mosvla_jax.skills.SOLVERS; dim_weights: optional (d_a,) >= 0 (see weight_dimensions).
    Returns:
      the table (num_datasets, k) float32 and diagnostics (num_datasets,) each (NaN where not refitted).
    """
    start = _start(previous, datasets, num_datasets)
    coefficients, objective, residual = _solve(
        [rows_of(d) for d in datasets],
        solver=solver,
        warm_start=None if start is None else start[list(datasets)],
        dim_weights=dim_weights,
        table_rows=list(datasets),
    )
    fitted = {d: (coefficients[i], objective[i], residual[i]) for i, d in enumerate(datasets)}
    return _merged(start, num_datasets, fitted)


def fit_table_across_processes(
    rows_of: RowsOf,
    datasets: Sequence[int],
    previous: np.ndarray | None,
    num_datasets: int,
    *,
    solver: str,
    dim_weights: np.ndarray | None = None,
) -> tuple[np.ndarray, Diagnostics]:
    """`fit_table` split over the processes of a multi-host run, as the paper does: process p reads the rows of
    and solves only the datasets in `datasets` that it hosts (d % process_count == p), then every process
    gathers the refitted rows, so that all hold the same table.

    Every process calls `rows_of` the same number of times (a process with fewer of `datasets` reads one of its
    own again and discards it unsolved): a forward through the model is one SPMD computation of all processes.
    """
    from mosvla_jax.training.distributed import allgather, hosted_datasets

    count, index = jax.process_count(), jax.process_index()
    start = _start(previous, datasets, num_datasets)
    wanted = set(datasets)
    hosted = [[d for d in hosted_datasets(num_datasets, p, count) if d in wanted] for p in range(count)]
    mine, slots = hosted[index], max(len(h) for h in hosted)
    spare = mine[0] if mine else hosted_datasets(num_datasets, index, count)[0]
    rows = [rows_of(mine[s] if s < len(mine) else spare) for s in range(slots)]
    k = rows[0][0].shape[1]
    coefficients, objective, residual = (
        np.full((slots, k), np.nan, np.float32),
        np.full(slots, np.nan),
        np.full(slots, np.nan),
    )
    if mine:  # the spare slots are padding of the gathered arrays, not fits (their rows may hold no sample)
        solved = _solve(
            rows[: len(mine)],
            solver=solver,
            warm_start=None if start is None else start[mine],
            dim_weights=dim_weights,
            table_rows=mine,
        )
        for padded, values in zip((coefficients, objective, residual), solved, strict=True):
            padded[: len(mine)] = values
    gathered = [allgather(v) for v in (coefficients, objective, residual)]  # (P, slots, ...)
    fitted = {
        d: (gathered[0][p, s], gathered[1][p, s], gathered[2][p, s])
        for p in range(count)
        for s, d in enumerate(hosted[p])
    }
    return _merged(start, num_datasets, fitted)


def calibrate_table(
    basis_fn: Callable[[Any], jax.Array],
    frame_sets: list[FrameSet],
    buffers: list[tuple[np.ndarray, np.ndarray]],
    *,
    solver: str,
    batch_size: int,
    warm_start: np.ndarray | None = None,
    dim_weights: np.ndarray | None = None,
) -> tuple[np.ndarray, Diagnostics]:
    """The paper's recalibration on one process: every dataset's buffer (indices (m,), mask (m,)) forwarded
    through basis_fn (batch -> (B, k, d_a)), `batch_size` samples at a time, and one L1 fit each.

    Returns the table (D, k) float32 and diagnostics (D,) each; `warm_start` (D, k) is the previous table.
    """
    rows_of = buffer_rows(basis_fn, frame_sets, buffers, batch_size)
    datasets = range(len(frame_sets))
    return fit_table(rows_of, datasets, warm_start, len(frame_sets), solver=solver, dim_weights=dim_weights)


def process_split_rows(
    basis_fn: Callable[[Any], jax.Array],
    frame_sets: Sequence[FrameSet | None],
    buffers: Sequence[tuple[np.ndarray, np.ndarray] | None],
    batch_sharding: Any,
    batch_size: int,
) -> RowsOf:
    """`buffer_rows` of a multi-process run: each call places `batch_size` rows of this process's dataset on
    its devices (over `batch_sharding`; rounded to a multiple of its local devices) and reads back the rows its
    devices computed; `basis_fn` takes the global batch."""
    from mosvla_jax.training.distributed import local_rows

    local_devices = len(batch_sharding.mesh.local_devices)
    rows = max(local_devices, batch_size // local_devices * local_devices)
    place = partial(_process_local_batch, sharding=batch_sharding)
    return buffer_rows(basis_fn, frame_sets, buffers, rows, place, local_rows)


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
