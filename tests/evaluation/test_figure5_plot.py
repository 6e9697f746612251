"""The Figure 5 plot (evaluation.report.bar_chart): datasets by mixture weight then the unseen ones, OpenVLA's
rows a bar of their own, and never taken for the baseline's line in the calibration plot."""

from __future__ import annotations

from pathlib import Path

from mosvla_jax.evaluation.l1_table import ResultRow
from mosvla_jax.evaluation.report import bar_chart, figure5_order, markdown_table

WEIGHTS = {"kuka": 0.83, "bridge_orig": 1.0, "taco_play": 2.0, "fractal20220817_data": 0.54, "unseen_a": 0.0}


def _rows() -> list[ResultRow]:
    rows = []
    for name in WEIGHTS:
        held = name.startswith("unseen")
        for method, calibration, l1 in (("mos_vla", "samples512", 0.1), ("mos_vla", "one_shot", 0.2)):
            rows.append(ResultRow(name, held, method, calibration, 512, l1, fit="lad", run=method))
        rows.append(ResultRow(name, held, "openvla", "none", 0, 0.3, run="openvla"))
        if not held:
            rows.append(ResultRow(name, held, "baseline", "none", 0, 0.4, run="baseline"))
    return rows


def test_datasets_are_ordered_by_mixture_weight_then_unseen() -> None:
    assert figure5_order(_rows(), WEIGHTS) == ["taco_play", "bridge_orig", "kuka", "fractal20220817_data", "unseen_a"]
    assert figure5_order(_rows()) == ["bridge_orig", "fractal20220817_data", "kuka", "taco_play", "unseen_a"]


def test_the_plot_and_table_have_a_column_per_method(tmp_path: Path) -> None:
    bar_chart(_rows(), tmp_path / "results.png", WEIGHTS)
    assert (tmp_path / "results.png").stat().st_size > 10_000
    header = markdown_table(_rows()).splitlines()[0]
    assert header.startswith("| dataset | held out | mos_vla (samples512) | mos_vla (one_shot) | openvla | baseline |")
    unseen = next(line for line in markdown_table(_rows()).splitlines() if line.startswith("| unseen_a"))
    assert unseen.split("|")[5].strip() == "0.3000"  # OpenVLA scored on the unseen dataset
    assert unseen.split("|")[6].strip() == ""  # the baseline only where it was trained
