"""benchmarks/adapt.py on the short trained run: the JSON has the issue's schema, the split adds up, and the
demonstration is what the docstring says."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks.adapt import demonstration, lab_frames, time_demo
from mosvla_jax import MoSVLAPolicy

# slow: it acts through the shared short trained runs (tests/conftest.py), ~2 min to train: make test runs it
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ("forward_s", "solve_s", "adapt_s", "batched_forward_s", "one_by_one_s")


@pytest.fixture(scope="module")
def policy(trained_runs):
    return MoSVLAPolicy.load(trained_runs["mos_vla"]["workdir"])


def test_demonstration_has_the_asked_length(policy):
    images, instruction, actions = demonstration(lab_frames(policy), 70)
    assert images.shape == (70, policy.config.model.image_size, policy.config.model.image_size, 3)
    assert actions.shape == (70, 7)
    assert isinstance(instruction, str)


@pytest.mark.filterwarnings("ignore::mosvla_jax.policy.policy.PoorFitWarning")
def test_figures_add_up(policy):
    result = time_demo(policy, lab_frames(policy), 12, repeats=2, solvers=["irls"])
    assert all(result[key] > 0 for key in FIGURES)
    assert result["forward_s"] + result["solve_s"] <= result["adapt_s"] * 1.5  # adapt is forward + solve + checks
    assert result["adapt_over_batched_forward"] == pytest.approx(result["adapt_s"] / result["batched_forward_s"])
    assert result["solvers"]["irls"]["relative_residual"] == pytest.approx(result["relative_residual"], abs=1e-3)


@pytest.mark.slow  # a subprocess that imports jax and TensorFlow
def test_the_script_writes_the_issues_schema(trained_runs, tmp_path):
    output = tmp_path / "adapt.json"
    command = [sys.executable, "benchmarks/adapt.py", "--workdir", str(trained_runs["mos_vla"]["workdir"])]
    command += ["--steps", "5,9", "--repeats", "1", "--solvers", "", "--output", str(output)]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "| 5 |" in done.stdout
    assert "target adapt <= 1.1" in done.stdout
    result = json.loads(output.read_text())
    assert sorted(result["demos"]) == ["5", "9"]
    for figures in result["demos"].values():
        assert all(np.isfinite(figures[key]) and figures[key] > 0 for key in FIGURES)
    assert isinstance(result["target_met"], bool)
