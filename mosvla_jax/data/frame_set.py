"""Frames held in memory: the pipeline's frames of one dataset materialised as numpy arrays (a FrameSet).

The in-memory training source, the calibration samples (buffers and one-shot demonstrations) and evaluation all
materialise frames here, through one step (`materialise`) over the pipeline's trajectories.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping

import numpy as np

from mosvla_jax.data.batch import Batch
from mosvla_jax.data.pipeline.config import PipelineConfig
from mosvla_jax.data.pipeline.frames import resize_images
from mosvla_jax.data.pipeline.trajectories import declared_image_size, ordered_trajectories
from mosvla_jax.data.pipeline.validate import UNLABELLED, SkipCounter, numpy_items
from mosvla_jax.data.prompts import PromptEncoder
from mosvla_jax.data.tf_setup import tf
from mosvla_jax.errors import InvalidInputError

log = logging.getLogger(__name__)


@dataclasses.dataclass
class FrameSet:
    """All steps of one split of one dataset, ready for the model.

    images (N, S, S, 3) uint8 at the model's resolution; actions (N, d_a) float32; prompt_ids (N,) int32 rows
    of `tokens` (P, L) int32 / `token_mask` (P, L) bool; episode_ids (N,) int32 (0-based, in file order);
    frame_index (N,) int64: each frame's position among all frames of the split in file order (what a seeded
    pick of the whole split names), or None when not known.
    """

    name: str
    images: np.ndarray
    actions: np.ndarray
    prompt_ids: np.ndarray
    episode_ids: np.ndarray
    tokens: np.ndarray
    token_mask: np.ndarray
    instructions: list[str]
    frame_index: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def num_episodes(self) -> int:
        """Number of episodes in this split."""
        return int(self.episode_ids.max()) + 1 if len(self) else 0

    def batch(self, indices: np.ndarray, dataset_id: int | np.ndarray = 0) -> Batch:
        """Samples `indices` (B,) as a model Batch whose dataset_id is `dataset_id` (a number or (B,))."""
        prompts = self.prompt_ids[indices]
        return Batch(
            images=self.images[indices],
            tokens=self.tokens[prompts],
            token_mask=self.token_mask[prompts],
            actions=self.actions[indices],
            dataset_id=np.broadcast_to(np.asarray(dataset_id, np.int32), (len(indices),)).copy(),
        )


def materialise(
    cfg: PipelineConfig,
    name: str,
    split: str,
    encoder: PromptEncoder,
    statistics: dict | None = None,
    steps: Mapping[int, np.ndarray] | None = None,
) -> FrameSet:
    """Materialise frames of one split of one dataset: every step of every episode, or `steps[e]` (step indices)
    of episode e for the episodes `steps` names (episodes numbered in file order, from 0).

    Args:
      cfg: the pipeline settings (image size, on_bad_data, reads); name / split: the dataset and "train", "val"
        or "all" (pipeline.reader); encoder: the prompt tokeniser; statistics: when given
        (pipeline.trajectories.dataset_statistics), actions are BOUNDS_Q99-normalised with them.
    Returns:
      A FrameSet in file order; its episode_ids number the materialised episodes from 0.
    Raises:
      DataNotFoundError for a missing dataset; InvalidInputError (on_bad_data="error") for NaN/inf actions or an
      image whose size differs from features.json's; with "skip" those are dropped with a warning. Unlabelled
      episodes are left out either way (logged), as in training.
    """
    declared = declared_image_size(cfg, name)
    counter = SkipCounter()
    trajectories = numpy_items(ordered_trajectories(cfg, name, split, statistics, counter), (cfg.data_dir, [name]))
    instructions: list[str] = []
    images, actions, prompt_ids, episode_ids, positions = [], [], [], [], []
    dropped = start = 0
    for index, episode in enumerate(trajectories):
        first, start = start, start + len(episode["action"])
        chosen = np.arange(len(episode["action"])) if steps is None else steps.get(index)
        if chosen is None or not len(chosen):  # not asked for, or emptied by standardisation
            continue
        pictures = [
            tf.io.decode_image(episode["image"][s], channels=3, expand_animations=False).numpy() for s in chosen
        ]
        keep = np.asarray([declared is None or p.shape[:2] == declared for p in pictures], bool)
        if not keep.all() and cfg.on_bad_data == "error":
            shape = next(p.shape[:2] for p in pictures if p.shape[:2] != declared)
            raise InvalidInputError(
                f"an image's size differs from what features.json declares: dataset {name!r} "
                f"declares (H, W) {declared}, got {shape} - fix the data or set "
                "config.data.on_bad_data='skip'"
            )
        dropped += int((~keep).sum())
        if not keep.any():
            continue
        kept = np.asarray(chosen)[keep]
        for s in kept:
            instruction = episode["instruction"][s].decode("utf-8")
            if instruction not in instructions:
                instructions.append(instruction)
            prompt_ids.append(instructions.index(instruction))
        images.append(np.stack([p for p, k in zip(pictures, keep, strict=True) if k]))
        actions.append(episode["action"][kept])
        positions.append(first + kept.astype(np.int64))
        episode_ids.append(np.full(len(kept), len(episode_ids), np.int32))
    unlabelled = counter.counts().get((name, UNLABELLED), 0)
    if unlabelled:
        log.info("left out %d unlabelled episodes of dataset %s split %s (no instruction)", unlabelled, name, split)
    if dropped:
        log.warning(
            "skipped %d frames of dataset %s whose image size differs from features.json's %s", dropped, name, declared
        )
    if not actions:
        raise InvalidInputError(
            f"dataset {name!r} split {split!r} has no usable frames (on_bad_data={cfg.on_bad_data!r}); check the data"
        )
    tokens, token_mask = encoder(instructions)
    return FrameSet(
        name=name,
        images=resize_images(np.concatenate(images), cfg.image_size),
        actions=np.concatenate(actions),
        prompt_ids=np.asarray(prompt_ids, np.int32),
        episode_ids=np.concatenate(episode_ids),
        tokens=tokens,
        token_mask=token_mask,
        instructions=instructions,
        frame_index=np.concatenate(positions),
    )
