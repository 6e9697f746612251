"""Evaluation maths on a known basis: the fits recover a true alpha, val L1 and the table's mean rows are the
hand values, and the baseline's row is its own prediction's L1 (a broken baseline cannot make ranking easier)."""

from __future__ import annotations

import numpy as np
import pytest

from mosvla_jax.evaluation.l1_table import LabBasis, ResultRow
from mosvla_jax.evaluation.report import markdown_table
from mosvla_jax.skills.fits import fit_alpha, unexplained_share

RNG = np.random.default_rng(5)
BASIS = RNG.normal(size=(60, 3, 2)).astype(np.float32)  # n = 60 samples, k = 3, d_a = 2
TRUE_ALPHA = np.array([0.5, -2.0, 1.0], np.float32)
TARGETS = np.einsum("k,nkd->nd", TRUE_ALPHA, BASIS)
TABLE = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)


def test_least_squares_is_the_ridge_formula():
    """lstsq is ridge least squares, (G^T G / m + 1e-3 I)^-1 G^T y / m over samples and action dims."""
    gram = np.einsum("nkd,njd->kj", BASIS, BASIS) / 60
    expected = np.linalg.solve(gram + 1e-3 * np.eye(3), np.einsum("nkd,nd->k", BASIS, TARGETS) / 60)
    alpha, _ = fit_alpha(BASIS, TARGETS, np.ones(60, bool), "lstsq", TABLE, 0.0, "highs")
    np.testing.assert_allclose(alpha, expected, rtol=1e-4, atol=1e-5)
    assert np.abs(alpha - TRUE_ALPHA).max() < 1e-2


@pytest.mark.parametrize("fit", ["lad", "lad_prior"])
def test_an_exact_target_is_recovered(fit):
    weight = 1e-3 if fit == "lad_prior" else 0.0  # a light pull leaves the exact fit optimal
    alpha, residual = fit_alpha(BASIS, TARGETS, np.ones(60, bool), fit, TABLE, weight, "highs")
    np.testing.assert_allclose(alpha, TRUE_ALPHA, atol=1e-4)
    assert residual < 1e-4
    assert unexplained_share(BASIS, TARGETS, np.ones(60, bool), alpha) < 1e-4


def test_lad_ignores_outliers_that_least_squares_follows():
    noisy = TARGETS.copy()
    noisy[:5] += 40.0  # five gross outliers out of 60
    lad, _ = fit_alpha(BASIS, noisy, np.ones(60, bool), "lad", TABLE, 0.0, "highs")
    squares, _ = fit_alpha(BASIS, noisy, np.ones(60, bool), "lstsq", TABLE, 0.0, "highs")
    np.testing.assert_allclose(lad, TRUE_ALPHA, atol=1e-3)
    assert np.abs(squares - TRUE_ALPHA).max() > 0.1


def test_masked_rows_do_not_count():
    broken = TARGETS.copy()
    broken[40:] = 99.0
    mask = np.arange(60) < 40
    alpha, _ = fit_alpha(BASIS, broken, mask, "lad", TABLE, 0.0, "highs")
    np.testing.assert_allclose(alpha, TRUE_ALPHA, atol=1e-4)


def test_val_l1_by_hand_and_per_task():
    val_basis = np.array([[[1.0, 0.0], [0.0, 1.0]], [[2.0, 2.0], [0.0, 0.0]], [[0.0, 1.0], [1.0, 0.0]]])
    val_actions = np.array([[1.0, 1.0], [0.0, 0.0], [3.0, 0.0]])
    lab = LabBasis(
        name="lab_a",
        train_episode_ids=np.zeros(0, np.int32),
        train_tasks=[],
        train_rows=np.zeros(0, np.int64),
        train_basis=np.zeros((0, 2, 2)),
        train_actions=np.zeros((0, 2)),
        val_basis=val_basis,
        val_actions=val_actions,
        val_tasks=np.array(["pick", "touch", "pick"]),
    )
    alpha = np.array([1.0, 2.0])
    # predictions (1, 2), (2, 2), (2, 1); errors |0|+|1|, |2|+|2|, |1|+|1| -> mean 7 / 6
    assert lab.val_l1(alpha) == pytest.approx(7 / 6)
    assert lab.val_l1(alpha, "pick") == pytest.approx(3 / 4)
    assert lab.val_l1(alpha, "touch") == pytest.approx(2.0)


