"""Llama decoder pieces against hand-written numpy references, and the scanned stack against a plain loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import given, settings
from hypothesis import strategies as st
from ml_collections import ConfigDict

from mosvla_jax.models.llama import Llama, LlamaAttention, RMSNorm, apply_rope, rope_cos_sin

jax.config.update("jax_default_matmul_precision", "highest")


def _llm_cfg(**overrides) -> ConfigDict:
    cfg = dict(vocab_size=50, width=16, depth=2, heads=4, kv_heads=2, mlp_dim=24, rope_theta=10000.0, norm_eps=1e-6)
    cfg.update(overrides)
    return ConfigDict(cfg)


def _np_rope(x: np.ndarray, positions: np.ndarray, theta: float) -> np.ndarray:
    """HF rotate-half RoPE on x (B, S, H, D) with positions (B, S), in float64."""
    d = x.shape[-1]
    inv = 1.0 / theta ** (np.arange(0, d, 2) / d)
    ang = positions[..., None] * inv
    ang = np.concatenate([ang, ang], -1)[:, :, None, :]
    half = np.concatenate([-x[..., d // 2 :], x[..., : d // 2]], -1)
    return x * np.cos(ang) + half * np.sin(ang)


def test_rmsnorm_matches_numpy():
    x = np.random.default_rng(0).normal(size=(3, 5, 8)).astype(np.float32) * 3.0
    norm = RMSNorm(8, eps=1e-5)
    scale = np.random.default_rng(1).normal(size=(8,)).astype(np.float32)
    norm.scale[...] = jnp.asarray(scale)
    ref = x / np.sqrt(np.mean(x.astype(np.float64) ** 2, -1, keepdims=True) + 1e-5) * scale
    np.testing.assert_allclose(np.asarray(norm(jnp.asarray(x))), ref, rtol=1e-5, atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(m=st.integers(0, 300), n=st.integers(0, 300), shift=st.integers(-200, 200), seed=st.integers(0, 2**16))
def test_rope_scores_depend_only_on_position_difference(m, n, shift, seed):
    shift = max(shift, -min(m, n))  # keep positions non-negative
    q, k = np.random.default_rng(seed).normal(size=(2, 1, 1, 1, 16)).astype(np.float32)

    def score(pq: int, pk: int) -> float:
        cq, sq = rope_cos_sin(jnp.array([[pq]]), 16, 10000.0)
        ck, sk = rope_cos_sin(jnp.array([[pk]]), 16, 10000.0)
        return float(jnp.sum(apply_rope(jnp.asarray(q), cq, sq) * apply_rope(jnp.asarray(k), ck, sk)))

    np.testing.assert_allclose(score(m, n), score(m + shift, n + shift), atol=2e-4 * 16)
    # rotation keeps the norm, and at zero offset the score is the plain dot product
    np.testing.assert_allclose(score(m, m), float(np.sum(q * k)), atol=2e-4 * 16)


def test_gqa_attention_matches_numpy():
    width, heads, kv_heads, B, S = 16, 4, 2, 2, 6
    attn = LlamaAttention(width, heads, kv_heads, 10000.0, dtype=jnp.float32, rngs=nnx.Rngs(0))
    rng = np.random.default_rng(0)
    x = rng.normal(size=(B, S, width)).astype(np.float32)
    positions = np.stack([np.arange(S), np.array([0, 1, 1, 2, 3, 4])]).astype(np.int32)
    valid = np.array([[1, 1, 1, 1, 1, 1], [1, 1, 0, 1, 1, 1]], bool)
    mask = valid[:, None, :] & np.tril(np.ones((S, S), bool))[None]
    cos, sin = rope_cos_sin(jnp.asarray(positions), width // heads, 10000.0)
    out = attn(jnp.asarray(x), cos, sin, jnp.asarray(mask))

    W = {n: np.asarray(getattr(attn, n).kernel[...], np.float64) for n in ("q_proj", "k_proj", "v_proj", "o_proj")}
    hd = width // heads
    q = _np_rope((x @ W["q_proj"]).reshape(B, S, heads, hd), positions, 10000.0)
    k = _np_rope((x @ W["k_proj"]).reshape(B, S, kv_heads, hd), positions, 10000.0)
    v = (x @ W["v_proj"]).reshape(B, S, kv_heads, hd)
    rep = heads // kv_heads  # HF repeat_kv: query head h reads kv head h // rep
    k, v = np.repeat(k, rep, axis=2), np.repeat(v, rep, axis=2)
    logits = np.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(hd)
    logits = np.where(mask[:, None], logits, -np.inf)
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    ref = np.einsum("bhqk,bkhd->bqhd", p, v).reshape(B, S, width) @ W["o_proj"]
    np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-4, atol=1e-5)


def test_bad_head_counts_are_refused():
    with pytest.raises(ValueError, match="kv_heads"):
        LlamaAttention(16, 4, 3, 10000.0, dtype=jnp.float32, rngs=nnx.Rngs(0))


@pytest.fixture(scope="module")
def llama() -> Llama:
    return Llama(_llm_cfg(), rngs=nnx.Rngs(0))


def _inputs(B: int = 2, S: int = 7):
    tokens = jax.random.randint(jax.random.key(0), (B, S), 0, 50)
    positions = jnp.broadcast_to(jnp.arange(S), (B, S))
    mask = jnp.broadcast_to(jnp.tril(jnp.ones((S, S), bool)), (B, S, S))
    return tokens, positions, mask


def test_layers_are_stacked_and_distinct(llama):
    q = llama.layers.self_attn.q_proj.kernel[...]
    assert q.shape == (2, 16, 16)
    assert not np.allclose(q[0], q[1])
    assert llama.lm_head.kernel.shape == (16, 50)


def test_scan_equals_layer_by_layer_loop(llama):
    tokens, positions, mask = _inputs()
    x = llama.embed(tokens)
    out = llama(x, positions, mask)
    assert out.shape == (2, 7, 16)

    graphdef, state = nnx.split(llama.layers)
    cos, sin = rope_cos_sin(positions, 4, 10000.0)
    h = x
    for i in range(2):
        layer = nnx.merge(graphdef, jax.tree.map(lambda a, i=i: a[i], state))
        h = layer(h, cos, sin, mask)
    np.testing.assert_allclose(np.asarray(out), np.asarray(llama.norm(h)), rtol=1e-5, atol=1e-5)


def test_causal_mask_hides_future_tokens(llama):
    tokens, positions, mask = _inputs()
    out = llama(llama.embed(tokens), positions, mask)
    changed = llama(llama.embed(tokens.at[:, 5].set((tokens[:, 5] + 1) % 50)), positions, mask)
    np.testing.assert_allclose(np.asarray(out[:, :5]), np.asarray(changed[:, :5]), atol=1e-6)
    assert not np.allclose(np.asarray(out[:, 5:]), np.asarray(changed[:, 5:]), atol=1e-4)


@pytest.mark.slow  # compiles the decoder twice more
def test_remat_and_bfloat16_run(llama):
    tokens, positions, mask = _inputs()
    state = nnx.state(llama)
    remat = Llama(_llm_cfg(), remat=True, rngs=nnx.Rngs(0))
    nnx.update(remat, state)

    # a random linear read-out (a sum of squares of RMS-normalised outputs would be nearly constant)
    w = jax.random.normal(jax.random.key(1), (2, 7, 16))

    def loss(model):
        return jnp.sum(model(model.embed(tokens), positions, mask).astype(jnp.float32) * w)

    g_plain = nnx.grad(loss)(llama)
    g_remat = nnx.grad(loss)(remat)
    for a, b in zip(jax.tree.leaves(g_plain), jax.tree.leaves(g_remat), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)

    bf16 = Llama(_llm_cfg(), dtype="bfloat16", rngs=nnx.Rngs(0))
    out = bf16(bf16.embed(tokens), positions, mask)
    assert out.dtype == jnp.bfloat16
    assert bf16.layers.mlp.up_proj.kernel[...].dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(out, np.float32)))
    with pytest.raises(ValueError, match="dtype"):
        Llama(_llm_cfg(), dtype="float16", rngs=nnx.Rngs(0))
