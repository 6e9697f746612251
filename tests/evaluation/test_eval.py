"""Evaluation of the short runs: the report files, and MoS-VLA beating the baseline on in-span held-out labs."""

import csv

import numpy as np

from mosvla_jax.evaluation.evaluate import evaluate_runs
from mosvla_jax.evaluation.report import write_report


def test_mos_vla_beats_baseline_on_in_span_held_out_labs(trained_runs, tmp_path):
    workdirs = [trained_runs["mos_vla"]["workdir"], trained_runs["baseline"]["workdir"]]
    rows = evaluate_runs(workdirs, ("samples", "one_shot"))
    paths = write_report(rows, tmp_path)

    with paths["csv"].open() as handle:
        records = list(csv.DictReader(handle))
    assert list(records[0]) == ["dataset", "held_out", "method", "calibration", "num_calib", "l1"]
    labs = trained_runs["mos_vla"]["config"].data.labs
    assert len(records) == 3 * len(labs)  # mos_vla x 2 calibrations + baseline, per lab
    assert {r["calibration"] for r in records} == {"samples128", "one_shot", "none"}
    assert paths["plot"].stat().st_size > 10_000 and "| dataset |" in paths["markdown"].read_text()

    l1 = {(r["dataset"], r["method"], r["calibration"]): float(r["l1"]) for r in records}
    for name in ("heldout_rot45", "heldout_rot135_inverted"):
        assert records and [r for r in records if r["dataset"] == name][0]["held_out"] == "true"
        assert l1[(name, "mos_vla", "samples128")] < 0.9 * l1[(name, "baseline", "none")], name
    one_shot_used = [int(r["num_calib"]) for r in records if r["calibration"] == "one_shot"]
    assert all(10 <= n <= 60 for n in one_shot_used)  # one whole episode, not a buffer
    assert np.isfinite([float(r["l1"]) for r in records]).all()
