"""Evaluation of the short runs: the report files, the calibration sets, the fit ablation and closed loop."""

import csv

import numpy as np
import pytest

from benchmarks.closed_loop_fits import closed_loop_by_fit
from mosvla_jax.evaluation.adaptation import CalibrationSet
from mosvla_jax.evaluation.evaluate import evaluate_runs
from mosvla_jax.evaluation.report import COLUMNS, write_report

pytestmark = pytest.mark.slow  # end-to-end evaluation of trained runs


def test_mos_vla_beats_baseline_on_in_span_held_out_labs(trained_runs, tmp_path):
    workdirs = [trained_runs["mos_vla"]["workdir"], trained_runs["baseline"]["workdir"]]
    result = evaluate_runs(workdirs, ("samples", "one_shot"))
    paths = write_report(result.rows, tmp_path, result.fit)

    with paths["csv"].open() as handle:
        records = list(csv.DictReader(handle))
    assert tuple(records[0]) == COLUMNS
    config = trained_runs["mos_vla"]["config"]
    labs = config.data.datasets
    fits = len(dict.fromkeys((config.eval.fit, *config.eval.ablation_fits)))
    # per lab: (2 demo sets + 2 sample sets) x fits for MoS-VLA, one baseline row
    assert len(records) == (4 * fits + 1) * len(labs)
    assert {r["calibration"] for r in records} == {"one_shot", "demos2", "samples16", "samples128", "none"}
    assert paths["plot"].stat().st_size > 10_000
    assert paths["calibration_plot"].stat().st_size > 10_000
    assert "| dataset |" in paths["markdown"].read_text()
    assert "Fit ablation" in paths["markdown"].read_text()

    main = {(r["dataset"], r["calibration"]): r for r in records if r["fit"] in (result.fit, "none")}
    for name in ("heldout_rot45", "heldout_rot135_inverted"):
        assert main[(name, "samples128")]["held_out"] == "true"
        assert float(main[(name, "samples128")]["l1"]) < 0.9 * float(main[(name, "none")]["l1"]), name
    for name in labs:
        one_shot, demos2 = main[(name, "one_shot")], main[(name, "demos2")]
        assert int(one_shot["draws"]) == config.eval.draws
        assert 10 <= int(one_shot["num_calib"]) <= 60  # one whole episode, not a buffer
        assert int(demos2["num_calib"]) > int(one_shot["num_calib"])
        assert float(one_shot["l1_q25"]) <= float(one_shot["l1"]) <= float(one_shot["l1_q75"])
        assert 0.0 < float(one_shot["relative_residual"]) < 2.0
        assert 0.0 < float(one_shot["unexplained"]) < 2.0
        assert int(main[(name, "samples128")]["num_calib"]) == 128
    assert np.isfinite([float(r["l1"]) for r in records]).all()


def test_closed_loop_rows_and_filmstrip(trained_runs, tmp_path):
    workdirs = [trained_runs["mos_vla"]["workdir"], trained_runs["baseline"]["workdir"]]
    datasets = ["lab_rot000_g10", "heldout_rot45"]
    result = evaluate_runs(workdirs, ("samples", "one_shot"), datasets=datasets, closed_loop=True)
    paths = write_report(result.rows, tmp_path, result.fit, result.closed_loop, result.rollouts)

    with paths["closed_loop_csv"].open() as handle:
        records = list(csv.DictReader(handle))
    assert list(records[0]) == ["dataset", "held_out", "task", "method", "calibration", "episodes", "success_rate"]
    methods = {(r["method"], r["calibration"]) for r in records}
    assert methods == {("expert", "none"), ("baseline", "none"), ("mos_vla", "one_shot"), ("mos_vla", "samples128")}
    assert len(records) == len(datasets) * 3 * len(methods)  # per lab, task and method
    expert = [float(r["success_rate"]) for r in records if r["method"] == "expert"]
    assert np.mean(expert) >= 0.9  # the scripted expert solves its tasks in closed loop, noise included
    assert set(result.rollouts) == {"heldout_rot45"}  # only held-out labs are recorded
    assert paths["filmstrip"].stat().st_size > 10_000
    assert "Closed-loop success" in paths["markdown"].read_text()

    # benchmarks/closed_loop_fits.py acts as eval.py does: the same draws, scenes and success for the run's own fit
    fit = trained_runs["mos_vla"]["config"].eval.fit
    by_fit = closed_loop_by_fit(
        workdirs[0], ["heldout_rot45"], [(fit, CalibrationSet(demos=1)), (fit, CalibrationSet(samples=128))]
    )
    for calibration in ("one_shot", "samples128"):
        expected = {
            r["task"]: float(r["success_rate"])
            for r in records
            if r["dataset"] == "heldout_rot45" and (r["method"], r["calibration"]) == ("mos_vla", calibration)
        }
        assert by_fit["heldout_rot45"][f"{fit}/{calibration}"]["success"] == pytest.approx(expected)
