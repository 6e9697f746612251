"""benchmarks/calibration_schemes.py without its training runs: every scheme is a valid config that differs
from the reference only under `calibration.`, the L1 summary reads the right rows, and the table and plot are
written for a result of the schema issue 15 asks for."""

from __future__ import annotations

import pytest

from benchmarks import calibration_schemes as bench
from mosvla_jax.evaluation.l1_table import ResultRow
from mosvla_jax.training.config_changes import COMPATIBLE, config_differences
from mosvla_jax.training.config_checks import validate_config


@pytest.mark.parametrize("name", list(bench.SCHEMES))
def test_every_scheme_is_a_valid_config_that_may_resume_the_shared_warm_up(name, tmp_path):
    config = bench.scheme_config(bench.SCHEMES[name], tmp_path / name, seed=0)
    validate_config(config)
    warmup = bench.scheme_config(bench.PAPER, tmp_path / "warmup", seed=0)
    warmup.train.steps = warmup.calibration.one_hot_warmup_steps
    changed = config_differences(warmup.to_json(), config)
    assert all(field.startswith("calibration.") or field == "train.steps" for field in changed), changed
    assert all(field in COMPATIBLE for field in changed), changed  # train.allow_config_change accepts them
    assert name in bench.SCHEME_NOTES


def _row(dataset: str, held_out: bool, calibration: str, l1: float, fit: str = "lad_span") -> ResultRow:
    return ResultRow(dataset, held_out, "mos_vla", calibration, 512, l1, fit=fit)


def test_lab_means_average_the_reported_fit_over_the_right_labs():
    rows = [
        _row("lab_a", False, "samples512", 0.1),
        _row("lab_b", False, "samples512", 0.3),
        _row("lab_a", False, "one_shot", 9.0),  # a training lab's one-shot row is not a held-out figure
        _row("held_a", True, "samples512", 0.2),
        _row("held_a", True, "one_shot", 0.4),
        _row("held_b", True, "one_shot", 0.6),
        _row("held_b", True, "samples512", 0.4),
        _row("held_b", True, "one_shot", 7.0, fit="lad"),  # an ablation fit
    ]
    means = bench.lab_means(rows, "lad_span")
    assert means == pytest.approx({"train_l1_512": 0.2, "heldout_l1_512": 0.3, "heldout_l1_one_shot": 0.5})
    with pytest.raises(ValueError, match="no samples512 rows"):
        bench.lab_means(rows, "lstsq")


def test_table_and_plot_of_a_result(tmp_path, capsys):
    def row(share: float, l1: float) -> dict:
        return {
            "calibration_share": share,
            "run_calibration_share": share / 4,
            "train_l1_512": l1,
            "heldout_l1_512": l1,
            "heldout_l1_one_shot": l1 * 1.2,
            "wall_seconds": 100.0,
        }

    schemes = {"paper": row(0.4, 0.10), "recent": row(0.08, 0.102)}
    bench.print_table(schemes)
    printed = capsys.readouterr().out
    assert "recent" in printed
    assert "+2.0%" in printed  # each L1 against the paper's
    bench.plot(schemes, tmp_path / "calibration.png")
    assert (tmp_path / "calibration.png").stat().st_size > 10_000
