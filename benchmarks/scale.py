"""On paper, for users who outgrow one machine: per-device memory and FLOPs of the openvla_7b train step on a mesh.

    python benchmarks/scale.py [--devices 32] [--layouts replicated,fsdp,fsdp8] [--batch_size 320]
                               [--llm_depth N] [--config openvla_7b] [--frozen_dtype bfloat16]
                               [--output benchmarks/results/scale.json]

The project's real MoS-VLA train step (`make_train_step` with the shardings the training loop pins:
`state_shardings`, `batch_sharding`, `replicated`) is lowered and compiled ABSTRACTLY: the train state is
`abstract_train_state(config)` (jax.ShapeDtypeStruct leaves, no weights allocated), the batch and the coefficient
table are ShapeDtypeStructs carrying their shardings. The devices are fake CPU devices
(`XLA_FLAGS=--xla_force_host_platform_device_count=N`); when jax does not see --devices of them, the script
re-runs itself in a subprocess with that flag set.

Layouts (mesh (data, fsdp) of --devices devices):
  replicated  data = N, fsdp = 1: every device holds all parameters and optimizer moments.
  fsdp        data = 1, fsdp = N: arrays with >= config.mesh.min_shard_size elements split over fsdp on their
              largest divisible axis (the project's rule), the rest replicated.
  fsdp8       data = N / 8, fsdp = 8 (hybrid: fsdp inside groups of 8, data parallel across them).

Per layout, from the compiled program: `memory_analysis()` (per-device argument, output, alias (donated
arguments reused as outputs), temp and generated-code bytes; peak = argument + output - alias + temp + code),
which of 16, 32, 80 and 96 GB accelerators the peak fits, the matmul FLOPs per step counted on the jaxpr (scan
bodies times their length; `benchmarks.flop_counts.jaxpr_matmul_flops`) and per device, XLA's `cost_analysis()`
FLOPs (per device, scan bodies counted once), compile time (trace + lower + compile) and parameter counts.

--llm_depth D1,D2 compiles shallower Llama stacks and extrapolates every byte and FLOP figure linearly to the
config's depth (32 for Llama-2 7B); a single value equal to the config's depth (the default) measures directly.
Prints tables and writes benchmarks/results/scale.json (--output).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def _requested_devices(argv: Sequence[str], default: int = 32) -> int:
    """The value of --devices in `argv` (either "--devices N" or "--devices=N"), else `default`."""
    for i, arg in enumerate(argv):
        if arg == "--devices" and i + 1 < len(argv):
            return int(argv[i + 1])
        if arg.startswith("--devices="):
            return int(arg.split("=", 1)[1])
    return default


if __name__ == "__main__" and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    # before jax is imported: run as a script, this process gets the fake CPU devices itself (no re-run)
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={_requested_devices(sys.argv[1:])}"
    ).strip()
    os.environ.setdefault("JAX_PLATFORMS", "cpu")

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from ml_collections import ConfigDict  # noqa: E402

from benchmarks.common import RESULTS_DIR, ROOT, comma_separated, machine_info, write_json  # noqa: E402
from benchmarks.flop_counts import jaxpr_matmul_flops, xla_flops  # noqa: E402
from configs import openvla_7b, tiny  # noqa: E402
from mosvla_jax.data.batch import Batch  # noqa: E402
from mosvla_jax.models.param_count import parameter_counts  # noqa: E402
from mosvla_jax.training.sharding import batch_sharding, make_mesh, replicated, state_shardings  # noqa: E402
from mosvla_jax.training.state import abstract_train_state, learning_rate_schedule  # noqa: E402
from mosvla_jax.training.step import make_train_step  # noqa: E402

RESULTS = RESULTS_DIR / "scale.json"
CONFIGS = {"openvla_7b": openvla_7b.get_config, "tiny": tiny.get_config}
CAPACITIES_GB = (16, 32, 80, 96)
GB = 1e9
MEMORY_KINDS = ("argument", "output", "alias", "temp", "generated_code", "peak")


def layout_mesh(layout: str, devices: int) -> tuple[int, int]:
    """(data, fsdp) mesh sizes of a layout name: "replicated" (N, 1), "fsdp" (1, N), "fsdpK" (N / K, K)."""
    if layout == "replicated":
        return devices, 1
    if layout == "fsdp":
        return 1, devices
    if layout.startswith("fsdp") and layout[4:].isdigit():
        fsdp = int(layout[4:])
        if devices % fsdp:
            raise ValueError(f"layout {layout!r}: {fsdp} does not divide --devices {devices}")
        return devices // fsdp, fsdp
    raise ValueError(f"unknown layout {layout!r}; use replicated, fsdp or fsdpK (K divides --devices)")


def scale_config(
    name: str, batch_size: int, llm_depth: int | None = None, frozen_dtype: str | None = None
) -> ConfigDict:
    """configs/<name>.py's MoS-VLA config with train.batch_size = `batch_size` and (if given) llm.depth and the
    storage dtype of LoRA's frozen base weights (model.lora.frozen_dtype)."""
    config = CONFIGS[name]("mos_vla")
    config.train.batch_size = batch_size
    if llm_depth is not None:
        config.model.llm.depth = llm_depth
    if frozen_dtype:
        config.model.lora.frozen_dtype = frozen_dtype
    return config


