"""benchmarks/calibration.py end to end on a very small setting: every figure is there, positive, and the
shares are the ratios the docstring defines."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmarks import calibration

pytestmark = pytest.mark.slow  # runs a benchmark


def test_calibration_cost_figures_and_shares(tmp_path: Path) -> None:
    output = tmp_path / "calibration_cost.json"
    args = ["--models", "tiny", "--datasets", "2", "--buffer_size", "32", "--every", "4", "--repeats", "1"]
    args += ["--processes", "2"]
    calibration.main([*args, "--output", str(output)])
    row = json.loads(output.read_text())["models"]["tiny"]
    for key in ("step_s", "recent_step_s", "forward_s", "solve_s", "host_calibration_s", "device_calibration_s"):
        assert math.isfinite(row[key])
        assert row[key] > 0, key
    training = row["every"] * row["step_s"]
    assert row["host_share"] == pytest.approx(row["host_calibration_s"] / (row["host_calibration_s"] + training))
    assert row["forward_share"] + row["solve_share"] == pytest.approx(row["host_share"])
    assert 0 < row["device_share"] < 1
    assert row["recent_step_overhead"] == pytest.approx(row["recent_step_s"] / row["step_s"] - 1.0)
    assert row["buffer_forwards_per_training_sample"] == pytest.approx(2 * 32 / (4 * row["batch_size"]))
    # two local processes: a split fit (solve + gather) and the gather alone were timed
    assert row["processes"] == 2
    assert row["gather_s"] > 0
    assert row["split_fit_s"] > 0
    assert row["gather_share"] == pytest.approx(row["gather_s"] / (row["host_calibration_s"] + training))


def test_bad_flags_are_refused(tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        calibration.main(["--models", "huge", "--output", str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()
