"""benchmarks/robosuite_sim.py on a few steps: every task and mode timed, and the frame costs something."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from tests.sim.conftest import require_robosuite

pytestmark = pytest.mark.slow  # runs a benchmark


def test_benchmark_few_steps(tmp_path: Path) -> None:
    require_robosuite()
    from benchmarks import robosuite_sim as benchmark

    output = tmp_path / "robosuite_sim.json"
    result = benchmark.main(["--tasks", "lift", "--steps", "6", "--image_size", "32", "--output", str(output)])
    assert json.loads(output.read_text()) == json.loads(json.dumps(result))
    modes = result["tasks"]["lift"]
    assert set(modes) == set(benchmark.MODES)
    for row in modes.values():
        assert row["steps"] == 6
        assert math.isfinite(row["ms_per_step"])
        assert row["ms_per_step"] > 0
        assert row["steps_per_s"] == pytest.approx(1000 / row["ms_per_step"])
