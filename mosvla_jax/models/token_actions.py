"""OpenVLA's own action path: causal decoding of action tokens with the lm_head (no placeholders, no basis).

Sequence (the same prefix as `MoSVLA.prefix_embeddings`): `[bos] [image tokens] ([proprio]) [prompt tokens]`,
right-padded, with plain causal attention over valid tokens and rotary positions counting valid tokens only.
OpenVLA's `predict_action` then decodes 7 tokens greedily (argmax over the whole lm_head vocabulary) and maps
them back to actions with its 256-bin `ActionTokenizer`. For OpenVLA checkpoints the prompt tokens should end
with the empty-piece token 29871 (see `mosvla_jax.data.prompts.openvla_inference_tokens`).

Per-row lengths: the padded prefix (S columns) is prefilled once into a KV cache; generated token t of every
row takes cache column S + t, whatever the row's length. The padding columns in between are never attended
and the rotary position of token t is (valid tokens of the row) + t, so this is exactly "append right after
the last valid token" without rolling or scattering rows.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from mosvla_jax.models.action_tokenizer import ActionTokenizer
from mosvla_jax.models.llama import Llama
from mosvla_jax.models.mosvla import MoSVLA, attention_mask, sequence_layout


def causal_logits(
    model: MoSVLA, images: jax.Array, tokens: jax.Array, token_mask: jax.Array, proprio: jax.Array | None = None
) -> jax.Array:
    """lm_head logits of the plain causal forward over the whole prefix (no cache).

    Takes images (B, H, W, 3) float32 in [0, 1] (H = W = cfg.image_size), tokens (B, L) int32 (bos first,
    right-padded), token_mask (B, L) bool, proprio (B, proprio_dim) iff cfg.proprio_dim > 0. Returns
    (B, S, vocab) with S = L + model.num_prefix_tokens, in sequence order `[bos] [image] ([proprio]) [prompt]`;
    rows at padding positions are meaningless.
    """
    x = model.prefix_embeddings(images, tokens, token_mask, proprio)
    valid, is_action, positions = sequence_layout(token_mask, model.num_prefix_tokens, 0)
    hidden = model.llm(x, positions, attention_mask(valid, is_action))
    return model.llm.logits(hidden)


def generate_action_tokens(
    model: MoSVLA,
    images: jax.Array,
    tokens: jax.Array,
    token_mask: jax.Array,
    num_actions: int = 7,
    proprio: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Greedy decoding of `num_actions` tokens after the prompt, with a KV cache.

    Takes the inputs of `causal_logits` and a static `num_actions` >= 1. Returns ids (B, num_actions) int32
    (argmax over the full lm_head vocabulary) and the logits they were taken from, (B, num_actions, vocab):
    logits[:, 0] is read at each row's last valid prefix token, logits[:, t] after feeding ids[:, t - 1].
    """
    if num_actions < 1:
        raise ValueError(f"num_actions must be >= 1, got {num_actions}")
    llm = model.llm
    x = model.prefix_embeddings(images, tokens, token_mask, proprio)
    valid, _, positions = sequence_layout(token_mask, model.num_prefix_tokens, 0)
    B, S, _ = x.shape
    # the last generated token is never fed back, so num_actions - 1 slots follow the prefix
    cache = llm.init_cache(B, S + num_actions - 1)
    hidden, cache = llm.forward_with_cache(x, positions, valid, cache)
    last = S - 1 - jnp.argmax(valid[:, ::-1], axis=1)  # last valid column of each row
    logits = llm.logits(hidden[jnp.arange(B), last])  # (B, vocab)
    next_position = jnp.sum(valid, axis=1, dtype=jnp.int32)  # (B,): valid tokens so far

    def step(llm: Llama, carry: tuple, t: jax.Array) -> tuple[tuple, tuple[jax.Array, jax.Array]]:
        cache, logits = carry
        ids = jnp.argmax(logits, axis=-1).astype(jnp.int32)
        h, cache = llm.forward_with_cache(
            llm.embed(ids[:, None]), (next_position + t)[:, None], jnp.ones((B, 1), bool), cache
        )
        return (cache, llm.logits(h[:, 0])), (ids, logits)

    (_, final_logits), (ids, all_logits) = nnx.scan(step, in_axes=(None, nnx.Carry, 0), out_axes=(nnx.Carry, 0))(
        llm, (cache, logits), jnp.arange(num_actions - 1)
    )
    all_logits = jnp.concatenate([jnp.moveaxis(all_logits, 0, 1), final_logits[:, None]], axis=1)
    ids = jnp.concatenate(
        [jnp.moveaxis(ids, 0, 1), jnp.argmax(final_logits, axis=-1).astype(jnp.int32)[:, None]], axis=1
    )
    return ids, all_logits


def predict_action_tokens(
    model: MoSVLA,
    images: jax.Array,
    tokens: jax.Array,
    token_mask: jax.Array,
    num_actions: int = 7,
    proprio: jax.Array | None = None,
) -> jax.Array:
    """OpenVLA's greedy action tokens: (B, num_actions) int32 (see `generate_action_tokens` for the inputs)."""
    return generate_action_tokens(model, images, tokens, token_mask, num_actions, proprio)[0]


def predict_actions(
    model: MoSVLA,
    images: jax.Array,
    tokens: jax.Array,
    token_mask: jax.Array,
    action_tokenizer: ActionTokenizer,
    proprio: jax.Array | None = None,
) -> jax.Array:
    """OpenVLA's `predict_action` before un-normalisation: (B, action_dim) float32 in [-1, 1].

    Decodes `model.action_dim` greedy tokens and maps them to bin centres with `action_tokenizer` (whose
    vocab_size is the text tokenizer's, 32000 for OpenVLA). Undo the dataset's BOUNDS_Q99 normalisation with
    `mosvla_jax.data.pipeline.statistics.unnormalize_bounds_q99`.
    """
    ids = predict_action_tokens(model, images, tokens, token_mask, model.action_dim, proprio)
    return action_tokenizer.decode(ids)
