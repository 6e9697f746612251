"""MoS-VLA: the Prismatic (OpenVLA) backbone with parallel action decoding and a basis head, Flax NNX.

Sequence read by the decoder, for prompt tokens (B, L) that start with bos and are right-padded:

    [bos] [N image tokens] ([proprio token]) [prompt tokens 1 .. L-1, padding included] [d_a action placeholders]

- image tokens: the featurizers' patch features concatenated on the feature axis, projected to the LLM width;
- proprio token (OpenVLA-OFT, only with `config.model.proprio_dim > 0`): the proprioceptive state projected by
  a 2-layer GELU MLP (`proprio_projector.fc1/fc2`) to the LLM width, right after the image tokens;
- placeholders: d_a = `action_dim` tokens whose input embeddings are zero (OpenVLA-OFT parallel decoding);
- positions count only valid tokens (cumsum of the validity mask minus one), so the placeholders continue
  right after the last real prompt token whatever the padding;
- attention: query i may attend key j iff key j is valid and (j <= i or i is a placeholder). The prefix is
  causal and never sees the placeholders; the placeholders see the whole prefix and each other.

The final hidden states of the placeholders (B, d_a, width) are flattened and mapped by the basis head to
(B, k, d_a). The baseline is the same model with `head.num_basis = 1`. `MoSVLA.prefix_embeddings` builds
everything before the placeholders; OpenVLA's token-by-token path (`token_actions.py`) reads the same prefix.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.models.basis_head import BasisHead
from mosvla_jax.models.llama import Llama, compute_dtype
from mosvla_jax.models.lora import add_lora, store_frozen_weights_as
from mosvla_jax.models.projector import Projector
from mosvla_jax.models.vit import ViT


class ProprioProjector(nnx.Module):
    """OpenVLA-OFT's proprio projector: fc1 (proprio_dim -> width), exact GELU, fc2 (width -> width), biases.

    Takes proprio (..., proprio_dim) (normalised state) and returns (..., width).
    """

    def __init__(self, proprio_dim: int, width: int, *, dtype: str = "float32", rngs: nnx.Rngs):
        kw = dict(dtype=compute_dtype(dtype), param_dtype=jnp.float32, rngs=rngs)
        self.fc1 = nnx.Linear(proprio_dim, width, **kw)
        self.fc2 = nnx.Linear(width, width, **kw)

    def __call__(self, proprio: jax.Array) -> jax.Array:
        """Project (..., proprio_dim) -> (..., width)."""
        return self.fc2(jax.nn.gelu(self.fc1(proprio), approximate=False))


def featurizer_names(vision_cfg: Any) -> tuple[str, ...]:
    """Order in which featurizer outputs are concatenated: sorted by name.

    Takes `config.model.vision` (a mapping of featurizer name -> ViT config) and returns the names sorted,
    which puts "dino" before "siglip" as OpenVLA does (DINOv2 first). Sorting makes the order independent
    of how the ConfigDict stores its keys.
    """
    names = tuple(sorted(vision_cfg.keys()))
    if not names:
        raise ValueError("config.model.vision defines no featurizer")
    return names


def sequence_layout(
    token_mask: jax.Array, num_image_tokens: int, num_actions: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Validity, placeholder flags and positions of the decoder sequence.

    Takes token_mask (B, L) bool (position 0 = bos) and returns, for S = L + num_image_tokens + num_actions:
    valid (B, S) bool, is_action (B, S) bool, positions (B, S) int32 (cumsum(valid) - 1, clipped at 0).
    """
    B, L = token_mask.shape
    token_mask = token_mask.astype(bool)
    valid = jnp.concatenate(
        [token_mask[:, :1], jnp.ones((B, num_image_tokens), bool), token_mask[:, 1:], jnp.ones((B, num_actions), bool)],
        axis=1,
    )
    is_action = jnp.concatenate([jnp.zeros((B, L + num_image_tokens), bool), jnp.ones((B, num_actions), bool)], axis=1)
    positions = jnp.maximum(jnp.cumsum(valid.astype(jnp.int32), axis=1) - 1, 0)
    return valid, is_action, positions


