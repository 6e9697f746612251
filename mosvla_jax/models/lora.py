"""LoRA on the backbone's linear layers (OpenVLA's recipe: rank 32, alpha 16, output scaled by alpha / rank).

`add_lora` swaps every `nnx.Linear` under the given parts of a model for a `LoRALinear` that keeps the same
`kernel` / `bias` variables (so checkpoint names do not change) and adds `lora_a` (in, r) and `lora_b` (r, out)
as `nnx.LoRAParam`. `lora_b` starts at zero, so a freshly adapted model computes exactly what the base did.
Layers stacked for `nnx.scan` keep their leading layer axis on the LoRA factors too. `merge_lora` folds the
factors into the kernels for export.
"""

from __future__ import annotations

import math
from typing import Any, cast

import jax
import jax.numpy as jnp
from flax import nnx


class LoRALinear(nnx.Module):
    """y = x W + b + (alpha / r) (x A) B, with W, b the wrapped layer's variables and A, B trainable factors."""

    def __init__(self, base: nnx.Linear, rank: int, alpha: float, *, rngs: nnx.Rngs):
        self.kernel = base.kernel
        self.bias = base.bias
        self.dtype = base.dtype
        self.scale = alpha / rank
        *lead, fan_in, fan_out = base.kernel.shape
        # A ~ U(-1/sqrt(in), 1/sqrt(in)) as PEFT's kaiming-uniform(a=sqrt(5)) default; B = 0
        bound = 1.0 / math.sqrt(fan_in)
        self.lora_a = nnx.LoRAParam(
            jax.random.uniform(rngs.params(), (*lead, fan_in, rank), jnp.float32, -bound, bound)
        )
        self.lora_b = nnx.LoRAParam(jnp.zeros((*lead, rank, fan_out), jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        """Apply the adapted layer to x (..., in) -> (..., out)."""
        dtype = self.dtype or x.dtype
        x = x.astype(dtype)
        y = x @ self.kernel[...].astype(dtype)
        if self.bias is not None:
            y = y + self.bias[...].astype(dtype)
        return y + self.scale * ((x @ self.lora_a[...].astype(dtype)) @ self.lora_b[...].astype(dtype))


def add_lora(
    model: nnx.Module,
    parts: tuple[str, ...],
    rank: int,
    alpha: float,
    seed: int,
    exclude: tuple[str, ...] = ("lm_head",),
) -> int:
    """Replace, in place, every nnx.Linear inside `model.<part>` for `part` in `parts` (except attributes
    named in `exclude`) by a LoRALinear of the given rank and alpha. Returns the number of layers adapted."""
    rngs = nnx.Rngs(params=seed)
    count = 0
    for part in parts:
        root = getattr(model, part)
        targets = [
            (path, module)
            for path, module in nnx.iter_modules(root)
            if isinstance(module, nnx.Linear) and path and path[-1] not in exclude
        ]
        for path, linear in targets:
            parent = root
            # graph path keys are attribute names (str) or list / dict entries
            for key in path[:-1]:
                name = cast(str, key)
                parent = parent[key] if isinstance(key, int) or not hasattr(parent, name) else getattr(parent, name)
            setattr(parent, cast(str, path[-1]), LoRALinear(linear, rank, alpha, rngs=rngs))
            count += 1
    return count


def merge_lora(model: nnx.Module) -> None:
    """Fold every LoRALinear's factors into its kernel (W += (alpha / r) A B) and zero B, in place; the model
    then computes the same function with LoRA contributing nothing, ready for export."""
    for _, module in nnx.iter_modules(model):
        if isinstance(module, LoRALinear):
            delta = module.scale * jnp.matmul(module.lora_a[...], module.lora_b[...])
            module.kernel[...] = (module.kernel[...] + delta).astype(module.kernel.dtype)
            module.lora_b[...] = jnp.zeros_like(module.lora_b[...])


def trainable_filter(lora_rank: int) -> Any:
    """What the optimizer trains: every Param without LoRA; with LoRA, the LoRA factors and the new modules the
    backbone does not have (the basis head, and the proprio projector when there is one)."""
    if lora_rank <= 0:
        return nnx.Param
    new_modules = nnx.Any(nnx.PathContains("head"), nnx.PathContains("proprio_projector"))
    return nnx.Any(nnx.LoRAParam, nnx.All(nnx.Param, new_modules))


def store_frozen_weights_as(model: nnx.Module, lora_rank: int, dtype: str) -> int:
    """Cast, in place, every parameter the optimizer leaves frozen under LoRA of `lora_rank` (the base weights)
    to `dtype` (e.g. "bfloat16", as OpenVLA keeps its frozen 7B base). Trainable parameters (LoRA factors, the
    head) stay float32. A no-op when `lora_rank` is 0 (nothing is frozen). Returns the number of arrays cast."""
    if lora_rank <= 0:
        return 0
    frozen = nnx.state(model, nnx.All(nnx.Param, nnx.Not(trainable_filter(lora_rank))))
    target = jnp.dtype(dtype)
    nnx.update(model, jax.tree.map(lambda x: x.astype(target), frozen))
    return len(jax.tree.leaves(frozen))
