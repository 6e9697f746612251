"""Names and layouts: OpenVLA (Hugging Face, PyTorch) checkpoint tensors <-> mosvla_jax parameters.

Our parameter paths follow the checkpoint's module names (see the docstrings of models/vit.py and
models/llama.py), so the mapping is mostly mechanical:

    vision.<featurizer>.<rest>   <-> vision_backbone.<featurizer | fused_featurizer>.<rest>
    projector.<rest>             <-> projector.<rest>
    llm.lm_head.kernel           <-> language_model.lm_head.weight
    llm.<rest>                   <-> language_model.model.<rest>

with the leaf renamed (Flax `kernel`, `scale`, `embedding` are torch `weight`) and re-laid out: a Linear
kernel is the transposed torch weight (in, out); a patch-embedding kernel is the conv weight (out, 3, p, p)
permuted to (p, p, 3, out) and flattened to (p*p*3, out). Stacked layers (`blocks`, `layers`: one array
with a leading layer axis in our model) are one tensor per layer in the checkpoint, `blocks.{i}.`.
"""

from __future__ import annotations

import re

import numpy as np

from mosvla_jax.models.pretrained import STACKED

# OpenVLA checkpoint tensors that no output of the model depends on, and why.
KNOWN_UNUSED = {
    r"vision_backbone\.(fused_)?featurizer\.norm\.(weight|bias)": (
        "final ViT norm: OpenVLA reads block outputs before it"
    ),
    r"vision_backbone\.(fused_)?featurizer\.fc_norm\.(weight|bias)": "ViT classifier norm, not used by OpenVLA",
    r"vision_backbone\.(fused_)?featurizer\.attn_pool\..+": "SigLIP attention-pooling head, not used by OpenVLA",
    r"vision_backbone\.(fused_)?featurizer\.head\.(weight|bias)": "ViT classifier head, not used by OpenVLA",
    r"language_model\.model\.layers\.\d+\.self_attn\.rotary_emb\.inv_freq": (
        "rotary frequencies saved by older transformers; recomputed from rope_theta"
    ),
}

_LEAF_TO_TORCH = {"kernel": "weight", "scale": "weight", "embedding": "weight"}


def is_known_unused(name: str) -> str | None:
    """Return why checkpoint tensor `name` is unused by the model, or None if the model needs it."""
    for pattern, reason in KNOWN_UNUSED.items():
        if re.fullmatch(pattern, name):
            return reason
    return None


def source_name(path: tuple[str, ...], featurizer_prefixes: dict[str, str]) -> str:
    """Checkpoint tensor name of one (unstacked) parameter.

    Takes our parameter path with the layer index spelled out after `blocks` / `layers`, e.g.
    ("vision", "dino", "blocks", "3", "attn", "qkv", "kernel"), and the checkpoint prefix of every featurizer
    (e.g. {"dino": "vision_backbone.featurizer", "siglip": "vision_backbone.fused_featurizer"}). Returns the
    torch name, e.g. "vision_backbone.featurizer.blocks.3.attn.qkv.weight".
    """
    *modules, leaf = path
    leaf = _LEAF_TO_TORCH.get(leaf, leaf)
    top = modules[0] if modules else leaf
    if top == "vision":
        return ".".join([featurizer_prefixes[modules[1]], *modules[2:], leaf])
    if top == "projector":
        return ".".join([*modules, leaf])
    if top == "llm":
        if modules[1:] == ["lm_head"]:
            return f"language_model.lm_head.{leaf}"
        return ".".join(["language_model.model", *modules[1:], leaf])
    raise ValueError(f"parameter {'.'.join(path)} is not part of the OpenVLA backbone")


def expected_torch_shape(
    path: tuple[str, ...], flax_shape: tuple[int, ...], patch_size: int | None = None
) -> tuple[int, ...]:
    """Shape the checkpoint tensor of parameter `path` must have, given our (unstacked) shape.

    A kernel (in, out) is stored (out, in); the patch-embedding kernel (p*p*3, out) is stored (out, 3, p, p)
    (pass `patch_size`). Other leaves have the same shape.
    """
    if path[-1] != "kernel":
        return tuple(flax_shape)
    fan_in, fan_out = flax_shape
    if path[-3:-1] == ("patch_embed", "proj"):
        if patch_size is None or patch_size * patch_size * 3 != fan_in:
            raise ValueError(f"patch kernel {flax_shape} does not match patch_size {patch_size}")
        return (fan_out, 3, patch_size, patch_size)
    return (fan_out, fan_in)


def torch_to_flax(path: tuple[str, ...], tensor: np.ndarray) -> np.ndarray:
    """Re-lay out one checkpoint tensor as our parameter `path` (unstacked); keeps the dtype.

    Linear weight (out, in) -> kernel (in, out); patch conv weight (out, 3, p, p) -> kernel (p*p*3, out)
    in (row, column, channel) order; everything else unchanged. Returns a C-contiguous array.
    """
    if path[-1] == "kernel":
        if tensor.ndim == 4:
            out, _, p, q = tensor.shape
            tensor = tensor.transpose(2, 3, 1, 0).reshape(p * q * 3, out)
        else:
            tensor = tensor.T
    return np.ascontiguousarray(tensor)


def unstack_paths(stacked: dict[tuple[str, ...], tuple[int, ...]]) -> dict[tuple[str, ...], tuple[int, ...]]:
    """Expand stacked parameters into one entry per layer.

    Takes {path: shape} of our parameters, where a path through `blocks` / `layers` has a leading layer axis,
    and returns {path with the layer index inserted after `blocks` / `layers`: shape without that axis}.
    """
    out = {}
    for path, shape in stacked.items():
        at = next((i for i, part in enumerate(path) if part in STACKED), None)
        if at is None:
            out[path] = tuple(shape)
            continue
        for layer in range(shape[0]):
            out[(*path[: at + 1], str(layer), *path[at + 1 :])] = tuple(shape[1:])
    return out
