"""Action statistics and OpenVLA's BOUNDS_Q99 normalisation (and its inverse for inference)."""

from __future__ import annotations

from typing import Any

import numpy as np


def action_statistics(actions: np.ndarray, num_trajectories: int) -> dict[str, np.ndarray | int]:
    """Per-dimension statistics of all steps of a dataset.

    Args:
      actions: (N, d_a) every step, all splits; num_trajectories: number of episodes they came from.
    Returns:
      {"mean", "std" (population), "min", "max", "q01", "q99"} each (d_a,) float32 (quantiles with numpy's
      default interpolation), plus "num_transitions" and "num_trajectories".
    """
    a = np.asarray(actions, np.float64)
    stats = {
        "mean": a.mean(0),
        "std": a.std(0),
        "min": a.min(0),
        "max": a.max(0),
        "q01": np.quantile(a, 0.01, axis=0),
        "q99": np.quantile(a, 0.99, axis=0),
    }
    return {
        **{k: v.astype(np.float32) for k, v in stats.items()},
        "num_transitions": len(a),
        "num_trajectories": int(num_trajectories),
    }


def normalize_bounds_q99(actions: Any, stats: dict, mask: Any, xp: Any = np) -> Any:
    """y = clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1) on dims where `mask` (d_a,) is True, others passed
    through; then every dim whose min equals its max is set to 0 (as OpenVLA does). Takes and returns (..., d_a)
    float32. `xp` is the array namespace: numpy, or `tf.experimental.numpy` inside a tf.data pipeline."""
    x = xp.asarray(actions, dtype=xp.float32)
    q01, q99 = (xp.asarray(stats[k], dtype=xp.float32) for k in ("q01", "q99"))
    scaled = xp.clip(2 * (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)
    y = xp.where(xp.asarray(mask, dtype=bool), scaled, x)
    constant = xp.asarray(np.asarray(stats["min"]) == np.asarray(stats["max"]))
    return xp.where(constant, xp.zeros_like(y), y)


def unnormalize_bounds_q99(normalized: np.ndarray, stats: dict, mask: np.ndarray) -> np.ndarray:
    """Inverse on masked dims: a = (y + 1) / 2 (q99 - q01) + q01; unmasked dims are returned as they are."""
    y = np.asarray(normalized, np.float32)
    q01, q99 = np.asarray(stats["q01"]), np.asarray(stats["q99"])
    return np.where(mask, 0.5 * (y + 1) * (q99 - q01) + q01, y).astype(np.float32)


EEF_POS_MASK = np.array([True] * 6 + [False])  # normalise the 6 deltas, keep the gripper in {0, 1}
