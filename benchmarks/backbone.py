"""Backbone throughput and the OpenVLA checkpoint converter: matmul peak, model steps, conversion speed and memory.

    python benchmarks/backbone.py [--parts A,B,C] [--steps 10] [--batch_size 32] [--llm_layers 1,3]

A. Matmul peak: float32 `jnp.matmul` of square (n, n) matrices (--matmul_sizes, default 2048 and 4096), jitted,
   warm, best of --matmul_repeats runs; FLOP/s = 2 n^3 / t. The best size gives the machine's peak.
B. Model throughput (--models, default tiny and small): configs/tiny.py's MoS-VLA and `small_config()` (the same
   model scaled up), random inputs of the real batch structure and a random coefficient table. The train step is
   the project's own (`make_train_step` on a `create_train_state` state, as the training loop builds it); the
   forward is `model(images, tokens, token_mask)` jitted over the split model state. Each function is lowered
   and compiled once (timed: "compile"), run twice to warm up, then timed over --steps calls (median). FLOPs:
   XLA's `cost_analysis()` of the compiled function, and the matmul FLOPs counted on the jaxpr (every
   dot_general, scan bodies times their length). XLA's analysis counts a while-loop body once, and the
   transformer layers run in an `nnx.scan`, so its figure misses (depth - 1) layers of every stack; the jaxpr
   count is the one used for achieved FLOP/s and the fraction of A's peak.
C. Converter: a synthetic OpenVLA checkpoint with the real OpenVLA-7B tensor names, shapes and bf16 dtype, but
   --llm_layers Llama decoder layers instead of 32 (default: two checkpoints, 1 and 3 layers, 2.5 and 3.4 GB),
   written with `safetensors_io.write_sharded` into a temporary directory, then
   `python -m mosvla_jax.convert.openvla SRC DST` run as a subprocess: wall time, peak resident memory
   (`ru_maxrss` of the converter, measured from a small launcher process so that this process's own memory does
   not leak into it, plus psutil sampling of its RSS every 0.1 s) and the size of the output. Time and memory
   are extrapolated to the full 32-layer checkpoint (linearly in the layer count, from two sizes). Target:
   the 15 GB checkpoint in <= 5 min with <= 2 GiB resident. Skipped with a message if the converter module
   is not there.

Prints a table per part and writes benchmarks/results/backbone.json (--output).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from typing import Any

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

from benchmarks.common import RESULTS_DIR, comma_separated, machine_info, write_json
from benchmarks.cpu_contention import contention, wait_until_quiet
from benchmarks.matmul_peak import matmul_peak, print_matmul
from benchmarks.model_configs import MODELS
from benchmarks.model_throughput import model_throughput, print_models
from benchmarks.openvla_converter import converter_benchmark, print_converter
from benchmarks.synthetic_openvla import LLAMA_7B

RESULTS = RESULTS_DIR / "backbone.json"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the parts named by --parts, print their tables, write the JSON (--output) and return it."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--parts", default="A,B,C", help="comma-separated subset of A (matmul), B (models), C (converter)"
    )
    parser.add_argument("--steps", type=int, default=10, help="timed calls per model function, after a warm-up")
    parser.add_argument("--batch_size", type=int, default=32)
    parser.add_argument("--models", default="tiny,small", help=f"comma-separated subset of {sorted(MODELS)}")
    parser.add_argument(
        "--unrolled_scan",
        action="store_true",
        help="also run every model with its layer "
        "scans unrolled (rows '<model>+unrolled'), a what-if for CPU training speed",
    )
    parser.add_argument("--matmul_sizes", default="2048,4096", help="comma-separated matrix sides for part A")
    parser.add_argument("--matmul_repeats", type=int, default=5)
    parser.add_argument(
        "--llm_layers",
        default="1,3",
        help="Llama layers of each synthetic checkpoint (C); two counts give a per-layer extrapolation to 32",
    )
    parser.add_argument(
        "--width_divisor",
        type=int,
        default=1,
        help="divide every width of the synthetic "
        "checkpoint (C) by this (1 = OpenVLA-7B's real shapes; 8 for a quick check)",
    )
    parser.add_argument(
        "--shard_gb", type=float, default=2.0, help="shard size limit of the synthetic checkpoint (C) in GiB"
    )
    parser.add_argument(
        "--shard_sweep",
        default="",
        help="comma-separated shard size limits (GiB) to convert "
        "the largest --llm_layers checkpoint with again (C), e.g. 0.5,5",
    )
    parser.add_argument("--vocab_size", type=int, default=LLAMA_7B["vocab_size"], help="embedding rows (C)")
    parser.add_argument(
        "--workdir", default=None, help="where the temporary checkpoints go (default: the system temporary directory)"
    )
    parser.add_argument(
        "--wait_quiet",
        type=float,
        default=0.0,
        help="before each part (and each model), wait "
        "up to this many seconds for other processes to use < 10%% of the CPUs",
    )
    parser.add_argument("--output", default=str(RESULTS), help="JSON file to write")
    args = parser.parse_args(argv)
    parts = {p.upper() for p in comma_separated(args.parts)}
    if not parts <= {"A", "B", "C"}:
        parser.error(f"--parts must be a subset of A,B,C, got {args.parts!r}")
    models = comma_separated(args.models)
    if unknown := [m for m in models if m not in MODELS]:
        parser.error(f"unknown --models {unknown}; choose from {sorted(MODELS)}")

    result: dict[str, Any] = {}
    load = {"start": os.getloadavg()}
    busy: dict[str, dict] = {}

    def quiet(part: str) -> dict[str, Any]:
        waited = wait_until_quiet(args.wait_quiet) if args.wait_quiet > 0 else 0.0
        return busy.setdefault(part, {"waited_for_quiet_s": waited})

    if "A" in parts:
        with contention(quiet("A")):
            result["matmul"] = matmul_peak(comma_separated(args.matmul_sizes, int), args.matmul_repeats)
        print_matmul(result["matmul"])
        load["after_A"] = os.getloadavg()
    if "B" in parts:
        peak = result.get("matmul", {}).get("peak_flops_per_s")
        rows = {}
        variants = [(m, False) for m in models] + [(m, True) for m in models if args.unrolled_scan]
        for name, unroll in variants:
            key = f"{name}+unrolled" if unroll else name
            with contention(quiet(f"B {key}")):
                row = model_throughput(MODELS[name](), args.batch_size, args.steps, unroll_scan=unroll)
            row["other_cpu_fraction"] = busy[f"B {key}"]["other_cpu_fraction"]
            row["layer_scan"] = "unrolled" if unroll else "scan"
            if peak:
                for fn in ("forward", "train_step"):
                    row[fn]["fraction_of_peak"] = row[fn]["flops_per_s"] / peak
            rows[key] = row
        result["models"] = rows
        print_models(rows, peak)
        load["after_B"] = os.getloadavg()
    if "C" in parts:
        with contention(quiet("C")):
            result["converter"] = converter_benchmark(
                comma_separated(args.llm_layers, int),
                width_divisor=args.width_divisor,
                vocab_size=args.vocab_size,
                max_shard_bytes=int(args.shard_gb * 1024**3),
                shard_sweep_gb=comma_separated(args.shard_sweep, float),
                workdir=args.workdir,
            )
        print_converter(result["converter"])
        load["after_C"] = os.getloadavg()
    result["machine"] = {
        **machine_info(),
        "memory_bytes": os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"),
        "load_average_1_5_15": load,
        "contention": busy,
    }
    print(
        "\nCPU share used by other processes while each part ran: "
        + ", ".join(f"{k} {v['other_cpu_fraction']:.0%}" for k, v in busy.items())
    )
    result["settings"] = {
        "parts": sorted(parts),
        "steps": args.steps,
        "batch_size": args.batch_size,
        "models": models,
        "unrolled_scan": args.unrolled_scan,
        "matmul_sizes": comma_separated(args.matmul_sizes, int),
        "llm_layers": comma_separated(args.llm_layers, int),
        "width_divisor": args.width_divisor,
        "vocab_size": args.vocab_size,
        "shard_gb": args.shard_gb,
        "shard_sweep_gb": comma_separated(args.shard_sweep, float),
    }
    write_json(args.output, result)
    return result


if __name__ == "__main__":
    main()
