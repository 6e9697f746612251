"""The L1 problem in matrix form: basis (datasets, m, k, d_a) -> G (datasets, m*d_a, k), for all solvers."""

from __future__ import annotations

from types import ModuleType
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def array_module(*arrays: Any) -> ModuleType:
    """jax.numpy if any argument is a jax array (tracers included), else numpy; None arguments are skipped."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def stack_rows(basis: Any, targets: Any, mask: Any, xp: ModuleType) -> tuple[Any, Any, Any]:
    """Rows are (sample, action dim) pairs, sample-major: row s*d_a + j holds action dim j of sample s.

    Args:
      basis: (datasets, m, k, d_a); targets: (datasets, m, d_a); mask: (datasets, m) bool or None (all valid).
      xp: numpy or jax.numpy, the module to compute with.
    Returns:
      G (datasets, m*d_a, k), y (datasets, m*d_a) and row validity (datasets, m*d_a) bool.
    """
    datasets, m, k, d_a = basis.shape
    G = xp.swapaxes(basis, 2, 3).reshape(datasets, m * d_a, k)
    y = targets.reshape(datasets, m * d_a)
    rows = xp.ones((datasets, m * d_a), bool) if mask is None else xp.repeat(xp.asarray(mask, bool), d_a, axis=1)
    return G, y, rows


def column_scales(G: np.ndarray) -> np.ndarray:
    """Root-mean-square of each column of G (n, k), with 1 in place of 0 so that dividing is always safe."""
    scale = np.sqrt(np.mean(G * G, axis=0)) if G.shape[0] else np.zeros(G.shape[1])
    return np.where(scale > 0, scale, 1.0)
