"""The cheaper calibration schemes' parts: staggered groups, partial refits, the schedule that picks them, and
the "recent" calibrator's choice between recent pairs and the fixed buffers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from configs.tiny import get_config
from mosvla_jax.training.calibration import fit_table
from mosvla_jax.training.calibrators import CoefficientTable, RecentCalibrator, stagger_group

K, D_A, M = 4, 3, 40


@settings(max_examples=60, deadline=None)
@given(datasets=st.integers(1, 40), stagger=st.integers(1, 8), processes=st.integers(1, 4), start=st.integers(0, 9))
def test_stagger_groups_cover_every_dataset_once_and_share_work_evenly(datasets, stagger, processes, start):
    stagger = min(stagger, datasets)
    groups = [stagger_group(datasets, stagger, start + g) for g in range(stagger)]
    assert sorted(d for group in groups for d in group) == list(range(datasets))  # a cycle refits each once
    assert all(groups)  # no fit of the cycle is empty
    for group in groups:  # processes host d % processes: their shares of a fit differ by one at most
        shares = [sum(1 for d in group if d % processes == p) for p in range(processes)]
        assert max(shares) - min(shares) <= 1
    assert stagger_group(datasets, stagger, start) == stagger_group(datasets, stagger, start + stagger)


def _rows(seed: int, datasets: int) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per dataset: a random basis (M, K, D_A), targets it explains with noise, and a mask with a few holes."""
    rng = np.random.default_rng(seed)
    out = {}
    for d in range(datasets):
        basis = rng.normal(size=(M, K, D_A)).astype(np.float32)
        alpha = rng.normal(size=K).astype(np.float32)
        targets = np.einsum("k,mkd->md", alpha, basis) + 0.01 * rng.normal(size=(M, D_A)).astype(np.float32)
        mask = rng.random(M) > 0.1
        out[d] = (basis, targets.astype(np.float32), mask)
    return out


def test_a_partial_refit_changes_only_its_rows_and_equals_the_full_fit_there():
    rows = _rows(0, 5)
    full, full_diagnostics = fit_table(rows.__getitem__, range(5), None, 5, solver="highs")
    previous = np.arange(5 * K, dtype=np.float32).reshape(5, K)
    partial, diagnostics = fit_table(rows.__getitem__, [1, 3], previous, 5, solver="highs")
    np.testing.assert_array_equal(partial[[0, 2, 4]], previous[[0, 2, 4]])
    np.testing.assert_allclose(partial[[1, 3]], full[[1, 3]], rtol=1e-6)
    assert np.isnan(diagnostics["objective"][[0, 2, 4]]).all()
    np.testing.assert_allclose(diagnostics["objective"][[1, 3]], full_diagnostics["objective"][[1, 3]], rtol=1e-6)
    with pytest.raises(ValueError, match="needs the previous table"):
        fit_table(rows.__getitem__, [1, 3], None, 5, solver="highs")


class Recorder:
    """A calibrator that records which datasets each fit refits, and writes step + 1 into their rows."""

    def __init__(self):
        self.fits: list[tuple[int, list[int], bool]] = []

    def fit(self, state, previous, step, datasets):
        self.fits.append((step, list(datasets), previous is not None))
        table = np.zeros((8, 16), np.float32) if previous is None else previous.copy()
        table[datasets] = step + 1
        return table, {"objective": np.zeros(8), "relative_residual": np.zeros(8)}


def _config(stagger: int):
    config = get_config("mos_vla")
    config.calibration.every, config.calibration.stagger = 4, stagger
    config.calibration.one_hot_warmup_steps = 6
    return config


def test_the_schedule_refits_all_after_the_warm_up_then_one_group_per_fit():
    recorder = Recorder()
    table = CoefficientTable(_config(stagger=4), recorder, 8, restored=None)
    for step in range(20):
        table.before_step(None, step)
    assert recorder.fits == [
        (6, list(range(8)), False),  # the first fit after the one-hot warm-up: every dataset, cold
        (8, [4, 5], True),  # step 8 is fit number 2 of every-4: group 2 % 4
        (12, [6, 7], True),
        (16, [0, 1], True),
    ]
    table.final_refit(None, 20)  # the end of a run: every dataset, so the saved table fits the saved parameters
    assert recorder.fits[-1] == (20, list(range(8)), True)


