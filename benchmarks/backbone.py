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
import contextlib
import importlib.util
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `configs` is a top-level folder of the repository, not part of the package
    sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import ml_dtypes  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402
from flax.typing import Missing  # noqa: E402
from ml_collections import ConfigDict  # noqa: E402

from configs import tiny  # noqa: E402
from mosvla_jax.convert.safetensors_io import write_sharded  # noqa: E402
from mosvla_jax.data.prompts import train_prompt_tokenizer  # noqa: E402
from mosvla_jax.training.state import create_train_state, learning_rate_schedule  # noqa: E402
from mosvla_jax.training.step import make_train_step  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "backbone.json"
CONVERTER_MODULE = "mosvla_jax.convert.openvla"
FULL_LLM_LAYERS = 32  # Llama-2 7B
TARGET_SECONDS = 300.0  # the full checkpoint in at most 5 minutes
TARGET_RSS_BYTES = 2 * 1024**3  # with at most 2 GiB resident
MB = 1e6


# ====================================================================== A. matmul peak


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


# ====================================================================== B. model throughput


def small_config() -> ConfigDict:
    """The "small" MoS-VLA: configs/tiny.py's model scaled up, still CPU-sized.

    Images 64 x 64; two ViTs (DINOv2-like with 4 registers, class token and LayerScale; SigLIP-like without)
    of width 128, depth 4, 4 heads, patch 8 (64 patches, features from block 3); projector 256 -> 512 -> 256;
    Llama decoder of width 256, depth 4, 4 heads (no GQA), SwiGLU 688 (Llama-2's 11008 / 4096 ratio); basis
    head MLP-ResNet of width 256, k = 16. Prompts of 32 tokens, so the decoder reads 1 + 64 + 31 + 7 = 103
    tokens. Everything else (float32, no LoRA, no remat, training recipe) is as in configs/tiny.py.
    """
    c = tiny.get_config("mos_vla")
    c.workdir = "runs/benchmark_small"
    c.data.image_size = 64
    c.model.image_size = 64
    dino, siglip = c.model.vision.dino, c.model.vision.siglip
    c.model.vision.dino = tiny._vit(
        width=128,
        depth=4,
        heads=4,
        patch=8,
        registers=4,
        class_token=True,
        layerscale=True,
        mean=dino.mean,
        std=dino.std,
    )
    c.model.vision.siglip = tiny._vit(
        width=128,
        depth=4,
        heads=4,
        patch=8,
        registers=0,
        class_token=False,
        layerscale=False,
        mean=siglip.mean,
        std=siglip.std,
    )
    c.model.projector_hidden = 512
    c.model.llm.width = 256
    c.model.llm.depth = 4
    c.model.llm.heads = 4
    c.model.llm.kv_heads = 4
    c.model.llm.mlp_dim = 688
    c.model.head.hidden = 256
    return c


MODELS: dict[str, Callable[[], ConfigDict]] = {"tiny": lambda: tiny.get_config("mos_vla"), "small": small_config}


