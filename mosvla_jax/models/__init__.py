"""Model package: ViT featurizers, projector, Llama decoder, basis head and the MoSVLA assembly."""

from mosvla_jax.models.basis_head import BasisHead, ResidualBlock
from mosvla_jax.models.llama import (
    Llama,
    LlamaAttention,
    LlamaDecoderLayer,
    LlamaMLP,
    RMSNorm,
    apply_rope,
    compute_dtype,
    rope_cos_sin,
)
from mosvla_jax.models.mosvla import MoSVLA, attention_mask, create_model, featurizer_names, sequence_layout
from mosvla_jax.models.projector import Projector
from mosvla_jax.models.vit import LayerNorm32, LayerScale, PatchEmbed, ViT, ViTAttention, ViTBlock, ViTMlp

__all__ = [
    "BasisHead", "LayerNorm32", "LayerScale", "Llama", "LlamaAttention", "LlamaDecoderLayer", "LlamaMLP",
    "MoSVLA", "PatchEmbed", "Projector", "RMSNorm", "ResidualBlock", "ViT", "ViTAttention", "ViTBlock",
    "ViTMlp", "apply_rope", "attention_mask", "compute_dtype", "create_model", "featurizer_names",
    "rope_cos_sin", "sequence_layout",
]
