"""The model configs the benchmarks time are valid run configs (they build and pass validate_config)."""

from __future__ import annotations

import pytest

from benchmarks.model_configs import MODELS
from mosvla_jax.training.config_checks import validate_config


@pytest.mark.parametrize("name", sorted(MODELS))
def test_benchmark_model_configs_are_valid(name: str, tmp_path) -> None:
    config = MODELS[name]()
    config.workdir = str(tmp_path / name)
    validate_config(config)
    assert config.method == "mos_vla"
