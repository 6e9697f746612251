"""Llama-2 style decoder (the Prismatic / OpenVLA language model), Flax NNX.

Parameter names follow Hugging Face's `LlamaForCausalLM` so a converter maps them one to one:

    embed_tokens.embedding                 <- model.embed_tokens.weight
    layers.input_layernorm.scale           <- model.layers.{i}.input_layernorm.weight
    layers.self_attn.{q,k,v,o}_proj.kernel <- model.layers.{i}.self_attn.{q,k,v,o}_proj.weight (transposed)
    layers.post_attention_layernorm.scale  <- model.layers.{i}.post_attention_layernorm.weight
    layers.mlp.{gate,up,down}_proj.kernel  <- model.layers.{i}.mlp.{gate,up,down}_proj.weight (transposed)
    norm.scale                             <- model.norm.weight
    lm_head.kernel                         <- lm_head.weight (transposed)

The `layers` are one stacked module (leading axis = layer index), created with `nnx.vmap` and run with
`nnx.scan`, so compile time does not grow with depth.

`Llama.forward_with_cache` runs the same decoder incrementally with a `KVCache` (prefill, then one token at a
time): the cache holds every layer's keys and values in static-size buffers, threaded through the layer scan
as per-layer inputs/outputs, so it stays functional and jit-friendly.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from mosvla_jax.models.sharding_hints import constrain

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def compute_dtype(name: str) -> Any:
    """Map a config dtype name ("float32" or "bfloat16") to the jnp dtype; raise ValueError otherwise."""
    if name not in _DTYPES:
        raise ValueError(f"config.model.dtype={name!r} is not supported; use one of {sorted(_DTYPES)}")
    return _DTYPES[name]


class RMSNorm(nnx.Module):
    """Root-mean-square norm as in HF Llama: statistics in float32, then `scale * x` in the input dtype.

    Takes x (..., dim), returns the same shape and dtype.
    """

    def __init__(self, dim: int, eps: float, *, rngs: nnx.Rngs | None = None):
        del rngs  # deterministic init; the argument keeps the usual module signature
        self.eps = eps
        self.scale = nnx.Param(jnp.ones((dim,), jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        """Normalise the last axis of x (..., dim) -> (..., dim), same dtype as x."""
        x32 = x.astype(jnp.float32)
        x32 = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        # HF casts back to the input dtype before multiplying by the weight
        return self.scale[...].astype(x.dtype) * x32.astype(x.dtype)


def rope_cos_sin(positions: jax.Array, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """Rotary tables in HF's rotate-half layout.

    Takes positions (B, S) int and returns cos, sin, each (B, S, head_dim) float32, where frequency j is
    repeated in columns j and j + head_dim/2.
    """
    if head_dim % 2:
        raise ValueError(f"rotary embeddings need an even head dimension, got {head_dim}")
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    angles = positions.astype(jnp.float32)[..., None] * inv_freq  # (B, S, head_dim/2)
    angles = jnp.concatenate([angles, angles], axis=-1)
    return jnp.cos(angles), jnp.sin(angles)


def rotate_half(x: jax.Array) -> jax.Array:
    """(x1, x2) -> (-x2, x1) on the last axis split in halves; same shape as x."""
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([-x2, x1], axis=-1)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """Rotate x (B, S, heads, head_dim) by cos/sin (B, S, head_dim); returns x's shape and dtype."""
    cos = cos[:, :, None, :]
    sin = sin[:, :, None, :]
    out = x.astype(jnp.float32) * cos + rotate_half(x.astype(jnp.float32)) * sin
    return out.astype(x.dtype)


