"""benchmarks/serve.py on the short trained run, few robots and requests: the JSON has the issue's schema."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ("p50_ms", "p99_ms", "actions_per_s")


@pytest.mark.slow  # two server processes that each import jax and TensorFlow
def test_the_script_writes_the_issues_schema(trained_runs, tmp_path):
    output = tmp_path / "serve.json"
    command = [sys.executable, "benchmarks/serve.py", "--workdir", str(trained_runs["mos_vla"]["workdir"])]
    command += ["--clients", "1,2", "--requests", "6", "--max_seconds", "20", "--max_batch", "2", "--trials", "2"]
    done = subprocess.run([*command, "--output", str(output)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "| 2 |" in done.stdout
    result = json.loads(output.read_text())
    assert sorted(result["clients"]) == ["1", "2"]
    for by_mode in result["clients"].values():
        assert sorted(by_mode) == ["batching", "no_batching"]
        for figures in by_mode.values():
            assert all(np.isfinite(figures[key]) and figures[key] > 0 for key in FIGURES)
            assert figures["p50_ms"] <= figures["p99_ms"]
            assert 1 <= figures["mean_batch"] <= 2
    assert [len(trials) for modes in result["every_trial"].values() for trials in modes.values()] == [2] * 4
    assert sorted(result["forward_ms"]) == ["1", "2"]
    assert all(ms > 0 for ms in result["forward_ms"].values())
    assert isinstance(result["target_met"], bool)