def test_a_resumed_run_picks_the_same_groups_as_the_uninterrupted_one():
    whole, resumed = Recorder(), Recorder()
    table = CoefficientTable(_config(stagger=4), whole, 8, restored=None)
    for step in range(30):
        table.before_step(None, step)
        if step == 13:
            saved = table.values.copy()
    table_b = CoefficientTable(_config(stagger=4), resumed, 8, restored=saved)
    for step in range(14, 30):
        table_b.before_step(None, step)
    assert [f for f in whole.fits if f[0] >= 14] == resumed.fits
    np.testing.assert_array_equal(table.values, table_b.values)


class BufferStub:
    """Stands for the buffers' calibrator: fits from the fixed buffers (`fit`) or from given rows (`fit_rows`),
    recording which datasets went which way; the rows come from `_rows`."""

    def __init__(self):
        self.buffer_fits, self.row_fits = [], []
        self.rows = _rows(1, 4)

    def fit(self, state, previous, step, datasets):
        self.buffer_fits.append(list(datasets))
        return fit_table(self.rows.__getitem__, datasets, previous, 4, solver="highs")

    def fit_rows(self, rows_of, previous, step, datasets):
        self.row_fits.append(list(datasets))
        return fit_table(rows_of, datasets, previous, 4, solver="highs")


def test_recent_fits_datasets_with_enough_young_pairs_on_them_and_the_others_on_their_buffers():
    config = get_config("mos_vla")
    config.model.head.num_basis, config.model.action_dim = K, D_A
    config.calibration.buffer_size, config.calibration.max_age = 16, 10  # a dataset needs 16 // 4 = 4 pairs
    stub = BufferStub()
    recent = RecentCalibrator(config, stub, 4)  # type: ignore[arg-type]
    table, _ = recent.fit(None, None, 0, range(4))  # nothing collected yet: all on the buffers
    assert stub.buffer_fits == [[0, 1, 2, 3]]
    assert stub.row_fits == []

    rng = np.random.default_rng(3)
    alpha = rng.normal(size=K).astype(np.float32)
    for step in range(10):  # datasets 0 and 2 get 2 pairs per step, 1 gets one pair at step 9 only
        ids = np.array([0, 0, 2, 2] + ([1] if step == 9 else []))
        basis = rng.normal(size=(len(ids), K, D_A)).astype(np.float32)
        recent.pairs.add(step, basis, np.einsum("k,bkd->bd", alpha, basis), ids)
    table, diagnostics = recent.fit(None, table, 10, [0, 1, 2, 3])
    assert stub.buffer_fits[-1] == [1, 3]
    assert stub.row_fits == [[0, 2]]
    np.testing.assert_allclose(table[[0, 2]], np.stack([alpha, alpha]), atol=1e-4)  # the pairs' exact fit
    assert np.isfinite(diagnostics["objective"]).all()  # both kinds of fit report their rows


def test_the_final_refit_of_recent_forwards_the_buffers_whatever_the_pairs():
    config = get_config("mos_vla")
    config.model.head.num_basis, config.model.action_dim = K, D_A
    config.calibration.buffer_size, config.calibration.max_age = 16, 10
    stub = BufferStub()
    recent = RecentCalibrator(config, stub, 4)  # type: ignore[arg-type]
    rng = np.random.default_rng(4)
    for step in range(10):  # every dataset has plenty of recent pairs
        ids = np.repeat(np.arange(4), 4)
        basis = rng.normal(size=(len(ids), K, D_A)).astype(np.float32)
        recent.pairs.add(step, basis, rng.normal(size=(len(ids), D_A)).astype(np.float32), ids)
    config.calibration.one_hot_warmup_steps, config.calibration.stagger = 0, 1
    table = CoefficientTable(config, recent, 4, restored=np.zeros((4, K), np.float32))
    table.before_step(None, 16)  # a scheduled fit reads the pairs ...
    assert stub.row_fits == [[0, 1, 2, 3]]
    assert stub.buffer_fits == []
    table.final_refit(None, 20)  # ... the end of the run fits the final parameters' buffers
    assert stub.buffer_fits == [[0, 1, 2, 3]]
