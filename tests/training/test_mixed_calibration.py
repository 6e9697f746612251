"""Calibration and sampling over several datasets at once, each dataset's part equal to that dataset alone.

A table fitted from datasets that share their samples cannot tell "row d is dataset d's fit" from "every row is
dataset 0's"; here every dataset differs in everything a calibration reads: its basis outputs (images), the
coefficients that explain its actions, the number of valid rows of its buffer (the rest is padding whose targets
are garbage, so a mask of another dataset spoils the fit), its previous table row and its recent pairs. Each part
of the joint computation (a table row, a ring of recent pairs, a dataset's share of the sampled frames) is
checked against the same part computed for that dataset alone: a fit of its rows alone, a ring fed only its
pairs, the documented mixture rate w_d * n_d / sum_j w_j n_j with weights that differ (every shipped config
gives its datasets one weight, so nothing else varies them).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from ml_collections import ConfigDict

from configs.tiny import get_config
from mosvla_jax.data.batch import Batch
from mosvla_jax.data.frame_set import FrameSet
from mosvla_jax.data.loading import dataset_names
from mosvla_jax.data.mixture import MixtureSampler
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.training import calibration, data_source, distributed
from mosvla_jax.training.calibration import Diagnostics, Rows, buffer_rows, calibrate_table, fit_table
from mosvla_jax.training.calibrators import HostCalibrator, RecentCalibrator, stagger_group
from mosvla_jax.training.recent_pairs import RecentPairs

K, D_A, M = 4, 3, 24  # basis functions, action dims, calibration rows per dataset
SIDE = 2  # image side: SIDE * SIDE * 3 == K * D_A pixel values, one per basis entry
GARBAGE = 1e3  # scale of the targets of masked-out (padding) rows and of the outlier frames


# ---------------------------------------------------------------------------------------------------------- helpers


def _rows(rng: np.random.Generator) -> Rows:
    """One dataset's calibration rows: basis (M, K, D_A) at its own scale, targets explained by its own
    coefficients plus Laplace noise, and a mask of its own number of valid rows (K + 1 .. M, scattered); the
    masked-out rows hold garbage targets, so that a fit reading them (another dataset's mask) is far off."""
    basis = (rng.normal(size=(M, K, D_A)) * rng.uniform(0.3, 3.0)).astype(np.float32)
    alpha = rng.normal(0, 2, size=K)
    targets = np.einsum("k,mkd->md", alpha, basis) + 0.05 * rng.laplace(size=(M, D_A))
    mask = np.zeros(M, bool)
    mask[rng.choice(M, size=int(rng.integers(K + 1, M + 1)), replace=False)] = True
    targets[~mask] = GARBAGE * rng.normal(size=(int((~mask).sum()), D_A))
    return basis, targets.astype(np.float32), mask


def _alone(rows: Rows, previous_row: np.ndarray | None, solver: str, dim_weights: np.ndarray | None = None) -> tuple:
    """(coefficients (K,), objective, relative residual) of one dataset's rows fitted as the only dataset, warm
    started from its own previous row."""
    start = None if previous_row is None else previous_row[None]
    table, diagnostics = fit_table(lambda _: rows, [0], start, 1, solver=solver, dim_weights=dim_weights)
    return table[0], diagnostics["objective"][0], diagnostics["relative_residual"][0]


def _check_table(
    table: np.ndarray,
    diagnostics: Diagnostics,
    alone: dict[int, tuple],
    previous: np.ndarray | None,
) -> None:
    """Row d of `table` (and of each diagnostic) is `alone[d]` for the refitted datasets; every other row is its
    own previous row, with NaN diagnostics."""
    for d in range(len(table)):
        if d in alone:
            alpha, objective, residual = alone[d]
            np.testing.assert_allclose(table[d], alpha, rtol=1e-6, atol=1e-6, err_msg=f"dataset {d}")
            np.testing.assert_allclose(diagnostics["objective"][d], objective, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(diagnostics["relative_residual"][d], residual, rtol=1e-6, atol=1e-6)
        else:
            assert previous is not None
            np.testing.assert_array_equal(table[d], previous[d], err_msg=f"dataset {d} kept")
            assert np.isnan(diagnostics["objective"][d])
            assert np.isnan(diagnostics["relative_residual"][d])


def _basis_of_images(images: np.ndarray) -> np.ndarray:
    """The stand-in model's basis outputs (B, K, D_A) of images (B, SIDE, SIDE, 3): each pixel value is one
    entry, so every frame has its own basis and the forward of a row depends on that row alone."""
    return (images.reshape(len(images), K, D_A).astype(np.float32) / 32.0 - 4.0).astype(np.float32)


def _frame_set(rng: np.random.Generator, name: str, clean: int, outliers: int) -> FrameSet:
    """A dataset of `clean` frames whose actions its own coefficients explain (with noise), then `outliers`
    frames of garbage actions (what its buffer's padding points at)."""
    size = clean + outliers
    images = rng.integers(0, 256, (size, SIDE, SIDE, 3), dtype=np.uint8)
    alpha = rng.normal(0, 2, size=K)
    actions = np.einsum("k,nkd->nd", alpha, _basis_of_images(images)) + 0.05 * rng.laplace(size=(size, D_A))
    actions[clean:] = GARBAGE * rng.normal(size=(outliers, D_A))
    return FrameSet(
        name=name,
        images=images,
        actions=actions.astype(np.float32),
        prompt_ids=np.zeros(size, np.int32),
        episode_ids=np.zeros(size, np.int32),
        tokens=np.ones((1, 4), np.int32),
        token_mask=np.ones((1, 4), bool),
        instructions=[name],
    )


def _buffer(rng: np.random.Generator, clean: int, outliers: int) -> tuple[np.ndarray, np.ndarray]:
    """A buffer (indices (M,), mask (M,)) of its own number of valid rows, distinct clean frames, whose padding
    points at the outlier frames (as a short dataset's buffer is padded)."""
    valid = int(rng.integers(K + 1, min(clean, M) + 1))
    indices = np.concatenate(
        [rng.choice(clean, size=valid, replace=False), clean + rng.integers(0, outliers, M - valid)]
    )
    return indices.astype(np.int64), np.arange(M) < valid


def _labs(seed: int, datasets: int) -> tuple[list[FrameSet], list[tuple[np.ndarray, np.ndarray]]]:
    """`datasets` FrameSets of their own sizes and coefficients, and a buffer of each."""
    rng = np.random.default_rng(seed)
    frame_sets, buffers = [], []
    for d in range(datasets):
        clean, outliers = int(rng.integers(K + 2, 2 * M)), int(rng.integers(1, 8))
        frame_sets.append(_frame_set(rng, f"lab_{d}", clean, outliers))
        buffers.append(_buffer(rng, clean, outliers))
    return frame_sets, buffers


def _buffer_alone(frames: FrameSet, buffer: tuple[np.ndarray, np.ndarray]) -> Rows:
    """Dataset rows of one buffer computed by hand, frame by frame: what a forward of that dataset alone gives."""
    indices, mask = buffer
    basis = np.concatenate([_basis_of_images(frames.images[i : i + 1]) for i in indices])
    return basis, frames.actions[indices], mask


def _basis_fn(batch: Batch) -> np.ndarray:
    """The stand-in model forward: batch -> basis outputs (B, K, D_A)."""
    return _basis_of_images(np.asarray(batch.images))


def _config(solver: str = "highs", forward_batch: int = 5, buffer_size: int = 16, max_age: int = 4) -> ConfigDict:
    """The tiny config at this file's sizes."""
    config = get_config("mos_vla")
    config.model.head.num_basis, config.model.action_dim = K, D_A
    config.calibration.solver, config.calibration.forward_batch = solver, forward_batch
    config.calibration.buffer_size, config.calibration.max_age = buffer_size, max_age
    config.calibration.warmup_dim_weights_steps = 0
    return config


def _previous(rng: np.random.Generator, datasets: int) -> np.ndarray:
    """A previous table (datasets, K) whose rows all differ."""
    return rng.normal(0, 3, size=(datasets, K)).astype(np.float32)


# ------------------------------------------------------------------------------------------------- 1. table fits


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    datasets=st.integers(2, 6),
    solver=st.sampled_from(["highs", "lstsq"]),
    weighted=st.booleans(),
    data=st.data(),
)
def test_each_row_of_a_table_fit_is_that_dataset_fitted_alone(
    seed: int, datasets: int, solver: str, weighted: bool, data: st.DataObject
) -> None:
    """A fit of all datasets from no previous table, then a partial fit (a random subset, in a random order)
    from a previous table whose rows differ: row d of the table and of its diagnostics is dataset d's rows fitted
    alone, each row not refitted is its own previous row. False if a fit read another dataset's rows or mask
    (every dataset's padding is garbage), or wrote its result into another dataset's row."""
    rng = np.random.default_rng(seed)
    rows = [_rows(rng) for _ in range(datasets)]
    dim_weights = rng.uniform(0.0, 2.0, D_A).astype(np.float32) if weighted else None
    table, diagnostics = fit_table(
        rows.__getitem__, range(datasets), None, datasets, solver=solver, dim_weights=dim_weights
    )
    _check_table(table, diagnostics, {d: _alone(rows[d], None, solver, dim_weights) for d in range(datasets)}, None)

    subset = data.draw(st.permutations(range(datasets)).map(lambda p: p[: max(1, len(p) // 2)]), label="subset")
    previous = _previous(rng, datasets)
    table, diagnostics = fit_table(rows.__getitem__, subset, previous, datasets, solver=solver, dim_weights=dim_weights)
    _check_table(table, diagnostics, {d: _alone(rows[d], previous[d], solver, dim_weights) for d in subset}, previous)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**16), datasets=st.integers(2, 6), data=st.data())
def test_the_solver_sees_each_datasets_own_rows_and_warm_start(seed: int, datasets: int, data: st.DataObject) -> None:
    """What the solver is given for dataset d in a partial fit of several datasets (basis, targets, mask and the
    warm start, the previous table's row) is what it is given when d is fitted alone. The warm start does not
    change a converged fit, so only the solver's input can show "every dataset starts from row 0" (a
    slower, or with few iterations a worse, fit)."""
    rng = np.random.default_rng(seed)
    rows = [_rows(rng) for _ in range(datasets)]
    previous = _previous(rng, datasets)
    subset = data.draw(st.permutations(range(datasets)).map(lambda p: p[: max(1, len(p) - 1)]), label="subset")
    calls: list[dict[str, np.ndarray]] = []
    solve = calibration.solve_coefficients

    def spy(basis: Any, targets: Any, mask: Any, **kwargs: Any) -> Any:
        calls.append({"basis": basis, "targets": targets, "mask": mask, "warm_start": kwargs["warm_start"]})
        return solve(basis, targets, mask, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(calibration, "solve_coefficients", spy)
        fit_table(rows.__getitem__, subset, previous, datasets, solver="highs")
        for d in subset:
            fit_table(lambda _, d=d: rows[d], [0], previous[d : d + 1], 1, solver="highs")
    together, alone = calls[0], calls[1:]
    for i, d in enumerate(subset):
        for key in ("basis", "targets", "mask", "warm_start"):
            np.testing.assert_array_equal(together[key][i], alone[i][key][0], err_msg=f"dataset {d}: {key}")


def test_irls_fits_each_dataset_as_if_alone_from_its_own_warm_start() -> None:
    """The on-device solver ("irls") solves the stacked datasets in one vmapped computation, warm-started from
    the previous table: row d of a partial fit (datasets that differ, previous rows that differ) is dataset d's
    rows fitted alone from its own previous row."""
    rng = np.random.default_rng(7)
    rows = [_rows(rng) for _ in range(4)]
    previous = _previous(rng, 4)
    subset = [3, 0, 2]
    table, diagnostics = fit_table(rows.__getitem__, subset, previous, 4, solver="irls")
    alone = {d: _alone(rows[d], previous[d], "irls") for d in subset}
    for d in subset:  # float32 on the device: batched and alone may round differently
        np.testing.assert_allclose(table[d], alone[d][0], rtol=1e-4, atol=1e-4, err_msg=f"dataset {d}")
        np.testing.assert_allclose(diagnostics["objective"][d], alone[d][1], rtol=1e-4)
    np.testing.assert_array_equal(table[1], previous[1])


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    datasets=st.integers(2, 5),
    forward_batch=st.sampled_from([1, 5, 7, 64]),
    warm=st.booleans(),
)
def test_calibrate_table_forwards_each_datasets_own_buffer(
    seed: int, datasets: int, forward_batch: int, warm: bool
) -> None:
    """The paper's recalibration over datasets of their own sizes, frames and coefficients, each with a buffer of
    its own number of valid rows (padding pointing at outlier frames), forwarded `forward_batch` frames at a time
    (the last batch padded): row d of the table is the fit of dataset d's buffer computed by hand, frame by frame,
    and fitted alone. False if a dataset's rows came from another dataset's frames, indices or mask."""
    frame_sets, buffers = _labs(seed, datasets)
    previous = _previous(np.random.default_rng(seed + 1), datasets) if warm else None
    table, diagnostics = calibrate_table(
        _basis_fn, frame_sets, buffers, solver="highs", batch_size=forward_batch, warm_start=previous
    )
    alone = {
        d: _alone(_buffer_alone(f, b), None if previous is None else previous[d], "highs")
        for d, (f, b) in enumerate(zip(frame_sets, buffers, strict=True))
    }
    _check_table(table, diagnostics, alone, previous)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**16), datasets=st.integers(2, 7), stagger=st.integers(2, 4), group=st.integers(0, 7))
def test_a_staggered_fit_refits_its_group_each_from_its_own_buffer(
    seed: int, datasets: int, stagger: int, group: int
) -> None:
    """A scheduled fit of one stagger group (the host calibrator, as the training loop calls it): each dataset of
    the group gets the fit of its own buffer alone, every other dataset keeps its own previous row. False if the
    group's datasets were fitted from the first one's buffer or written to the wrong rows."""
    stagger = min(stagger, datasets)
    frame_sets, buffers = _labs(seed, datasets)
    previous = _previous(np.random.default_rng(seed + 2), datasets)
    host = HostCalibrator(_config(), lambda state, batch: _basis_fn(batch), frame_sets, buffers)
    subset = stagger_group(datasets, stagger, group)
    table, diagnostics = host.fit(None, previous, 100, subset)
    alone = {d: _alone(_buffer_alone(frame_sets[d], buffers[d]), previous[d], "highs") for d in subset}
    _check_table(table, diagnostics, alone, previous)


def _across_processes(
    processes: int,
    rows_of: Sequence[Callable[[int], Rows]],
    datasets: Sequence[int],
    previous: np.ndarray | None,
    num_datasets: int,
) -> list[tuple[np.ndarray, Diagnostics]]:
    """fit_table_across_processes run as each of `processes` processes would run it, process p reading its rows
    through rows_of[p]: a first pass records what each process contributes to each all-gather, a second pass
    gives every process the gathered arrays of all. Returns each process's (table, diagnostics)."""
    sent: list[list[np.ndarray]] = [[] for _ in range(processes)]

    def run(p: int, gather: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, Diagnostics]:
        runtime = SimpleNamespace(process_count=lambda: processes, process_index=lambda: p)
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(calibration, "jax", runtime)
            patch.setattr(distributed, "allgather", gather)
            return calibration.fit_table_across_processes(rows_of[p], datasets, previous, num_datasets, solver="highs")

    for p in range(processes):

        def record(value: np.ndarray, p: int = p) -> np.ndarray:
            sent[p].append(np.array(value))
            return np.stack([value] * processes)

        run(p, record)

    def replay() -> Callable[[np.ndarray], np.ndarray]:
        """The all-gather of a second pass: its i-th call returns every process's i-th contribution."""
        calls = iter(range(len(sent[0])))

        def gather(value: np.ndarray) -> np.ndarray:
            i = next(calls)
            return np.stack([sent[q][i] for q in range(processes)])

        return gather

    return [run(p, replay()) for p in range(processes)]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**16), processes=st.integers(1, 4), extra=st.integers(0, 4), data=st.data())
