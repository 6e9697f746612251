"""benchmarks/suite_time.py and its plugin (tests/suite_timing.py): a small suite run with the plugin records each
phase with its compile time and subprocesses, and the summary puts each phase under the right kind."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from benchmarks import suite_time

ROOT = Path(__file__).resolve().parents[1]

SMALL_SUITE = """
import subprocess, sys, time
import jax, jax.numpy as jnp
import pytest

@pytest.fixture
def slow_fixture():
    time.sleep(0.3)
    return 1

def test_compiles(slow_fixture):
    jax.jit(lambda x: jnp.sin(x) * 2 + slow_fixture)(jnp.arange(7.0)).block_until_ready()

def test_starts_two_subprocesses():
    for _ in range(2):
        subprocess.run([sys.executable, "-c", "pass"], check=True)

def test_plain():
    assert sum(range(10)) == 45
"""


def test_the_plugin_records_compiles_and_subprocesses_and_the_summary_sorts_them(tmp_path: Path) -> None:
    (tmp_path / "test_small.py").write_text(SMALL_SUITE)
    records = tmp_path / "records"
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "tests.suite_timing", "-p", "no:cacheprovider", "test_small.py"],
        cwd=tmp_path,
        env={**os.environ, suite_time.ENV: str(records), "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    rows = {(r["nodeid"].split("::")[1], r["when"]): r for r in suite_time.read_records(records)}
    assert len(rows) == 9  # three tests, three phases each
    assert rows[("test_compiles", "call")]["compile_seconds"] > 0
    assert rows[("test_compiles", "setup")]["seconds"] >= 0.3  # the fixture's sleep is setup, not the call
    assert rows[("test_starts_two_subprocesses", "call")]["subprocesses"] == 2
    assert rows[("test_plain", "call")]["subprocesses"] == 0
    assert rows[("test_plain", "call")]["compile_seconds"] == 0

    summary = suite_time.summarise(list(rows.values()), slowest=2)
    kinds = summary["by_kind"]
    assert kinds["tests that start subprocesses"]["tests"] == 1
    assert kinds["in-process: XLA compiles"]["seconds"] > 0
    assert kinds["fixtures (setup and teardown)"]["seconds"] >= 0.3
    assert kinds["mutation check"]["tests"] == kinds["notebooks"]["tests"] == 0
    assert abs(sum(k["seconds"] for k in kinds.values()) - summary["total_seconds"]) < 0.5
    assert summary["tests"] == 3
    assert len(summary["slowest"]) == 2
    assert summary["subprocesses"] == 2
