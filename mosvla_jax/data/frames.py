"""Frames: the per-step samples a model reads (image, prompt tokens, action), loaded from one RLDS dataset."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from mosvla_jax.data.prompts import Tokenizer, tokenize_prompts
from mosvla_jax.data.stream.frames import resize_uint8
from mosvla_jax.data.tf_setup import tf
from mosvla_jax.errors import InvalidInputError

log = logging.getLogger(__name__)


@dataclasses.dataclass
class FrameSet:
    """All steps of one split of one dataset, ready for the model.

    images (N, S, S, 3) uint8 at the model's resolution; actions (N, d_a) float32; prompt_ids (N,) int32 rows
    of `tokens` (P, L) int32 / `token_mask` (P, L) bool; episode_ids (N,) int32 (0-based, in file order).
    """

    name: str
    images: np.ndarray
    actions: np.ndarray
    prompt_ids: np.ndarray
    episode_ids: np.ndarray
    tokens: np.ndarray
    token_mask: np.ndarray
    instructions: list[str]

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def num_episodes(self) -> int:
        """Number of episodes in this split."""
        return int(self.episode_ids.max()) + 1 if len(self) else 0

    def batch(self, indices: np.ndarray, dataset_id: int | np.ndarray = 0) -> dict[str, np.ndarray]:
        """Gather samples `indices` (B,) into a model batch.

        Returns:
          {"images": (B, S, S, 3) uint8, "tokens": (B, L) int32, "token_mask": (B, L) bool,
           "actions": (B, d_a) float32, "dataset_id": (B,) int32}.
        """
        prompts = self.prompt_ids[indices]
        return {
            "images": self.images[indices],
            "tokens": self.tokens[prompts],
            "token_mask": self.token_mask[prompts],
            "actions": self.actions[indices],
            "dataset_id": np.broadcast_to(np.asarray(dataset_id, np.int32), (len(indices),)).copy(),
        }


def resize_images(images: np.ndarray, size: int) -> np.ndarray:
    """Resize uint8 images (N, H, W, 3) to (N, size, size, 3) with Lanczos3 + antialias, as OpenVLA does."""
    if images.shape[1:3] == (size, size):
        return images
    out = [
        resize_uint8(tf.constant(images[start : start + 1024]), size).numpy() for start in range(0, len(images), 1024)
    ]
    return np.concatenate(out) if out else np.zeros((0, size, size, 3), np.uint8)


def load_frames(
    data_dir: str | Path,
    name: str,
    split: str,
    *,
    image_size: int,
    max_tokens: int,
    tokenizer: Tokenizer,
    statistics: dict | None = None,
    on_bad_data: str = "error",
    num_parallel_reads: int = 4,
) -> FrameSet:
    """Read one split of one RLDS dataset into memory as a FrameSet.

    Args:
      data_dir: TFDS data_dir; name: dataset name; split: "train", "val" or "all" (see stream.reader).
      image_size: model resolution S; max_tokens: prompt length L; tokenizer: encodes the prompts.
      statistics: when given (see stream.pipeline.dataset_statistics), actions are BOUNDS_Q99-normalised.
      on_bad_data / num_parallel_reads: as `config.data` (see stream.pipeline.StreamConfig).
      Episodes go through the same standardisation and validation as the streaming pipeline
      (mosvla_jax.data.oxe registry, or the generated-lab layout), and images must have the size that
      features.json declares.
    Raises:
      DataNotFoundError for a missing dataset; InvalidInputError (on_bad_data="error") for NaN/inf actions,
      empty instructions or a mis-sized image; with "skip" those episodes (frames) are dropped with a warning.
    """
    from mosvla_jax.data.stream.pipeline import StreamConfig, declared_image_size, ordered_trajectories
    from mosvla_jax.data.stream.validate import numpy_items

    cfg = StreamConfig(
        data_dir=str(data_dir),
        datasets=((name, 1.0),),
        image_size=image_size,
        batch_size=1,
        on_bad_data=on_bad_data,
        num_parallel_reads=num_parallel_reads,
    )
    declared = declared_image_size(cfg, name)
    instructions: list[str] = []
    images, actions, prompt_ids, episode_ids = [], [], [], []
    trajectories = numpy_items(ordered_trajectories(cfg, name, split, statistics), (cfg.data_dir, [name]))
    episodes = [t for t in trajectories if len(t["action"])]  # standardising may empty an episode
    dropped = 0
    for episode in episodes:
        pictures = [tf.io.decode_image(b, channels=3, expand_animations=False).numpy() for b in episode["image"]]
        keep = np.asarray([declared is None or p.shape[:2] == declared for p in pictures], bool)
        if not keep.all() and on_bad_data == "error":
            shape = next(p.shape[:2] for p in pictures if p.shape[:2] != declared)
            raise InvalidInputError(
                f"an image's size differs from what features.json declares: dataset {name!r} "
                f"declares (H, W) {declared}, got {shape} - fix the data or set "
                "config.data.on_bad_data='skip'"
            )
        dropped += int((~keep).sum())
        if not keep.any():
            continue
        instruction = episode["instruction"][0].decode("utf-8")
        if instruction not in instructions:
            instructions.append(instruction)
        images.append(np.stack([p for p, k in zip(pictures, keep, strict=True) if k]))
        actions.append(episode["action"][keep])
        prompt_ids.append(np.full(int(keep.sum()), instructions.index(instruction), np.int32))
        episode_ids.append(np.full(int(keep.sum()), len(episode_ids), np.int32))
    if dropped:
        log.warning(
            "skipped %d frames of dataset %s whose image size differs from features.json's %s", dropped, name, declared
        )
    if not actions:
        raise InvalidInputError(
            f"dataset {name!r} split {split!r} has no usable frames (on_bad_data={on_bad_data!r}); check the data"
        )
    tokens, token_mask = tokenize_prompts(instructions, tokenizer, max_tokens)
    return FrameSet(
        name=name,
        images=resize_images(np.concatenate(images), image_size),
        actions=np.concatenate(actions),
        prompt_ids=np.concatenate(prompt_ids),
        episode_ids=np.concatenate(episode_ids),
        tokens=tokens,
        token_mask=token_mask,
        instructions=instructions,
    )
