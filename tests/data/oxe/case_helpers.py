"""What one dataset's test needs: its raw step layout and the standardised values worked out by hand."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

T = 5  # steps per test episode (Bridge uses 6: it loses two)


@dataclass(frozen=True)
class Case:
    """One dataset: `steps` is the raw RLDS step layout (numpy (T, ...), lists of T strings, Img markers);
    the rest is the expected output of standardize_trajectory."""

    name: str
    steps: dict
    action: np.ndarray  # (T', 7)
    proprio: np.ndarray  # (T', P)
    instruction: str  # the same at every step, already lowercased
    images: list[int] | None  # pixel code of the primary image per output step; None = no primary camera
    T: int = T
    metadata: dict | None = None
    version: str = "0.1.0"


def seq(width: int, scale: float = 0.01, offset: float = 0.0, steps: int = T) -> np.ndarray:
    """(steps, width) float32 with distinct, easily-read values offset + scale * (0, 1, 2, ...)."""
    return (offset + scale * np.arange(steps * width).reshape(steps, width)).astype(np.float32)


def col(*values: float) -> np.ndarray:
    """A (T, 1) float32 column."""
    return np.array(values, np.float32)[:, None]


def scalars(*values: float) -> np.ndarray:
    """A (T,) float32 per-step scalar."""
    return np.array(values, np.float32)


def text(sentence: str, steps: int = T) -> list[str]:
    """The same instruction at every step."""
    return [sentence] * steps


def zeros(width: int, steps: int = T) -> np.ndarray:
    return np.zeros((steps, width), np.float32)


def hstack(*parts: np.ndarray) -> np.ndarray:
    """Concatenate (T, k) parts (or (T,) columns) along the last axis, as float32."""
    return np.concatenate([p[:, None] if p.ndim == 1 else p for p in parts], axis=1).astype(np.float32)


def codes(base: int, steps: range | list[int] = range(T)) -> list[int]:
    """Pixel codes of camera `base` at the given steps (Img(base) has value base + t at step t)."""
    return [base + t for t in steps]


def rpy_to_quaternion(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(x, y, z, w) of the rotation Rz(yaw) Ry(pitch) Rx(roll) (roll about x first, all about fixed axes):
    the Hamilton product q_z(yaw) q_y(pitch) q_x(roll) of the three half-angle axis quaternions, multiplied out."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        np.float64,
    )
