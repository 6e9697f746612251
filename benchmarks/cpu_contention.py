"""How much of the machine other processes use while a benchmark runs (Linux: /proc/stat and getrusage).

`contention` records the share of all cores' CPU time that other processes took during a block;
`wait_until_quiet` waits for a quiet machine before a measurement starts.
"""

from __future__ import annotations

import contextlib
import os
import resource
import time
from collections.abc import Iterator
from typing import Any


def _cpu_seconds() -> tuple[float, float]:
    """(CPU seconds all processes have used since boot, CPU seconds of this process and its waited children)."""
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:]]
    busy = sum(fields) - fields[3] - fields[4]  # minus idle and iowait
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return busy / os.sysconf("SC_CLK_TCK"), own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


@contextlib.contextmanager
def contention(record: dict[str, Any]) -> Iterator[None]:
    """Fill `record` with {"wall_s", "other_cpu_fraction"}: the share of the machine's CPU time (all cores) that
    other processes used while the block ran; 0 means the benchmark had the machine to itself. Linux only."""
    start, (busy, own) = time.perf_counter(), _cpu_seconds()
    try:
        yield
    finally:
        wall = time.perf_counter() - start
        busy_end, own_end = _cpu_seconds()
        other = max(0.0, (busy_end - busy) - (own_end - own))
        record.update(wall_s=wall, other_cpu_fraction=other / max(wall * (os.cpu_count() or 1), 1e-9))


def wait_until_quiet(max_wait_s: float, threshold: float = 0.1, window_s: float = 3.0) -> float:
    """Wait (up to `max_wait_s`) until other processes use less than `threshold` of the machine's CPU over a
    `window_s` window; returns the seconds waited. For shared machines: a part then at least starts quiet."""
    start = time.perf_counter()
    while time.perf_counter() - start < max_wait_s:
        record: dict[str, Any] = {}
        with contention(record):
            time.sleep(window_s)
        if record["other_cpu_fraction"] < threshold:
            break
    return time.perf_counter() - start
