"""The demonstrations a skill space is grown from: whole episodes of one or more new settings, checked and
fingerprinted (the grown run records which demonstrations made it)."""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from mosvla_jax.data.pipeline.frames import augment_images
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.policy.inputs import check_camera_images, check_demo_actions, check_instruction


@dataclasses.dataclass(frozen=True, eq=False)
class Demonstration:
    """One expert episode of a new setting.

    images: (T, H, W, 3) uint8 camera frames; instruction: the task shown; actions: (T, d_a) the actions taken
    in the setting's own convention and units; setting: the name of the setting (the row its coefficients get
    in the grown model's table; demonstrations of the same setting share one row).
    """

    images: np.ndarray
    instruction: str
    actions: np.ndarray
    setting: str


def check_demonstrations(demos: Any, action_dim: int) -> list[Demonstration]:
    """`demos` as a checked list of Demonstration (images uint8, actions (T, action_dim) float32, finite).

    Raises InvalidInputError naming the demonstration (by index) and what is wrong with it: an empty list, an
    entry that is not a Demonstration, an empty setting name, or the image / instruction / action problems that
    `adapt` reports.
    """
    if not isinstance(demos, Sequence) or isinstance(demos, str | bytes) or not len(demos):
        raise InvalidInputError("grow takes a non-empty list of Demonstration(images, instruction, actions, setting)")
    checked = []
    for index, demo in enumerate(demos):
        where = f"demonstration {index}"
        if not isinstance(demo, Demonstration):
            raise InvalidInputError(
                f"{where} is a {type(demo).__name__}; wrap each episode as Demonstration(images=..., "
                "instruction=..., actions=..., setting=...)"
            )
        if not isinstance(demo.setting, str) or not demo.setting.strip():
            raise InvalidInputError(f"{where} has no setting name; name the new setting it shows, e.g. 'my_lab'")
        try:
            images = check_camera_images(demo.images)
            instruction = check_instruction(demo.instruction)
            actions = check_demo_actions(demo.actions, len(images), action_dim)
        except InvalidInputError as error:
            raise InvalidInputError(f"{where}: {error}") from None
        checked.append(Demonstration(images, instruction, actions, demo.setting))
    return checked


def with_augmented_copies(pixels: np.ndarray, copies: int, rng: np.random.Generator) -> np.ndarray:
    """pixels (N, S, S, 3) uint8 followed by `copies` augmented copies of every frame (the training's image
    augmentation, data.pipeline.frames.augment_images, seeded from `rng`): (N * (copies + 1), S, S, 3)."""
    if not copies:
        return pixels
    tiled = np.tile(pixels, (copies, 1, 1, 1))
    return np.concatenate([pixels, augment_images(tiled, rng.integers(0, 2**31 - 1, size=(len(tiled), 2)))])


def settings_of(demos: Sequence[Demonstration]) -> list[str]:
    """The distinct settings of `demos`, in order of first appearance."""
    return list(dict.fromkeys(d.setting for d in demos))


def demonstrations_fingerprint(demos: Sequence[Demonstration]) -> str:
    """16 hex digits of sha256 over every demonstration's setting, instruction, image and action bytes (with
    their shapes), in order: two growths from the same demonstrations record the same fingerprint."""
    digest = hashlib.sha256()
    for demo in demos:
        images, actions = np.ascontiguousarray(demo.images), np.ascontiguousarray(demo.actions, np.float32)
        digest.update(f"{demo.setting}|{demo.instruction}|{images.shape}|{actions.shape}|".encode())
        digest.update(images.tobytes())
        digest.update(actions.tobytes())
    return digest.hexdigest()[:16]
