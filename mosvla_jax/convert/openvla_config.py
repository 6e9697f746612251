"""Model configuration of an OpenVLA checkpoint, from its config.json and its tensor shapes.

Widths, depths, MLP sizes, patch sizes, register counts and the vocabulary are read from the tensor shapes.
What shapes cannot tell comes from config.json: head counts (from `text_config` when present, else from the
architecture ids: timm `timm_model_ids` and `llm_backbone_id`), RMSNorm eps and rotary theta (`text_config`,
else what OpenVLA's PyTorch model runs with: 1e-6 and 10000), and the image size (`image_sizes`).
Explicit overrides win over both, for checkpoints whose ids are not in the tables (e.g. tiny test models).
"""

from __future__ import annotations

from typing import Any, cast

from ml_collections import ConfigDict

from mosvla_jax.errors import InvalidInputError

# featurizer checkpoint prefixes, in OpenVLA's order (the fused featurizer's features come second)
FEATURIZER_PREFIXES = ("vision_backbone.featurizer", "vision_backbone.fused_featurizer")

# attention heads of the timm ViTs Prismatic uses
TIMM_HEADS = {
    "vit_large_patch14_reg4_dinov2.lvd142m": 16,
    "vit_so400m_patch14_siglip_224": 16,
    "vit_so400m_patch14_siglip_384": 16,
    "vit_base_patch16_224.augreg2_in21k_ft_in1k": 12,
}
# attention heads of the Prismatic LLM backbones (Llama-2 7B / 13B)
LLM_HEADS = {
    "llama2-7b-pure": 32,
    "llama2-7b-chat": 32,
    "llama2-13b-pure": 40,
    "llama2-13b-chat": 40,
    "vicuna-v15-7b": 32,
    "vicuna-v15-13b": 40,
}

# per-family featurizer name and input normalisation (DINOv2: ImageNet statistics as stored in bf16)
FAMILIES = {
    "dinov2": ("dino", (0.484375, 0.455078125, 0.40625), (0.228515625, 0.2236328125, 0.224609375)),
    "siglip": ("siglip", (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)),
}

DEFAULT_RMS_EPS = 1e-6  # OpenVLA's config.json names none, so HF's LlamaConfig default is what runs
DEFAULT_ROPE_THETA = 10000.0


def featurizer_family(timm_id: str) -> tuple[str, tuple[float, ...], tuple[float, ...]]:
    """(our featurizer name, mean, std) of a timm model id; InvalidInputError for unsupported families."""
    for key, value in FAMILIES.items():
        if key in timm_id:
            return value
    raise InvalidInputError(
        f"timm model {timm_id!r} is not supported by the converter: only DINOv2 and SigLIP "
        f"featurizers are ({', '.join(FAMILIES)})"
    )


def _count_layers(shapes: dict[str, Any], prefix: str) -> int:
    indices = {int(name[len(prefix) :].split(".", 1)[0]) for name in shapes if name.startswith(prefix)}
    if indices != set(range(len(indices))):
        raise InvalidInputError(f"layers under {prefix}* are not numbered 0..n-1: found {sorted(indices)}")
    return len(indices)


def _shape(shapes: dict[str, Any], name: str) -> tuple[int, ...]:
    if name not in shapes:
        raise InvalidInputError(
            f"checkpoint has no tensor {name!r}; it is not an OpenVLA (Prismatic) checkpoint "
            "or the download is incomplete"
        )
    return tuple(shapes[name][0])


def vision_config(shapes: dict[str, Any], prefix: str, timm_id: str, heads: int | None) -> ConfigDict:
    """One featurizer's config (the fields of configs/common.py `vit_config`) from the tensors under `prefix`."""
    width = _shape(shapes, f"{prefix}.pos_embed")[-1]
    patch = _shape(shapes, f"{prefix}.patch_embed.proj.weight")[-1]
    registers = _shape(shapes, f"{prefix}.reg_token")[1] if f"{prefix}.reg_token" in shapes else 0
    if heads is None:
        if timm_id not in TIMM_HEADS:
            raise InvalidInputError(
                f"the number of attention heads of {timm_id!r} is unknown; pass it with --vision_heads"
            )
        heads = TIMM_HEADS[timm_id]
    _, mean, std = featurizer_family(timm_id)
    return ConfigDict(
        dict(
            width=width,
            depth=_count_layers(shapes, f"{prefix}.blocks."),
            heads=int(heads),
            mlp_dim=_shape(shapes, f"{prefix}.blocks.0.mlp.fc1.weight")[0],
            patch_size=patch,
            num_registers=registers,
            class_token=f"{prefix}.cls_token" in shapes,
            layerscale=f"{prefix}.blocks.0.ls1.scale_factor" in shapes or f"{prefix}.blocks.0.ls1.gamma" in shapes,
            mean=mean,
            std=std,
            norm_eps=1e-6,
        )
    )


