"""A statistics cache is written with the folder's default permissions (a shared data directory works for every
user), not the 0600 of a temporary file."""

from __future__ import annotations

import os
import stat

from mosvla_jax.data.pipeline.statistics import cached_statistics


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