def attention_mask(valid: jax.Array, is_action: jax.Array) -> jax.Array:
    """Prefix-causal, placeholder-bidirectional mask.

    Takes valid (B, S) bool and is_action (B, S) bool; returns (B, S, S) bool [query, key], True where query
    i may attend key j: key j valid and (j <= i or query i is an action placeholder).
    """
    S = valid.shape[1]
    causal = jnp.tril(jnp.ones((S, S), bool))
    return valid[:, None, :] & (causal[None] | is_action[:, :, None])


class MoSVLA(nnx.Module):
    """Prismatic VLA with a basis head.

    Args:
      cfg: `config.model` (image_size, action_dim, dtype, remat, vision, projector_hidden, llm, head, and the
        optional proprio_dim, 0 when absent).
      rngs: parameter init RNG.

    Submodules: `vision` (an `nnx.Dict` of ViT featurizers, keyed as in the config), `projector`, `llm`
    (with its `lm_head`, used only by OpenVLA's token path), `head` (the BasisHead), and `proprio_projector`
    only when proprio_dim > 0. `num_prefix_tokens` = image tokens + proprio token: the always-valid tokens
    between bos and the prompt.
    """

    def __init__(self, cfg: Any, *, rngs: nnx.Rngs):
        self.action_dim = int(cfg.action_dim)
        self.image_size = int(cfg.image_size)
        self.names = featurizer_names(cfg.vision)
        self.vision = nnx.Dict(
            {
                name: ViT(cfg.vision[name], self.image_size, dtype=cfg.dtype, remat=cfg.remat, rngs=rngs)
                for name in self.names
            }
        )
        num_patches = {self.vision[n].num_patches for n in self.names}
        if len(num_patches) != 1:
            raise ValueError(
                f"featurizers {self.names} give different patch counts {sorted(num_patches)} at "
                f"image_size {self.image_size}; fused features need equal patch grids"
            )
        self.num_image_tokens = num_patches.pop()
        vision_dim = sum(int(cfg.vision[n].width) for n in self.names)
        width = int(cfg.llm.width)
        self.projector = Projector(vision_dim, int(cfg.projector_hidden), width, dtype=cfg.dtype, rngs=rngs)
        self.llm = Llama(cfg.llm, dtype=cfg.dtype, remat=cfg.remat, rngs=rngs)
        self.head = BasisHead(self.action_dim * width, cfg.head, self.action_dim, dtype=cfg.dtype, rngs=rngs)
        self.proprio_dim = int(cfg.get("proprio_dim", 0))
        if self.proprio_dim < 0:
            raise ValueError(f"config.model.proprio_dim must be >= 0 (0 = no proprio token), got {self.proprio_dim}")
        if self.proprio_dim:  # no attribute at all when off: the parameter tree stays as without proprio
            self.proprio_projector = ProprioProjector(self.proprio_dim, width, dtype=cfg.dtype, rngs=rngs)
        self.num_prefix_tokens = self.num_image_tokens + (1 if self.proprio_dim else 0)

    def image_tokens(self, images: jax.Array) -> jax.Array:
        """Project fused patch features: images (B, S, S, 3) in [0, 1] -> (B, num_image_tokens, llm width)."""
        feats = jnp.concatenate([self.vision[n](images) for n in self.names], axis=-1)
        return self.projector(feats)

    def prefix_embeddings(
        self, images: jax.Array, tokens: jax.Array, token_mask: jax.Array, proprio: jax.Array | None = None
    ) -> jax.Array:
        """Decoder input embeddings of `[bos] [image tokens] ([proprio token]) [prompt tokens 1 .. L-1]`.

        Takes images (B, S, S, 3) float32 in [0, 1] with S = cfg.image_size, tokens (B, L) int32 (bos first,
        right-padded), token_mask (B, L) bool (True = real token), proprio (B, proprio_dim) float32 (required
        iff cfg.proprio_dim > 0). Returns (B, L + num_prefix_tokens, llm width) in the compute dtype; its
        validity and positions are `sequence_layout(token_mask, num_prefix_tokens, 0)`.
        Raises InvalidInputError on inconsistent shapes or a missing / unexpected proprio.
        """
        self._check_inputs(images, tokens, token_mask, proprio)
        tok = self.llm.embed(tokens)
        parts = [tok[:, :1], self.image_tokens(images).astype(tok.dtype)]
        if self.proprio_dim:
            assert proprio is not None  # _check_inputs requires proprio when proprio_dim > 0
            parts.append(self.proprio_projector(proprio)[:, None, :].astype(tok.dtype))
        return jnp.concatenate([*parts, tok[:, 1:]], axis=1)

    def action_hidden_states(
        self, images: jax.Array, tokens: jax.Array, token_mask: jax.Array, proprio: jax.Array | None = None
    ) -> jax.Array:
        """Final decoder hidden states at the action placeholders.

        Takes images (B, S, S, 3) float32 in [0, 1] with S = cfg.image_size, tokens (B, L) int32 (bos first,
        right-padded), token_mask (B, L) bool (True = real token), proprio (B, proprio_dim) (only and always
        with cfg.proprio_dim > 0). Returns (B, action_dim, llm width).
        """
        prefix = self.prefix_embeddings(images, tokens, token_mask, proprio)
        B = prefix.shape[0]
        placeholders = jnp.zeros((B, self.action_dim, prefix.shape[-1]), prefix.dtype)
        x = jnp.concatenate([prefix, placeholders], axis=1)
        valid, is_action, positions = sequence_layout(token_mask, self.num_prefix_tokens, self.action_dim)
        hidden = self.llm(x, positions, attention_mask(valid, is_action))
        return hidden[:, -self.action_dim :]

    def __call__(
        self, images: jax.Array, tokens: jax.Array, token_mask: jax.Array, proprio: jax.Array | None = None
    ) -> jax.Array:
        """Basis functions for each sample.

        Takes images (B, S, S, 3) float32 in [0, 1], tokens (B, L) int32, token_mask (B, L) bool, proprio
        (B, proprio_dim) or None (see `action_hidden_states`). Returns basis (B, num_basis, action_dim)
        float32; row i is g_i(s).
        """
        h = self.action_hidden_states(images, tokens, token_mask, proprio)
        return self.head(h.reshape(h.shape[0], -1))

    def _check_inputs(
        self, images: jax.Array, tokens: jax.Array, token_mask: jax.Array, proprio: jax.Array | None
    ) -> None:
        if tokens.ndim != 2 or tokens.shape[1] < 1:
            raise InvalidInputError(f"tokens must be (B, L) with L >= 1 (bos first), got {tuple(tokens.shape)}")
        if token_mask.shape != tokens.shape:
            raise InvalidInputError(
                f"token_mask shape {tuple(token_mask.shape)} differs from tokens shape {tuple(tokens.shape)}"
            )
        expected = (tokens.shape[0], self.image_size, self.image_size, 3)
        if tuple(images.shape) != expected:
            raise InvalidInputError(
                f"images must be {expected} (batch of tokens, config.model.image_size, RGB), got "
                f"{tuple(images.shape)}; resize them to config.model.image_size before the model"
            )
        if self.proprio_dim and proprio is None:
            raise InvalidInputError(
                f"config.model.proprio_dim={self.proprio_dim}: pass proprio (B, "
                f"{self.proprio_dim}), the normalised proprioceptive state"
            )
        if not self.proprio_dim and proprio is not None:
            raise InvalidInputError(
                "got proprio, but this model has no proprio token (config.model.proprio_dim"
                " = 0); drop the argument or set config.model.proprio_dim"
            )
        if proprio is not None and tuple(proprio.shape) != (tokens.shape[0], self.proprio_dim):
            raise InvalidInputError(
                f"proprio must be (B, proprio_dim) = {(tokens.shape[0], self.proprio_dim)}, got {tuple(proprio.shape)}"
            )


def create_model(model_cfg: Any, seed: int) -> MoSVLA:
    """Build a randomly initialised MoSVLA from `config.model` with parameter seed `seed`; with
    `model_cfg.lora.rank > 0`, LoRA factors are added to every linear layer of the backbone (not the head) and
    the frozen base weights are stored in `model_cfg.lora.frozen_dtype` (default float32)."""
    model = MoSVLA(model_cfg, rngs=nnx.Rngs(params=seed))
    lora = model_cfg.get("lora")
    if lora is not None and lora.rank > 0:
        add_lora(model, ("vision", "projector", "llm"), lora.rank, lora.alpha, seed=seed + 1)
        store_frozen_weights_as(model, lora.rank, lora.get("frozen_dtype", "float32"))
    return model
