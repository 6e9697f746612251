"""benchmarks/scale.py on a tiny setting: configs/tiny.py, 4 fake CPU devices (in a subprocess), both layouts."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmarks import scale

pytestmark = pytest.mark.slow  # runs a benchmark


def _positive(value: float) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def test_layout_mesh():
    assert scale.layout_mesh("replicated", 32) == (32, 1)
    assert scale.layout_mesh("fsdp", 32) == (1, 32)
    assert scale.layout_mesh("fsdp8", 32) == (4, 8)


def test_benchmark_tiny_setting(tmp_path: Path):
    output = tmp_path / "scale.json"
    # jax in this process has its own device count, so main() re-runs the script with 4 fake CPU devices
    result = scale.main(
        [
            "--config",
            "tiny",
            "--devices",
            "4",
            "--layouts",
            "replicated,fsdp",
            "--batch_size",
            "8",
            "--llm_depth",
            "1",
            "--output",
            str(output),
        ]
    )
    assert json.loads(output.read_text()) == result
    assert result["devices"] == 4
    assert result["batch_size"] == 8
    assert result["measured_llm_depths"] == [1]
    assert _positive(result["params"]["total"])
    assert _positive(result["params"]["trainable"])
    assert set(result["layouts"]) == {"replicated", "fsdp"}
    for name, row in result["layouts"].items():
        assert set(row["memory"]) == set(scale.MEMORY_KINDS)
        for kind in ("argument", "output", "temp", "peak"):
            assert _positive(row["memory"][kind]), (name, kind)
        for key in (
            "flops_matmul",
            "flops_matmul_per_device",
            "flops_xla_per_device",
            "compile_s",
            "state_bytes_per_device",
        ):
            assert _positive(row[key]), (name, key)
        assert set(row["fits"]) == {"16GB", "32GB", "80GB", "96GB"}
        assert all(row["fits"].values())  # a tiny model fits everywhere
    rep, fsdp = result["layouts"]["replicated"], result["layouts"]["fsdp"]
    assert rep["mesh"] == {"data": 4, "fsdp": 1}
    assert fsdp["mesh"] == {"data": 1, "fsdp": 4}
    assert fsdp["memory"]["argument"] < rep["memory"]["argument"]
    assert fsdp["state_bytes_per_device"] < rep["state_bytes_per_device"]
    assert math.isclose(fsdp["flops_matmul"], rep["flops_matmul"], rel_tol=1e-6)  # same program, split differently


def test_extrapolate_is_linear():
    def row(depth: int) -> dict:
        return {
            "mesh": {"data": 1, "fsdp": 2},
            "compile_s": 1.0,
            "trace_s": 0.1,
            "lower_s": 0.2,
            "memory": {k: 100 + 10 * depth for k in scale.MEMORY_KINDS},
            "flops_matmul": 5.0 * depth,
            "flops_matmul_per_device": 2.5 * depth,
            "flops_xla_per_device": 1.0,
            "state_bytes_per_device": 7.0,
        }

    out = scale.extrapolate({1: row(1), 2: row(2)}, 32)
    assert out["memory"]["peak"] == 420
    assert out["flops_matmul"] == 160.0
    assert out["per_llm_layer"]["memory"]["temp"] == 10.0
    assert out["extrapolated_from"] == [1, 2]
