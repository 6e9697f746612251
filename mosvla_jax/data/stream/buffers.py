"""Calibration buffers and one-shot demonstrations read straight from an RLDS dataset, without loading it.

Both pick exactly what `mosvla_jax.data.buffers` picks from the same split held in memory (same seeded rules
over frames and episodes in file order), so streaming and in-memory runs calibrate on the same samples. A
first pass counts steps per episode from the actions alone (no image is decoded); a second decodes only the
chosen frames.
"""

from __future__ import annotations

import numpy as np

from mosvla_jax.data.buffers import calibration_picks, one_shot_episode
from mosvla_jax.data.frames import resize_images
from mosvla_jax.data.prompts import Tokenizer, tokenize_prompts
from mosvla_jax.data.stream.pipeline import StreamConfig, ordered_trajectories
from mosvla_jax.data.stream.validate import numpy_items
from mosvla_jax.data.tf_setup import tf


def episode_lengths(cfg: StreamConfig, name: str, split: str) -> np.ndarray:
    """Steps per episode (E,) of `name`/`split` after standardisation, in file order (images not decoded)."""
    ds = ordered_trajectories(cfg, name, split).map(lambda t: tf.shape(t["action"])[0])
    return np.fromiter(numpy_items(ds, (cfg.data_dir, [name])), np.int64)


def _gather(
    cfg: StreamConfig,
    name: str,
    split: str,
    picks: dict[int, np.ndarray],
    statistics: dict | None,
    tokenizer: Tokenizer,
    max_tokens: int,
) -> dict[str, np.ndarray]:
    """Frames picks[episode] (step indices) of the chosen episodes as one model batch (in file order)."""
    images, actions, proprios, instructions = [], [], [], []
    for index, t in enumerate(numpy_items(ordered_trajectories(cfg, name, split, statistics), (cfg.data_dir, [name]))):
        if index not in picks:
            continue
        steps = picks[index]
        images += [tf.io.decode_image(t["image"][s], channels=3, expand_animations=False).numpy() for s in steps]
        actions.append(t["action"][steps])
        proprios.append(t["proprio"][steps])
        instructions += [t["instruction"][s].decode("utf-8") for s in steps]
    unique = sorted(set(instructions))
    tokens, mask = tokenize_prompts(unique, tokenizer, max_tokens)
    rows = np.asarray([unique.index(i) for i in instructions], np.int64)
    return {
        "images": resize_images(np.stack(images), cfg.image_size),
        "tokens": tokens[rows],
        "token_mask": mask[rows],
        "actions": np.concatenate(actions),
        "proprio": np.concatenate(proprios),
    }


def calibration_buffer(
    cfg: StreamConfig,
    name: str,
    size: int,
    seed: int,
    tokenizer: Tokenizer,
    max_tokens: int,
    statistics: dict | None = None,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The fixed, seeded calibration buffer of `name` (train split): (batch of `size` rows, mask (size,) bool).

    Rows past the split's size repeat its first frame with mask False. `statistics` normalises the actions.
    """
    lengths = episode_lengths(cfg, name, "train")
    indices, mask = calibration_picks(name, int(lengths.sum()), size, seed)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    episode_of = np.searchsorted(np.cumsum(lengths), indices[mask], side="right")
    picks: dict[int, list[int]] = {}
    for frame, episode in zip(indices[mask], episode_of, strict=True):
        picks.setdefault(int(episode), []).append(int(frame - starts[episode]))
    batch = _gather(cfg, name, "train", {k: np.asarray(v) for k, v in picks.items()}, statistics, tokenizer, max_tokens)
    pad = size - len(batch["actions"])
    return {k: np.concatenate([v, np.repeat(v[:1], pad, axis=0)]) for k, v in batch.items()}, mask


def one_shot_demonstration(
    cfg: StreamConfig,
    name: str,
    seed: int,
    tokenizer: Tokenizer,
    max_tokens: int,
    min_steps: int = 1,
    statistics: dict | None = None,
) -> dict[str, np.ndarray]:
    """Every step of one seeded random train episode of `name` (at least `min_steps` long when one is) as a
    batch of T rows: the single expert demonstration one-shot adaptation fits coefficients on."""
    lengths = episode_lengths(cfg, name, "train")
    episode = one_shot_episode(name, lengths, seed, min_steps)
    return _gather(cfg, name, "train", {episode: np.arange(lengths[episode])}, statistics, tokenizer, max_tokens)
