"""A converted OpenVLA checkpoint as a policy: camera images and instructions in, 7-D robot actions out.

    policy = PretrainedPolicy.load("checkpoints/openvla-7b")
    actions = policy.predict_action(images, ["pick up the spoon"], unnorm_key="bridge_orig")  # (1, 7)
    hidden = policy.action_hidden_states(images, ["pick up the spoon"])                          # (1, 7, 4096)

`predict_action` is OpenVLA's own path (greedy action tokens from the lm_head, de-tokenised, un-normalised
with the checkpoint's statistics); `action_hidden_states` is what MoS-VLA's basis head reads (OFT-style
parallel decoding with 7 zero placeholders). Preprocessing is OpenVLA's: RGB, bicubic resize to the model's
image size, scale to [0, 1] (each featurizer then applies its own mean/std); prompts use its template and
end with the empty-piece token, as its `predict_action` does.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from PIL import Image

from mosvla_jax.data.pipeline.statistics import unnormalize_bounds_q99
from mosvla_jax.data.prompts import Tokenizer, build_prompt
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.models.action_tokenizer import ActionTokenizer
from mosvla_jax.models.mosvla import MoSVLA
from mosvla_jax.models.pretrained import PretrainedInfo, load_pretrained
from mosvla_jax.models.token_actions import predict_action_tokens
from mosvla_jax.policy.inputs import check_instructions

# one compile per input shape; the model is an nnx graph argument, the number of actions a static one
_greedy_action_tokens = nnx.jit(predict_action_tokens, static_argnums=(4,))


def preprocess_images(images: np.ndarray, size: int) -> np.ndarray:
    """OpenVLA's image preprocessing: (B, H, W, 3) uint8 RGB -> (B, size, size, 3) float32 in [0, 1], each
    image resized with PIL bicubic interpolation (float input in [0, 1] is converted to uint8 first)."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise InvalidInputError(f"images must be (B, H, W, 3) RGB, got shape {images.shape}")
    if not len(images):
        raise InvalidInputError("the batch is empty: pass at least one (H, W, 3) image")
    if images.dtype != np.uint8:
        if not np.issubdtype(images.dtype, np.floating):
            raise InvalidInputError(f"images must be uint8 in [0, 255] or float in [0, 1], got dtype {images.dtype}")
        if not np.isfinite(images).all():
            raise InvalidInputError("images hold NaN or inf values")
        low, high = float(images.min()), float(images.max())
        if low < 0.0 or high > 1.0:
            raise InvalidInputError(
                f"float images must lie in [0, 1], got values in [{low:.3g}, {high:.3g}]; "
                "pass uint8 images, or divide by 255"
            )
        images = np.clip(np.round(images * 255.0), 0, 255).astype(np.uint8)
    out = [
        np.asarray(Image.fromarray(im).resize((size, size), Image.Resampling.BICUBIC), np.float32) / 255.0
        for im in images
    ]
    return np.stack(out)


