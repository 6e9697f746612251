"""The optional OpenVLA-OFT proprio token: absent by default (same tree, same outputs), a real input when on."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from configs.tiny import get_config
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.models import attention_mask, create_model, sequence_layout
from tests.models.random_init import random_model

jax.config.update("jax_default_matmul_precision", "highest")

B, L, P = 2, 6, 8
LENGTHS = np.array([6, 3])


def _cfg(proprio_dim: int | None):
    cfg = get_config().model
    del cfg.vision["siglip"]  # one featurizer keeps the compiles short
    if proprio_dim is None:
        del cfg["proprio_dim"]  # an old config without the field
    else:
        cfg.proprio_dim = proprio_dim
    return cfg


def _paths(cfg) -> dict[str, tuple]:
    state = nnx.state(nnx.eval_shape(lambda: create_model(cfg, 0)), nnx.Param)
    return {"/".join(map(str, p)): v.shape for p, v in nnx.to_flat_state(state)}


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(0)
    images = rng.uniform(size=(B, 32, 32, 3)).astype(np.float32)
    mask = np.arange(L)[None, :] < LENGTHS[:, None]
    tokens = np.where(mask, rng.integers(4, 384, size=(B, L)), 0).astype(np.int32)
    tokens[:, 0] = 1
    return jnp.asarray(images), jnp.asarray(tokens), jnp.asarray(mask)


def test_off_adds_no_parameters():
    off, old = _paths(_cfg(0)), _paths(_cfg(None))
    assert off == old
    assert not any("proprio" in p for p in off)
    on = _paths(_cfg(P))
    extra = {p: s for p, s in on.items() if p not in off}
    assert extra == {
        "proprio_projector/fc1/kernel": (P, 64),
        "proprio_projector/fc1/bias": (64,),
        "proprio_projector/fc2/kernel": (64, 64),
        "proprio_projector/fc2/bias": (64,),
    }
    assert {p: on[p] for p in off} == off


def test_off_output_is_the_placeholder_layout(batch):
    """Off, the model computes `[bos] [image] [prompt] [placeholders]` exactly as written out here."""
    model = random_model(_cfg(0))
    graphdef, state = nnx.split(model)

    def by_hand(m, images, tokens, mask):
        tok = m.llm.embed(tokens)
        x = jnp.concatenate([tok[:, :1], m.image_tokens(images), tok[:, 1:], jnp.zeros((B, 7, 64))], axis=1)
        valid, is_action, positions = sequence_layout(mask, m.num_image_tokens, 7)
        h = m.llm(x, positions, attention_mask(valid, is_action))[:, -7:]
        return m.head(h.reshape(B, -1))

    fn = jax.jit(lambda s, *a: (nnx.merge(graphdef, s)(*a), by_hand(nnx.merge(graphdef, s), *a)))
    out, ref = fn(state, *batch)
    assert out.shape == (B, 16, 7)
    assert model.num_prefix_tokens == model.num_image_tokens
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-6, atol=1e-6)


def test_on_uses_the_proprio_token(batch):
    model = random_model(_cfg(P))
    N = model.num_image_tokens
    assert model.num_prefix_tokens == N + 1
    graphdef, state = nnx.split(model)

    def run(s, images, tokens, mask, proprio):
        m = nnx.merge(graphdef, s)
        return (
            m(images, tokens, mask, proprio),
            m.prefix_embeddings(images, tokens, mask, proprio),
            m.proprio_projector(proprio),
        )

    fn = jax.jit(run)
    proprio = jnp.asarray(np.random.default_rng(1).normal(size=(B, P)), jnp.float32)
    out, prefix, projected = fn(state, *batch, proprio)
    assert out.shape == (B, 16, 7)
    assert prefix.shape == (B, L + N + 1, 64)
    np.testing.assert_allclose(np.asarray(prefix[:, N + 1]), np.asarray(projected), rtol=1e-6, atol=1e-6)
    other, other_prefix, _ = fn(state, *batch, proprio.at[1].add(1.0))
    assert not np.allclose(np.asarray(other[1]), np.asarray(out[1]), atol=1e-4)  # row 1 sees its proprio
    np.testing.assert_allclose(np.asarray(other[0]), np.asarray(out[0]), rtol=1e-6, atol=1e-6)  # row 0 not
    # only the proprio token of the prefix changes
    changed = np.any(np.asarray(other_prefix) != np.asarray(prefix), axis=-1)
    np.testing.assert_array_equal(np.argwhere(changed), [[1, N + 1]])


def test_proprio_is_required_exactly_when_configured(batch):
    on = nnx.eval_shape(lambda: create_model(_cfg(P), 0))
    off = nnx.eval_shape(lambda: create_model(_cfg(0), 0))
    with pytest.raises(InvalidInputError, match="proprio_dim=8"):
        on(*batch)
    with pytest.raises(InvalidInputError, match=r"proprio must be \(B, proprio_dim\)"):
        on(*batch, jnp.zeros((B, P + 1)))
    with pytest.raises(InvalidInputError, match="no proprio token"):
        off(*batch, jnp.zeros((B, P)))
    with pytest.raises(ValueError, match="proprio_dim must be >= 0"):
        nnx.eval_shape(lambda: create_model(_cfg(-1), 0))
