"""PretrainedPolicy's input checks: float images outside [0, 1], NaN images, an empty batch and a bare string
instruction are refused with one clear error (before any model work)."""

from __future__ import annotations

import numpy as np
import pytest

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.policy.inputs import check_instructions
from mosvla_jax.policy.openvla import preprocess_images


@pytest.mark.parametrize(
    ("images", "needle"),
    [
        (np.full((1, 8, 8, 3), 2.0, np.float32), r"must lie in \[0, 1\], got values in \[2, 2\]"),
        (np.full((1, 8, 8, 3), -0.5, np.float32), r"must lie in \[0, 1\]"),
        (np.full((1, 8, 8, 3), np.nan, np.float32), "NaN or inf"),
        (np.zeros((0, 8, 8, 3), np.uint8), "the batch is empty"),
        (np.zeros((1, 8, 8), np.uint8), r"\(B, H, W, 3\)"),
        (np.zeros((1, 8, 8, 3), np.int64), "uint8 in"),
    ],
)
def test_bad_images_are_refused(images, needle):
    with pytest.raises(InvalidInputError, match=needle):
        preprocess_images(images, 8)


def test_images_in_range_pass_and_floats_match_uint8():
    uint8 = np.random.default_rng(0).integers(0, 256, (2, 8, 8, 3)).astype(np.uint8)
    np.testing.assert_array_equal(preprocess_images(uint8, 8), preprocess_images(uint8 / 255.0, 8))


@pytest.mark.parametrize(
    ("instructions", "needle"),
    [
        ("pick up the spoon", "bare string"),
        ([], "the batch is empty"),
        ([3], "list of strings"),
        (None, "list of strings"),
    ],
)
def test_bad_instructions_are_refused(instructions, needle):
    with pytest.raises(InvalidInputError, match=needle):
        check_instructions(instructions)
    check_instructions(["pick up the spoon"])
