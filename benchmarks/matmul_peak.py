"""The machine's matmul peak: the best FLOP/s of a jitted float32 square matmul (part A of backbone.py)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.flop_counts import gflops


def matmul_peak(sizes: Sequence[int] = (2048, 4096), repeats: int = 5, seed: int = 0) -> dict[str, Any]:
    """Best-of-`repeats` time of a jitted float32 (n, n) @ (n, n) for each n in `sizes`, after a warm-up call.

    Returns {"dtype", "repeats", "sizes": {str(n): {"best_s", "median_s", "flops", "flops_per_s"}},
    "peak_flops_per_s" (the best size), "peak_size"}.
    """
    matmul = jax.jit(jnp.matmul)
    rows = {}
    for n in sizes:
        ka, kb = jax.random.split(jax.random.key(seed + n))
        a = jax.random.normal(ka, (n, n), jnp.float32)
        b = jax.random.normal(kb, (n, n), jnp.float32)
        matmul(a, b).block_until_ready()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            matmul(a, b).block_until_ready()
            times.append(time.perf_counter() - start)
        flops = 2.0 * n**3
        rows[str(n)] = {
            "best_s": min(times),
            "median_s": float(np.median(times)),
            "flops": flops,
            "flops_per_s": flops / min(times),
        }
    peak = max(rows, key=lambda n: rows[n]["flops_per_s"])
    return {
        "dtype": "float32",
        "repeats": repeats,
        "sizes": rows,
        "peak_flops_per_s": rows[peak]["flops_per_s"],
        "peak_size": int(peak),
    }


def print_matmul(result: dict[str, Any]) -> None:
    """Print `matmul_peak`'s result: one line per size (best, median, GFLOP/s), then the peak."""
    print(f"\nA. matmul peak ({result['dtype']}, best of {result['repeats']})")
    print(f"{'n':>6}{'best':>11}{'median':>11}{'GFLOP/s':>10}")
    for n, row in result["sizes"].items():
        print(f"{n:>6}{row['best_s'] * 1e3:>9.1f}ms{row['median_s'] * 1e3:>9.1f}ms{gflops(row['flops_per_s']):>10}")
    print(f"peak: {gflops(result['peak_flops_per_s'])} GFLOP/s (n = {result['peak_size']})")