@dataclasses.dataclass
class PretrainedPolicy:
    """A loaded model with its tokenizer, action tokenizer and dataset statistics."""

    model: MoSVLA
    info: PretrainedInfo
    tokenizer: Tokenizer
    action_tokenizer: ActionTokenizer

    @classmethod
    def load(cls, checkpoint_dir: str | Path, dtype: str | None = None) -> PretrainedPolicy:
        """Load a converted checkpoint (`python -m mosvla_jax.convert.openvla`); dtype overrides the compute
        dtype ("bfloat16" for the 7B on an accelerator)."""
        model, info = load_pretrained(checkpoint_dir, dtype=dtype)
        facts = info.openvla
        action_tokenizer = ActionTokenizer(
            vocab_size=int(facts["action_vocab_size"]), n_bins=int(facts.get("n_action_bins", 256))
        )
        return cls(model, info, Tokenizer(info.tokenizer_path), action_tokenizer)

    def prompt_tokens(self, instructions: list[str], pad_multiple: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """OpenVLA inference prompts: tokens (B, L) int32 right-padded and mask (B, L) bool; L is the longest
        prompt rounded up to a multiple of `pad_multiple` (few shapes to compile)."""
        rows = [self.tokenizer.encode_for_inference(build_prompt(i)) for i in instructions]
        length = -(-max(len(r) for r in rows) // pad_multiple) * pad_multiple
        tokens = np.full((len(rows), length), self.tokenizer.pad_id, np.int32)
        mask = np.zeros((len(rows), length), bool)
        for b, row in enumerate(rows):
            tokens[b, : len(row)], mask[b, : len(row)] = row, True
        return tokens, mask

    def _inputs(
        self, images: np.ndarray, instructions: list[str], pad_multiple: int = 1
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        check_instructions(instructions)
        if len(instructions) != len(images):
            raise InvalidInputError(f"got {len(images)} images but {len(instructions)} instructions")
        tokens, mask = self.prompt_tokens(instructions, pad_multiple)
        pixels = preprocess_images(images, self.model.image_size)
        return jnp.asarray(pixels), jnp.asarray(tokens), jnp.asarray(mask)

    def normalized_actions(self, images: np.ndarray, instructions: list[str], pad_to: int | None = None) -> np.ndarray:
        """OpenVLA's actions before un-normalisation: (B, 7) float32 bin centres in [-1, 1] (the gripper as
        trained, in [0, 1]). One jitted greedy decode; with `pad_to` the batch is padded to that many rows (the
        last row repeated) and prompts to a multiple of 16 tokens, so a loop over a dataset compiles once."""
        images, instructions = np.asarray(images), list(instructions)
        rows = len(images)
        if pad_to is not None and pad_to > rows > 0:
            images = np.concatenate([images, np.repeat(images[-1:], pad_to - rows, axis=0)])
            instructions = instructions + [instructions[-1]] * (pad_to - rows)
        pixels, tokens, mask = self._inputs(images, instructions, 16 if pad_to is not None else 1)
        ids = _greedy_action_tokens(self.model, pixels, tokens, mask, self.model.action_dim)
        return np.asarray(self.action_tokenizer.decode(ids), np.float32)[:rows]

    def action_hidden_states(self, images: np.ndarray, instructions: list[str]) -> np.ndarray:
        """Final hidden states of the 7 action placeholders: images (B, H, W, 3) uint8 and B instructions ->
        (B, 7, llm width) float32."""
        return np.asarray(self.model.action_hidden_states(*self._inputs(images, instructions)), np.float32)

    def predict_action(self, images: np.ndarray, instructions: list[str], unnorm_key: str | None = None) -> np.ndarray:
        """OpenVLA's predict_action: images (B, H, W, 3) uint8 and B instructions -> (B, 7) float32 actions,
        un-normalised with the statistics of dataset `unnorm_key` (optional when the checkpoint has one)."""
        normalized = self.normalized_actions(images, instructions)
        return self.unnormalize(normalized, unnorm_key)

    def unnormalize(self, normalized: np.ndarray, unnorm_key: str | None = None) -> np.ndarray:
        """(B, 7) actions in [-1, 1] -> the robot's units with the checkpoint's statistics of `unnorm_key`
        (optional when the checkpoint has one): BOUNDS_Q99 undone on every dim but the gripper."""
        stats = self.info.statistics
        if unnorm_key is None:
            if len(stats) != 1:
                raise InvalidInputError(f"the checkpoint has statistics for {sorted(stats)}; pass unnorm_key")
            unnorm_key = next(iter(stats))
        if unnorm_key not in stats:
            raise InvalidInputError(
                f"unnorm_key {unnorm_key!r} is not in the checkpoint's statistics; choose one of {sorted(stats)}"
            )
        action = stats[unnorm_key]["action"]
        mask = np.asarray(action.get("mask", [True] * (len(action["q01"]) - 1) + [False]), bool)
        return unnormalize_bounds_q99(normalized, action, mask)
