"""benchmarks/backbone.py end to end on a very small setting: the JSON has every figure, each positive."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmarks import backbone, synthetic_openvla

pytestmark = pytest.mark.slow  # runs a benchmark


def _positive(value: float) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def test_real_shapes_match_openvla_7b_size():
    shapes = synthetic_openvla.openvla_tensor_shapes()
    assert shapes["vision_backbone.featurizer.blocks.23.attn.qkv.weight"] == (3072, 1024)
    assert shapes["vision_backbone.fused_featurizer.attn_pool.kv.weight"] == (2304, 1152)
    assert shapes["projector.fc1.weight"] == (8704, 2176)
    assert shapes["language_model.model.layers.31.mlp.down_proj.weight"] == (4096, 11008)
    assert 7.5e9 < synthetic_openvla.checkpoint_bytes() / 2 < 7.6e9  # OpenVLA-7B: 7.54 B parameters


def test_benchmark_small_setting(tmp_path: Path):
    output = tmp_path / "backbone.json"
    parts = "A,B,C"
    result = backbone.main(
        [
            "--parts",
            parts,
            "--matmul_sizes",
            "64,128",
            "--matmul_repeats",
            "2",
            "--models",
            "tiny",
            "--steps",
            "2",
            "--batch_size",
            "4",
            "--llm_layers",
            "1",
            "--width_divisor",
            "8",
            "--vocab_size",
            "512",
            "--workdir",
            str(tmp_path),
            "--output",
            str(output),
        ]
    )
    assert json.loads(output.read_text()) == json.loads(json.dumps(result))

    assert set(result["matmul"]["sizes"]) == {"64", "128"}
    assert _positive(result["matmul"]["peak_flops_per_s"])
    row = result["models"]["tiny"]
    assert _positive(row["params"])
    assert row["batch_size"] == 4
    for fn in ("forward", "train_step"):
        for key in (
            "compile_s",
            "median_s",
            "samples_per_s",
            "flops_xla",
            "flops_matmul",
            "flops_per_s",
            "fraction_of_peak",
        ):
            assert _positive(row[fn][key]), (fn, key, row[fn][key])
    # a train step does about 3x a forward's matmuls (backward: 2x)
    assert 2 < row["train_step"]["flops_matmul"] / row["forward"]["flops_matmul"] < 4

    converter = result["converter"]
    assert "skipped" not in converter, converter
    (run,) = converter["runs"]
    assert run["llm_layers"] == 1
    for key in ("bytes", "write_s", "write_mb_per_s"):
        assert _positive(run["checkpoint"][key]), key
    for key in ("seconds", "ru_maxrss_bytes", "sampled_peak_rss_bytes", "output_bytes"):
        assert _positive(run["convert"][key]), key
    for key in ("vmrss", "rssanon", "rssfile"):
        assert _positive(run["convert"]["sampled_peak_bytes"][key]), key
    assert _positive(converter["target"]["full_seconds_estimate"])
    assert _positive(converter["target"]["full_rss_bytes_estimate"])
    assert list(tmp_path.iterdir()) == [output]  # the synthetic checkpoint and the conversion are deleted
