"""benchmarks/checkpoint.py on the tiny model: every figure present and positive, the JSON equals the return."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmarks import checkpoint as benchmark

pytestmark = pytest.mark.slow  # runs a benchmark


def _positive(value: float) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def test_benchmark_tiny(tmp_path: Path) -> None:
    output = tmp_path / "checkpoint.json"
    result = benchmark.main(["--models", "tiny", "--repeats", "1", "--dir", str(tmp_path), "--output", str(output)])
    assert json.loads(output.read_text()) == result
    row = result["models"]["tiny"]
    for key in (
        "params",
        "param_bytes",
        "state_bytes",
        "disk_bytes",
        "blocking_s",
        "async_blocked_s",
        "async_total_s",
        "seal_s",
        "verify_s",
        "restore_s",
    ):
        assert _positive(row[key]), key
    assert row["state_bytes"] > row["param_bytes"] == 4 * row["params"]  # float32 parameters + Adam moments
    assert row["async_blocked_s"] <= row["async_total_s"]
    assert list(tmp_path.iterdir()) == [output]  # the temporary checkpoints are gone
