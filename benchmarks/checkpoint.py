"""How long a checkpoint holds up training: orbax asynchronous saves (the project's) against blocking saves.

    python benchmarks/checkpoint.py [--models tiny,small,medium] [--repeats 3] [--dir /fast/disk]

For each model, the real train state (`create_train_state`: parameters + Adam moments, float32; every float
redrawn from N(0, 1), since a fresh state's zero moments would compress to nothing) is saved through
the project's own `checkpoints.save` into a `checkpoints.make_manager` manager, with the coefficient table and a
metadata JSON, as the training loop does:
  - blocking (the reference: orbax with `enable_async_checkpointing=False`): the loop waits for the whole save;
  - asynchronous (the project's default): "blocked" is how long `save` holds the loop (orbax copies the arrays
    to host memory and starts the write), "total" is until `wait_until_finished()` returns (the write done);
  - seal: the digest (sha256 of every file) a training run writes once a save has finished;
  - restore: `checkpoints.restore` into the abstract state (what a resumed run does), arrays on the device,
    which checks the digest first ("of it digest": that check alone).
Each figure is the median of --repeats saves of distinct steps (the manager keeps the last 2, as training
does). Also recorded: parameter and state bytes, the bytes on disk of one checkpoint, and the load the machine
had (`benchmarks.cpu_contention.contention`). Checkpoints go to a temporary folder under --dir (default: the system's
temporary folder), removed at the end.

Models: "tiny" (configs/tiny.py, 0.3 M parameters), "small" (`benchmarks.model_configs.small_config`, 6 M), and
"medium": small with a Llama of width 1024, depth 8, SwiGLU 2752 (about 0.1 B parameters, 1.3 GB of state).

Prints a table and writes benchmarks/results/checkpoint.json (--output).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

import jax
import numpy as np
from ml_collections import ConfigDict

from benchmarks.common import MB, RESULTS_DIR, comma_separated, directory_bytes, machine_info, write_json
from benchmarks.cpu_contention import contention
from benchmarks.model_configs import small_config, tiny_config
from mosvla_jax import file_digest
from mosvla_jax.training import checkpoints
from mosvla_jax.training.state import abstract_train_state, create_train_state

RESULTS = RESULTS_DIR / "checkpoint.json"


def medium_config() -> ConfigDict:
    """`small_config()` with a larger Llama (width 1024, depth 8, 8 heads, SwiGLU 2752)."""
    c = small_config()
    c.model.llm.update(width=1024, depth=8, heads=8, kv_heads=8, mlp_dim=2752)
    return c


MODELS: dict[str, Callable[[], ConfigDict]] = {
    "tiny": tiny_config,
    "small": small_config,
    "medium": medium_config,
}


def _tree_bytes(tree: Any) -> int:
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)))


def _like_trained(state: Any, seed: int = 0) -> Any:
    """`state` with every floating array redrawn from N(0, 1): a fresh state's Adam moments are zeros, which
    compress to almost nothing on disk, while a trained run's do not."""
    leaves, treedef = jax.tree.flatten(state)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    redrawn = [
        jax.random.normal(k, x.shape, x.dtype) if jax.numpy.issubdtype(x.dtype, jax.numpy.floating) else x
        for k, x in zip(keys, leaves, strict=True)
    ]
    return jax.block_until_ready(jax.tree.unflatten(treedef, redrawn))


