"""Coefficient calibration: evaluate the basis on fixed samples of each dataset and solve one L1 fit each."""

from __future__ import annotations

from collections.abc import Callable

import jax
import numpy as np

from mosvla_jax.data.frames import FrameSet
from mosvla_jax.skills import solve_coefficients


def evaluate_basis(basis_fn: Callable[[dict], jax.Array], frames: FrameSet, indices: np.ndarray,
                   batch_size: int) -> np.ndarray:
    """Basis outputs (len(indices), k, d_a) float32 of `frames[indices]`, in batches of `batch_size`.

    The last batch is padded to `batch_size` so that only one shape is ever compiled.
    """
    outputs = []
    for start in range(0, len(indices), batch_size):
        chunk = indices[start:start + batch_size]
        padded = np.concatenate([chunk, np.full(batch_size - len(chunk), chunk[0])])
        outputs.append(np.asarray(basis_fn(frames.batch(padded)))[: len(chunk)])
    return np.concatenate(outputs)


def calibrate_table(basis_fn: Callable[[dict], jax.Array], frame_sets: list[FrameSet],
                    buffers: list[tuple[np.ndarray, np.ndarray]], *, solver: str, batch_size: int,
                    warm_start: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Recompute the coefficient table: one least-absolute-error fit per dataset on its buffer.

    Args:
      basis_fn: batch -> basis (B, k, d_a); frame_sets: D datasets; buffers: per dataset (indices (m,), mask (m,)).
      solver: a name in mosvla_jax.skills.SOLVERS; batch_size: samples per forward pass.
      warm_start: (D, k) previous table; the on-device "irls" solver starts from it, the others ignore it.
    Returns:
      coefficients (D, k) float32 and diagnostics (each (D,)): "objective", "relative_residual".
    """
    pairs = list(zip(frame_sets, buffers, strict=True))
    basis = np.stack([evaluate_basis(basis_fn, f, idx, batch_size) for f, (idx, _) in pairs])
    targets = np.stack([f.actions[idx] for f, (idx, _) in pairs])
    mask = np.stack([m for _, m in buffers])
    result = solve_coefficients(basis, targets, mask, solver=solver, warm_start=warm_start)
    diagnostics = {"objective": np.asarray(result.objective), "relative_residual": np.asarray(result.relative_residual)}
    return np.asarray(result.coefficients, np.float32), diagnostics