def random_batch(config: ConfigDict, batch_size: int, num_datasets: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A batch with the structure of `FrameSet.batch`, filled with random values.

    Returns {"images": (B, S, S, 3) uint8 with S = config.model.image_size, "tokens": (B, L) int32 (bos = 1
    first, random ids, zero padding), "token_mask": (B, L) bool (random lengths 4 .. L), "actions": (B, d_a)
    float32, "dataset_id": (B,) int32 in [0, num_datasets)} with L = config.data.max_prompt_tokens.
    """
    rng = np.random.default_rng(seed)
    S, L, B = config.model.image_size, config.data.max_prompt_tokens, batch_size
    lengths = rng.integers(min(4, L), L + 1, size=B)
    token_mask = np.arange(L)[None, :] < lengths[:, None]
    tokens = rng.integers(4, config.data.tokenizer_vocab_size, size=(B, L)).astype(np.int32)
    tokens[:, 0] = 1
    tokens[~token_mask] = 0
    return {
        "images": rng.integers(0, 256, size=(B, S, S, 3), dtype=np.uint8),
        "tokens": tokens,
        "token_mask": token_mask,
        "actions": rng.normal(size=(B, config.model.action_dim)).astype(np.float32),
        "dataset_id": rng.integers(0, num_datasets, size=B).astype(np.int32),
    }


def jaxpr_matmul_flops(fn: Callable, *args: Any) -> float:
    """Matmul FLOPs of `fn(*args)`: 2 * prod(output) * prod(contracted dims) summed over every dot_general of
    its jaxpr, with the body of a scan counted `length` times (and the larger branch of a cond)."""
    return _jaxpr_flops(jax.make_jaxpr(fn)(*args).jaxpr)


def _jaxpr_flops(jaxpr: Any) -> float:
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (contract, _), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval.shape
            total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * math.prod(lhs[d] for d in contract)
            continue
        subs = [_jaxpr_flops(j) for j in _sub_jaxprs(eqn.params)]
        if name == "scan":
            total += eqn.params["length"] * sum(subs)
        elif name == "cond":
            total += max(subs, default=0.0)
        else:  # pjit, remat, custom_jvp/vjp calls, while (body counted once: trip count unknown)
            total += sum(subs)
    return total


def _sub_jaxprs(params: dict[str, Any]) -> Iterator[Any]:
    for value in params.values():
        for item in value if isinstance(value, tuple | list) else (value,):
            if isinstance(item, jax.extend.core.ClosedJaxpr):
                yield item.jaxpr
            elif isinstance(item, jax.extend.core.Jaxpr):
                yield item


def xla_flops(compiled: Any) -> float:
    """FLOPs that XLA's cost analysis reports for a compiled function (while-loop bodies counted once)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):
        cost = cost[0]
    return float(cost.get("flops", 0.0))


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
    num_datasets = sum(not lab.held_out for lab in config.data.labs.values())
    train_state = create_train_state(config)
    step_fn = make_train_step(train_state.graphdef, config.train.gram_weight, learning_rate_schedule(config.train))
    batch = jax.device_put(random_batch(config, batch_size, num_datasets, seed))
    rng = np.random.default_rng(seed + 1)
    coefficients = jax.device_put(rng.normal(size=(num_datasets, config.model.head.num_basis)).astype(np.float32))

    model, _ = nnx.merge(train_state.graphdef, train_state.state)
    params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
    model_def, model_state = nnx.split(model)
    images = batch["images"].astype(jnp.float32) / 255.0

    def forward(state: nnx.State, images: jax.Array, tokens: jax.Array, token_mask: jax.Array) -> jax.Array:
        return nnx.merge(model_def, state)(images, tokens, token_mask)

    forward_jit = jax.jit(forward)
    forward_args = (model_state, images, batch["tokens"], batch["token_mask"])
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


# ====================================================================== C. synthetic checkpoint and converter

LLAMA_7B = {
    "hidden_size": 4096,
    "intermediate_size": 11008,
    "num_attention_heads": 32,
    "num_key_value_heads": 32,
    "vocab_size": 32064,
}


def _vit_shapes(prefix: str, width: int, depth: int, mlp: int, *, dino: bool) -> dict[str, tuple[int, ...]]:
    shapes: dict[str, tuple[int, ...]] = {}
    if dino:
        shapes[prefix + "cls_token"] = (1, 1, width)
        shapes[prefix + "reg_token"] = (1, 4, width)
    shapes[prefix + "pos_embed"] = (1, 256, width)
    shapes[prefix + "patch_embed.proj.weight"] = (width, 3, 14, 14)
    shapes[prefix + "patch_embed.proj.bias"] = (width,)
    for i in range(depth):
        b = f"{prefix}blocks.{i}."
        shapes |= {
            b + "norm1.weight": (width,),
            b + "norm1.bias": (width,),
            b + "attn.qkv.weight": (3 * width, width),
            b + "attn.qkv.bias": (3 * width,),
            b + "attn.proj.weight": (width, width),
            b + "attn.proj.bias": (width,),
        }
        if dino:
            shapes[b + "ls1.scale_factor"] = (width,)
        shapes |= {
            b + "norm2.weight": (width,),
            b + "norm2.bias": (width,),
            b + "mlp.fc1.weight": (mlp, width),
            b + "mlp.fc1.bias": (mlp,),
            b + "mlp.fc2.weight": (width, mlp),
            b + "mlp.fc2.bias": (width,),
        }
        if dino:
            shapes[b + "ls2.scale_factor"] = (width,)
    shapes |= {prefix + "norm.weight": (width,), prefix + "norm.bias": (width,)}
    if not dino:
        p = prefix + "attn_pool."
        shapes |= {
            p + "latent": (1, 1, width),
            p + "q.weight": (width, width),
            p + "q.bias": (width,),
            p + "kv.weight": (2 * width, width),
            p + "kv.bias": (2 * width,),
            p + "proj.weight": (width, width),
            p + "proj.bias": (width,),
            p + "norm.weight": (width,),
            p + "norm.bias": (width,),
            p + "mlp.fc1.weight": (mlp, width),
            p + "mlp.fc1.bias": (mlp,),
            p + "mlp.fc2.weight": (width, mlp),
            p + "mlp.fc2.bias": (width,),
        }
    return shapes


def openvla_tensor_shapes(
    num_llm_layers: int = FULL_LLM_LAYERS, *, width_divisor: int = 1, vocab_size: int = LLAMA_7B["vocab_size"]
) -> dict[str, tuple[int, ...]]:
    """OpenVLA-7B's Hugging Face tensor names and torch shapes (Linear weights (out, in)), in checkpoint order.

    DINOv2 ViT-L/14 reg4 (`vision_backbone.featurizer.`, 24 blocks, width 1024, MLP 4096), SigLIP SO400M/14
    (`vision_backbone.fused_featurizer.`, 27 blocks, width 1152, MLP 4304, attention pool), the fused GELU
    projector (`projector.fc1/2/3`: 2176 -> 8704 -> 4096 -> 4096) and Llama-2 (`language_model.`) with
    `num_llm_layers` decoder layers (width 4096, MLP 11008) and a `vocab_size` x 4096 embedding and lm_head.
    `width_divisor` divides every width and hidden size (not the 256 patches, 14 x 14 x 3 patch or the block
    counts), for small test checkpoints with the same names; it must keep widths divisible by 16 heads (ViTs)
    and 32 heads (Llama), e.g. 1, 2, 4 or 8. Returns {name: shape}.
    """
    d = width_divisor
    if d < 1 or 1024 % (16 * d) or 1152 % (16 * d) or 4096 % (32 * d):
        raise ValueError(f"width_divisor={d} must divide the widths into whole heads; use 1, 2, 4 or 8")
    dino, siglip, llm, mlp = 1024 // d, 1152 // d, 4096 // d, 11008 // d
    shapes = _vit_shapes("vision_backbone.featurizer.", dino, 24, 4096 // d, dino=True)
    shapes |= _vit_shapes("vision_backbone.fused_featurizer.", siglip, 27, 4304 // d, dino=False)
    fused = dino + siglip
    shapes |= {
        "projector.fc1.weight": (4 * fused, fused),
        "projector.fc1.bias": (4 * fused,),
        "projector.fc2.weight": (llm, 4 * fused),
        "projector.fc2.bias": (llm,),
        "projector.fc3.weight": (llm, llm),
        "projector.fc3.bias": (llm,),
    }
    shapes["language_model.model.embed_tokens.weight"] = (vocab_size, llm)
    for i in range(num_llm_layers):
        b = f"language_model.model.layers.{i}."
        shapes |= {b + f"self_attn.{p}_proj.weight": (llm, llm) for p in "qkvo"}
        shapes |= {
            b + "mlp.gate_proj.weight": (mlp, llm),
            b + "mlp.up_proj.weight": (mlp, llm),
            b + "mlp.down_proj.weight": (llm, mlp),
            b + "input_layernorm.weight": (llm,),
            b + "post_attention_layernorm.weight": (llm,),
        }
    shapes["language_model.model.norm.weight"] = (llm,)
    shapes["language_model.lm_head.weight"] = (vocab_size, llm)
    return shapes


def checkpoint_bytes(num_llm_layers: int = FULL_LLM_LAYERS, **kwargs: Any) -> int:
    """Size in bytes of the bf16 tensors of `openvla_tensor_shapes(num_llm_layers, **kwargs)`."""
    return 2 * sum(math.prod(s) for s in openvla_tensor_shapes(num_llm_layers, **kwargs).values())


def _synthetic_tensors(shapes: dict[str, tuple[int, ...]], seed: int) -> Iterator[tuple[str, np.ndarray]]:
    """One bf16 tensor at a time, cut from one fixed 64 MB block of N(0, 0.02^2) values (tiled where a tensor
    is larger); norms and LayerScale factors around 1. Tiling is a memory copy, so 3 GB take seconds, not
    minutes, and the values have the entropy of real bf16 weights: a repeat every 64 MB is far beyond what a
    per-chunk compressor (orbax / tensorstore) can see, so output sizes stay realistic."""
    block = np.random.default_rng(seed).standard_normal(1 << 25, dtype=np.float32) * 0.02
    block = block.astype(ml_dtypes.bfloat16)
    for i, (name, shape) in enumerate(shapes.items()):
        size = math.prod(shape)
        if size <= block.size:
            start = (i * 104729) % (block.size - size + 1)  # a different cut for each tensor
            array = block[start : start + size].reshape(shape)
        else:
            array = np.resize(block, shape)
        if name.endswith(("norm.weight", "norm1.weight", "norm2.weight", "layernorm.weight", "scale_factor")):
            array = (array.astype(np.float32) + 1.0).astype(ml_dtypes.bfloat16)
        yield name, array


def _dataset_statistics() -> dict[str, Any]:
    rng = np.random.default_rng(0)

    def stats(mask: bool) -> dict[str, list]:
        mean = rng.normal(scale=0.1, size=7)
        std = rng.uniform(0.05, 0.5, size=7)
        out = {
            "mean": mean,
            "std": std,
            "max": mean + 4 * std,
            "min": mean - 4 * std,
            "q01": mean - 2.5 * std,
            "q99": mean + 2.5 * std,
        }
        out = {k: [float(x) for x in v] for k, v in out.items()}
        if mask:
            out["mask"] = [True] * 6 + [False]
        return out

    return {
        "bridge_orig": {
            "action": stats(True),
            "proprio": stats(False),
            "num_transitions": 2135463,
            "num_trajectories": 60064,
        }
    }


def _hf_config(num_llm_layers: int, width_divisor: int, vocab_size: int) -> dict[str, Any]:
    text = {
        "model_type": "llama",
        "pad_token_id": 32000,
        "torch_dtype": "bfloat16",
        "vocab_size": vocab_size,
        "num_hidden_layers": num_llm_layers,
    }
    if width_divisor != 1:  # OpenVLA's config leaves these at LlamaConfig's (Llama-2 7B) defaults; state them
        text |= {
            "hidden_size": 4096 // width_divisor,
            "intermediate_size": 11008 // width_divisor,
            "num_attention_heads": 32,
            "num_key_value_heads": 32,
        }
    return {
        "architectures": ["OpenVLAForActionPrediction"],
        "model_type": "openvla",
        "vision_backbone_id": "dinosiglip-vit-so-224px",
        "llm_backbone_id": "llama2-7b-pure",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "use_fused_vision_backbone": True,
        "image_resize_strategy": "resize-naive",
        "image_sizes": [224, 224],
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "timm_override_act_layers": [None, None],
        "pad_token_id": 32000,
        "pad_to_multiple_of": 64,
        "n_action_bins": 256,
        "text_config": text,
        "torch_dtype": "bfloat16",
    }


def write_synthetic_openvla(
    dst: str | Path,
    num_llm_layers: int,
    *,
    width_divisor: int = 1,
    vocab_size: int = LLAMA_7B["vocab_size"],
    max_shard_bytes: int = 2 * 1024**3,
    seed: int = 0,
) -> dict[str, Any]:
    """Write a synthetic OpenVLA Hugging Face checkpoint directory `dst` (random bf16 weights).

    Tensors: `openvla_tensor_shapes(num_llm_layers, width_divisor=..., vocab_size=...)`, written one at a time
    with `safetensors_io.write_sharded` (shards of at most `max_shard_bytes`), then fsynced. Also writes
    `config.json` (OpenVLA's HF config with `text_config.num_hidden_layers = num_llm_layers`), a small
    sentencepiece `tokenizer.model` and an OpenVLA-format `dataset_statistics.json`.
    Returns {"bytes", "tensors", "shards", "write_s" (tensor generation + write_sharded), "fsync_s",
    "write_mb_per_s" (bytes / write_s, MB = 1e6 bytes), "write_fsync_mb_per_s"}.
    """
    root = Path(dst)
    shapes = openvla_tensor_shapes(num_llm_layers, width_divisor=width_divisor, vocab_size=vocab_size)
    start = time.perf_counter()
    shards = write_sharded(root, _synthetic_tensors(shapes, seed), max_shard_bytes=max_shard_bytes)
    write_s = time.perf_counter() - start
    for path in shards:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    fsync_s = time.perf_counter() - start - write_s
    (root / "config.json").write_text(json.dumps(_hf_config(num_llm_layers, width_divisor, vocab_size), indent=2))
    instructions = ["put the spoon in the pot", "open the drawer", "pick up the red block", "wipe the table"]
    (root / "tokenizer.model").write_bytes(train_prompt_tokenizer(instructions, vocab_size=384))
    (root / "dataset_statistics.json").write_text(json.dumps(_dataset_statistics(), indent=2))
    size = checkpoint_bytes(num_llm_layers, width_divisor=width_divisor, vocab_size=vocab_size)
    return {
        "bytes": size,
        "tensors": len(shapes),
        "shards": len(shards),
        "write_s": write_s,
        "fsync_s": fsync_s,
        "write_mb_per_s": size / MB / write_s,
        "write_fsync_mb_per_s": size / MB / (write_s + fsync_s),
    }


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


def directory_bytes(path: str | Path) -> int:
    """Total size in bytes of the files under `path`."""
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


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


# ====================================================================== tables and main


def _cpu_seconds() -> tuple[float, float]:
    """(CPU seconds all processes have used since boot, CPU seconds of this process and its waited children)."""
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:]]
    busy = sum(fields) - fields[3] - fields[4]  # minus idle and iowait
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return busy / os.sysconf("SC_CLK_TCK"), own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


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


def _gflops(x: float) -> str:
    return f"{x / 1e9:.1f}"


def print_matmul(result: dict[str, Any]) -> None:
    print(f"\nA. matmul peak ({result['dtype']}, best of {result['repeats']})")
    print(f"{'n':>6}{'best':>11}{'median':>11}{'GFLOP/s':>10}")
    for n, row in result["sizes"].items():
        print(f"{n:>6}{row['best_s'] * 1e3:>9.1f}ms{row['median_s'] * 1e3:>9.1f}ms{_gflops(row['flops_per_s']):>10}")
    print(f"peak: {_gflops(result['peak_flops_per_s'])} GFLOP/s (n = {result['peak_size']})")


def print_models(rows: dict[str, Any], peak: float | None) -> None:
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
                f"{r['flops_matmul'] / 1e9:>8.2f}{r['flops_xla'] / 1e9:>10.2f}{_gflops(r['flops_per_s']):>9}"
                f"{share:>8}"
            )