def test_a_fit_split_over_processes_gives_each_dataset_its_own_fit(
    seed: int, processes: int, extra: int, data: st.DataObject
) -> None:
    """The multi-host fit, simulated: process p holds the frames and buffers only of its datasets (d % P == p;
    the others are absent, None) and solves them; after the all-gathers every process holds the same table, in
    which row d is dataset d's buffer fitted alone (a partial fit: rows not refitted keep their own previous
    row). Every process reads the same number of rows (one SPMD forward each). False if a gathered fit landed
    in another dataset's row, or a process read a dataset it does not hold (its buffer is absent there)."""
    num_datasets = processes + extra
    frame_sets, buffers = _labs(seed, num_datasets)
    partial = data.draw(st.booleans(), label="partial")
    datasets = (
        data.draw(st.permutations(range(num_datasets)).map(lambda p: sorted(p[: max(1, len(p) // 2)])), label="subset")
        if partial
        else list(range(num_datasets))
    )
    previous = _previous(np.random.default_rng(seed + 3), num_datasets) if partial else None
    reads: list[list[int]] = [[] for _ in range(processes)]

    def rows_of_process(p: int) -> Callable[[int], Rows]:
        own = [f if d % processes == p else None for d, f in enumerate(frame_sets)]
        own_buffers = [b if d % processes == p else None for d, b in enumerate(buffers)]
        rows = buffer_rows(_basis_fn, own, own_buffers, 5)

        def read(d: int) -> Rows:
            reads[p].append(d)
            return rows(d)

        return read

    results = _across_processes(
        processes, [rows_of_process(p) for p in range(processes)], datasets, previous, num_datasets
    )
    alone = {
        d: _alone(_buffer_alone(frame_sets[d], buffers[d]), None if previous is None else previous[d], "highs")
        for d in datasets
    }
    for table, diagnostics in results:
        _check_table(table, diagnostics, alone, previous)
    assert len({len(r) for r in reads}) == 1, reads


# ------------------------------------------------------------------------------------------- 2. recent pairs


def _mixed_step(
    rng: np.random.Generator, datasets: int, size: int, alphas: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One train step's outputs over a mixed batch: basis (size, K, D_A), actions (size, D_A) that dataset
    ids[r]'s own coefficients explain, ids (size,) (a dataset may have no row); a few rows have a non-finite
    basis (a diverged step's)."""
    ids = rng.integers(0, datasets, size)
    basis = rng.normal(size=(size, K, D_A)).astype(np.float32)
    actions = np.einsum("bk,bkd->bd", alphas[ids], basis) + 0.01 * rng.laplace(size=(size, D_A))
    basis[rng.random(size) < 0.05, 0, 0] = np.nan
    return basis, actions.astype(np.float32), ids


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    datasets=st.integers(2, 5),
    capacity=st.integers(1, 12),
    max_age=st.integers(1, 6),
    steps=st.integers(1, 12),
    size=st.integers(1, 16),
    flush_after=st.integers(1, 5),
)
def test_each_datasets_recent_pairs_are_those_it_would_keep_alone(
    seed: int, datasets: int, capacity: int, max_age: int, steps: int, size: int, flush_after: int
) -> None:
    """Rings fed mixed batches (rows of every dataset interleaved, some datasets missing from some steps): dataset
    d's ring (basis, actions, steps) and the rows a fit reads from it are exactly those of a ring that was fed
    only dataset d's rows of the same steps. False if a dataset's pairs were stored under, or read from, another
    dataset's ring, or its basis paired with another row's action."""
    rng = np.random.default_rng(seed)
    alphas = rng.normal(size=(datasets, K))
    mixed = RecentPairs(datasets, capacity, K, D_A, max_age, flush_after=flush_after)
    alone = [RecentPairs(1, capacity, K, D_A, max_age, flush_after=flush_after) for _ in range(datasets)]
    for step in range(steps):
        basis, actions, ids = _mixed_step(rng, datasets, size, alphas)
        mixed.add(step, basis, actions, ids)
        for d in range(datasets):
            mine = ids == d
            alone[d].add(step, basis[mine], actions[mine], np.zeros(int(mine.sum()), int))
    for t in (steps, steps + max_age // 2):
        counts = mixed.count(t)  # reads the waiting steps into the rings, as `rows` does
        for d in range(datasets):
            alone[d].flush()
            np.testing.assert_array_equal(mixed.basis[d], alone[d].basis[0])
            np.testing.assert_array_equal(mixed.actions[d], alone[d].actions[0])
            np.testing.assert_array_equal(mixed.steps[d], alone[d].steps[0])
            for got, want in zip(mixed.rows(d, t), alone[d].rows(0, t), strict=True):
                np.testing.assert_array_equal(got, want)
            assert counts[d] == alone[d].count(t)[0]


KINDS = ("many", "few", "none")  # a dataset's rows per train step: 1 to 3; one every third step; none


def _rows_per_step(rng: np.random.Generator, kind: str, step: int) -> int:
    """How many rows of a dataset of `kind` (KINDS) train step `step`'s batch holds: over the 4 young steps of a
    fit at step 10, "many" has 4 to 12 pairs (a fit needs 4), "few" has 2, "none" none."""
    if kind == "many":
        return int(rng.integers(1, 4))
    return int(kind == "few" and step % 3 == 0)


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    kinds=st.lists(st.sampled_from(KINDS), max_size=3).map(lambda k: ["many", "many", "few", *k]),
    stagger=st.integers(1, 3),
    group=st.integers(0, 5),
    data=st.data(),
)
def test_a_recent_fit_gives_each_dataset_the_fit_of_its_own_pairs_or_buffer(
    seed: int, kinds: list[str], stagger: int, group: int, data: st.DataObject
) -> None:
    """The "recent" calibrator over datasets that differ, some of which collected enough young pairs ("many":
    fitted on them) and some not ("few", "none": fitted on their fixed buffers), their rows interleaved in every
    step's batch: in a fit of all datasets (two or more ready, one or more short), a staggered fit of one group
    and a first fit (no previous table: every dataset on its buffer), each refitted row and its diagnostics is
    that dataset's own pairs (a ring fed only its rows) or own buffer fitted alone, and the rows not refitted
    keep their own previous rows. The pairs' coefficients differ from the buffers', so a dataset fitted on the
    wrong kind of sample, or on another dataset's, shows."""
    kinds = data.draw(st.permutations(kinds), label="kinds")
    datasets, steps = len(kinds), 10
    stagger = min(stagger, datasets)
    rng = np.random.default_rng(seed)
    frame_sets, buffers = _labs(seed, datasets)
    config = _config(buffer_size=16, max_age=4)  # a dataset needs 16 // 4 = 4 young pairs: "many" has them
    host = HostCalibrator(config, lambda state, batch: _basis_fn(batch), frame_sets, buffers)
    recent = RecentCalibrator(config, host, datasets)
    alone = [RecentPairs(1, 16, K, D_A, 4) for _ in range(datasets)]
    alphas = rng.normal(0, 2, size=(datasets, K))
    for step in range(steps):
        counts = [_rows_per_step(rng, kind, step) for kind in kinds]
        ids = rng.permutation(np.repeat(np.arange(datasets), counts))
        basis = rng.normal(size=(len(ids), K, D_A)).astype(np.float32)
        noise = 0.01 * rng.laplace(size=(len(ids), D_A))
        actions = (np.einsum("bk,bkd->bd", alphas[ids], basis) + noise).astype(np.float32)
        recent.pairs.add(step, basis, actions, ids)
        for d in range(datasets):
            alone[d].add(step, basis[ids == d], actions[ids == d], np.zeros(int((ids == d).sum()), int))

    def expected(subset: Sequence[int], previous: np.ndarray | None) -> dict[int, tuple]:
        fits = {}
        for d in subset:
            start = None if previous is None else previous[d]
            if previous is not None and alone[d].count(steps)[0] >= recent.min_pairs:
                fits[d] = _alone(alone[d].rows(0, steps), start, "highs")
            else:
                fits[d] = _alone(_buffer_alone(frame_sets[d], buffers[d]), start, "highs")
        return fits

    previous = _previous(rng, datasets)
    for subset in (list(range(datasets)), stagger_group(datasets, stagger, group)):
        table, diagnostics = recent.fit(None, previous, steps, subset)
        _check_table(table, diagnostics, expected(subset, previous), previous)
    table, diagnostics = recent.fit(None, None, steps, range(datasets))
    _check_table(table, diagnostics, expected(range(datasets), None), None)


# ------------------------------------------------------------------------------------------- 3. dataset weights


def _numbered_frames(name: str, size: int, dataset: int) -> FrameSet:
    """A dataset of `size` frames whose action row is (dataset, frame index, 0): a sampled row names its frame."""
    actions = np.zeros((size, 3), np.float32)
    actions[:, 0], actions[:, 1] = dataset, np.arange(size)
    return FrameSet(
        name=name,
        images=np.zeros((size, 1, 1, 3), np.uint8),
        actions=actions,
        prompt_ids=np.zeros(size, np.int32),
        episode_ids=np.zeros(size, np.int32),
        tokens=np.ones((1, 2), np.int32),
        token_mask=np.ones((1, 2), bool),
        instructions=[name],
    )


def _check_rates(dataset_ids: np.ndarray, weights: Sequence[float], sizes: Sequence[int]) -> None:
    """The share of draws of each dataset is p_d = w_d n_d / sum_j w_j n_j within 5 binomial standard errors
    (a false alarm in about one of 1.7 million checks); a dataset of weight 0 is never drawn."""
    mass = np.asarray(weights, float) * np.asarray(sizes, float)
    p = mass / mass.sum()
    n = len(dataset_ids)
    counts = np.bincount(dataset_ids, minlength=len(p))
    for d, (count, p_d) in enumerate(zip(counts, p, strict=True)):
        if p_d == 0:
            assert count == 0, f"dataset {d} of weight 0 drawn {count} times"
            continue
        sigma = np.sqrt(n * p_d * (1 - p_d))
        assert abs(count - n * p_d) <= 5 * sigma + 1e-9, (
            f"dataset {d}: {count} of {n} draws, expected {n * p_d:.1f} +- {sigma:.1f}"
        )


@settings(max_examples=6, deadline=None)
@given(
    weights=st.lists(st.sampled_from([0.0, 0.5, 1.0, 2.5, 4.0]), min_size=2, max_size=4).filter(lambda w: max(w) > 0),
    sizes_seed=st.integers(0, 2**16),
    seed=st.integers(0, 2**16),
)
def test_the_mixture_samples_each_dataset_at_weight_times_size(
    weights: list[float], sizes_seed: int, seed: int
) -> None:
    """The in-memory mixture over datasets of different weights and sizes, 40,000 draws: dataset d makes up
    w_d n_d / sum_j w_j n_j of the draws (5 standard errors, see _check_rates), and each of its frames is drawn
    n w_d / sum_j w_j n_j times (6 standard errors, a false alarm in one of 500 million: a few hundred frames
    are checked), every row carrying its
    own dataset's frame. False if the sampler ignored the weights or the sizes, mixed them up between datasets,
    or drew dataset d's frames from another dataset's range."""
    sizes = np.random.default_rng(sizes_seed).integers(5, 60, len(weights)).tolist()
    frame_sets = [_numbered_frames(f"lab_{d}", n, d) for d, n in enumerate(sizes)]
    sampler = MixtureSampler(frame_sets, weights, batch_size=500, seed=seed)
    batches = [sampler.batch(step) for step in range(80)]
    ids = np.concatenate([b.dataset_id for b in batches])
    actions = np.concatenate([b.actions for b in batches])
    np.testing.assert_array_equal(actions[:, 0], ids)  # each row is a frame of its own dataset
    _check_rates(ids, weights, sizes)
    total = float(np.dot(weights, sizes))
    for d, (w, size) in enumerate(zip(weights, sizes, strict=True)):
        frames = np.bincount(actions[ids == d, 1].astype(int), minlength=size)
        assert len(frames) == size
        p = w / total
        sigma = np.sqrt(len(ids) * p * (1 - p))
        assert np.all(np.abs(frames - len(ids) * p) <= 6 * sigma + 1e-9), (d, frames, len(ids) * p)


def test_the_in_memory_source_weighs_each_dataset_by_its_own_config_weight(monkeypatch: pytest.MonkeyPatch) -> None:
    """The training source's mixture over the eight training labs, each given its own weight in
    config.data.datasets and its own size: the sampling probabilities are w_d n_d / sum_j w_j n_j by name, and
    40,000 sampled frames follow them (5 standard errors). False if a lab got another lab's weight (they are
    all 1 in the shipped configs, so nothing else would notice)."""
    config = get_config("mos_vla")
    names = dataset_names(config.data, held_out=False)
    weights = [0.5, 3.0, 1.0, 0.0, 2.0, 1.5, 4.0, 0.25][: len(names)]
    sizes = [40, 12, 25, 30, 8, 50, 20, 33][: len(names)]
    for name, weight in zip(names, weights, strict=True):
        config.data.datasets[name].weight = weight
    config.data.augment = False
    config.train.batch_size = 500
    frames = {name: _numbered_frames(name, n, d) for d, (name, n) in enumerate(zip(names, sizes, strict=True))}
    monkeypatch.setattr(data_source, "dataset_statistics_for", lambda config, names: {})
    monkeypatch.setattr(data_source, "load_split", lambda config, names, split, statistics: [frames[n] for n in names])
    source = data_source.InMemoryData(config, names)
    mass = np.asarray(weights) * np.asarray(sizes)
    np.testing.assert_allclose(source.sampler.probabilities, mass / mass.sum(), rtol=1e-12)
    batches = [source.batch(step) for step in range(80)]
    ids = np.concatenate([b.dataset_id for b in batches])
    np.testing.assert_array_equal(np.concatenate([b.actions[:, 0] for b in batches]), ids)
    _check_rates(ids, weights, sizes)


def test_the_stream_samples_each_dataset_at_weight_times_size(tmp_path: Path) -> None:
    """The streaming mixture (the Open X-Embodiment path, whose mixtures do weigh datasets differently) over
    three small RLDS datasets of different sizes, each with its own weight in the run config: its probabilities
    are w_d n_d / sum_j w_j n_j, and 6,000 streamed frames follow them (5 standard errors). False if the stream
    sampled the datasets uniformly or by size alone, or a dataset got another's weight."""
    from mosvla_jax.data.pipeline.batches import build_mixture
    from mosvla_jax.data.pipeline.config import PipelineConfig
    from tests.data.pipeline.small_rlds import episode, write_dataset

    names, weights, lengths = ["lab_mix_a", "lab_mix_b", "lab_mix_c"], [4.0, 0.5, 1.0], [[6], [10, 14], [5, 5, 7]]
    for d, (name, episodes) in enumerate(zip(names, lengths, strict=True)):
        splits = {
            "train": [
                episode(np.full((t, 7), 0.1 * d, np.float32), f"task {d}", image_side=4, seed=10 * d + e)
                for e, t in enumerate(episodes)
            ]
        }
        write_dataset(tmp_path, name, splits, image_shape=(4, 4, 3))
    config = get_config("mos_vla")
    config.data.datasets = ConfigDict({n: {"weight": w} for n, w in zip(names, weights, strict=True)})
    config.data.data_dir, config.data.augment, config.data.shuffle_buffer = str(tmp_path), False, 64
    config.model.image_size, config.train.batch_size = 4, 200
    cfg = dataclasses.replace(PipelineConfig.from_config(config, names), statistics_cache=str(tmp_path / "cache"))
    mixture = build_mixture(cfg, progress=False)
    sizes = [sum(t) for t in lengths]
    assert [mixture.statistics[n]["num_transitions"] for n in names] == sizes
    mass = np.asarray(weights) * np.asarray(sizes)
    np.testing.assert_allclose(mixture.probabilities, mass / mass.sum(), rtol=1e-12)
    ids = np.concatenate([b["dataset_id"] for b in mixture.dataset.take(30).as_numpy_iterator()])
    assert len(ids) == 6000
    _check_rates(ids.astype(int), weights, sizes)


@pytest.mark.parametrize("solver", ["highs", "irls"])
def test_a_solver_error_names_the_table_row_of_a_partial_fit(solver: str) -> None:
    """A partial (staggered or recent) fit hands the solver a subset of the table's rows, which it numbers
    0..n-1: its errors once named "dataset 1" for the table's row 5. They name the table row."""
    rng = np.random.default_rng(3)
    table = {d: _rows(rng) for d in range(6)}
    basis, targets, mask = table[5]
    table[5] = (basis, targets, np.zeros_like(mask))  # dataset 5's buffer selects no sample
    previous = rng.normal(size=(6, K)).astype(np.float32)
    with pytest.raises(InvalidInputError, match=r"dataset 5\b") as raised:
        fit_table(table.__getitem__, [2, 5], previous, 6, solver=solver)
    assert "dataset 1" not in str(raised.value)
    basis, targets, mask = table[4]
    basis = basis.copy()
    basis[0, 0, 0] = np.nan
    table[4] = (basis, targets, mask)
    with pytest.raises(InvalidInputError, match=r"dataset 4\b") as raised:
        fit_table(table.__getitem__, [1, 4], previous, 6, solver=solver)
    assert "dataset 1 " not in str(raised.value)
