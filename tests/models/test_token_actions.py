"""OpenVLA's action tokenizer, and KV-cached greedy action decoding against a recompute-everything reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import given, settings
from hypothesis import strategies as st
from ml_collections import ConfigDict

from configs.tiny import get_config
from mosvla_jax.models import (
    ActionTokenizer,
    Llama,
    causal_logits,
    generate_action_tokens,
    predict_action_tokens,
    predict_actions,
)
from tests.models.random_init import random_model

jax.config.update("jax_default_matmul_precision", "highest")

VOCAB = 32000
TOK = ActionTokenizer(VOCAB)
HALF_BIN = 1.0 / 255  # bins are 2 / 255 apart

# ---------------------------------------------------------------- tokenizer


def test_bins_and_edge_ids():
    assert TOK.bins.shape == (256,)
    assert TOK.bin_centers.shape == (255,)
    assert TOK.bins[0] == -1.0
    assert TOK.bins[-1] == 1.0
    ids = TOK.encode(np.array([-1.0, 1.0, 0.0, -7.0, 7.0]))
    # digitize(-1) = 1 -> the last id; digitize(1) = 256 -> the first action id; out of range clips
    np.testing.assert_array_equal(ids, [VOCAB - 1, VOCAB - 256, VOCAB - 128, VOCAB - 1, VOCAB - 256])
    assert ids.dtype == np.int32
    assert TOK.first_action_id == VOCAB - 256
    # decode clips d - 1 into [0, 254]: id vocab - 256 decodes like vocab - 255, and ids past the end to 0
    decoded = np.asarray(TOK.decode(np.array([VOCAB - 1, VOCAB - 255, VOCAB - 256, VOCAB, 5])))
    np.testing.assert_allclose(decoded, TOK.bin_centers[[0, 254, 254, 0, 254]], rtol=0, atol=1e-7)
    assert decoded.dtype == np.float32


def test_jax_encode_matches_numpy_and_decode_jits():
    a = np.random.default_rng(0).uniform(-1.2, 1.2, size=(5, 7)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(jax.jit(TOK.encode)(jnp.asarray(a))), TOK.encode(a))
    ids = TOK.encode(a)
    np.testing.assert_array_equal(np.asarray(jax.jit(TOK.decode)(jnp.asarray(ids))), np.asarray(TOK.decode(ids)))


@settings(max_examples=200, deadline=None)
@given(a=st.floats(-1.0, 1.0, allow_nan=False), b=st.floats(-1.0, 1.0, allow_nan=False))
def test_round_trip_within_half_a_bin_and_monotone(a, b):
    ids = TOK.encode(np.array([a, b]))
    assert ((ids >= VOCAB - 256) & (ids < VOCAB)).all()
    back = np.asarray(TOK.decode(ids), np.float64)
    assert np.all(np.abs(back - [a, b]) <= HALF_BIN + 1e-6)
    if a <= b:  # larger actions get smaller ids
        assert ids[0] >= ids[1]


@settings(max_examples=100, deadline=None)
@given(token=st.integers(VOCAB - 255, VOCAB - 1))
def test_encode_inverts_decode_on_action_ids(token):
    assert int(TOK.encode(np.asarray(TOK.decode(np.array([token])), np.float64))[0]) == token


def test_bad_tokenizer_settings_are_refused():
    with pytest.raises(ValueError, match="n_bins <= vocab_size"):
        ActionTokenizer(100)
    with pytest.raises(ValueError, match="min_action < max_action"):
        ActionTokenizer(VOCAB, min_action=1.0, max_action=-1.0)


# ---------------------------------------------------------------- the decoder's KV cache


def test_llama_cache_in_chunks_equals_the_full_causal_forward():
    """Prefill 4 columns, then 1, then 2 (grouped-query heads, a padded column): same hidden states as one
    causal-and-valid forward, and the cache ends full with the validity it was fed."""
    cfg = ConfigDict(
        dict(vocab_size=50, width=16, depth=2, heads=4, kv_heads=2, mlp_dim=24, rope_theta=10000.0, norm_eps=1e-6)
    )
    llm = random_model(None, build=lambda: Llama(cfg, rngs=nnx.Rngs(0)))
    S = 7
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, S, 16)), jnp.float32)
    valid = jnp.asarray([[1, 1, 1, 1, 1, 1, 1], [1, 1, 0, 0, 1, 1, 1]], bool)
    positions = jnp.maximum(jnp.cumsum(valid, axis=1) - 1, 0)
    full = nnx.jit(lambda m, *a: m(*a))(llm, x, positions, valid[:, None, :] & jnp.tril(jnp.ones((S, S), bool)))
    step = nnx.jit(lambda m, *a: m.forward_with_cache(*a))
    cache = llm.init_cache(2, S)
    outs = []
    for lo, hi in ((0, 4), (4, 5), (5, 7)):
        h, cache = step(llm, x[:, lo:hi], positions[:, lo:hi], valid[:, lo:hi], cache)
        outs.append(h)
    got = np.asarray(jnp.concatenate(outs, axis=1))
    keep = np.asarray(valid)
    np.testing.assert_allclose(got[keep], np.asarray(full)[keep], rtol=1e-5, atol=1e-5)
    assert int(cache.index) == S
    assert cache.k.shape == (2, 2, S, 2, 4)
    np.testing.assert_array_equal(np.asarray(cache.valid), keep)


# ---------------------------------------------------------------- greedy decoding on a tiny random model

B, L, A = 3, 8, 4
LENGTHS = np.array([8, 5, 2])  # real tokens per row, bos included: rows are right-padded differently


@pytest.fixture(scope="module")
def model():
    cfg = get_config().model
    del cfg.vision["siglip"]  # one featurizer is enough here and halves the compile time
    return random_model(cfg)


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(3)  # numpy: eager jax.random would compile a kernel per call
    images = rng.uniform(size=(B, 32, 32, 3)).astype(np.float32)
    mask = np.arange(L)[None, :] < LENGTHS[:, None]
    tokens = np.where(mask, rng.integers(4, 384, size=(B, L)), 0).astype(np.int32)
    tokens[:, 0] = 1
    return jnp.asarray(images), jnp.asarray(tokens), jnp.asarray(mask)


@pytest.fixture(scope="module")
def generate(model):
    """The functional pattern: jit of (state, inputs) -> (ids, logits), `A` tokens."""
    graphdef, state = nnx.split(model)
    fn = jax.jit(lambda s, *args: generate_action_tokens(nnx.merge(graphdef, s), *args, num_actions=A))
    return lambda *args: fn(state, *args)


@pytest.fixture(scope="module")
def logits_fn(model):
    return nnx.jit(causal_logits)


def _reference(model, logits_fn, images, tokens, mask, steps):
    """No cache: recompute the causal forward over the whole sequence for every new token; the token is written
    right after each row's last real token of a buffer long enough for all of them."""
    buf = np.zeros((B, L + steps), np.int32)
    buf_mask = np.zeros((B, L + steps), bool)
    buf[:, :L], buf_mask[:, :L] = np.asarray(tokens), np.asarray(mask)
    n = np.asarray(mask).sum(1)
    ids, logits = [], []
    for _ in range(steps):
        full = np.asarray(logits_fn(model, images, jnp.asarray(buf), jnp.asarray(buf_mask)))
        row = full[np.arange(B), model.num_image_tokens + n - 1]  # last real token of each row
        nxt = row.argmax(-1)
        buf[np.arange(B), n], buf_mask[np.arange(B), n] = nxt, True
        n = n + 1
        ids.append(nxt)
        logits.append(row)
    return np.stack(ids, 1), np.stack(logits, 1)


