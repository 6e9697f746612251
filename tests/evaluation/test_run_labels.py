"""Two runs of one method stay apart in results.csv (the run column) and in results.md (one column each)."""

from __future__ import annotations

import csv

import pytest

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.evaluation.evaluate import run_labels
from mosvla_jax.evaluation.l1_table import ResultRow
from mosvla_jax.evaluation.report import markdown_table, write_csv


def test_labels_are_the_method_unless_runs_share_it():
    assert run_labels(["mos_vla", "baseline"], ["runs/a/mos_vla", "runs/a/baseline"]) == ["mos_vla", "baseline"]
    assert run_labels(["mos_vla", "mos_vla", "baseline"], ["runs/s0/mos_vla", "runs/s1/mos_vla", "b"]) == [
        "mos_vla:runs/s0/mos_vla",
        "mos_vla:runs/s1/mos_vla",
        "baseline",
    ]
    with pytest.raises(InvalidInputError, match="more than once"):
        run_labels(["mos_vla", "mos_vla"], ["runs/a", "runs/a/"])


def test_two_runs_of_one_method_get_their_own_columns_and_rows(tmp_path):
    labels = run_labels(["mos_vla", "mos_vla"], ["s0", "s1"])
    rows = [
        ResultRow(
            dataset="lab_a",
            held_out=False,
            method="mos_vla",
            calibration="one_shot",
            num_calib=20,
            l1=l1,
            fit="lad",
            run=label,
        )
        for l1, label in ((0.25, labels[0]), (0.5, labels[1]))
    ]
    table = markdown_table(rows)
    assert "mos_vla:s0 (one_shot) | mos_vla:s1 (one_shot)" in table
    assert "| lab_a | no | 0.2500 | 0.5000 |" in table
    write_csv(rows, tmp_path / "results.csv")
    with (tmp_path / "results.csv").open() as handle:
        written = list(csv.DictReader(handle))
    assert [(r["run"], r["l1"]) for r in written] == [("mos_vla:s0", "0.250000"), ("mos_vla:s1", "0.500000")]