def abstract_inputs(config: ConfigDict, mesh: jax.sharding.Mesh) -> tuple[Any, Any, Any, Any]:
    """Abstract (state, batch, coefficients) placed on `mesh` as the training loop places them, and the state's
    shardings.

    Returns (state: nnx.State of ShapeDtypeStructs with the `state_shardings` rule, batch: a Batch of
    ShapeDtypeStructs (images (B, S, S, 3) uint8, tokens / token_mask (B, L), actions (B, d_a), dataset_id (B,))
    split over all devices on B, coefficients: (D, k) float32 replicated, shardings), B =
    config.train.batch_size, S = config.model.image_size, L = config.data.max_prompt_tokens, D = training labs.
    """
    train_state = abstract_train_state(config)
    shardings = state_shardings(train_state.state, mesh, config.mesh.min_shard_size)
    state = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), train_state.state, shardings)
    B, S, L = config.train.batch_size, config.model.image_size, config.data.max_prompt_tokens
    split = batch_sharding(mesh)
    batch = Batch(
        images=jax.ShapeDtypeStruct((B, S, S, 3), jnp.uint8, sharding=split),
        tokens=jax.ShapeDtypeStruct((B, L), jnp.int32, sharding=split),
        token_mask=jax.ShapeDtypeStruct((B, L), jnp.bool_, sharding=split),
        actions=jax.ShapeDtypeStruct((B, config.model.action_dim), jnp.float32, sharding=split),
        dataset_id=jax.ShapeDtypeStruct((B,), jnp.int32, sharding=split),
    )
    num_datasets = sum(not lab.held_out for lab in config.data.datasets.values())
    coefficients = jax.ShapeDtypeStruct(
        (num_datasets, config.model.head.num_basis), jnp.float32, sharding=replicated(mesh)
    )
    return train_state.graphdef, state, batch, coefficients, shardings


def compile_layout(config: ConfigDict, data: int, fsdp: int) -> dict[str, Any]:
    """Lower and compile the train step abstractly on a (data, fsdp) mesh of the visible devices.

    Returns {"mesh": {"data", "fsdp"}, "compile_s", "trace_s", "lower_s", "memory": {kind: per-device bytes
    for kind in MEMORY_KINDS}, "flops_matmul" (whole step, jaxpr), "flops_matmul_per_device",
    "flops_xla_per_device" (cost_analysis), "state_bytes_per_device" (sum of the state's shards)}.
    """
    config = ConfigDict(config.to_dict())
    config.mesh.data, config.mesh.fsdp = data, fsdp
    start = time.perf_counter()
    mesh = make_mesh(config)
    graphdef, state, batch, coefficients, shardings = abstract_inputs(config, mesh)
    step = make_train_step(
        graphdef,
        config.train.gram_weight,
        learning_rate_schedule(config.train),
        state_shardings=shardings,
        batch_sharding=batch_sharding(mesh),
        replicated=replicated(mesh),
    )
    traced = step.trace(state, batch, coefficients)
    trace_s = time.perf_counter() - start
    lowered = traced.lower()
    lower_s = time.perf_counter() - start - trace_s
    compiled = lowered.compile()
    compile_s = time.perf_counter() - start
    flops = jaxpr_matmul_flops(step, state, batch, coefficients)
    m = compiled.memory_analysis()
    memory = {
        "argument": m.argument_size_in_bytes,
        "output": m.output_size_in_bytes,
        "alias": m.alias_size_in_bytes,
        "temp": m.temp_size_in_bytes,
        "generated_code": m.generated_code_size_in_bytes,
    }
    memory["peak"] = memory["argument"] + memory["output"] - memory["alias"] + memory["temp"] + memory["generated_code"]
    state_bytes = sum(_shard_bytes(x) for x in jax.tree.leaves(state))
    return {
        "mesh": {"data": data, "fsdp": fsdp},
        "trace_s": trace_s,
        "lower_s": lower_s,
        "compile_s": compile_s,
        "memory": {k: int(v) for k, v in memory.items()},
        "flops_matmul": flops,
        "flops_matmul_per_device": flops / mesh.size,
        "flops_xla_per_device": xla_flops(compiled),
        "state_bytes_per_device": state_bytes,
    }


def _shard_bytes(x: jax.ShapeDtypeStruct) -> int:
    shape = x.sharding.shard_shape(x.shape)
    return math.prod(shape) * jnp.dtype(x.dtype).itemsize


