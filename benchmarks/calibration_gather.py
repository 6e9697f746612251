"""The multi-process part of a recalibration: P processes on localhost (jax.distributed, gloo), each solving its
own datasets' fits and gathering the table, as `training.calibration.fit_table_across_processes` does.

    python benchmarks/calibration_gather.py [--processes 2] [--datasets 8] [--buffer_size 512] [--num_basis 16]

Each process holds random basis rows (buffer_size, num_basis, 7) for the datasets it hosts, so what is timed is
the solve of its share plus the gather, and the gather alone (the all-gather of the coefficients, objectives and
residuals every refit makes). The forwards are `benchmarks/calibration.py`'s (each process forwards 1/P of
them). Used by benchmarks/calibration.py; prints one JSON line when run by itself.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ACTION_DIM = 7


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _best_of(call: Any, repeats: int) -> float:
    call()  # warm-up: compiles the collective
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return min(times)


def worker(args: argparse.Namespace) -> None:
    """One process: time its split fit (solve + gather) and the gather alone; process 0 prints them as JSON."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import jax
    import numpy as np

    from mosvla_jax.training.calibration import fit_table_across_processes
    from mosvla_jax.training.distributed import allgather

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(f"127.0.0.1:{args.port}", args.processes, args.process_id)
    rng = np.random.default_rng(args.process_id)
    rows = {}
    for d in range(args.datasets):
        basis = rng.normal(size=(args.buffer_size, args.num_basis, ACTION_DIM)).astype(np.float32)
        targets = rng.normal(size=(args.buffer_size, ACTION_DIM)).astype(np.float32)
        rows[d] = (basis, targets, np.ones(args.buffer_size, bool))
    previous = np.zeros((args.datasets, args.num_basis), np.float32)
    datasets = list(range(args.datasets))

    def fit() -> Any:
        return fit_table_across_processes(rows.__getitem__, datasets, previous, args.datasets, solver="highs")

    slots = -(-args.datasets // args.processes)
    parts = [np.zeros((slots, args.num_basis), np.float32), np.zeros(slots), np.zeros(slots)]
    fit_s = _best_of(fit, args.repeats)
    gather_s = _best_of(lambda: [allgather(p) for p in parts], args.repeats)
    if args.process_id == 0:
        print(json.dumps({"processes": args.processes, "split_fit_s": fit_s, "gather_s": gather_s}), flush=True)
    jax.distributed.shutdown()


def gather_cost(
    processes: int, datasets: int, buffer_size: int, num_basis: int, repeats: int = 3, timeout: float = 600
) -> dict[str, float]:
    """{"processes", "split_fit_s" (a process's solve of its datasets + the gather), "gather_s"} measured by
    `processes` local processes (one CPU device each)."""
    port = _free_port()
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    flags = ["--processes", str(processes), "--datasets", str(datasets), "--buffer_size", str(buffer_size)]
    flags += ["--num_basis", str(num_basis), "--repeats", str(repeats), "--port", str(port)]
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, *flags, "--process_id", str(p)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for p in range(processes)
    ]
    outputs = [p.communicate(timeout=timeout) for p in procs]
    failed = [i for i, p in enumerate(procs) if p.returncode != 0]
    if failed:
        raise RuntimeError(f"gather worker {failed[0]} failed:\n{outputs[failed[0]][1][-2000:]}")
    line = next(line for line in outputs[0][0].splitlines() if line.startswith("{"))
    return json.loads(line)


def main(argv: list[str] | None = None) -> None:
    """Run as a worker (with --process_id) or measure with --processes local workers and print the JSON."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--datasets", type=int, default=8)
    parser.add_argument("--buffer_size", type=int, default=512)
    parser.add_argument("--num_basis", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--port", type=int, default=0, help="(worker) the coordinator's port")
    parser.add_argument("--process_id", type=int, default=-1, help="(worker) this process's id")
    args = parser.parse_args(argv)
    if args.processes < 2 or args.datasets < args.processes:
        parser.error("--processes at least 2 and --datasets at least --processes")
    if args.process_id >= 0:
        worker(args)
        return
    print(json.dumps(gather_cost(args.processes, args.datasets, args.buffer_size, args.num_basis, args.repeats)))


if __name__ == "__main__":
    main()
