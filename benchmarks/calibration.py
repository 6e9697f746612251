"""What calibration costs at the paper's schedule: the share of training time spent refitting coefficients.

    python benchmarks/calibration.py [--models tiny,small] [--datasets 8] [--buffer_size 512] [--every 16]
                                     [--solver highs] [--repeats 3] [--output benchmarks/results/calibration_cost.json]

The paper refits every dataset's coefficients every `every` steps from a fixed buffer of `buffer_size` samples
per dataset. Per model (benchmarks/model_configs.py), on random inputs and the project's own functions:

- train step: `make_train_step` on a batch of `train.batch_size`, seconds per step;
- host calibration (one process), split into the buffer forwards (`make_basis_fn`, `calibration.forward_batch`
  samples per call, as `training.calibration.calibrate_table` makes them) and the solve (`solve_coefficients`
  with `--solver` over the D x buffer_size samples);
- device calibration (`calibration.on_device`): forward and irls solve as one jitted computation
  (`make_device_calibration`);
- what `calibration.samples = "recent"` adds to a train step: returning the batch's basis outputs and keeping
  them on the host (`RecentPairs`), seconds per step against the plain step;

- the multi-process gather (`--processes` local processes, benchmarks/calibration_gather.py): each solves its
  own datasets and all-gathers the table, as `training.calibration.fit_table_across_processes` does.

calibration share = calibration / (calibration + every x step). Prints a table and writes JSON (issue 15's
measurement; the cheaper schemes are compared in benchmarks/calibration_schemes.py).
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from typing import Any

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

import jax
import numpy as np

from benchmarks.calibration_gather import gather_cost
from benchmarks.common import RESULTS_DIR, comma_separated, machine_info, write_json
from benchmarks.model_configs import MODELS
from benchmarks.random_inputs import random_batch, random_coefficients
from mosvla_jax.skills import solve_coefficients
from mosvla_jax.training.recent_pairs import RecentPairs
from mosvla_jax.training.state import create_train_state, learning_rate_schedule
from mosvla_jax.training.step import make_basis_fn, make_device_calibration, make_train_step


def best_of(call: Callable[[], Any], repeats: int) -> float:
    """The fastest of `repeats` timed calls of `call` (after one untimed warm-up call), in seconds."""
    jax.block_until_ready(call())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - start)
    return min(times)


def calibration_cost(
    model: str,
    datasets: int,
    buffer_size: int,
    every: int,
    solver: str,
    repeats: int,
    processes: int = 0,
    seed: int = 0,
) -> dict[str, Any]:
    """Seconds per train step, per host calibration (forwards and solve) and per device calibration of
    `model` with `datasets` buffers of `buffer_size` samples, and the calibration share at one refit every
    `every` steps; with `processes` >= 2, also the gather of a refit split over that many local processes.
    Returns a dict of those figures and the settings."""
    config = MODELS[model]()
    batch_size, forward_batch = int(config.train.batch_size), int(config.calibration.forward_batch)
    num_basis = int(config.model.head.num_basis)
    train_state = create_train_state(config)
    graphdef = train_state.graphdef
    step_fn = make_train_step(graphdef, config.train.gram_weight, learning_rate_schedule(config.train))
    batch = jax.tree.map(jax.numpy.asarray, random_batch(config, batch_size, datasets, seed))
    coefficients = jax.numpy.asarray(random_coefficients(datasets, num_basis, seed))
    state = {"now": train_state.state}

    def train_step() -> Any:
        state["now"], metrics = step_fn(state["now"], batch, coefficients)
        return metrics["loss"]

    step_s = best_of(train_step, repeats)

    # calibration.samples = "recent": the step also returns its (basis, action, dataset) pairs, which the host
    # keeps; timed per step over 8 steps and one copy into the rings (training copies every 64 steps)
    recent_fn = make_train_step(
        graphdef, config.train.gram_weight, learning_rate_schedule(config.train), return_recent=True
    )
    pairs = RecentPairs(datasets, buffer_size, num_basis, int(config.model.action_dim), max_age=64, flush_after=8)

    def recent_steps() -> Any:
        for i in range(pairs.flush_after):
            state["now"], metrics, outputs = recent_fn(state["now"], batch, coefficients)
            pairs.add(i, *outputs)
        return metrics["loss"]

    recent_step_s = best_of(recent_steps, repeats) / pairs.flush_after

    basis_fn = make_basis_fn(graphdef)
    rows = datasets * buffer_size
    chunks = math.ceil(rows / forward_batch)
    chunk = jax.tree.map(jax.numpy.asarray, random_batch(config, forward_batch, datasets, seed + 1))

    def forwards() -> Any:
        return [basis_fn(state["now"], chunk) for _ in range(chunks)]

    forward_s = best_of(forwards, repeats)
    basis = np.asarray(basis_fn(state["now"], chunk))
    picks = np.random.default_rng(seed).integers(0, forward_batch, size=(datasets, buffer_size))
    buffer_basis = basis[picks]  # (D, m, k, d_a): real basis outputs of the random inputs
    targets = np.random.default_rng(seed + 2).normal(size=(datasets, buffer_size, basis.shape[-1]))
    targets = targets.astype(np.float32)
    solve_s = best_of(lambda: solve_coefficients(buffer_basis, targets, solver=solver).coefficients, repeats)

    device_chunk = math.gcd(buffer_size, forward_batch)
    device_fn = make_device_calibration(graphdef, device_chunk)
    buffers = jax.tree.map(lambda v: jax.numpy.asarray(np.asarray(v)[picks]), chunk)  # (D, m, ...) per field
    mask = jax.numpy.ones((datasets, buffer_size), bool)
    device_s = best_of(lambda: device_fn(state["now"], buffers, mask).coefficients, repeats)

    host_s = forward_s + solve_s
    training_s = every * step_s
    split = gather_cost(processes, datasets, buffer_size, num_basis, repeats) if processes >= 2 else None
    return {
        "model": model,
        "datasets": datasets,
        "buffer_size": buffer_size,
        "every": every,
        "batch_size": batch_size,
        "forward_batch": forward_batch,
        "solver": solver,
        "step_s": step_s,
        "recent_step_s": recent_step_s,
        "recent_step_overhead": recent_step_s / step_s - 1.0,
        "forward_s": forward_s,
        "solve_s": solve_s,
        "host_calibration_s": host_s,
        "device_calibration_s": device_s,
        "host_share": host_s / (host_s + training_s),
        "forward_share": forward_s / (host_s + training_s),
        "solve_share": solve_s / (host_s + training_s),
        "device_share": device_s / (device_s + training_s),
        "buffer_forwards_per_training_sample": rows / (every * batch_size),
        "processes": processes if split else 1,
        "gather_s": split["gather_s"] if split else float("nan"),
        "split_fit_s": split["split_fit_s"] if split else float("nan"),
        "gather_share": split["gather_s"] / (host_s + training_s) if split else float("nan"),
    }


def print_table(rows: list[dict[str, Any]]) -> None:
    """One line per model: times and shares."""
    print(
        "| model | D x m | every | step s (recent) | forwards s | solve s | host share (forward / solve) | device s | "
        "device share | gather s (processes) | gather share | buffer forwards per training sample |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['model']} | {r['datasets']} x {r['buffer_size']} | {r['every']} | {r['step_s']:.3f} "
            f"({r['recent_step_s']:.3f}) | "
            f"{r['forward_s']:.3f} | {r['solve_s']:.3f} | {r['host_share']:.0%} ({r['forward_share']:.0%} / "
            f"{r['solve_share']:.0%}) | {r['device_calibration_s']:.3f} | {r['device_share']:.0%} | "
            f"{r['gather_s']:.4f} ({r['processes']}) | {r['gather_share']:.2%} | "
            f"{r['buffer_forwards_per_training_sample']:.1f} |"
        )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the measurement for each model of --models; print the table and write --output. Returns the JSON."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", default="tiny,small", help=f"comma list of {sorted(MODELS)}")
    parser.add_argument("--datasets", type=int, default=8, help="datasets calibrated (tiny run: 8; paper: 27)")
    parser.add_argument("--buffer_size", type=int, default=512, help="samples per dataset buffer (paper: 512)")
    parser.add_argument("--every", type=int, default=16, help="train steps between refits (paper: 16)")
    parser.add_argument("--solver", default="highs", help="host solver (mosvla_jax.skills.SOLVERS)")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per figure (the fastest is kept)")
    parser.add_argument("--processes", type=int, default=2, help="local processes for the gather (0: skip it)")
    parser.add_argument("--output", default=str(RESULTS_DIR / "calibration_cost.json"))
    args = parser.parse_args(argv)
    models = comma_separated(args.models)
    unknown = [m for m in models if m not in MODELS]
    if unknown or not models or min(args.datasets, args.buffer_size, args.every, args.repeats) < 1:
        parser.error(
            f"--models from {sorted(MODELS)} (got {models}); --datasets, --buffer_size, --every and "
            "--repeats at least 1"
        )
    if args.processes == 1 or args.processes < 0 or (args.processes and args.datasets < args.processes):
        parser.error(f"--processes 0 (no gather) or 2 to --datasets (got {args.processes})")
    rows = [
        calibration_cost(m, args.datasets, args.buffer_size, args.every, args.solver, args.repeats, args.processes)
        for m in models
    ]
    print_table(rows)
    result = {"machine": machine_info(), "models": {r["model"]: r for r in rows}}
    write_json(args.output, result)
    return result


if __name__ == "__main__":
    main()
