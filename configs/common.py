"""Config building blocks that every config in configs/ shares."""

from __future__ import annotations

from ml_collections import ConfigDict


def vit_config(
    *,
    width: int,
    depth: int,
    heads: int,
    patch: int,
    registers: int,
    class_token: bool,
    layerscale: bool,
    mean: tuple[float, ...],
    std: tuple[float, ...],
) -> ConfigDict:
    """One ViT featurizer: features are the patch tokens after block `depth - 1` (OpenVLA's second-to-last)."""
    return ConfigDict(
        dict(
            width=width,
            depth=depth,
            heads=heads,
            mlp_dim=4 * width,
            patch_size=patch,
            num_registers=registers,
            class_token=class_token,
            layerscale=layerscale,
            mean=mean,
            std=std,
            norm_eps=1e-6,
            # position embeddings start at std 1.0 (timm: 0.02): Adam grows a weight by ~lr per step, so from 0.02
            # a random tiny ViT takes hundreds of steps before it knows where a patch is (benchmarks/README.md)
            pos_embed_init="normal",
            pos_embed_init_std=1.0,
            layerscale_init=1e-5,
        )
    )