def extrapolate(rows: dict[int, dict[str, Any]], depth: int) -> dict[str, Any]:
    """Linear fit of every memory kind and FLOP figure over the measured llm depths, evaluated at `depth`.

    `rows` maps depth -> compile_layout result (two or more depths). Returns a row of the same form with
    "extrapolated_from" (the depths) and "per_llm_layer" (the fitted slope of each figure).
    """
    depths = sorted(rows)
    lo, hi = rows[depths[0]], rows[depths[-1]]
    span = depths[-1] - depths[0]

    def fit(a: float, b: float) -> tuple[float, float]:
        slope = (b - a) / span
        return b + slope * (depth - depths[-1]), slope

    out: dict[str, Any] = {
        "mesh": hi["mesh"],
        "extrapolated_from": depths,
        "per_llm_layer": {"memory": {}},
        "compile_s": hi["compile_s"],
        "trace_s": hi["trace_s"],
        "lower_s": hi["lower_s"],
        "memory": {},
    }
    for kind in MEMORY_KINDS:
        value, slope = fit(lo["memory"][kind], hi["memory"][kind])
        out["memory"][kind] = int(value)
        out["per_llm_layer"]["memory"][kind] = slope
    for key in ("flops_matmul", "flops_matmul_per_device", "flops_xla_per_device", "state_bytes_per_device"):
        out[key], out["per_llm_layer"][key] = fit(lo[key], hi[key])
    return out


def fits(peak_bytes: float) -> dict[str, bool]:
    """{"16GB": peak <= 16e9, ...} for each capacity in CAPACITIES_GB (decimal GB, as accelerators are sold)."""
    return {f"{c}GB": peak_bytes <= c * GB for c in CAPACITIES_GB}


def run(
    config_name: str,
    devices: int,
    layouts: Sequence[str],
    batch_size: int,
    llm_depths: Sequence[int] | None,
    frozen_dtype: str | None = None,
) -> dict[str, Any]:
    """Compile every layout (at each of `llm_depths`, extrapolating when they are not the config's depth).

    Returns {"config", "devices", "batch_size", "llm_depth", "params": {"total", "trainable", ...},
    "layouts": {name: row}, "settings": {...}}.
    """
    base = scale_config(config_name, batch_size, frozen_dtype=frozen_dtype)
    full_depth = int(base.model.llm.depth)
    depths = sorted(set(llm_depths or [full_depth]))
    if len(depths) == 1 and depths[0] != full_depth:
        print(f"note: one --llm_depth ({depths[0]}) != the config's {full_depth}: figures are for that depth")
    counts = parameter_counts(base.model)
    result: dict[str, Any] = {
        "config": config_name,
        "devices": devices,
        "batch_size": batch_size,
        "llm_depth": full_depth,
        "measured_llm_depths": depths,
        "params": counts,
        "model": {
            "image_size": int(base.model.image_size),
            "max_prompt_tokens": int(base.data.max_prompt_tokens),
            "lora_rank": int(base.model.lora.rank),
            "lora_alpha": float(base.model.lora.alpha),
            "frozen_dtype": str(base.model.lora.get("frozen_dtype", "float32")),
            "num_basis": int(base.model.head.num_basis),
            "dtype": str(base.model.dtype),
            "remat": bool(base.model.remat),
            "min_shard_size": int(base.mesh.min_shard_size),
        },
        "layouts": {},
    }
    for layout in layouts:
        data, fsdp = layout_mesh(layout, devices)
        measured = {}
        for depth in depths:
            config = scale_config(config_name, batch_size, depth, frozen_dtype)
            print(f"compiling {layout} (data={data}, fsdp={fsdp}), llm depth {depth} ...", flush=True)
            measured[depth] = compile_layout(config, data, fsdp)
            print(
                f"  {measured[depth]['compile_s']:.1f} s, peak {measured[depth]['memory']['peak'] / GB:.2f} GB/device",
                flush=True,
            )
        if len(depths) == 1:
            row = measured[depths[0]]
            row["extrapolated_from"] = None
        else:
            row = extrapolate(measured, full_depth)
            row["measured"] = {str(d): r for d, r in measured.items()}
        row["fits"] = fits(row["memory"]["peak"])
        result["layouts"][layout] = row
    return result


