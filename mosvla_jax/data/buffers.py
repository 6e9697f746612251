"""Calibration data: fixed per-dataset sample buffers and single trajectories for one-shot adaptation."""

from __future__ import annotations

import zlib

import numpy as np

from mosvla_jax.data.frames import FrameSet


def calibration_indices(frames: FrameSet, size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A fixed, seeded set of `size` distinct samples of `frames`.

    Returns indices (size,) int64 and mask (size,) bool. When the split has fewer than `size` samples, all
    are used and the tail is padding with mask False (the solvers ignore masked rows).
    """
    rng = np.random.default_rng([seed, zlib.crc32(frames.name.encode())])
    count = min(size, len(frames))
    indices = np.zeros(size, np.int64)
    indices[:count] = np.sort(rng.choice(len(frames), size=count, replace=False))
    mask = np.arange(size) < count
    return indices, mask


def one_shot_indices(frames: FrameSet, seed: int, min_steps: int = 1) -> np.ndarray:
    """All step indices (T,) of one seeded random episode of `frames`: the single demonstration.

    The episode is drawn among those with at least `min_steps` steps (all episodes if none is that long), so
    that a demo is a whole task rather than a two-step fragment.
    """
    rng = np.random.default_rng([seed, zlib.crc32(frames.name.encode()), 1])
    lengths = np.bincount(frames.episode_ids, minlength=frames.num_episodes)
    candidates = np.flatnonzero(lengths >= min_steps)
    if len(candidates) == 0:
        candidates = np.arange(frames.num_episodes)
    episode = int(rng.choice(candidates))
    return np.flatnonzero(frames.episode_ids == episode)