def test_the_mean_rows_average_training_and_held_out_labs_apart():
    def row(name, held_out, method, calibration, l1, fit):
        return ResultRow(
            dataset=name, held_out=held_out, method=method, calibration=calibration, num_calib=1, l1=l1, fit=fit
        )

    rows = [
        row("lab_a", False, "mos_vla", "one_shot", 0.1, "lad"),
        row("lab_b", False, "mos_vla", "one_shot", 0.3, "lad"),
        row("held", True, "mos_vla", "one_shot", 0.5, "lad"),
        row("lab_a", False, "baseline", "none", 0.4, "none"),
        row("lab_b", False, "baseline", "none", 0.6, "none"),
        row("held", True, "baseline", "none", 0.9, "none"),
    ]
    lines = markdown_table(rows).splitlines()
    assert lines[0].startswith("| dataset | held out | mos_vla (one_shot) | baseline |")
    assert "| **mean (training labs)** | | 0.2000 | 0.5000 |" in lines[-2]
    assert "| **mean (held-out labs)** | | 0.5000 | 0.9000 |" in lines[-1]


def test_the_baseline_row_scores_its_own_head_by_hand():
    """The baseline (k = 1, alpha = [1]) is scored on its head's own output: a broken baseline score would make
    the ranking test (test_eval.py) easier to pass, so its formula is pinned here."""
    from types import SimpleNamespace

    from mosvla_jax.evaluation.l1_table import baseline_row

    head = np.array([[[0.5, 1.0]], [[2.0, -1.0]]])  # (V = 2, k = 1, d_a = 2)
    actions = np.array([[0.0, 1.0], [1.0, 1.0]])
    lab = LabBasis(
        name="lab_a",
        train_episode_ids=np.zeros(0, np.int32),
        train_tasks=[],
        train_rows=np.zeros(0, np.int64),
        train_basis=np.zeros((0, 1, 2)),
        train_actions=np.zeros((0, 2)),
        val_basis=head,
        val_actions=actions,
        val_tasks=np.array(["pick", "pick"]),
    )
    run = SimpleNamespace(coefficients=np.ones((8, 1), np.float32), method="baseline")
    row = baseline_row(run, "lab_a", False, lab)
    assert row.l1 == pytest.approx((0.5 + 0.0 + 1.0 + 2.0) / 4)  # errors |0.5|, |0|, |1|, |-2|
    assert (row.calibration, row.fit, row.num_calib) == ("none", "none", 0)


def test_span_prior_fit_stays_in_the_span_and_is_pulled_to_its_centre():
    """lad_span_prior: alpha in the table's affine span {(1 - t, t, 0)}, at lad_span's optimum under a light pull
    and at the table's mean (0.5, 0.5, 0) under a heavy one."""
    mask = np.ones(60, bool)
    span, _ = fit_alpha(BASIS, TARGETS, mask, "lad_span", TABLE, 0.0, "highs")
    for weight in (1e-4, 1e4):
        alpha, _ = fit_alpha(BASIS, TARGETS, mask, "lad_span_prior", TABLE, weight, "highs")
        assert alpha[2] == pytest.approx(0.0, abs=1e-6)
        assert alpha[0] + alpha[1] == pytest.approx(1.0, abs=1e-5)
        np.testing.assert_allclose(alpha, span if weight < 1 else [0.5, 0.5, 0.0], atol=1e-3)
    assert np.abs(span - [0.5, 0.5, 0.0]).max() > 0.1  # the pull moved it
