"""Calibration samples: each dataset's fixed, seeded buffer of frames, and the single episode one-shot adaptation
fits on.

The picks are pure functions of (dataset name, frame or episode counts in file order, seed), so a split held in
memory (`calibration_indices`, `one_shot_indices`) and one read straight from the pipeline without loading it
(`calibration_buffer`, `one_shot_demonstration`) give the same samples. Reading from the pipeline takes two
passes: one counts the steps per episode from the actions alone (no image decoded), one materialises the chosen
frames.
"""

from __future__ import annotations

import zlib

import numpy as np

from mosvla_jax.data.frame_set import FrameSet, materialise
from mosvla_jax.data.pipeline.config import PipelineConfig
from mosvla_jax.data.pipeline.trajectories import ordered_trajectories
from mosvla_jax.data.pipeline.validate import numpy_items
from mosvla_jax.data.prompts import PromptEncoder
from mosvla_jax.data.tf_setup import tf


def calibration_picks(name: str, num_frames: int, size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A fixed, seeded set of `size` distinct frame indices of dataset `name`'s split of `num_frames` frames
    (frames numbered in file order). Returns indices (size,) int64 sorted, and mask (size,) bool: when the split
    is smaller than `size`, all frames are used and the tail is padding with mask False (solvers ignore it)."""
    rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
    count = min(size, num_frames)
    indices = np.zeros(size, np.int64)
    indices[:count] = np.sort(rng.choice(num_frames, size=count, replace=False))
    return indices, np.arange(size) < count


def one_shot_episode(name: str, episode_lengths: np.ndarray, seed: int, min_steps: int = 1) -> int:
    """Index of one seeded random episode of dataset `name` (episode_lengths (E,) in file order), drawn among
    those with at least `min_steps` steps (all episodes if none is that long), so that the single demonstration
    is a whole task rather than a two-step fragment."""
    rng = np.random.default_rng([seed, zlib.crc32(name.encode()), 1])
    candidates = np.flatnonzero(np.asarray(episode_lengths) >= min_steps)
    if len(candidates) == 0:
        candidates = np.arange(len(episode_lengths))
    return int(rng.choice(candidates))


def calibration_indices(frames: FrameSet, size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """`calibration_picks` over an in-memory FrameSet: indices (size,) into `frames` and mask (size,) bool."""
    return calibration_picks(frames.name, len(frames), size, seed)


def one_shot_indices(frames: FrameSet, seed: int, min_steps: int = 1) -> np.ndarray:
    """All step indices (T,) of the `one_shot_episode` of an in-memory FrameSet."""
    lengths = np.bincount(frames.episode_ids, minlength=frames.num_episodes)
    return np.flatnonzero(frames.episode_ids == one_shot_episode(frames.name, lengths, seed, min_steps))


def episode_lengths(cfg: PipelineConfig, name: str, split: str) -> np.ndarray:
    """Steps per episode (E,) of `name`/`split` after standardisation, in file order (images not decoded)."""
    return episode_index(cfg, name, split)[0]


def episode_index(cfg: PipelineConfig, name: str, split: str) -> tuple[np.ndarray, list[str]]:
    """One pass over `name`/`split` that decodes no image: the steps of each episode (E,) int64 and its first
    step's instruction (E,), in file order after standardisation (unlabelled episodes left out)."""
    ds = ordered_trajectories(cfg, name, split).map(lambda t: (tf.shape(t["action"])[0], t["instruction"][0]))
    lengths, instructions = [], []
    for length, instruction in numpy_items(ds, (cfg.data_dir, [name])):
        lengths.append(int(length))
        instructions.append(instruction.decode("utf-8"))
    return np.asarray(lengths, np.int64), instructions


def steps_of_frames(lengths: np.ndarray, frames: np.ndarray) -> dict[int, np.ndarray]:
    """{episode: step indices} of frame positions `frames` (F,) among all frames of episodes of `lengths` (E,)
    laid end to end in file order; the form `frame_set.materialise` takes."""
    ends = np.cumsum(lengths)
    if len(frames) and (frames.min() < 0 or frames.max() >= (ends[-1] if len(ends) else 0)):
        raise ValueError(f"frame positions must lie in [0, {int(ends[-1]) if len(ends) else 0}), got {frames}")
    episodes = np.searchsorted(ends, frames, side="right")
    starts = ends - lengths
    return {int(e): frames[episodes == e] - starts[e] for e in np.unique(episodes)}


def calibration_buffer(
    cfg: PipelineConfig, name: str, size: int, seed: int, encoder: PromptEncoder, statistics: dict | None = None
) -> tuple[FrameSet, tuple[np.ndarray, np.ndarray]]:
    """The calibration buffer of `name` (train split) read from the pipeline: the picked frames as a FrameSet
    (in file order) and (indices (size,) into it, mask (size,) bool), as `calibration_indices` gives for the
    split held in memory (padding rows point at frame 0 with mask False). `statistics` normalises the actions."""
    lengths = episode_lengths(cfg, name, "train")
    indices, mask = calibration_picks(name, int(lengths.sum()), size, seed)
    frames = materialise(cfg, name, "train", encoder, statistics, steps_of_frames(lengths, indices[mask]))
    kept = np.arange(size) < len(frames)  # on_bad_data="skip" may have dropped a picked frame
    return frames, (np.where(kept, np.arange(size), 0), kept)


def one_shot_demonstration(
    cfg: PipelineConfig,
    name: str,
    seed: int,
    encoder: PromptEncoder,
    min_steps: int = 1,
    statistics: dict | None = None,
) -> FrameSet:
    """Every step (T,) of the `one_shot_episode` of `name`'s train split, read from the pipeline: the single
    expert demonstration one-shot adaptation fits coefficients on."""
    lengths = episode_lengths(cfg, name, "train")
    episode = one_shot_episode(name, lengths, seed, min_steps)
    return materialise(cfg, name, "train", encoder, statistics, {episode: np.arange(lengths[episode])})
