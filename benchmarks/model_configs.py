"""The MoS-VLA configs the benchmarks time: configs/tiny.py's and `small_config()`, the same model scaled up."""

from __future__ import annotations

from collections.abc import Callable

from ml_collections import ConfigDict

from configs import tiny
from configs.common import vit_config


def tiny_config() -> ConfigDict:
    """configs/tiny.py's MoS-VLA config."""
    return tiny.get_config("mos_vla")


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
    c.model.vision.dino = vit_config(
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
    c.model.vision.siglip = vit_config(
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


MODELS: dict[str, Callable[[], ConfigDict]] = {"tiny": tiny_config, "small": small_config}
