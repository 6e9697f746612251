"""The one batch type of the project: what every data source yields, the train step and the basis forward read,
and evaluation builds."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Batch:
    """B samples, as numpy or jax arrays (a pytree, so it passes through jit, tree maps and shardings).

    images (B, S, S, 3) uint8; tokens (B, L) int32 prompt ids; token_mask (B, L) bool (True on real tokens);
    actions (B, d_a) float32 targets (normalised where the run normalises); dataset_id (B,) int32, the row of
    each sample's dataset in the coefficient table; proprio (B, P) float32 or None (the streamed sources carry
    it; no model reads it yet).
    """

    images: Any
    tokens: Any
    token_mask: Any
    actions: Any
    dataset_id: Any
    proprio: Any = None

    def __len__(self) -> int:
        return int(np.shape(self.actions)[0])

    def replace(self, **changes: Any) -> Batch:
        """A copy with the given fields replaced."""
        return dataclasses.replace(self, **changes)

    def take(self, indices: np.ndarray) -> Batch:
        """Rows `indices` (N,) of every field."""
        return jax.tree.map(lambda field: field[indices], self)

    @staticmethod
    def concatenate(parts: Sequence[Batch]) -> Batch:
        """The rows of `parts` one after the other (numpy)."""
        return jax.tree.map(lambda *fields: np.concatenate(fields), *parts)
