"""Where the suite's time goes: a pytest plugin that records, for each phase of each test, its wall time, the
XLA compile time spent in this process and the subprocesses it started (benchmarks/suite_time.py reads it).

Active only when MOSVLA_SUITE_TIMING names a folder: each pytest process (one per xdist worker) appends one JSON
line per test phase to <folder>/<worker>.jsonl:

    {"nodeid", "when" ("setup" | "call" | "teardown"), "seconds", "compile_seconds", "subprocesses"}

compile_seconds sums jax's tracing, lowering and XLA backend-compile events of this process during the phase (a
compile done inside a subprocess is not seen); subprocesses counts every `subprocess.Popen` started (the notebook
kernels and the CLI runs included).
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import pytest

ENV = "MOSVLA_SUITE_TIMING"
# jax's monitoring events of a compile: tracing to a jaxpr, lowering to MLIR, XLA's backend compile
COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)


class SuiteTiming:
    """The plugin's state: the running totals the listeners add to and the file it appends to."""

    def __init__(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        self.path = folder / f"{worker}.jsonl"
        self.compile_seconds = 0.0
        self.subprocesses = 0
        self._listening = False
        start = subprocess.Popen.__init__

        def counting_start(popen, *args, **kwargs):
            self.subprocesses += 1
            start(popen, *args, **kwargs)

        subprocess.Popen.__init__ = counting_start  # type: ignore[method-assign]

    def listen_to_jax(self) -> None:
        """Register the compile-event listener once jax is imported (importing it here would slow every run)."""
        if self._listening:
            return
        import jax.monitoring

        def on_duration(event: str, seconds: float, **_: object) -> None:
            if event in COMPILE_EVENTS:
                self.compile_seconds += seconds

        jax.monitoring.register_event_duration_secs_listener(on_duration)
        self._listening = True

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        self.listen_to_jax()
        yield

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_setup(self, item):
        yield from self._measured(item, "setup")

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_call(self, item):
        yield from self._measured(item, "call")

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_teardown(self, item, nextitem):
        yield from self._measured(item, "teardown")

    def _measured(self, item, when: str):
        compile_before, spawned_before, start = self.compile_seconds, self.subprocesses, time.perf_counter()
        yield
        row = {
            "nodeid": item.nodeid,
            "when": when,
            "seconds": round(time.perf_counter() - start, 4),
            "compile_seconds": round(self.compile_seconds - compile_before, 4),
            "subprocesses": self.subprocesses - spawned_before,
        }
        with self.path.open("a") as out:
            out.write(json.dumps(row) + "\n")


def pytest_configure(config) -> None:
    """Register the plugin when MOSVLA_SUITE_TIMING is set."""
    folder = os.environ.get(ENV)
    if folder:
        config.pluginmanager.register(SuiteTiming(Path(folder)), "mosvla_suite_timing")