def print_converter(result: dict[str, Any]) -> None:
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


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo, or what platform knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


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
    parts = {p.strip().upper() for p in args.parts.split(",") if p.strip()}
    if not parts <= {"A", "B", "C"}:
        parser.error(f"--parts must be a subset of A,B,C, got {args.parts!r}")
    models = [m.strip() for m in args.models.split(",") if m.strip()]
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
            result["matmul"] = matmul_peak(_ints(args.matmul_sizes), args.matmul_repeats)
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
                _ints(args.llm_layers),
                width_divisor=args.width_divisor,
                vocab_size=args.vocab_size,
                max_shard_bytes=int(args.shard_gb * 1024**3),
                shard_sweep_gb=_floats(args.shard_sweep),
                workdir=args.workdir,
            )
        print_converter(result["converter"])
        load["after_C"] = os.getloadavg()
    result["machine"] = {
        "platform": platform.platform(),
        "processor": cpu_name(),
        "cpu_count": os.cpu_count(),
        "jax_device": str(jax.devices()[0].device_kind),
        "jax": jax.__version__,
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
        "matmul_sizes": _ints(args.matmul_sizes),
        "llm_layers": _ints(args.llm_layers),
        "width_divisor": args.width_divisor,
        "vocab_size": args.vocab_size,
        "shard_gb": args.shard_gb,
        "shard_sweep_gb": _floats(args.shard_sweep),
    }
    output = Path(args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {output.relative_to(Path.cwd()) if output.is_relative_to(Path.cwd()) else output}")
    return result


if __name__ == "__main__":
    main()
