"""Forward and train-step speed of a MoS-VLA config on random inputs (part B of backbone.py).

The train step is the project's own (`make_train_step` on a `create_train_state` state, as the training loop
builds it); the forward is `model(images, tokens, token_mask)` jitted over the split model state. Each is
lowered and compiled once (timed), run twice to warm up, then timed call by call; FLOPs come from
`benchmarks.flop_counts`.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from flax.typing import Missing
from ml_collections import ConfigDict

from benchmarks.flop_counts import gflops, jaxpr_matmul_flops, xla_flops
from benchmarks.random_inputs import random_batch, random_coefficients
from mosvla_jax.training.state import create_train_state, learning_rate_schedule
from mosvla_jax.training.step import make_train_step


def _time_calls(call: Callable[[], Any], steps: int) -> list[float]:
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - start)
    return times


@contextlib.contextmanager
def unrolled_layer_scans() -> Iterator[None]:
    """Within the block, every `nnx.scan` the models trace runs with `unroll=True` (all iterations inlined).

    A what-if for CPU: XLA runs the backward pass of a scanned layer stack much slower than the same layers
    unrolled (see benchmarks/README.md), and for a few layers compiles it slower too. The models call
    `nnx.scan` through the `nnx` module at trace time, so swapping the attribute reaches them.
    """
    original = nnx.scan

    def scan(f: Any = Missing, **kwargs: Any) -> Any:
        return original(f, **{**kwargs, "unroll": True})

    nnx.scan = scan
    try:
        yield
    finally:
        nnx.scan = original


def model_throughput(
    config: ConfigDict, batch_size: int = 32, steps: int = 10, seed: int = 0, unroll_scan: bool = False
) -> dict[str, Any]:
    """Forward and train-step speed of one config on random inputs; `unroll_scan` traces the model inside
    `unrolled_layer_scans()`.

    Returns {"params", "batch_size", "decoder_tokens", "forward": {...}, "train_step": {...}}, each of the last
    two {"compile_s" (trace + lower + XLA compile), "median_s", "min_s", "samples_per_s", "flops_xla",
    "flops_matmul", "flops_per_s" (matmul FLOPs / median time)}.
    """
    with unrolled_layer_scans() if unroll_scan else contextlib.nullcontext():
        return _model_throughput(config, batch_size, steps, seed)


def _model_throughput(config: ConfigDict, batch_size: int, steps: int, seed: int) -> dict[str, Any]:
    num_datasets = sum(not lab.held_out for lab in config.data.datasets.values())
    train_state = create_train_state(config)
    step_fn = make_train_step(train_state.graphdef, config.train.gram_weight, learning_rate_schedule(config.train))
    batch = jax.device_put(random_batch(config, batch_size, num_datasets, seed))
    coefficients = jax.device_put(random_coefficients(num_datasets, config.model.head.num_basis, seed + 1))

    model, _ = nnx.merge(train_state.graphdef, train_state.state)
    params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
    model_def, model_state = nnx.split(model)
    images = batch.images.astype(jnp.float32) / 255.0

    def forward(state: nnx.State, images: jax.Array, tokens: jax.Array, token_mask: jax.Array) -> jax.Array:
        return nnx.merge(model_def, state)(images, tokens, token_mask)

    forward_jit = jax.jit(forward)
    forward_args = (model_state, images, batch.tokens, batch.token_mask)
    start = time.perf_counter()
    forward_compiled = forward_jit.lower(*forward_args).compile()
    forward_compile = time.perf_counter() - start
    for _ in range(2):
        forward_compiled(*forward_args).block_until_ready()
    forward_times = _time_calls(lambda: forward_compiled(*forward_args), steps)
    forward_row = _row(
        forward_compile,
        forward_times,
        batch_size,
        xla_flops(forward_compiled),
        jaxpr_matmul_flops(forward, *forward_args),
    )

    state = train_state.state
    step_flops = jaxpr_matmul_flops(step_fn, state, batch, coefficients)
    start = time.perf_counter()
    step_compiled = step_fn.lower(state, batch, coefficients).compile()
    step_compile = time.perf_counter() - start
    for _ in range(2):  # warm-up; the second call is the first on a state the step itself made (and donates)
        state, metrics = step_compiled(state, batch, coefficients)
        jax.block_until_ready((state, metrics))
    step_times = []
    for _ in range(steps):
        begin = time.perf_counter()
        state, metrics = step_compiled(state, batch, coefficients)
        jax.block_until_ready((state, metrics))
        step_times.append(time.perf_counter() - begin)
    step_row = _row(step_compile, step_times, batch_size, xla_flops(step_compiled), step_flops)
    step_row["loss"] = float(metrics["loss"])
    tokens = 1 + model.num_image_tokens + config.data.max_prompt_tokens - 1 + model.action_dim
    return {
        "params": params,
        "batch_size": batch_size,
        "steps": steps,
        "decoder_tokens": tokens,
        "image_size": int(config.model.image_size),
        "forward": forward_row,
        "train_step": step_row,
    }


def _row(compile_s: float, times: list[float], batch_size: int, flops_xla: float, flops_matmul: float) -> dict:
    median = float(np.median(times))
    return {
        "compile_s": compile_s,
        "median_s": median,
        "min_s": min(times),
        "samples_per_s": batch_size / median,
        "flops_xla": flops_xla,
        "flops_matmul": flops_matmul,
        "flops_per_s": flops_matmul / median,
    }


def print_models(rows: dict[str, Any], peak: float | None) -> None:
    """Print one line per model and function of `rows` ({name: model_throughput's dict}): params, compile time,
    ms/step, samples/s, jaxpr and XLA GFLOP, GFLOP/s and its share of the matmul `peak` FLOP/s (when given)."""
    print("\nB. model throughput (median; FLOP/s from jaxpr matmul FLOPs)")
    print(
        f"{'model':<15}{'fn':<7}{'params':>10}{'batch':>6}{'compile':>9}{'ms/step':>9}{'samples/s':>10}"
        f"{'GFLOP':>8}{'XLA GFLOP':>10}{'GFLOP/s':>9}{'of peak':>8}"
    )
    for name, row in rows.items():
        for fn in ("forward", "train_step"):
            r = row[fn]
            share = f"{r['flops_per_s'] / peak:.0%}" if peak else "-"
            print(
                f"{name:<15}{'fwd' if fn == 'forward' else 'train':<7}{row['params']:>10,}{row['batch_size']:>6}"
                f"{r['compile_s']:>8.1f}s{r['median_s'] * 1e3:>9.1f}{r['samples_per_s']:>10.1f}"
                f"{r['flops_matmul'] / 1e9:>8.2f}{r['flops_xla'] / 1e9:>10.2f}{gflops(r['flops_per_s']):>9}"
                f"{share:>8}"
            )
