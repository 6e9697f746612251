"""The converter infers configs/openvla_7b.py from the real OpenVLA-7B tensor names and shapes."""

from __future__ import annotations

import pytest

from configs import openvla_7b
from mosvla_jax.convert import openvla_config
from mosvla_jax.convert.openvla import plan_conversion
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.models.pretrained import check_architecture

# OpenVLA-7B's config.json, as published (no head counts or eps: those come from the architecture ids)
HF_CONFIG = {
    "arch_specifier": "no-align+fused-gelu-mlp",
    "llm_backbone_id": "llama2-7b-pure",
    "vision_backbone_id": "dinosiglip-vit-so-224px",
    "image_sizes": [224, 224],
    "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
    "timm_override_act_layers": [None, None],
    "pad_to_multiple_of": 64,
    "n_action_bins": 256,
    "text_config": {"model_type": "llama", "pad_token_id": 32000, "torch_dtype": "bfloat16", "vocab_size": 32064},
}


ATTENTION_POOL = [
    f"vision_backbone.fused_featurizer.attn_pool.{n}"
    for n in (
        "latent",
        "q.weight",
        "q.bias",
        "kv.weight",
        "kv.bias",
        "proj.weight",
        "proj.bias",
        "norm.weight",
        "norm.bias",
        "mlp.fc1.weight",
        "mlp.fc1.bias",
        "mlp.fc2.weight",
        "mlp.fc2.bias",
    )
]
FINAL_NORMS = [f"vision_backbone.{p}.norm.{n}" for p in ("featurizer", "fused_featurizer") for n in ("weight", "bias")]


@pytest.fixture(scope="module")
def real_shapes() -> dict:
    """{tensor name: (torch shape, "BF16")} of OpenVLA-7B from the list written out by hand in
    benchmarks/synthetic_openvla.py (independent of the converter's name mapping)."""
    from benchmarks.synthetic_openvla import openvla_tensor_shapes

    return {name: (shape, "BF16") for name, shape in openvla_tensor_shapes().items()}


def test_inferred_config_is_openvla_7b(real_shapes: dict) -> None:
    inferred = openvla_config.model_config(HF_CONFIG, real_shapes)
    check_architecture(openvla_7b.get_config().model, inferred)
    assert inferred.vision.siglip.mlp_dim == 4304
    assert inferred.vision.dino.num_registers == 4
    assert inferred.llm.norm_eps == 1e-6
    assert inferred.llm.heads == 32
    assert inferred.llm.kv_heads == 32
    mapping, unused = plan_conversion(HF_CONFIG, real_shapes, inferred)
    assert sorted(unused) == sorted(ATTENTION_POOL + FINAL_NORMS)  # all 17 unused tensors, each named
    assert len(mapping) == len(real_shapes) - len(unused)
    assert sum(1 for n in mapping if n.startswith("language_model.model.layers.")) == 32 * 9


def test_check_architecture_names_the_differing_field(real_shapes: dict) -> None:
    inferred = openvla_config.model_config(HF_CONFIG, real_shapes)
    mine = openvla_7b.get_config().model
    mine.llm.norm_eps = 1e-5
    with pytest.raises(InvalidInputError, match=r"config.model.llm.norm_eps = 1e-05"):
        check_architecture(mine, inferred)


def test_unsupported_architectures_are_refused(real_shapes: dict) -> None:
    with pytest.raises(InvalidInputError, match="projector"):
        openvla_config.model_config({**HF_CONFIG, "arch_specifier": "no-align+gelu-mlp"}, real_shapes)
    with pytest.raises(InvalidInputError, match="timm_override_act_layers"):
        openvla_config.model_config({**HF_CONFIG, "timm_override_act_layers": ["quick_gelu", None]}, real_shapes)
    with pytest.raises(InvalidInputError, match="only DINOv2 and SigLIP"):
        openvla_config.model_config(
            {**HF_CONFIG, "timm_model_ids": ["vit_large_patch14_clip_224.openai", HF_CONFIG["timm_model_ids"][1]]},
            real_shapes,
        )
