"""Checks of what a user hands a policy: camera images, instructions, demonstration actions. Each bad input gets
one InvalidInputError that names the problem and the fix, before any model work."""

from __future__ import annotations

from typing import Any

import numpy as np

from mosvla_jax.errors import InvalidInputError


def check_instructions(instructions: Any) -> None:
    """Raise InvalidInputError unless `instructions` is a non-empty list (or tuple) of strings."""
    if isinstance(instructions, str | bytes):
        raise InvalidInputError(
            f"instructions must be a list of strings, one per image, got the bare string "
            f"{instructions!r}; wrap it: [{instructions!r}]"
        )
    if not isinstance(instructions, list | tuple) or not all(isinstance(i, str) for i in instructions):
        raise InvalidInputError(f"instructions must be a list of strings, got {type(instructions).__name__}")
    if not instructions:
        raise InvalidInputError("the batch is empty: pass at least one instruction")


def check_instruction(instruction: Any) -> str:
    """The demonstration's instruction: a non-empty string (InvalidInputError otherwise)."""
    if not isinstance(instruction, str):
        raise InvalidInputError(f"instruction must be a string, got {type(instruction).__name__}")
    if not instruction.strip():
        raise InvalidInputError("instruction is empty: pass the task's instruction, e.g. 'pick up the red block'")
    return instruction


def check_camera_images(images: Any, what: str = "images") -> np.ndarray:
    """Camera frames as the camera gives them: (N, H, W, 3) uint8 RGB with N >= 1, returned as an ndarray.

    Raises:
      InvalidInputError for another rank or channel count, another dtype (float images included: convert them
      with `(x * 255).round().astype(np.uint8)`) or an empty batch.
    """
    array = np.asarray(images)
    if array.ndim != 4 or array.shape[-1] != 3:
        raise InvalidInputError(f"{what} must be (N, H, W, 3) RGB frames, got shape {array.shape}")
    if array.dtype != np.uint8:
        raise InvalidInputError(
            f"{what} must be uint8 as the camera gives them, got dtype {array.dtype}; convert floats in [0, 1] "
            "with (x * 255).round().astype(np.uint8)"
        )
    if not len(array):
        raise InvalidInputError(f"{what} is empty: pass at least one (H, W, 3) frame")
    if array.shape[1] < 1 or array.shape[2] < 1:
        raise InvalidInputError(f"{what} have no pixels: shape {array.shape}")
    return array


def check_demo_actions(actions: Any, steps: int, action_dim: int) -> np.ndarray:
    """A demonstration's actions: (steps, action_dim) finite numbers, returned as float32.

    Raises:
      InvalidInputError for another shape (the message names the images' length and the model's action width),
      a non-numeric dtype, or NaN / inf values (naming the first bad step).
    """
    array = np.asarray(actions)
    if array.ndim != 2 or array.shape[1] != action_dim:
        raise InvalidInputError(
            f"actions must be (T, {action_dim}), one {action_dim}-D action per frame, got shape {array.shape}"
        )
    if len(array) != steps:
        raise InvalidInputError(f"the demonstration has {steps} frames but {len(array)} actions; pass one per frame")
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise InvalidInputError(f"actions must be numbers, got dtype {array.dtype}")
    array = array.astype(np.float32)
    bad = ~np.isfinite(array).all(axis=1)
    if bad.any():
        raise InvalidInputError(
            f"actions hold NaN or inf at {int(bad.sum())} step(s), the first at step {int(np.flatnonzero(bad)[0])}; "
            "drop those steps (and their frames) from the demonstration"
        )
    return array
