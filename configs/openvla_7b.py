"""MoS-VLA at OpenVLA-7B size: the real backbone shapes and the paper's training recipe.

Not runnable on a CPU; use it for shapes, parameter counts and (later) converted OpenVLA weights:
  python -m mosvla_jax.models.param_count --config configs/openvla_7b.py

Fields not set here keep the meaning and value documented in configs/tiny.py.
"""

from ml_collections import ConfigDict

from configs import tiny
from configs.common import vit_config


def get_config(method: str = "mos_vla") -> ConfigDict:
    """The openvla_7b configuration for `method` ("mos_vla" or "baseline")."""
    c = tiny.get_config(method)
    c.workdir = f"runs/openvla_7b/{method}"
    c.model.image_size = 224
    c.model.dtype = "bfloat16"
    c.model.remat = True
    # DINOv2 ViT-L/14 with 4 registers (timm vit_large_patch14_reg4_dinov2.lvd142m) and SigLIP ViT-SO400M/14
    # (vit_so400m_patch14_siglip_224); features from the second-to-last block, concatenated (1024 + 1152).
    c.model.vision.dino = vit_config(
        width=1024,
        depth=24,
        heads=16,
        patch=14,
        registers=4,
        class_token=True,
        layerscale=True,
        mean=c.model.vision.dino.mean,
        std=c.model.vision.dino.std,
    )
    c.model.vision.siglip = vit_config(
        width=1152,
        depth=27,
        heads=16,
        patch=14,
        registers=0,
        class_token=False,
        layerscale=False,
        mean=(0.5, 0.5, 0.5),
        std=(0.5, 0.5, 0.5),
    )
    c.model.vision.siglip.mlp_dim = 4304
    c.model.projector_hidden = 4 * (1024 + 1152)  # OpenVLA's fused projector: 2176 -> 8704 -> 4096 -> 4096
    # Llama-2 7B; vocabulary 32000 padded to a multiple of 64, RMSNorm eps as OpenVLA's HF checkpoint runs it.
    c.model.llm = ConfigDict(
        dict(
            vocab_size=32064,
            width=4096,
            depth=32,
            heads=32,
            kv_heads=32,
            mlp_dim=11008,
            rope_theta=10000.0,
            norm_eps=1e-6,
        )
    )
    c.model.head.hidden = 4096  # the paper's MLP-ResNet width
    c.model.lora.rank = 32  # OpenVLA's recipe: LoRA r = 32, alpha = 16 on the backbone, the head fully trained
    c.model.lora.alpha = 16.0
    c.model.lora.frozen_dtype = "bfloat16"  # the frozen 7B base in bf16 (15 GB, not 30), as OpenVLA loads it
    c.data.image_size = 224
    c.data.max_prompt_tokens = 64
    c.data.normalize_actions = True  # real data: BOUNDS_Q99 per dataset, as OpenVLA
    c.data.augment = True  # OpenVLA's fine-tuning recipe trains with its image augmentation, as MoS-VLA fine-tunes it
    # The paper's recipe: Adam 1e-4 with 10 warm-up steps, global batch 320, 5000 steps.
    c.train.steps = 5000
    c.train.batch_size = 320
    c.train.learning_rate = 1e-4
    c.train.warmup_steps = 10
    c.train.log_every = 10
    c.train.checkpoint_every = 500
    c.calibration.forward_batch = 64
    # The paper's schedule and loss, not the tiny CPU run's shortcuts: L1 from the first step, the table re-fitted
    # every 16 steps on 512 samples per dataset from step 0, timm's position-embedding init for random weights.
    c.train.l2_warmup_steps = 0
    c.train.l2_blend_steps = 0
    c.calibration.every = 16
    c.calibration.buffer_size = 512
    c.calibration.samples, c.calibration.stagger = "buffers", 1  # the cheaper schemes: benchmarks/README.md
    c.calibration.one_hot_warmup_steps = 0
    for vit in (c.model.vision.dino, c.model.vision.siglip):
        vit.pos_embed_init_std = 0.02
    return c
