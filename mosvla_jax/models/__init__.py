"""Model package: ViT featurizers, projector, Llama decoder, basis head and the MoSVLA assembly; OpenVLA's
action tokenizer and its token-by-token action path."""

from mosvla_jax.models.action_tokenizer import ActionTokenizer
from mosvla_jax.models.basis_head import BasisHead, ResidualBlock
from mosvla_jax.models.llama import (
    KVCache,
    Llama,
    LlamaAttention,
    LlamaDecoderLayer,
    LlamaMLP,
    RMSNorm,
    apply_rope,
    compute_dtype,
    rope_cos_sin,
)
from mosvla_jax.models.mosvla import (
    MoSVLA,
    ProprioProjector,
    attention_mask,
    create_model,
    featurizer_names,
    sequence_layout,
)
from mosvla_jax.models.projector import Projector
from mosvla_jax.models.token_actions import (
    causal_logits,
    generate_action_tokens,
    predict_action_tokens,
    predict_actions,
)
from mosvla_jax.models.vit import LayerNorm32, LayerScale, PatchEmbed, ViT, ViTAttention, ViTBlock, ViTMlp

__all__ = [
    "ActionTokenizer",
    "BasisHead",
    "KVCache",
    "LayerNorm32",
    "LayerScale",
    "Llama",
    "LlamaAttention",
    "LlamaDecoderLayer",
    "LlamaMLP",
    "MoSVLA",
    "PatchEmbed",
    "Projector",
    "ProprioProjector",
    "RMSNorm",
    "ResidualBlock",
    "ViT",
    "ViTAttention",
    "ViTBlock",
    "ViTMlp",
    "apply_rope",
    "attention_mask",
    "causal_logits",
    "compute_dtype",
    "create_model",
    "featurizer_names",
    "generate_action_tokens",
    "predict_action_tokens",
    "predict_actions",
    "rope_cos_sin",
    "sequence_layout",
]
