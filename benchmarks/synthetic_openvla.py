"""A synthetic OpenVLA-7B Hugging Face checkpoint: the real tensor names, torch shapes and bf16 dtype, random values.

`openvla_tensor_shapes` lists OpenVLA-7B's tensors (both ViTs, the projector, Llama-2 with any number of decoder
layers, optionally every width divided), `checkpoint_bytes` their size, and `write_synthetic_openvla` writes such
a checkpoint directory (sharded safetensors, config.json, tokenizer.model, dataset_statistics.json) for the
converter benchmark (part C of backbone.py) and the converter's tests.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np

from benchmarks.common import MB
from mosvla_jax.convert.safetensors_io import write_sharded
from mosvla_jax.data.prompts import train_prompt_tokenizer

FULL_LLM_LAYERS = 32  # Llama-2 7B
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
