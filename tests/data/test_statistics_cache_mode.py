"""A statistics cache is written with the folder's default permissions (a shared data directory works for every
user), not the 0600 of a temporary file; a damaged cache file is computed anew, with one warning."""

from __future__ import annotations

import json
import logging
import os
import stat

import numpy as np
import pytest

from mosvla_jax.data.pipeline import statistics
from mosvla_jax.data.pipeline.statistics import (
    STATISTIC_KEYS,
    action_statistics,
    cached_statistics,
    statistics_problem,
)


def test_cache_file_gets_the_default_mode(tmp_path):
    builder = tmp_path / "lab_a" / "1.0.0"
    builder.mkdir(parents=True)
    (builder / "dataset_info.json").write_text("{}")
    old = os.umask(0o022)
    try:
        stats = cached_statistics(builder, "lab_a", "standardisation", lambda: {"num_transitions": 3})
    finally:
        os.umask(old)
    (written,) = builder.glob("dataset_statistics_*.json")
    assert stat.S_IMODE(written.stat().st_mode) == 0o644
    assert stats == {"num_transitions": 3}


def _statistics(action_dim: int = 7, proprio_dim: int = 8) -> dict:
    """Statistics in the layout compute_statistics returns."""
    group = {key: [0.5] * action_dim for key in STATISTIC_KEYS}
    return {
        "action": group,
        "proprio": {key: [0.0] * proprio_dim for key in STATISTIC_KEYS},
        "num_transitions": 12,
        "num_trajectories": 3,
    }


def _wrong(field: str, value: object) -> bytes:
    stats = _statistics()
    node, *rest = field.split(".")
    if rest:
        stats[node][rest[0]] = value
    else:
        stats[node] = value
    return json.dumps(stats).encode()


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b"\x00\xff garbage", "not JSON"),
        (b'{"action": {"mean": [0.1', "not JSON"),
        (b"", "not JSON"),
        (b"{}", "no 'action' object"),
        (b"[1, 2]", "a JSON list, not an object"),
        (_wrong("action", [1, 2]), "no 'action' object"),
        (_wrong("action.q99", "high"), "action.q99 is not a list of finite numbers"),
        (_wrong("action.q01", [0.1] * 6), "action.q01 has 6 values, not 7"),
        (_wrong("proprio.std", [True] * 8), "proprio.std is not a list of finite numbers"),
        (_wrong("proprio.max", [0.0] * 3), "proprio.max has 3 values, not 8"),
        (_wrong("action.min", [float("nan")] * 7), "action.min is not a list of finite numbers"),
        (_wrong("num_transitions", "12"), "num_transitions is '12', not an integer >= 1"),
        (_wrong("num_trajectories", 0), "num_trajectories is 0, not an integer >= 1"),
    ],
)
def test_a_damaged_cache_is_computed_anew_with_one_warning(tmp_path, monkeypatch, content, reason):
    """Garbage, `{}` or wrong types in a cache file: the statistics are computed again (one warning line naming
    the file and the problem) and the cache file is replaced by the good ones, which the next call reads."""
    monkeypatch.setattr(statistics, "USER_CACHE", tmp_path / "user_cache")
    builder = tmp_path / "lab_a" / "1.0.0"
    builder.mkdir(parents=True)
    (builder / "dataset_info.json").write_text("{}")
    calls = []

    def compute() -> dict:
        calls.append(1)
        return _statistics()

    assert cached_statistics(builder, "lab_a", "std", compute) == _statistics()
    (cache,) = builder.glob("dataset_statistics_*.json")
    cache.write_bytes(content)
    warnings = _Recorder()
    statistics.log.addHandler(warnings)
    try:
        assert cached_statistics(builder, "lab_a", "std", compute) == _statistics()
    finally:
        statistics.log.removeHandler(warnings)
    assert len(calls) == 2
    (line,) = warnings.lines
    assert str(cache) in line
    assert reason in line
    assert "computing the statistics of lab_a again" in line
    assert "\n" not in line
    assert json.loads(cache.read_text()) == _statistics()
    assert cached_statistics(builder, "lab_a", "std", compute) == _statistics()
    assert len(calls) == 2  # the rewritten cache is read


def test_a_damaged_cache_in_the_configured_folder_is_replaced(tmp_path):
    """config.data.statistics_cache (cache_dir): a damaged file there is recomputed and replaced too."""
    builder = tmp_path / "lab_a" / "1.0.0"
    builder.mkdir(parents=True)
    (builder / "dataset_info.json").write_text("{}")
    cache_dir = tmp_path / "shared_cache"
    cached_statistics(builder, "lab_a", "std", _statistics, cache_dir=cache_dir)
    (cache,) = (cache_dir / "lab_a").glob("dataset_statistics_*.json")
    cache.write_text("{}")
    assert cached_statistics(builder, "lab_a", "std", _statistics, cache_dir=cache_dir) == _statistics()
    assert json.loads(cache.read_text()) == _statistics()
    assert not list(builder.glob("dataset_statistics_*.json"))


def test_real_statistics_pass_the_layout_check():
    rng = np.random.default_rng(0)
    stats = action_statistics(rng.standard_normal((20, 7)), 4)
    layout = {
        "action": {k: np.asarray(stats[k]).tolist() for k in STATISTIC_KEYS},
        "proprio": {k: [] for k in STATISTIC_KEYS},  # a dataset without proprio
        "num_transitions": 20,
        "num_trajectories": 4,
    }
    assert statistics_problem(layout) is None


class _Recorder(logging.Handler):
    """Collects the formatted lines logged to it (the tests run without pytest's logging plugin)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())
