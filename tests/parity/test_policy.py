"""PretrainedPolicy (image + instruction -> action) against OpenVLA's predict_action written out in PyTorch."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.policy.openvla import PretrainedPolicy
from tests.parity.conftest import Parity
from tests.parity.torch_setup import torch

pytestmark = pytest.mark.slow  # PyTorch reference models

INSTRUCTIONS = ["Pick up the red block", "touch the blue block"]


@pytest.fixture(scope="module")
def policy(parity: Parity) -> PretrainedPolicy:
    return PretrainedPolicy.load(parity.converted)


def _camera_images() -> np.ndarray:
    return np.random.default_rng(5).integers(0, 256, (2, 72, 96, 3), dtype=np.uint8)


def reference_normalized_action(
    parity: Parity, policy: PretrainedPolicy, image: np.ndarray, instruction: str
) -> np.ndarray:
    """OpenVLA's predict_action before un-normalisation, step by step in PyTorch: PIL bicubic resize, prompt +
    empty piece, greedy generate, ActionTokenizer decode. Returns (7,) bin centres in [-1, 1]."""
    size = parity.info.model_config.image_size
    pixels = np.asarray(Image.fromarray(image).resize((size, size), Image.BICUBIC), np.float32)[None] / 255.0
    prompt = f"In: What action should the robot take to {instruction.lower()}?\nOut:"
    ids = policy.tokenizer.encode(prompt)
    empty = policy.tokenizer.empty_piece_id
    if empty is not None and ids[-1] != empty:
        ids = [*ids, empty]
    with torch.no_grad():
        embeddings = parity.torch_model.multimodal_embeddings(pixels, np.asarray([ids]))
        out = parity.torch_model.llm.generate(
            inputs_embeds=embeddings, max_new_tokens=7, do_sample=False, pad_token_id=0, eos_token_id=None
        )
    tokens = out[0, -7:].numpy()
    vocab = parity.info.openvla["action_vocab_size"]
    bins = np.linspace(-1, 1, 256)
    centers = (bins[:-1] + bins[1:]) / 2
    return centers[np.clip(vocab - tokens - 1, 0, 254)]


def _reference_action(parity: Parity, policy: PretrainedPolicy, image: np.ndarray, instruction: str) -> np.ndarray:
    """OpenVLA's predict_action: `reference_normalized_action`, then BOUNDS_Q99 un-normalisation."""
    normalized = reference_normalized_action(parity, policy, image, instruction)
    stats = parity.info.statistics["tiny_lab"]["action"]
    q01, q99, mask = np.asarray(stats["q01"]), np.asarray(stats["q99"]), np.asarray(stats["mask"])
    return np.where(mask, 0.5 * (normalized + 1) * (q99 - q01) + q01, normalized)


def test_predict_action_matches_openvla_reference(parity: Parity, policy: PretrainedPolicy) -> None:
    images = _camera_images()
    actions = policy.predict_action(images, INSTRUCTIONS)
    assert actions.shape == (2, 7)
    assert actions.dtype == np.float32
    for row in range(2):
        np.testing.assert_allclose(
            actions[row], _reference_action(parity, policy, images[row], INSTRUCTIONS[row]), atol=1e-6
        )


def test_action_hidden_states_match_reference(parity: Parity, policy: PretrainedPolicy) -> None:
    images = _camera_images()
    hidden = policy.action_hidden_states(images, INSTRUCTIONS)
    assert hidden.shape == (2, 7, parity.info.model_config.llm.width)
    tokens, mask = policy.prompt_tokens(INSTRUCTIONS)
    size = parity.info.model_config.image_size
    pixels = np.stack(
        [np.asarray(Image.fromarray(im).resize((size, size), Image.BICUBIC), np.float32) / 255.0 for im in images]
    )
    with torch.no_grad():
        theirs = parity.torch_model.placeholder_hidden(pixels, tokens, mask).numpy()
    assert np.max(np.abs(hidden - theirs)) / max(1.0, float(np.std(theirs))) < 1e-4


def test_bad_policy_input(policy: PretrainedPolicy) -> None:
    with pytest.raises(InvalidInputError, match="unnorm_key"):
        policy.predict_action(_camera_images(), INSTRUCTIONS, unnorm_key="bridge_orig")
    with pytest.raises(InvalidInputError, match="2 images but 1 instructions"):
        policy.predict_action(_camera_images(), INSTRUCTIONS[:1])
    with pytest.raises(InvalidInputError, match="RGB"):
        policy.predict_action(_camera_images()[..., :2], INSTRUCTIONS)
