"""Where the test suite's time goes, by kind of work, from the records of tests/suite_timing.py.

    python benchmarks/suite_time.py --run                 # runs the suite as `make test` does, then the table
    python benchmarks/suite_time.py --run --marker "not slow"   # the fast tier (`make test-fast`)
    python benchmarks/suite_time.py --records DIR         # the table of records written earlier

Prints the time by kind and the slowest tests, and writes benchmarks/results/suite_time.json. Each test phase is
one kind, decided in this order: the mutation check (tests/test_mutations.py: a pytest subprocess per mutant),
the notebooks (a kernel each), fixture setup and teardown (data generation, the shared short trainings, module
setups), a test body that started a subprocess (the CLIs, multi-process and kill-and-resume tests), and the
rest, in-process test bodies, split into their XLA compile time (jax's trace, lower and compile events) and the
remainder (training steps, data, solvers, hypothesis examples). Seconds are summed over the workers, so with two
workers they add up to about twice the wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

from benchmarks.common import RESULTS_DIR, ROOT, machine_info, write_json

ENV = "MOSVLA_SUITE_TIMING"
MUTATIONS, NOTEBOOKS = "tests/test_mutations.py", "tests/test_notebooks.py"
KINDS = (
    "mutation check",
    "notebooks",
    "fixtures (setup and teardown)",
    "tests that start subprocesses",
    "in-process: XLA compiles",
    "in-process: the rest",
)


def read_records(folder: Path) -> list[dict]:
    """Every JSON line of the *.jsonl files in `folder` (one file per pytest worker), each with "worker" added."""
    records = []
    for path in sorted(folder.glob("*.jsonl")):
        for line in path.read_text().splitlines():
            if line.strip():
                records.append({**json.loads(line), "worker": path.stem})
    if not records:
        raise SystemExit(f"error: {folder} holds no *.jsonl records; run with --run, or point --records at them")
    return records


def kind_seconds(record: dict) -> dict[str, float]:
    """{kind: seconds} of one test-phase record (two kinds for an in-process test body: compile and the rest)."""
    path = record["nodeid"].split("::")[0]
    if path == MUTATIONS:
        return {"mutation check": record["seconds"]}
    if path == NOTEBOOKS:
        return {"notebooks": record["seconds"]}
    if record["when"] != "call":
        return {"fixtures (setup and teardown)": record["seconds"]}
    if record["subprocesses"]:
        return {"tests that start subprocesses": record["seconds"]}
    compile_seconds = min(record["compile_seconds"], record["seconds"])
    return {"in-process: XLA compiles": compile_seconds, "in-process: the rest": record["seconds"] - compile_seconds}


def summarise(records: list[dict], slowest: int) -> dict:
    """The time by kind ({kind: {"seconds", "tests", "share"}}), the slowest tests (setup + call + teardown), the
    busiest worker's seconds and the compile seconds inside fixtures."""
    by_kind: dict[str, float] = defaultdict(float)
    tests_of_kind: dict[str, set[str]] = defaultdict(set)
    per_test: dict[str, float] = defaultdict(float)
    per_worker: dict[str, float] = defaultdict(float)
    for record in records:
        for kind, seconds in kind_seconds(record).items():
            by_kind[kind] += seconds
            tests_of_kind[kind].add(record["nodeid"])
        per_test[record["nodeid"]] += record["seconds"]
        per_worker[record["worker"]] += record["seconds"]
    total = sum(by_kind.values())
    fixture_compile = sum(r["compile_seconds"] for r in records if r["when"] != "call")
    return {
        "total_seconds": round(total, 1),
        "tests": len(per_test),
        "workers": {worker: round(seconds, 1) for worker, seconds in sorted(per_worker.items())},
        "by_kind": {
            kind: {
                "seconds": round(by_kind[kind], 1),
                "tests": len(tests_of_kind[kind]),
                "share": round(by_kind[kind] / total, 4) if total else 0.0,
            }
            for kind in KINDS
        },
        "fixture_compile_seconds": round(fixture_compile, 1),
        "subprocesses": sum(r["subprocesses"] for r in records),
        "slowest": [
            {"test": nodeid, "seconds": round(seconds, 1)}
            for nodeid, seconds in sorted(per_test.items(), key=lambda item: -item[1])[:slowest]
        ],
    }


def start_up_seconds(repeats: int = 3) -> float:
    """Median seconds of a fresh `python -c "import jax, tensorflow, mosvla_jax.training.loop"` (what each CLI
    subprocess pays before its first line of work)."""
    code = "import jax, tensorflow, mosvla_jax.training.loop"
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, capture_output=True)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def run_suite(folder: Path, marker: str | None, workers: str) -> tuple[int, float]:
    """Run pytest as `make test` does (`-n workers --dist loadgroup`, optionally `-m marker`) with the timing plugin
    writing to `folder`; returns (exit code, wall seconds)."""
    command = [sys.executable, "-m", "pytest", "-q", "-n", workers, "--dist", "loadgroup"]
    if marker:
        command += ["-m", marker]
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, env={**os.environ, ENV: str(folder)})
    return done.returncode, time.perf_counter() - start


def print_table(summary: dict, wall: float | None, start_up: float) -> None:
    """The time-by-kind table and the slowest tests, as markdown."""
    print("\n| kind | tests | seconds | share |\n|---|---:|---:|---:|")
    for kind, row in summary["by_kind"].items():
        print(f"| {kind} | {row['tests']} | {row['seconds']:.0f} | {100 * row['share']:.0f}% |")
    print(f"| all (summed over workers {summary['workers']}) | {summary['tests']} | {summary['total_seconds']:.0f} | |")
    if wall is not None:
        print(f"\nwall time {wall:.0f} s")
    print(
        f"XLA compiles inside fixtures: {summary['fixture_compile_seconds']:.0f} s; subprocesses started: "
        f"{summary['subprocesses']}; one start-up of python with jax + TensorFlow + the training loop: {start_up:.1f} s"
    )
    print("\n| slowest test (setup + call + teardown) | seconds |\n|---|---:|")
    for row in summary["slowest"]:
        print(f"| {row['test']} | {row['seconds']:.0f} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--run", action="store_true", help="run the suite (as make test does) and record it")
    source.add_argument("--records", type=Path, help="a folder of tests/suite_timing.py records to summarise")
    parser.add_argument("--marker", default=None, help='pytest -m expression, e.g. "not slow" for make test-fast')
    parser.add_argument("--workers", default="auto", help="pytest-xdist workers (default: auto, one per core)")
    parser.add_argument("--slowest", type=int, default=25, help="how many of the slowest tests to list")
    parser.add_argument("--output", type=Path, default=RESULTS_DIR / "suite_time.json")
    args = parser.parse_args(argv)

    wall, exit_code = None, 0
    if args.run:
        folder = Path(tempfile.mkdtemp(prefix="suite_timing_"))
        exit_code, wall = run_suite(folder, args.marker, args.workers)
    else:
        folder = args.records
        if not folder.is_dir():
            raise SystemExit(f"error: --records {folder} is not a folder")
    summary = summarise(read_records(folder), args.slowest)
    start_up = start_up_seconds()
    print_table(summary, wall, start_up)
    result = {
        "machine": machine_info(),
        "marker": args.marker,
        "pytest_exit_code": exit_code,
        "wall_seconds": None if wall is None else round(wall, 1),
        "start_up_seconds": round(start_up, 2),
        **summary,
    }
    write_json(args.output, result)
    return exit_code


if __name__ == "__main__":
    sys.exit(main())
