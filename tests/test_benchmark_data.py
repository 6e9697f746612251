"""benchmarks/data.py on a very small setting: the JSON has every figure, each positive."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmarks import data as benchmark
from configs import tiny

pytestmark = pytest.mark.slow  # runs a benchmark


def _positive(value: float) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def test_benchmark_small_setting(data_dir: Path, tmp_path: Path) -> None:
    output = tmp_path / "data.json"
    result = benchmark.main(
        [
            "--parts",
            "A",
            "--pipelines",
            "generated",
            "--generated_dir",
            str(data_dir),
            "--batches",
            "3",
            "--warmup",
            "1",
            "--batch_size",
            "8",
            "--image_size",
            "32",
            "--shuffle_buffer",
            "64",
            "--output",
            str(output),
        ]
    )
    assert json.loads(output.read_text()) == json.loads(json.dumps(result))
    assert set(result["pipeline"]) == {"generated", "generated+augment"}
    for key, row in result["pipeline"].items():
        assert row["augment"] == key.endswith("+augment")
        assert row["image_shape"] == [8, 32, 32, 3]
        assert row["batches"] == 3
        assert row["frames"] == 24
        assert len(row["datasets"]) == 8
        assert row["max_tokens"] == tiny.get_config("mos_vla").data.max_prompt_tokens
        for field in (
            "statistics_s",
            "first_batch_s",
            "seconds",
            "frames_per_s",
            "batches_per_s",
            "batch_ms_median",
            "batch_ms_p90",
        ):
            assert _positive(row[field]), (key, field, row[field])
        assert not Path(row["data_dir"]).is_absolute()
    machine = result["machine"]
    assert machine["cpu_count"] >= 1
    assert len(machine["load_average_1_5_15"]["start"]) == 3
    assert set(machine["contention"]) == {"A generated", "A generated+augment"}
    assert result["settings"]["image_size"] == 32
    assert "train_steps" not in result

    model = {"tiny": {"samples_per_s": result["pipeline"]["generated"]["frames_per_s"] / 2}}
    ratios = benchmark.verdict(result["pipeline"] | {"bridge": {"skipped": "absent"}}, model)
    assert set(ratios) == {"generated", "generated+augment"}
    assert math.isclose(ratios["generated"]["tiny"], 2.0)


def test_benchmark_resume_part(data_dir: Path, tmp_path: Path) -> None:
    output = tmp_path / "resume.json"
    result = benchmark.main(
        [
            "--parts",
            "D",
            "--generated_dir",
            str(data_dir),
            "--resume_batches",
            "3",
            "--batch_size",
            "8",
            "--image_size",
            "32",
            "--shuffle_buffer",
            "64",
            "--output",
            str(output),
        ]
    )
    row = result["resume"]
    assert json.loads(output.read_text()) == json.loads(json.dumps(result))
    assert row["identical"]
    assert row["frames_skipped"] == 24
    assert row["resume_batches"] == 3
    for field in ("read_s", "start_batch_s", "speedup"):
        assert _positive(row[field]), field