def print_tables(result: dict[str, Any]) -> None:
    """Parameter counts, per-device memory by kind with fits, and FLOPs / compile time per layout."""
    p, m = result["params"], result["model"]
    print(
        f"\n{result['config']} MoS-VLA train step, {result['devices']} devices, global batch "
        f"{result['batch_size']}, image {m['image_size']}, prompt {m['max_prompt_tokens']} tokens, LoRA r="
        f"{m['lora_rank']} alpha={m['lora_alpha']:g} (frozen base in {m.get('frozen_dtype', 'float32')}), k="
        f"{m['num_basis']}, {m['dtype']} compute, remat={m['remat']}"
    )
    print(
        f"parameters: total {p['total']:,} ({p['total'] / 1e9:.2f} B, LoRA factors excluded), trainable "
        f"{p['trainable']:,} ({p['trainable'] / 1e6:.1f} M)"
    )
    if len(result["measured_llm_depths"]) > 1:
        print(
            f"(llm depths {result['measured_llm_depths']} compiled; figures extrapolated linearly to "
            f"{result['llm_depth']} layers)"
        )
    print("\nPer-device memory (GB, XLA CPU memory_analysis; peak = argument + output - alias + temp + code)")
    print(
        f"{'layout':<12}{'mesh':>8}{'state':>8}{'arg':>8}{'output':>8}{'alias':>8}{'temp':>8}{'code':>8}"
        f"{'peak':>8}" + "".join(f"{c:>6}GB" for c in CAPACITIES_GB)
    )
    for name, row in result["layouts"].items():
        mem = row["memory"]
        mesh = f"{row['mesh']['data']}x{row['mesh']['fsdp']}"
        print(
            f"{name:<12}{mesh:>8}{row['state_bytes_per_device'] / GB:>8.2f}"
            + "".join(f"{mem[k] / GB:>8.2f}" for k in MEMORY_KINDS)
            + "".join(f"{'yes' if ok else 'no':>8}" for ok in row["fits"].values())
        )
    print("\nFLOPs and compile time")
    print(f"{'layout':<12}{'TFLOP/step':>12}{'TFLOP/dev':>11}{'XLA TFLOP/dev':>15}{'compile':>9}")
    for name, row in result["layouts"].items():
        print(
            f"{name:<12}{row['flops_matmul'] / 1e12:>12.1f}{row['flops_matmul_per_device'] / 1e12:>11.2f}"
            f"{row['flops_xla_per_device'] / 1e12:>15.2f}{row['compile_s']:>8.1f}s"
        )
    print(
        "(TFLOP: jaxpr matmul FLOPs, scan bodies x length, remat recompute included; XLA: cost_analysis of "
        "the per-device program, every scanned layer stack's body counted once)"
    )


def _device_flag_env(devices: int) -> dict[str, str]:
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    return {
        **os.environ,
        "XLA_FLAGS": " ".join([*flags, f"--xla_force_host_platform_device_count={devices}"]),
        "JAX_PLATFORMS": "cpu",
    }


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Parse flags; compile each layout (re-running in a subprocess with --devices fake CPU devices if jax sees
    another count), print the tables, write the JSON and return it."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="openvla_7b", choices=sorted(CONFIGS))
    parser.add_argument("--devices", type=int, default=32, help="fake CPU devices of the mesh")
    parser.add_argument(
        "--layouts", default="replicated,fsdp,fsdp8", help="comma-separated: replicated, fsdp (1 x N), fsdpK (N/K x K)"
    )
    parser.add_argument("--batch_size", type=int, default=320, help="global batch (split over all devices)")
    parser.add_argument(
        "--llm_depth",
        default="",
        help="comma-separated Llama depths to compile instead of the "
        "config's; two or more are extrapolated linearly to the config's depth",
    )
    parser.add_argument(
        "--frozen_dtype",
        default="",
        help="storage dtype of LoRA's frozen base weights "
        "(float32 or bfloat16); default: the config's model.lora.frozen_dtype",
    )
    parser.add_argument("--output", default=str(RESULTS), help="JSON file to write")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    layouts = comma_separated(args.layouts)
    for layout in layouts:
        try:
            layout_mesh(layout, args.devices)
        except ValueError as e:
            parser.error(str(e))
    if args.batch_size % args.devices:
        parser.error(f"--batch_size {args.batch_size} is not a multiple of --devices {args.devices}")
    output = Path(args.output).resolve()
    if jax.device_count() != args.devices or jax.default_backend() != "cpu":
        argv_list = list(sys.argv[1:] if argv is None else argv)
        if "--output" not in argv_list:
            argv_list += ["--output", str(output)]
        subprocess.run(
            [sys.executable, str(Path(__file__).resolve()), *argv_list],
            check=True,
            cwd=ROOT,
            env=_device_flag_env(args.devices),
        )
        return json.loads(output.read_text())
    depths = comma_separated(args.llm_depth, int) or None
    start = time.perf_counter()
    result = run(args.config, args.devices, layouts, args.batch_size, depths, args.frozen_dtype or None)
    result["total_s"] = time.perf_counter() - start
    result["machine"] = {
        **machine_info(),
        "backend": jax.default_backend(),
        "device_count": jax.device_count(),
    }
    print_tables(result)
    write_json(output, result)
    return result


if __name__ == "__main__":
    main()