class LlamaAttention(nnx.Module):
    """Grouped-query self-attention with rotary embeddings (no biases, as in Llama-2).

    `heads` query heads share `kv_heads` key/value heads (heads % kv_heads == 0; equal means plain
    multi-head attention). Head dim = width // heads.
    """

    def __init__(self, width: int, heads: int, kv_heads: int, rope_theta: float, *, dtype: Any, rngs: nnx.Rngs):
        if width % heads or heads % kv_heads:
            raise ValueError(
                f"llm width {width}, heads {heads}, kv_heads {kv_heads}: need "
                "width % heads == 0 and heads % kv_heads == 0"
            )
        self.heads, self.kv_heads = heads, kv_heads
        self.head_dim = width // heads
        self.rope_theta = rope_theta
        lin: dict[str, Any] = dict(use_bias=False, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
        self.q_proj = nnx.Linear(width, heads * self.head_dim, **lin)
        self.k_proj = nnx.Linear(width, kv_heads * self.head_dim, **lin)
        self.v_proj = nnx.Linear(width, kv_heads * self.head_dim, **lin)
        self.o_proj = nnx.Linear(heads * self.head_dim, width, **lin)

    def __call__(self, x: jax.Array, cos: jax.Array, sin: jax.Array, attention_mask: jax.Array) -> jax.Array:
        """Attend.

        Takes x (B, S, width), cos/sin (B, S, head_dim) from `rope_cos_sin`, attention_mask (B, S, S) bool
        [query, key] (True = may attend). Returns (B, S, width).
        """
        B, S, _ = x.shape
        q, k, v = self._qkv(x, cos, sin)
        # jax.nn.dot_product_attention broadcasts the kv heads over query-head groups (GQA)
        out = jax.nn.dot_product_attention(q, k, v, mask=attention_mask[:, None, :, :])
        return self.o_proj(out.reshape(B, S, self.heads * self.head_dim))

    def forward_with_cache(
        self,
        x: jax.Array,
        cos: jax.Array,
        sin: jax.Array,
        attention_mask: jax.Array,
        k_cache: jax.Array,
        v_cache: jax.Array,
        index: jax.Array,
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Attend with cached keys/values.

        Takes x (B, T, width), cos/sin (B, T, head_dim), attention_mask (B, T, M) bool [query, cache slot],
        k_cache/v_cache (B, M, kv_heads, head_dim) and index () int32: the new keys/values are written to
        slots [index, index + T) before attending. Returns (B, T, width) and the updated k_cache, v_cache.
        """
        B, T, _ = x.shape
        q, k, v = self._qkv(x, cos, sin)
        k_cache = jax.lax.dynamic_update_slice(k_cache, k.astype(k_cache.dtype), (0, index, 0, 0))
        v_cache = jax.lax.dynamic_update_slice(v_cache, v.astype(v_cache.dtype), (0, index, 0, 0))
        out = jax.nn.dot_product_attention(
            q, k_cache.astype(q.dtype), v_cache.astype(q.dtype), mask=attention_mask[:, None, :, :]
        )
        return self.o_proj(out.reshape(B, T, self.heads * self.head_dim)), k_cache, v_cache

    def _qkv(self, x: jax.Array, cos: jax.Array, sin: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Rotated queries (B, S, heads, head_dim), rotated keys and values (B, S, kv_heads, head_dim)."""
        B, S, _ = x.shape
        q = self.q_proj(x).reshape(B, S, self.heads, self.head_dim)
        k = self.k_proj(x).reshape(B, S, self.kv_heads, self.head_dim)
        v = self.v_proj(x).reshape(B, S, self.kv_heads, self.head_dim)
        return apply_rope(q, cos, sin), apply_rope(k, cos, sin), v


class LlamaMLP(nnx.Module):
    """SwiGLU feed-forward: down(silu(gate(x)) * up(x)); takes and returns (..., width)."""

    def __init__(self, width: int, mlp_dim: int, *, dtype: Any, rngs: nnx.Rngs):
        lin: dict[str, Any] = dict(use_bias=False, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
        self.gate_proj = nnx.Linear(width, mlp_dim, **lin)
        self.up_proj = nnx.Linear(width, mlp_dim, **lin)
        self.down_proj = nnx.Linear(mlp_dim, width, **lin)

    def __call__(self, x: jax.Array) -> jax.Array:
        """Apply the MLP to x (..., width) -> (..., width)."""
        return self.down_proj(jax.nn.silu(self.gate_proj(x)) * self.up_proj(x))


class LlamaDecoderLayer(nnx.Module):
    """One pre-norm decoder layer: x + attn(norm(x)), then x + mlp(norm(x))."""

    def __init__(self, cfg: Any, *, dtype: Any, rngs: nnx.Rngs):
        self.input_layernorm = RMSNorm(cfg.width, cfg.norm_eps)
        self.self_attn = LlamaAttention(cfg.width, cfg.heads, cfg.kv_heads, cfg.rope_theta, dtype=dtype, rngs=rngs)
        self.post_attention_layernorm = RMSNorm(cfg.width, cfg.norm_eps)
        self.mlp = LlamaMLP(cfg.width, cfg.mlp_dim, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array, cos: jax.Array, sin: jax.Array, attention_mask: jax.Array) -> jax.Array:
        """Takes x (B, S, width), cos/sin (B, S, head_dim), mask (B, S, S) bool; returns (B, S, width)."""
        x = x + self.self_attn(self.input_layernorm(x), cos, sin, attention_mask)
        return x + self.mlp(self.post_attention_layernorm(x))

    def forward_with_cache(
        self,
        x: jax.Array,
        cos: jax.Array,
        sin: jax.Array,
        attention_mask: jax.Array,
        k_cache: jax.Array,
        v_cache: jax.Array,
        index: jax.Array,
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """`__call__` with this layer's cache (see `LlamaAttention.forward_with_cache` for the shapes)."""
        a, k_cache, v_cache = self.self_attn.forward_with_cache(
            self.input_layernorm(x), cos, sin, attention_mask, k_cache, v_cache, index
        )
        x = x + a
        return x + self.mlp(self.post_attention_layernorm(x)), k_cache, v_cache


class KVCache(NamedTuple):
    """Keys and values of every layer for incremental decoding (a pytree; all sizes static).

    k, v: (depth, B, max_len, kv_heads, head_dim), rotated keys and values in the compute dtype.
    valid: (B, max_len) bool, True on slots holding a real (unmasked) token.
    index: () int32, the next slot to write; slots >= index are empty.
    """

    k: jax.Array
    v: jax.Array
    valid: jax.Array
    index: jax.Array


class Llama(nnx.Module):
    """Llama-2 decoder: token embedding, `depth` scanned decoder layers, final RMSNorm, and an lm_head.

    Args:
      cfg: `config.model.llm` (vocab_size, width, depth, heads, kv_heads, mlp_dim, rope_theta, norm_eps).
      dtype: compute dtype name ("float32" / "bfloat16"); parameters are always float32.
      remat: rematerialise each layer in the backward pass.
    """

    def __init__(self, cfg: Any, *, dtype: str = "float32", remat: bool = False, rngs: nnx.Rngs):
        self.dtype = compute_dtype(dtype)
        self.remat = bool(remat)
        self.depth = int(cfg.depth)
        self.head_dim = cfg.width // cfg.heads
        self.kv_heads = int(cfg.kv_heads)
        self.rope_theta = float(cfg.rope_theta)
        if self.depth < 1:
            raise ValueError(f"config.model.llm.depth must be >= 1, got {self.depth}")
        self.embed_tokens = nnx.Embed(cfg.vocab_size, cfg.width, dtype=self.dtype, param_dtype=jnp.float32, rngs=rngs)

        @nnx.split_rngs(splits=self.depth)
        @nnx.vmap(in_axes=(0,), out_axes=0)
        def make_layers(rngs: nnx.Rngs) -> LlamaDecoderLayer:
            return LlamaDecoderLayer(cfg, dtype=self.dtype, rngs=rngs)

        self.layers = make_layers(rngs)
        self.norm = RMSNorm(cfg.width, cfg.norm_eps)
        # OpenVLA's action-token head; the basis path does not use it
        self.lm_head = nnx.Linear(
            cfg.width, cfg.vocab_size, use_bias=False, dtype=self.dtype, param_dtype=jnp.float32, rngs=rngs
        )

    def embed(self, tokens: jax.Array) -> jax.Array:
        """Look up token embeddings: tokens (B, L) int32 -> (B, L, width) in the compute dtype."""
        return self.embed_tokens(tokens)

    def __call__(self, embeddings: jax.Array, positions: jax.Array, attention_mask: jax.Array) -> jax.Array:
        """Run the decoder on input embeddings.

        Takes embeddings (B, S, width), positions (B, S) int32 (rotary positions), attention_mask (B, S, S)
        bool [query, key]. Returns the final hidden states after the final norm, (B, S, width), compute dtype.
        """
        cos, sin = rope_cos_sin(positions, self.head_dim, self.rope_theta)
        x = embeddings.astype(self.dtype)

        def body(h: jax.Array, layer: LlamaDecoderLayer) -> jax.Array:
            return constrain(layer(constrain(h), cos, sin, attention_mask))

        if self.remat:
            body = nnx.remat(body)
        x = nnx.scan(body, in_axes=(nnx.Carry, 0), out_axes=nnx.Carry)(x, self.layers)
        return self.norm(x)

    def init_cache(self, batch: int, max_len: int) -> KVCache:
        """An empty cache for `batch` rows and `max_len` slots (prefill + generated tokens)."""
        shape = (self.depth, batch, max_len, self.kv_heads, self.head_dim)
        return KVCache(
            k=jnp.zeros(shape, self.dtype),
            v=jnp.zeros(shape, self.dtype),
            valid=jnp.zeros((batch, max_len), bool),
            index=jnp.zeros((), jnp.int32),
        )

    def forward_with_cache(
        self, embeddings: jax.Array, positions: jax.Array, valid: jax.Array, cache: KVCache
    ) -> tuple[jax.Array, KVCache]:
        """Run the decoder on T new tokens after the cached ones (causal attention over valid slots).

        Takes embeddings (B, T, width), positions (B, T) int32 (rotary positions), valid (B, T) bool (False =
        padding: never attended by later tokens) and a cache with index + T <= max_len. The new tokens take
        slots [index, index + T); new token i attends slot j iff slot j is valid and j <= index + i. With
        T = S and an empty cache this equals `__call__` with a causal-and-valid mask. Returns the final hidden
        states (B, T, width) after the final norm, and the cache with the new keys/values and index + T.
        Inference only (no remat). index + T > max_len cannot be caught under jit (the index is traced) and
        would make `dynamic_update_slice` clamp the write: size the cache for prefill + generated tokens.
        """
        _B, T = valid.shape
        max_len = cache.valid.shape[1]
        if max_len < T:
            raise ValueError(f"{T} new tokens do not fit a KV cache of {max_len} slots")
        index = cache.index
        key_valid = jax.lax.dynamic_update_slice(cache.valid, valid.astype(bool), (0, index))
        slots = jnp.arange(max_len)
        causal = slots[None, :] <= index + jnp.arange(T)[:, None]  # (T, M)
        mask = key_valid[:, None, :] & causal[None]
        cos, sin = rope_cos_sin(positions, self.head_dim, self.rope_theta)
        x = embeddings.astype(self.dtype)

        def body(
            h: jax.Array, layer: LlamaDecoderLayer, k: jax.Array, v: jax.Array
        ) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
            h, k, v = layer.forward_with_cache(h, cos, sin, mask, k, v, index)
            return h, (k, v)

        scan = nnx.scan(body, in_axes=(nnx.Carry, 0, 0, 0), out_axes=(nnx.Carry, 0))
        x, (k, v) = scan(x, self.layers, cache.k, cache.v)
        return self.norm(x), KVCache(k=k, v=v, valid=key_valid, index=index + T)

    def logits(self, hidden: jax.Array) -> jax.Array:
        """Token logits from final hidden states: (B, S, width) -> (B, S, vocab_size)."""
        return self.lm_head(hidden)