def test_cached_greedy_equals_recomputed_reference(model, logits_fn, generate, batch):
    ids, logits = generate(*batch)
    assert ids.shape == (B, A)
    assert ids.dtype == jnp.int32
    assert logits.shape == (B, A, 384)
    ref_ids, ref_logits = _reference(model, logits_fn, *batch, steps=A)
    np.testing.assert_array_equal(np.asarray(ids), ref_ids)
    np.testing.assert_allclose(np.asarray(logits), ref_logits, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(ids), np.asarray(logits).argmax(-1))
    assert len({tuple(r) for r in np.asarray(ids)}) > 1  # rows differ: the test would see mixed-up rows


def test_padding_and_row_order_do_not_matter(model, logits_fn, generate, batch):
    """Padding contents and row order leave ids and logits unchanged. (Padding *length*: the reference test
    already compares this L-column prefill with a causal forward over L + A columns.)"""
    images, tokens, mask = batch
    ids, logits = generate(*batch)
    noise = jnp.asarray(np.random.default_rng(9).integers(0, 384, size=tokens.shape), jnp.int32)
    ids2, logits2 = generate(images, jnp.where(mask, tokens, noise), mask)
    np.testing.assert_array_equal(np.asarray(ids2), np.asarray(ids))
    np.testing.assert_allclose(np.asarray(logits2), np.asarray(logits), rtol=1e-5, atol=1e-5)
    ids3, logits3 = generate(images[::-1], tokens[::-1], mask[::-1])
    np.testing.assert_array_equal(np.asarray(ids3), np.asarray(ids)[::-1])
    np.testing.assert_allclose(np.asarray(logits3), np.asarray(logits)[::-1], rtol=1e-5, atol=1e-5)

    # causal logits at valid positions do not depend on the padding contents (shape of the reference's calls)
    longer = jnp.concatenate([tokens, jnp.full((B, A), 7, jnp.int32)], axis=1)
    longer_mask = jnp.concatenate([mask, jnp.zeros((B, A), bool)], axis=1)
    a = np.asarray(logits_fn(model, images, longer, longer_mask))
    b = np.asarray(logits_fn(model, images, jnp.where(longer_mask, longer, 3), longer_mask))
    N = model.num_image_tokens
    valid = np.concatenate([np.ones((B, N + 1), bool), np.asarray(longer_mask)[:, 1:]], axis=1)
    assert a.shape == (B, L + A + N, 384)
    np.testing.assert_allclose(a[valid], b[valid], rtol=1e-5, atol=1e-5)
    assert not np.allclose(a[~valid], b[~valid], atol=1e-3)  # padding rows themselves do change


def test_predict_wrappers_trace_to_the_right_shapes(model, batch):
    graphdef, state = nnx.split(model)
    ids = jax.eval_shape(lambda s: predict_action_tokens(nnx.merge(graphdef, s), *batch, num_actions=5), state)
    assert ids.shape == (B, 5)
    assert ids.dtype == jnp.int32
    out = jax.eval_shape(lambda s: predict_actions(nnx.merge(graphdef, s), *batch, ActionTokenizer(384)), state)
    assert out.shape == (B, model.action_dim)
    assert out.dtype == jnp.float32
    with pytest.raises(ValueError, match="num_actions"):
        generate_action_tokens(model, *batch, num_actions=0)
