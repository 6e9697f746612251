"""A tiny random OpenVLA in PyTorch (timm ViTs, the fused projector, transformers Llama), saved as an OpenVLA
Hugging Face checkpoint directory, with reference forwards written the way OpenVLA's PyTorch code runs them.

Shapes are small but the structure is real: timm's DINOv2-with-registers and SigLIP so400m architectures
(created from their timm ids with smaller widths), the 3-layer GELU projector, and LlamaForCausalLM with
grouped-query attention. Weights are re-drawn at O(1) scale, because default inits (LayerScale 1e-5, small
normal weights) hide errors such as a tanh-approximate GELU below 1e-5.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tests.parity.torch_setup import timm, torch, transformers

IMAGE_SIZE = 56  # 4 x 4 patches of 14 pixels
DINO_ID = "vit_large_patch14_reg4_dinov2.lvd142m"
SIGLIP_ID = "vit_so400m_patch14_siglip_224"
DINO = dict(embed_dim=32, depth=3, num_heads=2)
SIGLIP = dict(embed_dim=48, depth=3, num_heads=3)  # mlp_ratio stays so400m's 3.7362 -> 179
LLM = dict(hidden_size=64, intermediate_size=112, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2)
TOKENIZER_VOCAB = 320
PAD_MULTIPLE = 64
DINO_MEAN, DINO_STD = (0.484375, 0.455078125, 0.40625), (0.228515625, 0.2236328125, 0.224609375)


class FusedProjector(torch.nn.Module):
    """OpenVLA's FusedMLPProjector: fc1 (d -> 4d), GELU, fc2 (4d -> llm), GELU, fc3 (llm -> llm)."""

    def __init__(self, vision_dim: int, llm_dim: int):
        super().__init__()
        self.fc1 = torch.nn.Linear(vision_dim, 4 * vision_dim)
        self.fc2 = torch.nn.Linear(4 * vision_dim, llm_dim)
        self.fc3 = torch.nn.Linear(llm_dim, llm_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gelu = torch.nn.functional.gelu
        return self.fc3(gelu(self.fc2(gelu(self.fc1(x)))))


@dataclass
class TorchOpenVLA:
    """The reference modules; `vocab_size` is the padded embedding size."""

    dino: torch.nn.Module
    siglip: torch.nn.Module
    projector: FusedProjector
    llm: torch.nn.Module
    vocab_size: int

    def features(self, images: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Patch features of both ViTs, as Prismatic computes them: images (B, H, W, 3) in [0, 1] ->
        (B, N, dino width), (B, N, siglip width); outputs of the second-to-last block, prefix tokens dropped."""
        x = torch.from_numpy(np.asarray(images, np.float32)).permute(0, 3, 1, 2)
        out = []
        for vit, mean, std in ((self.dino, DINO_MEAN, DINO_STD), (self.siglip, (0.5,) * 3, (0.5,) * 3)):
            norm = (x - torch.tensor(mean)[:, None, None]) / torch.tensor(std)[:, None, None]
            out.append(vit.get_intermediate_layers(norm, n={len(vit.blocks) - 2})[0])
        return out[0], out[1]

    def multimodal_embeddings(self, images: np.ndarray, tokens: np.ndarray) -> torch.Tensor:
        """PrismaticForConditionalGeneration's input: [bos] [projected patches] [rest of the prompt]."""
        dino, siglip = self.features(images)
        patches = self.projector(torch.cat([dino, siglip], dim=-1))
        embed = self.llm.get_input_embeddings()(torch.from_numpy(np.asarray(tokens, np.int64)))
        return torch.cat([embed[:, :1], patches, embed[:, 1:]], dim=1)

    def causal_logits(self, images: np.ndarray, tokens: np.ndarray, token_mask: np.ndarray) -> torch.Tensor:
        """OpenVLA's forward: (B, 1 + N + L - 1, vocab) logits with a 2-D padding mask (right padding)."""
        x = self.multimodal_embeddings(images, tokens)
        mask = torch.from_numpy(np.asarray(token_mask, np.int64))
        num_patches = x.shape[1] - mask.shape[1]
        mask = torch.cat([mask[:, :1], torch.ones(mask.shape[0], num_patches, dtype=mask.dtype), mask[:, 1:]], 1)
        return self.llm(inputs_embeds=x, attention_mask=mask).logits

    def placeholder_hidden(
        self, images: np.ndarray, tokens: np.ndarray, token_mask: np.ndarray, num_actions: int = 7
    ) -> torch.Tensor:
        """OpenVLA-OFT parallel decoding: append `num_actions` zero embeddings that attend bidirectionally.

        Mask written element by element: query i sees key j iff j is valid and (j <= i or i is a placeholder);
        positions count valid tokens. Returns the placeholders' final hidden states (B, num_actions, width).
        """
        x = self.multimodal_embeddings(images, tokens)
        B, S0, D = x.shape
        x = torch.cat([x, torch.zeros(B, num_actions, D)], dim=1)
        S = S0 + num_actions
        num_patches = S0 - tokens.shape[1]
        mask = np.zeros((B, 1, S, S), np.float32)
        positions = np.zeros((B, S), np.int64)
        for b in range(B):
            valid = [bool(token_mask[b, 0])] + [True] * num_patches + [bool(v) for v in token_mask[b, 1:]]
            valid += [True] * num_actions
            count = 0
            for i in range(S):
                positions[b, i] = max(count - 1 + int(valid[i]), 0)
                count += int(valid[i])
                for j in range(S):
                    if not (valid[j] and (j <= i or i >= S0)):
                        mask[b, 0, i, j] = torch.finfo(torch.float32).min
        out = self.llm.model(
            inputs_embeds=x, attention_mask=torch.from_numpy(mask), position_ids=torch.from_numpy(positions)
        )
        return out.last_hidden_state[:, S0:]

    def state_dict(self) -> dict[str, np.ndarray]:
        """All tensors under OpenVLA's checkpoint names (LayerScale `gamma` renamed `scale_factor`)."""
        out = {}
        for prefix, module in (
            ("vision_backbone.featurizer.", self.dino),
            ("vision_backbone.fused_featurizer.", self.siglip),
            ("projector.", self.projector),
            ("language_model.", self.llm),
        ):
            for name, tensor in module.state_dict().items():
                name = name.replace("ls1.gamma", "ls1.scale_factor").replace("ls2.gamma", "ls2.scale_factor")
                out[prefix + name] = tensor.detach().numpy().copy()
        return out


def _reinit(module: torch.nn.Module, generator: torch.Generator) -> None:
    """Redraw every parameter at O(1) scale: weights N(0, 1/fan_in), biases N(0, 0.5^2), norm and LayerScale
    weights around 1, embeddings and tokens N(0, 1)."""
    with torch.no_grad():
        for name, p in module.named_parameters():
            if p.ndim >= 2 and not any(k in name for k in ("embed_tokens", "pos_embed", "_token", "latent")):
                fan_in = math.prod(p.shape[1:])
                p.copy_(torch.randn(p.shape, generator=generator) / math.sqrt(fan_in))
            elif ("norm" in name and name.endswith("weight")) or "gamma" in name:
                p.copy_(1.0 + 0.3 * torch.randn(p.shape, generator=generator))
            elif name.endswith("bias"):
                p.copy_(0.5 * torch.randn(p.shape, generator=generator))
            else:
                p.copy_(torch.randn(p.shape, generator=generator))


def build_reference(seed: int = 0) -> TorchOpenVLA:
    """Create the tiny random reference model (float32, eval mode)."""
    generator = torch.Generator().manual_seed(seed)
    dino = timm.create_model(DINO_ID, pretrained=False, num_classes=0, img_size=IMAGE_SIZE, **DINO)
    siglip = timm.create_model(SIGLIP_ID, pretrained=False, num_classes=0, img_size=IMAGE_SIZE, **SIGLIP)
    vocab = int(math.ceil((TOKENIZER_VOCAB + 1) / PAD_MULTIPLE) * PAD_MULTIPLE)  # + <PAD>, as OpenVLA
    config = transformers.LlamaConfig(vocab_size=vocab, attn_implementation="eager", **LLM)
    llm = transformers.LlamaForCausalLM(config)
    projector = FusedProjector(DINO["embed_dim"] + SIGLIP["embed_dim"], LLM["hidden_size"])
    for module in (dino, siglip, projector, llm):
        _reinit(module, generator)
        module.eval()
    return TorchOpenVLA(dino, siglip, projector, llm, vocab)


def write_checkpoint(
    reference: TorchOpenVLA, directory: Path, tokenizer_model: bytes, max_shard_bytes: int = 200_000
) -> Path:
    """Write `reference` as an OpenVLA HF checkpoint: sharded safetensors + index, config.json (as OpenVLA's,
    with a text_config that names the head counts), tokenizer.model and dataset_statistics.json."""
    from mosvla_jax.convert.safetensors_io import write_sharded

    directory.mkdir(parents=True, exist_ok=True)
    write_sharded(directory, reference.state_dict().items(), max_shard_bytes=max_shard_bytes)
    config = {
        "architectures": ["OpenVLAForActionPrediction"],
        "model_type": "openvla",
        "vision_backbone_id": "dinosiglip-vit-so-224px",
        "llm_backbone_id": "llama2-7b-pure",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "use_fused_vision_backbone": True,
        "image_resize_strategy": "resize-naive",
        "image_sizes": [IMAGE_SIZE, IMAGE_SIZE],
        "timm_model_ids": [DINO_ID, SIGLIP_ID],
        "timm_override_act_layers": [None, None],
        "pad_token_id": TOKENIZER_VOCAB,
        "pad_to_multiple_of": PAD_MULTIPLE,
        "n_action_bins": 256,
        "text_config": {
            "model_type": "llama",
            "pad_token_id": TOKENIZER_VOCAB,
            "vocab_size": reference.vocab_size,
            "num_attention_heads": LLM["num_attention_heads"],
            "num_key_value_heads": LLM["num_key_value_heads"],
        },
        "torch_dtype": "float32",
    }
    (directory / "config.json").write_text(json.dumps(config, indent=2))
    (directory / "tokenizer.model").write_bytes(tokenizer_model)
    stats = {
        "tiny_lab": {
            "action": {
                "mean": [0.0] * 7,
                "std": [1.0] * 7,
                "max": [1.0] * 7,
                "min": [-1.0] * 7,
                "q01": [-0.5, -0.4, -0.3, -0.2, -0.1, -0.05, 0.0],
                "q99": [0.5, 0.4, 0.3, 0.2, 0.1, 0.05, 1.0],
                "mask": [True] * 6 + [False],
            },
            "proprio": {k: [0.0] * 7 for k in ("mean", "std", "max", "min", "q01", "q99")},
            "num_transitions": 100,
            "num_trajectories": 4,
        }
    }
    (directory / "dataset_statistics.json").write_text(json.dumps(stats))
    return directory
