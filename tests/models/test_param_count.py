"""The openvla_7b config has OpenVLA-7B's shapes, counted without allocating."""

from configs.openvla_7b import get_config
from mosvla_jax.models.param_count import parameter_counts


def test_openvla_7b_parameter_counts():
    counts = parameter_counts(get_config().model)
    # Llama-2 7B (6,738,415,616) with the vocabulary padded from 32000 to 32064 rows in embed and lm_head
    assert counts["llm"] == 6_738_415_616 + 2 * 64 * 4096
    # OpenVLA-7B reports 7,541,237,184 parameters; SigLIP's attention-pool head and both ViTs' final norms
    # (about 15.2M, never used for the features) are not built here
    backbone = counts["vision"] + counts["projector"] + counts["llm"]
    assert 7_541_237_184 - 16_000_000 < backbone < 7_541_237_184
    # basis head: 28672 -> 4096, two 4096 residual blocks, 4096 -> 16 x 7, with LayerNorms
    assert counts["head"] == 151_548_016
    # LoRA r = 32 on every backbone linear layer (about 109M factors) plus the fully trained head
    assert 100_000_000 < counts["trainable"] - counts["head"] < 120_000_000
