"""The OpenVLA checkpoint converter's speed and peak memory on synthetic checkpoints (part C of backbone.py).

`converter_benchmark` writes synthetic checkpoints (`benchmarks.synthetic_openvla`) with a few Llama layers, runs
`python -m mosvla_jax.convert.openvla SRC DST` on each as a subprocess (`run_converter`: wall time, ru_maxrss,
sampled RSS) and extrapolates time and memory to the full 32-layer checkpoint (`extrapolate`), against the
target of the 15 GB checkpoint in <= 5 min with <= 2 GiB resident.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.common import MB, ROOT, directory_bytes
from benchmarks.synthetic_openvla import FULL_LLM_LAYERS, LLAMA_7B, checkpoint_bytes, write_synthetic_openvla

CONVERTER_MODULE = "mosvla_jax.convert.openvla"
TARGET_SECONDS = 300.0  # the full checkpoint in at most 5 minutes
TARGET_RSS_BYTES = 2 * 1024**3  # with at most 2 GiB resident


def converter_status() -> str | None:
    """None if `python -m mosvla_jax.convert.openvla --help` works, else why the converter part is skipped."""
    if importlib.util.find_spec(CONVERTER_MODULE) is None:
        return f"{CONVERTER_MODULE} does not exist yet"
    proc = subprocess.run(
        [sys.executable, "-m", CONVERTER_MODULE, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    if proc.returncode != 0:
        return f"`python -m {CONVERTER_MODULE} --help` failed (exit {proc.returncode}): {proc.stderr[-500:]}"
    return None


# Runs in a fresh, small process: a child's ru_maxrss starts from its parent's resident size (Linux keeps the
# high-water mark across fork and exec), so the converter is started from here, not from the benchmark process.
_LAUNCHER = r"""
import json, resource, subprocess, sys, time
import psutil
out, cmd = sys.argv[1], sys.argv[2:]
FIELDS = ("VmRSS", "RssAnon", "RssFile", "RssShmem")
def status(pid):
    values = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key, _, rest = line.partition(":")
            if key in FIELDS:
                values[key] = int(rest.split()[0]) * 1024
    return values
def tree_rss(p):
    total = p.memory_info().rss
    for c in p.children(recursive=True):
        try:
            total += c.memory_info().rss
        except psutil.Error:
            pass
    return total
start = time.perf_counter()
proc = subprocess.Popen(cmd)
watched = psutil.Process(proc.pid)
peak, peaks, at_peak = 0, dict.fromkeys(FIELDS, 0), {}
while proc.poll() is None:
    try:
        peak = max(peak, tree_rss(watched))
        now = status(proc.pid)
        if now.get("VmRSS", 0) > peaks["VmRSS"]:
            at_peak = now
        peaks = {k: max(v, now.get(k, 0)) for k, v in peaks.items()}
    except (psutil.Error, OSError):
        pass
    time.sleep(0.1)
seconds = time.perf_counter() - start
maxrss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
with open(out, "w") as f:
    json.dump({"returncode": proc.returncode, "seconds": seconds, "ru_maxrss_bytes": maxrss,
               "sampled_peak_rss_bytes": peak,
               "sampled_peak_bytes": {k.lower(): v for k, v in peaks.items()},
               "sampled_at_rss_peak_bytes": {k.lower(): v for k, v in at_peak.items()}}, f)
