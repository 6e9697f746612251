"""A converted OpenVLA's batch of rows that differ, each row's action equal to that row's predicted alone.

Rows differ in image and in instruction, the instructions of different token lengths, so every prompt of a
batch is right-padded by a different amount: a decode that reads the logits at the padded length, appends
generated tokens after the padding, or hands every row the first row's prompt is told from a correct one. The
checkpoint is the parity tests' tiny random OpenVLA (O(1) weights, so the greedy tokens follow the inputs),
with a second dataset's statistics beside its own, so each batch is un-normalised in two datasets' units.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mosvla_jax.convert.openvla import convert_openvla
from mosvla_jax.data.prompts import train_prompt_tokenizer
from mosvla_jax.policy.openvla import PretrainedPolicy
from tests.mixed_rows import random_statistics
from tests.parity import reference
from tests.parity.conftest import INSTRUCTIONS as TOKENIZER_TEXTS
from tests.parity.conftest import VISION_HEADS

pytestmark = pytest.mark.slow  # PyTorch builds the checkpoint; each new (rows, prompt length) compiles a decode

# prompts of 18, 26, 34 and 58 tokens with the checkpoint's tokenizer: a batch pads all but its longest
PROMPTS = (
    "go",
    "touch the blue block",
    "hover above the green block",
    "pick up the red block, then put it in the pot beside the spoon",
)
KEYS = ("tiny_lab", "other_lab")
# The decode is greedy, so a row's normalised action is a vector of bin centres: equal rows are equal exactly,
# and a row whose decode read another row's prompt or the padding is off by whole bins (2 / 255 before
# un-normalisation, >= 3.9e-4 after it with these statistics) wherever its greedy token changed. 1e-6 leaves
# room for float32 rounding of the un-normalisation alone, far below one bin.
ATOL = 1e-6


@pytest.fixture(scope="module")
def policy(tmp_path_factory: pytest.TempPathFactory) -> PretrainedPolicy:
    """The tiny random OpenVLA converted by the real converter, with a second dataset ("other_lab", whose
    q01..q99 lie above "tiny_lab"'s on every un-normalised dim) in its dataset_statistics.json."""
    root = tmp_path_factory.mktemp("mixed_openvla")
    tokenizer = train_prompt_tokenizer(TOKENIZER_TEXTS * 4, reference.TOKENIZER_VOCAB)
    source = reference.write_checkpoint(reference.build_reference(seed=0), root / "hf", tokenizer)
    converted = root / "converted"
    convert_openvla(source, converted, vision_heads=VISION_HEADS, progress=False)
    path = converted / "dataset_statistics.json"
    statistics = json.loads(path.read_text())
    other = json.loads(json.dumps(statistics["tiny_lab"]))
    drawn = random_statistics(np.random.default_rng(7), 7)  # q01 in [-2, 0]: shifted past tiny_lab's q99 <= 0.5
    other["action"].update({k: (np.asarray(drawn[k]) + 3.0).tolist() for k in ("q01", "q99", "min", "max")})
    other["action"]["mask"] = [True] * 6 + [False]
    statistics["other_lab"] = other
    path.write_text(json.dumps(statistics))
    policy = PretrainedPolicy.load(converted)
    lengths = [len(policy.prompt_tokens([p])[0][0]) for p in PROMPTS]
    assert len(set(lengths)) == len(PROMPTS), f"the prompts must differ in token length, got {lengths}"
    return policy


def _rows(seed: int, count: int, at_model_size: bool, image_size: int) -> tuple[np.ndarray, list[str]]:
    """`count` random camera images (at the model's size, or 72 x 96 to be resized) and instructions: every
    prompt once (as far as `count` allows), then random ones, shuffled."""
    rng = np.random.default_rng(seed)
    height, width = (image_size, image_size) if at_model_size else (72, 96)
    images = rng.integers(0, 256, (count, height, width, 3), dtype=np.uint8)
    picks = list(rng.permutation(len(PROMPTS)))[:count] + list(rng.integers(0, len(PROMPTS), max(0, count - 4)))
    rng.shuffle(picks)
    return images, [PROMPTS[int(i)] for i in picks]


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**16), count=st.integers(2, 6), at_model_size=st.booleans())
def test_each_row_of_a_mixed_openvla_batch_is_that_row_predicted_alone(
    policy: PretrainedPolicy, seed: int, count: int, at_model_size: bool
) -> None:
    """Each row of `predict_action` (and of `normalized_actions`) over 2-6 rows of different images and
    differently padded prompts equals that row predicted alone, in each of two datasets' units, and the two
    datasets' units differ. False if the batched greedy decode mixed rows: read a short row's first action
    token at the padded length instead of its last prompt token, placed its generated tokens' rotary
    positions after the padding, attended to padding, or gave rows another row's prompt or image; or if
    `unnorm_key` were ignored (both datasets' actions equal)."""
    images, instructions = _rows(seed, count, at_model_size, policy.model.image_size)
    assert len({len(policy.prompt_tokens([i])[0][0]) for i in instructions}) >= 2  # prompts padded differently
    normalized = policy.normalized_actions(images, instructions)
    assert normalized.shape == (count, 7)
    together = {key: policy.predict_action(images, instructions, key) for key in KEYS}
    for row in range(count):
        alone = policy.normalized_actions(images[row : row + 1], instructions[row : row + 1])
        np.testing.assert_allclose(normalized[row], alone[0], rtol=0, atol=ATOL, err_msg=f"row {row}")
        for key in KEYS:
            single = policy.predict_action(images[row : row + 1], instructions[row : row + 1], key)
            np.testing.assert_allclose(together[key][row], single[0], rtol=0, atol=ATOL, err_msg=f"{key} row {row}")
        # other_lab's q01..q99 lie above tiny_lab's (by > 0.5) on every un-normalised dim
        gap = together["other_lab"][row, :6] - together["tiny_lab"][row, :6]
        assert (gap > 0.4).all(), f"row {row}: unnorm_key changed too little: {gap}"
        np.testing.assert_array_equal(together["tiny_lab"][row, 6], together["other_lab"][row, 6])  # gripper kept
