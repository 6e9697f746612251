"""What the policy server serves: `ServablePolicy`, the part of MoSVLAPolicy the server calls, and `ServedOpenVLA`,
a converted OpenVLA checkpoint behind the same interface (OpenVLA's own actions, un-normalised with the
statistics of the dataset a request names; it has no basis, so nothing to adapt).

    python -m mosvla_jax.serving --openvla checkpoints/openvla-7b     # act with skill = a dataset of its statistics
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.policy.inputs import check_camera_images, check_instructions
from mosvla_jax.policy.openvla import PretrainedPolicy
from mosvla_jax.policy.policy import bucket

OPENVLA_FORWARD_BATCH = 32  # the largest batch one greedy decode takes (the server's max_batch is capped by it)


class ServablePolicy(Protocol):
    """The policy the server drives: metadata for hello, act on a batch (one skill per row), adapt, skills."""

    @property
    def model_id(self) -> str: ...

    @property
    def datasets(self) -> list[str]: ...

    @property
    def forward_batch(self) -> int: ...

    @property
    def method(self) -> str: ...

    @property
    def action_dim(self) -> int: ...

    @property
    def num_basis(self) -> int: ...

    @property
    def image_size(self) -> int: ...

    @property
    def normalizes(self) -> bool: ...

    def act(self, images: Any, instructions: Sequence[str], skill: Any = None) -> np.ndarray: ...

    def adapt(self, *, images: Any, instruction: str, actions: Any, statistics: Any = None) -> Any: ...

    def load_skill(self, path: str | Path) -> Any: ...


class ServedOpenVLA:
    """A converted OpenVLA as a servable policy. Its "skills" are the datasets of its statistics (OpenVLA's
    unnorm_key): `act` rows each name one and get OpenVLA's action in that dataset's units; `adapt` is refused.
    model_id: 16 hex digits of sha256 over the checkpoint's config.json."""

    method = "openvla"
    num_basis = 0
    normalizes = True

    def __init__(self, policy: PretrainedPolicy, checkpoint_dir: str | Path):
        """Wrap a loaded `policy` (PretrainedPolicy.load(checkpoint_dir))."""
        self.policy = policy
        self.datasets = sorted(policy.info.statistics)
        self.model_id = hashlib.sha256((Path(checkpoint_dir) / "config.json").read_bytes()).hexdigest()[:16]
        self.forward_batch = OPENVLA_FORWARD_BATCH

    @classmethod
    def load(cls, checkpoint_dir: str | Path, dtype: str | None = None) -> ServedOpenVLA:
        """Load a converted checkpoint (`python -m mosvla_jax.convert.openvla`)."""
        return cls(PretrainedPolicy.load(checkpoint_dir, dtype=dtype), checkpoint_dir)

    @property
    def action_dim(self) -> int:
        """7: OpenVLA's action width."""
        return int(self.policy.model.action_dim)

    @property
    def image_size(self) -> int:
        """The resolution camera images are resized to."""
        return int(self.policy.model.image_size)

    def act(self, images: Any, instructions: Sequence[str], skill: Any = None) -> np.ndarray:
        """Actions (B, 7) float32 for images (B, H, W, 3) uint8 and B instructions; skill: one dataset name for
        every row or one per row (None: the checkpoint's only dataset). One greedy decode padded to its bucket."""
        images = check_camera_images(images)
        check_instructions(instructions)
        if len(instructions) != len(images):
            raise InvalidInputError(f"got {len(images)} images but {len(instructions)} instructions")
        keys = list(skill) if isinstance(skill, list | tuple) else [skill] * len(images)
        if len(keys) != len(images):
            raise InvalidInputError(f"got {len(images)} images but {len(keys)} skills; pass one or one per image")
        normalized = self.policy.normalized_actions(
            images, list(instructions), pad_to=bucket(len(images), self.forward_batch)
        )
        return np.stack([self.policy.unnormalize(row[None], key)[0] for row, key in zip(normalized, keys, strict=True)])

    def adapt(self, **_: Any) -> Any:
        """Refused: a converted OpenVLA has no basis functions to fit coefficients over."""
        raise InvalidInputError(
            "this server serves a converted OpenVLA: it has no basis to adapt; act with one of its datasets "
            f"({self.datasets}), or serve a MoS-VLA run (--workdir) to adapt"
        )

    def load_skill(self, path: str | Path) -> Any:
        """Refused, as adapt: a skill file is a MoS-VLA's."""
        raise InvalidInputError(f"{path} is a MoS-VLA skill; a converted OpenVLA serves its datasets only")