def measure(config: ConfigDict, folder: Path, repeats: int) -> dict[str, Any]:
    """Blocking and asynchronous save times, restore time and sizes of `config`'s train state.

    Returns {"params", "param_bytes", "state_bytes", "disk_bytes", "blocking_s", "async_blocked_s",
    "async_total_s", "seal_s", "verify_s", "restore_s" (medians over `repeats`), "samples": {name: [seconds, ...]}}.
    """
    config.workdir = str(folder)
    state = _like_trained(create_train_state(config).state)
    table = np.ones((8, config.model.head.num_basis), np.float32)
    meta = {"config": config.to_json(), "step": 0}
    samples: dict[str, list[float]] = {
        "blocking_s": [],
        "async_blocked_s": [],
        "async_total_s": [],
        "seal_s": [],
        "verify_s": [],
        "restore_s": [],
    }
    for asynchronous, name in ((False, "blocking"), (True, "async")):
        workdir = folder / name
        manager = checkpoints.make_manager(workdir, config.train, asynchronous=asynchronous)
        for step in range(1, repeats + 2):  # the first save is a warm-up (orbax's own set-up)
            start = time.perf_counter()
            checkpoints.save(manager, step, state, table, meta)
            returned = time.perf_counter()
            manager.wait_until_finished()
            done = time.perf_counter()
            if step == 1:
                continue
            if asynchronous:
                samples["async_blocked_s"].append(returned - start)
                samples["async_total_s"].append(done - start)
                start = time.perf_counter()  # the seal a training run adds once the save has finished
                file_digest.write_digest(checkpoints.checkpoint_dir(workdir) / str(step), {"finite": True})
                samples["seal_s"].append(time.perf_counter() - start)
            else:
                samples["blocking_s"].append(done - start)
        if asynchronous:
            abstract = abstract_train_state(config).state
            for _ in range(repeats):
                start = time.perf_counter()
                file_digest.verify_digest(checkpoints.checkpoint_dir(workdir) / str(manager.latest_step()))
                samples["verify_s"].append(time.perf_counter() - start)
                start = time.perf_counter()  # the restore checks the digest again: verify_s is part of it
                restored, _, _ = checkpoints.restore(manager, manager.latest_step(), abstract)
                jax.block_until_ready(restored)
                samples["restore_s"].append(time.perf_counter() - start)
            disk = directory_bytes(checkpoints.checkpoint_dir(workdir) / str(manager.latest_step()))
        manager.close()
    params = int(sum(x.size for x in jax.tree.leaves(state[0])))  # entry 0: the model; 1: the optimizer
    return {
        "params": params,
        "param_bytes": _tree_bytes(state[0]),
        "state_bytes": _tree_bytes(state),
        "disk_bytes": disk,
        **{k: statistics.median(v) for k, v in samples.items()},
        "samples": samples,
    }


def print_table(rows: dict[str, Any]) -> None:
    """One line per model: sizes, blocking save, asynchronous blocked / total, restore."""
    print(
        f"\n{'model':<8}{'params':>10}{'state MB':>10}{'disk MB':>9}{'blocking':>10}{'async: blocked':>16}"
        f"{'total':>9}{'hidden':>8}{'seal':>8}{'restore':>9}{'of it digest':>13}"
    )
    for name, r in rows.items():
        hidden = 1 - r["async_blocked_s"] / r["blocking_s"]
        print(
            f"{name:<8}{r['params'] / 1e6:>9.2f}M{r['state_bytes'] / MB:>10.1f}{r['disk_bytes'] / MB:>9.1f}"
            f"{r['blocking_s']:>9.3f}s{r['async_blocked_s']:>15.3f}s{r['async_total_s']:>8.3f}s{hidden:>8.0%}"
            f"{r['seal_s']:>7.3f}s{r['restore_s']:>8.3f}s{r['verify_s']:>12.3f}s"
        )
    print("(hidden: the share of the blocking save's time the loop no longer waits for)")


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Parse flags, measure every model, print the table, write the JSON and return it."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", default="tiny,small,medium", help=f"comma-separated, from {sorted(MODELS)}")
    parser.add_argument("--repeats", type=int, default=3, help="saves (and restores) timed per mode")
    parser.add_argument("--dir", default=tempfile.gettempdir(), help="where the temporary checkpoints go")
    parser.add_argument("--output", default=str(RESULTS), help="JSON file to write")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    models = comma_separated(args.models)
    unknown = sorted(set(models) - set(MODELS))
    if unknown:
        parser.error(f"unknown --models {unknown}; choose from {sorted(MODELS)}")
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    rows, machine = {}, {**machine_info(), "contention": {}}
    scratch = Path(tempfile.mkdtemp(prefix="mosvla_checkpoint_benchmark_", dir=args.dir))
    try:
        for name in models:
            print(f"measuring {name} ...", flush=True)
            record: dict[str, Any] = {}
            with contention(record):
                rows[name] = measure(MODELS[name](), scratch / name, args.repeats)
            machine["contention"][name] = record
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    print_table(rows)
    result = {"models": rows, "repeats": args.repeats, "jax": jax.__version__, "machine": machine}
    write_json(args.output, result)
    return result


if __name__ == "__main__":
    main()