"""


def run_converter(src: str | Path, dst: str | Path, timeout: float = 3600.0) -> dict[str, Any]:
    """Run `python -m mosvla_jax.convert.openvla SRC DST` as a subprocess (through the launcher above).

    Returns {"returncode", "seconds" (wall time of the converter process), "ru_maxrss_bytes" (its peak
    resident set), "sampled_peak_rss_bytes" (psutil, every 0.1 s, the converter and its children),
    "sampled_peak_bytes" (peaks of /proc/PID/status VmRSS, RssAnon (heap), RssFile (mapped files, e.g. mmapped
    safetensors shards), RssShmem, each sampled every 0.1 s), "sampled_at_rss_peak_bytes" (the same fields at
    the sample with the largest VmRSS), "output_bytes"}. Raises RuntimeError if the converter fails.
    """
    with tempfile.TemporaryDirectory() as tmp:
        result_file = Path(tmp) / "result.json"
        subprocess.run(
            [
                sys.executable,
                "-c",
                _LAUNCHER,
                str(result_file),
                sys.executable,
                "-m",
                CONVERTER_MODULE,
                str(src),
                str(dst),
            ],
            cwd=ROOT,
            check=True,
            timeout=timeout,
        )
        result = json.loads(result_file.read_text())
    if result["returncode"] != 0:
        raise RuntimeError(f"the converter exited with {result['returncode']} on {src}")
    result["output_bytes"] = directory_bytes(dst)
    return result


def converter_benchmark(
    llm_layers: Sequence[int] = (1, 3),
    *,
    width_divisor: int = 1,
    vocab_size: int = LLAMA_7B["vocab_size"],
    max_shard_bytes: int = 2 * 1024**3,
    shard_sweep_gb: Sequence[float] = (),
    workdir: str | Path | None = None,
) -> dict[str, Any]:
    """Write a synthetic checkpoint per entry of `llm_layers`, convert it, delete both; extrapolate to 32 layers.
    Then the same for the largest layer count with each shard size limit of `shard_sweep_gb` (GiB).

    Returns {"skipped": reason} if the converter is missing, else {"runs": [{"llm_layers", "checkpoint":
    write_synthetic_openvla's dict, "convert": run_converter's dict, "convert_mb_per_s"}], "full": {"bytes",
    "seconds_linear_in_bytes", "rss_bytes_largest_run", and for X in seconds, rss_bytes (ru_maxrss),
    anon_bytes (RssAnon), output_bytes: "X_per_layer" and "X_per_layer_fit" (the value at 32 layers)},
    "target": {"full_seconds_estimate", "full_rss_bytes_estimate", "meets_time", "meets_memory", ...}}.
    "shard_sweep": runs like those of "runs" (with "max_shard_bytes"), one per `shard_sweep_gb` entry.
    The per-layer fits need two layer counts; with one, the time estimate is linear in bytes and the memory
    estimate is the measured peak. The converter's memory-mapped reads make its RSS include up to one shard
    of the source (RssFile), so the peak depends on `max_shard_bytes`.
    """
    reason = converter_status()
    if reason is not None:
        print(f"\nC. converter: skipped ({reason})")
        return {"skipped": reason}

    def convert_one(layers: int, shard_bytes: int) -> dict[str, Any]:
        with tempfile.TemporaryDirectory(prefix="openvla_synthetic_", dir=workdir) as tmp:
            src, dst = Path(tmp) / "src", Path(tmp) / "dst"
            checkpoint = write_synthetic_openvla(
                src, layers, width_divisor=width_divisor, vocab_size=vocab_size, max_shard_bytes=shard_bytes
            )
            print(
                f"wrote a synthetic checkpoint with {layers} Llama layers: {checkpoint['bytes'] / 1e9:.2f} GB "
                f"in {checkpoint['shards']} shards of <= {shard_bytes / 2**30:.2f} GiB, "
                f"{checkpoint['write_s']:.1f} s (+ {checkpoint['fsync_s']:.1f} s fsync); converting",
                flush=True,
            )
            convert = run_converter(src, dst)
        return {
            "llm_layers": layers,
            "max_shard_bytes": shard_bytes,
            "checkpoint": checkpoint,
            "convert": convert,
            "convert_mb_per_s": checkpoint["bytes"] / MB / convert["seconds"],
        }

    runs = [convert_one(layers, max_shard_bytes) for layers in llm_layers]
    sweep = [convert_one(max(llm_layers), int(gib * 1024**3)) for gib in shard_sweep_gb]
    full_bytes = checkpoint_bytes(FULL_LLM_LAYERS, width_divisor=width_divisor, vocab_size=vocab_size)
    layer_bytes = checkpoint_bytes(2, width_divisor=width_divisor, vocab_size=vocab_size) - checkpoint_bytes(
        1, width_divisor=width_divisor, vocab_size=vocab_size
    )
    full, target = extrapolate(runs, full_bytes, layer_bytes)
    return {
        "width_divisor": width_divisor,
        "vocab_size": vocab_size,
        "max_shard_bytes": max_shard_bytes,
        "runs": runs,
        "shard_sweep": sweep,
        "full": full,
        "target": target,
    }


def extrapolate(runs: list[dict[str, Any]], full_bytes: int, layer_bytes: int) -> tuple[dict, dict]:
    """Estimate the full checkpoint's conversion time and peak memory from `runs` (converter_benchmark's).

    Time: the larger (more cautious) of two estimates, linear in bytes from the largest run (which scales the
    fixed start-up cost too) and linear in the layer count through the two extreme runs (which a noisy machine
    can bend). Memory: the largest measured ru_maxrss, unless it grows by more than a tenth of a decoder layer's
    bytes per layer (the converter would then hold layers), in which case the per-layer fit.
    Returns ({"llm_layers", "bytes", "seconds_linear_in_bytes", "rss_bytes_largest_run", "X_per_layer",
    "X_per_layer_fit" for X in seconds, rss_bytes, anon_bytes, output_bytes}, target dict).
    """
    largest = max(runs, key=lambda r: r["llm_layers"])
    full: dict[str, Any] = {
        "llm_layers": FULL_LLM_LAYERS,
        "bytes": full_bytes,
        "seconds_linear_in_bytes": largest["convert"]["seconds"] * full_bytes / largest["checkpoint"]["bytes"],
        "rss_bytes_largest_run": max(r["convert"]["ru_maxrss_bytes"] for r in runs),
    }
    seconds, rss = full["seconds_linear_in_bytes"], full["rss_bytes_largest_run"]
    if len({r["llm_layers"] for r in runs}) >= 2:
        a = min(runs, key=lambda r: r["llm_layers"])
        span = largest["llm_layers"] - a["llm_layers"]
        for key, field in (
            ("seconds", "seconds"),
            ("rss_bytes", "ru_maxrss_bytes"),
            ("anon_bytes", "rssanon"),
            ("output_bytes", "output_bytes"),
        ):
            slope = (_field(largest["convert"], field) - _field(a["convert"], field)) / span
            full[f"{key}_per_layer"] = slope
            full[f"{key}_per_layer_fit"] = _field(largest["convert"], field) + slope * (
                FULL_LLM_LAYERS - largest["llm_layers"]
            )
        seconds = max(seconds, full["seconds_per_layer_fit"])
        if full["rss_bytes_per_layer"] > 0.1 * layer_bytes:
            rss = full["rss_bytes_per_layer_fit"]
    target = {
        "seconds": TARGET_SECONDS,
        "rss_bytes": TARGET_RSS_BYTES,
        "full_seconds_estimate": seconds,
        "full_rss_bytes_estimate": rss,
        "meets_time": seconds <= TARGET_SECONDS,
        "meets_memory": rss <= TARGET_RSS_BYTES,
    }
    return full, target


def _field(convert: dict[str, Any], field: str) -> float:
    return convert["sampled_peak_bytes"][field] if field.startswith("rss") else convert[field]


def print_converter(result: dict[str, Any]) -> None:
    """Print `converter_benchmark`'s result: one line per conversion (sizes, write and convert speed, peak
    memory by kind, output size), then the full checkpoint's estimates against the targets. Nothing if skipped."""
    if "skipped" in result:
        return
    print("\nC. OpenVLA converter on synthetic checkpoints (real shapes, bf16, fewer Llama layers)")
    print(
        f"{'layers':>6}{'shard':>10}{'size':>9}{'write':>10}{'convert':>10}{'MB/s':>7}{'maxrss':>10}{'sampled':>10}"
        f"{'anon':>10}{'file':>10}{'output':>9}"
    )
    for r in result["runs"] + result["shard_sweep"]:
        c, k = r["convert"], r["checkpoint"]
        peaks = c["sampled_peak_bytes"]
        print(
            f"{r['llm_layers']:>6}{r['max_shard_bytes'] / 2**30:>7.2f}GiB{k['bytes'] / 1e9:>7.2f}GB"
            f"{k['write_mb_per_s']:>6.0f}MB/s{c['seconds']:>9.1f}s"
            f"{r['convert_mb_per_s']:>7.0f}{c['ru_maxrss_bytes'] / 2**20:>7.0f}MiB"
            f"{c['sampled_peak_rss_bytes'] / 2**20:>7.0f}MiB{peaks['rssanon'] / 2**20:>7.0f}MiB"
            f"{peaks['rssfile'] / 2**20:>7.0f}MiB{c['output_bytes'] / 1e9:>7.2f}GB"
        )
    print(
        "(shard: size limit of the source shards; maxrss: ru_maxrss of the converter; sampled: psutil every "
        "0.1 s;\n anon / file: peak RssAnon / RssFile of /proc/PID/status, heap and mapped files)"
    )
    t, full = result["target"], result["full"]
    print(
        f"full checkpoint ({full['llm_layers']} layers, {full['bytes'] / 1e9:.1f} GB): "
        f"~{t['full_seconds_estimate']:.0f} s "
        f"(target {t['seconds']:.0f} s: {'met' if t['meets_time'] else 'NOT met'}), peak RSS "
        f"~{t['full_rss_bytes_estimate'] / 2**20:.0f} MiB (target {t['rss_bytes'] / 2**20:.0f} MiB: "
        f"{'met' if t['meets_memory'] else 'NOT met'})"
    )
