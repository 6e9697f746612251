"""Session fixtures for the parity tests: one tiny random PyTorch OpenVLA, its HF checkpoint, and our model
loaded from that checkpoint through the real converter."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from mosvla_jax.convert.openvla import convert_openvla
from mosvla_jax.data.prompts import Tokenizer, tokenize_prompts, train_prompt_tokenizer
from mosvla_jax.models.mosvla import MoSVLA
from mosvla_jax.models.pretrained import PretrainedInfo, load_pretrained
from tests.parity import reference

INSTRUCTIONS = [
    "pick up the red block",
    "touch the blue block",
    "hover above the green block",
    "put the spoon in the pot",
]
VISION_HEADS = (reference.DINO["num_heads"], reference.SIGLIP["num_heads"])


@dataclass
class Parity:
    """Everything a parity test compares: the torch reference, our converted model, and inputs."""

    torch_model: reference.TorchOpenVLA
    source: Path
    converted: Path
    model: MoSVLA
    info: PretrainedInfo
    images: np.ndarray  # (B, 56, 56, 3) float32 in [0, 1]
    tokens: np.ndarray  # (B, L) int32, bos first, right-padded
    token_mask: np.ndarray  # (B, L) bool


@pytest.fixture(scope="session")
def tokenizer_model() -> bytes:
    """A small sentencepiece model (the checkpoint's tokenizer.model)."""
    return train_prompt_tokenizer(INSTRUCTIONS * 4, reference.TOKENIZER_VOCAB)


@pytest.fixture(scope="session")
def openvla_checkpoint(
    tmp_path_factory: pytest.TempPathFactory, tokenizer_model: bytes
) -> tuple[reference.TorchOpenVLA, Path]:
    """(torch reference, its OpenVLA HF checkpoint directory)."""
    torch_model = reference.build_reference(seed=0)
    source = reference.write_checkpoint(torch_model, tmp_path_factory.mktemp("hf") / "openvla-tiny", tokenizer_model)
    return torch_model, source


@pytest.fixture(scope="session")
def parity(openvla_checkpoint: tuple[reference.TorchOpenVLA, Path], tmp_path_factory: pytest.TempPathFactory) -> Parity:
    """The reference, the converted checkpoint, our model loaded from it, and a right-padded batch."""
    torch_model, source = openvla_checkpoint
    converted = tmp_path_factory.mktemp("converted") / "openvla-tiny"
    convert_openvla(source, converted, vision_heads=VISION_HEADS, progress=False)
    model, info = load_pretrained(converted)
    tokenizer = Tokenizer(info.tokenizer_path)
    tokens, token_mask = tokenize_prompts(INSTRUCTIONS[:3], tokenizer, max_tokens=40)
    rng = np.random.default_rng(0)
    images = rng.uniform(0.0, 1.0, (3, reference.IMAGE_SIZE, reference.IMAGE_SIZE, 3)).astype(np.float32)
    return Parity(
        torch_model, source, converted, model, info, images, np.asarray(tokens, np.int32), np.asarray(token_mask, bool)
    )