def llm_config(
    shapes: dict[str, Any], hf_config: dict[str, Any], heads: int | None, kv_heads: int | None
) -> ConfigDict:
    """The Llama config (fields of configs/tiny.py `model.llm`) from shapes and config.json."""
    text = hf_config.get("text_config") or {}
    vocab, width = _shape(shapes, "language_model.model.embed_tokens.weight")
    heads = heads or text.get("num_attention_heads") or LLM_HEADS.get(hf_config.get("llm_backbone_id", ""))
    if not heads:
        raise InvalidInputError(
            f"the number of attention heads of LLM {hf_config.get('llm_backbone_id')!r} is "
            "unknown; pass it with --llm_heads"
        )
    head_dim = width // heads
    kv_out = _shape(shapes, "language_model.model.layers.0.self_attn.k_proj.weight")[0]
    # config.json values are untyped: an int when present, else the count the k_proj shape implies
    kv_heads = cast(int, kv_heads or text.get("num_key_value_heads") or kv_out // head_dim)
    if kv_heads * head_dim != kv_out:
        raise InvalidInputError(
            f"k_proj has {kv_out} outputs, not kv_heads {kv_heads} x head_dim {head_dim}; "
            "check --llm_heads / --llm_kv_heads"
        )
    rope = text.get("rope_theta") or (text.get("rope_parameters") or {}).get("rope_theta") or DEFAULT_ROPE_THETA
    return ConfigDict(
        dict(
            vocab_size=vocab,
            width=width,
            depth=_count_layers(shapes, "language_model.model.layers."),
            heads=int(heads),
            kv_heads=int(kv_heads),
            mlp_dim=_shape(shapes, "language_model.model.layers.0.mlp.gate_proj.weight")[0],
            rope_theta=float(rope),
            norm_eps=float(text.get("rms_norm_eps") or DEFAULT_RMS_EPS),
        )
    )


def model_config(
    hf_config: dict[str, Any],
    shapes: dict[str, Any],
    *,
    vision_heads: tuple[int, ...] | None = None,
    llm_heads: int | None = None,
    llm_kv_heads: int | None = None,
) -> ConfigDict:
    """Our `config.model` for an OpenVLA checkpoint.

    Takes the parsed config.json, {tensor name: (shape, dtype)} from the safetensors headers and optional
    head-count overrides (one per featurizer, in checkpoint order). Returns a ConfigDict with the fields of
    configs/tiny.py `model` (basis head k = 16 with hidden = LLM width, LoRA off, float32 compute).
    Raises InvalidInputError for unsupported architectures.
    """
    arch = hf_config.get("arch_specifier", "")
    if "fused-gelu-mlp" not in arch:
        raise InvalidInputError(
            f"projector {arch!r} is not supported: the converter handles OpenVLA's fused "
            "backbone with its 3-layer GELU projector (arch_specifier *fused-gelu-mlp)"
        )
    timm_ids = list(hf_config.get("timm_model_ids") or [])
    overrides = list(hf_config.get("timm_override_act_layers") or [None] * len(timm_ids))
    if any(o is not None for o in overrides):
        raise InvalidInputError(
            f"timm_override_act_layers={overrides}: only the models' own (exact GELU) activations are supported"
        )
    prefixes = [p for p in FEATURIZER_PREFIXES if f"{p}.pos_embed" in shapes]
    if len(prefixes) != len(timm_ids) or not prefixes:
        raise InvalidInputError(
            f"config.json names {len(timm_ids)} timm featurizers {timm_ids} but the checkpoint "
            f"holds {len(prefixes)} ({prefixes})"
        )
    if vision_heads is not None and len(vision_heads) != len(prefixes):
        raise InvalidInputError(
            f"--vision_heads needs {len(prefixes)} values (one per featurizer), got {list(vision_heads)}"
        )
    vision = ConfigDict()
    for i, (prefix, timm_id) in enumerate(zip(prefixes, timm_ids, strict=True)):
        name = featurizer_family(timm_id)[0]
        vision[name] = vision_config(shapes, prefix, timm_id, vision_heads[i] if vision_heads else None)
    image_sizes = hf_config.get("image_sizes") or [224]
    llm = llm_config(shapes, hf_config, llm_heads, llm_kv_heads)
    c = ConfigDict()
    c.image_size = int(image_sizes[0])
    c.action_dim = 7
    c.dtype = "float32"
    c.remat = False
    c.vision = vision
    c.projector_hidden = _shape(shapes, "projector.fc1.weight")[0]
    c.llm = llm
    c.lora = ConfigDict(dict(rank=0, alpha=16.0, frozen_dtype="float32"))
    c.head = ConfigDict(dict(num_basis=16, hidden=llm.width, num_blocks=2))
    return c


def featurizer_prefix_map(hf_config: dict[str, Any], shapes: dict[str, Any]) -> dict[str, str]:
    """{our featurizer name: checkpoint prefix}, e.g. {"dino": "vision_backbone.featurizer", ...}."""
    prefixes = [p for p in FEATURIZER_PREFIXES if f"{p}.pos_embed" in shapes]
    return {featurizer_family(t)[0]: p for p, t in zip(prefixes, hf_config.get("timm_model_ids") or [], strict=False)}
