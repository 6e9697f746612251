"""MoSVLA assembly on configs/tiny.py: shapes, padding invariance, the attention layout, jit parity."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from configs.tiny import get_config
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.models import MoSVLA, attention_mask, create_model, featurizer_names, sequence_layout

jax.config.update("jax_default_matmul_precision", "highest")

B, L = 3, 10
LENGTHS = (10, 4, 1)  # real tokens per row (bos included); row 2 is bos only


@pytest.fixture(scope="module")
def cfg():
    return get_config().model


@pytest.fixture(scope="module")
def model(cfg) -> MoSVLA:
    return create_model(cfg, seed=0)


@pytest.fixture(scope="module")
def forward(model):
    """The functional pattern: split once, jit a function that merges and calls."""
    graphdef, state = nnx.split(model)
    fn = jax.jit(lambda s, images, tokens, mask: nnx.merge(graphdef, s)(images, tokens, mask))
    return lambda images, tokens, mask: fn(state, images, tokens, mask)


def _batch(length: int = L, seed: int = 0):
    k1, k2 = jax.random.split(jax.random.key(seed))
    images = jax.random.uniform(k1, (B, 32, 32, 3))
    tokens = jax.random.randint(k2, (B, length), 0, 256).at[:, 0].set(257)
    mask = jnp.arange(length)[None, :] < jnp.asarray(LENGTHS)[:, None]
    return images, tokens, mask


def test_output_shapes(cfg, model, forward):
    images, tokens, mask = _batch()
    assert forward(images, tokens, mask).shape == (B, 16, 7)
    graphdef, state = nnx.split(model)
    hidden = jax.eval_shape(lambda s: nnx.merge(graphdef, s).action_hidden_states(images, tokens, mask), state)
    assert hidden.shape == (B, 7, 64)
    assert model.num_image_tokens == 16
    assert model.llm.lm_head.kernel.shape == (64, cfg.llm.vocab_size)


def test_baseline_is_one_basis_function():
    graphdef, state = nnx.split(nnx.eval_shape(lambda: create_model(get_config("baseline").model, seed=0)))
    images, tokens, mask = _batch()
    basis = jax.eval_shape(lambda s: nnx.merge(graphdef, s)(images, tokens, mask), state)
    assert basis.shape == (B, 1, 7)


def test_bfloat16_remat_traces_with_float32_params_and_output(cfg):
    """Abstract only (no compile): the bf16 + remat variant builds, differentiates and returns float32."""
    c = cfg.copy_and_resolve_references()
    c.dtype, c.remat = "bfloat16", True
    graphdef, state = nnx.split(nnx.eval_shape(lambda: create_model(c, seed=0)))
    images, tokens, mask = _batch()

    def loss(s):
        return jnp.mean(nnx.merge(graphdef, s)(images, tokens, mask))

    basis = jax.eval_shape(lambda s: nnx.merge(graphdef, s)(images, tokens, mask), state)
    grads = jax.eval_shape(jax.grad(loss), state)
    assert basis.shape == (B, 16, 7)
    assert basis.dtype == jnp.float32
    assert {a.dtype for a in jax.tree.leaves(grads)} == {jnp.dtype(jnp.float32)}


def test_padding_is_ignored(model, forward):
    images, tokens, mask = _batch()
    base = np.asarray(forward(images, tokens, mask))
    noise = jax.random.randint(jax.random.key(5), tokens.shape, 0, 256)
    repadded = jnp.where(mask, tokens, noise)
    np.testing.assert_allclose(np.asarray(forward(images, repadded, mask)), base, rtol=1e-5, atol=1e-5)

    # a longer padding needs a new compile anyway: take it through nnx.jit on the live module
    longer = jnp.concatenate([tokens, jnp.full((B, 5), 256)], axis=1)
    longer_mask = jnp.concatenate([mask, jnp.zeros((B, 5), bool)], axis=1)
    padded = nnx.jit(lambda m, *a: m(*a))(model, images, longer, longer_mask)
    np.testing.assert_allclose(np.asarray(padded), base, rtol=1e-5, atol=1e-5)


def test_real_tokens_and_images_matter(forward):
    images, tokens, mask = _batch()
    base = np.asarray(forward(images, tokens, mask))
    changed = np.asarray(forward(images, tokens.at[:, 3].add(1), mask))
    assert not np.allclose(changed[:2], base[:2], atol=1e-5)  # rows 0 and 1 have a real token at 3
    np.testing.assert_allclose(changed[2], base[2], rtol=1e-5, atol=1e-5)  # row 2: padding
    other_images = np.asarray(forward(images[::-1], tokens, mask))
    assert not np.allclose(other_images, base, atol=1e-5)


def test_sequence_layout_and_mask():
    n_img, n_act = 4, 3
    token_mask = jnp.asarray(np.arange(6)[None, :] < np.array([6, 3])[:, None])
    valid, is_action, positions = sequence_layout(token_mask, n_img, n_act)
    S = 6 + n_img + n_act
    assert valid.shape == is_action.shape == positions.shape == (2, S)
    # bos, 4 image tokens, 5 prompt slots, 3 placeholders
    np.testing.assert_array_equal(np.asarray(valid[1]), [1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(np.asarray(positions[0]), np.arange(S))
    # placeholders continue right after the last real prompt token, whatever the padding
    np.testing.assert_array_equal(np.asarray(positions[1, -n_act:]), [7, 8, 9])
    np.testing.assert_array_equal(np.asarray(positions[1, :7]), np.arange(7))

    mask = np.asarray(attention_mask(valid, is_action))
    prefix, act = slice(0, S - n_act), slice(S - n_act, S)
    assert not mask[:, prefix, act].any()  # the prefix never sees the placeholders
    valid = np.asarray(valid)
    causal = np.tril(np.ones((S - n_act,) * 2, bool))
    np.testing.assert_array_equal(mask[:, prefix, prefix], causal[None] & valid[:, None, prefix])
    # placeholders see every valid key, themselves included (bidirectional)
    np.testing.assert_array_equal(mask[:, act, :], np.broadcast_to(valid[:, None, :], (2, n_act, S)))
    assert not mask[1, :, 7:10].any()  # padded keys are never attended


# The eager tests below share shapes (B, L) so that they reuse the op compilations of the first one.


@pytest.mark.slow  # runs the whole model eagerly
def test_jit_equals_eager(model, forward):
    images, tokens, mask = _batch(seed=1)
    eager = np.asarray(model(images, tokens, mask))
    np.testing.assert_allclose(np.asarray(forward(images, tokens, mask)), eager, rtol=1e-5, atol=1e-5)


def test_featurizers_concatenate_dino_first(cfg, model):
    assert featurizer_names(cfg.vision) == ("dino", "siglip") == model.names
    images = _batch()[0]
    fused = jnp.concatenate([model.vision["dino"](images), model.vision["siglip"](images)], axis=-1)
    np.testing.assert_allclose(
        np.asarray(model.image_tokens(images)), np.asarray(model.projector(fused)), rtol=1e-5, atol=1e-5
    )
    assert model.projector.fc1.kernel.shape == (64, 128)


def test_prefix_hidden_states_ignore_placeholders(model):
    """With the layout's mask, placeholder inputs cannot reach prefix outputs (checked in the decoder)."""
    valid, is_action, positions = sequence_layout(_batch()[2], model.num_image_tokens, 7)
    mask = attention_mask(valid, is_action)
    S = L + model.num_image_tokens + 7
    x = jax.random.normal(jax.random.key(0), (B, S, 64))
    y = jnp.where(is_action[..., None], jax.random.normal(jax.random.key(1), x.shape), x)
    a, b = np.asarray(model.llm(x, positions, mask)), np.asarray(model.llm(y, positions, mask))
    np.testing.assert_allclose(a[:, : S - 7], b[:, : S - 7], rtol=1e-5, atol=1e-5)
    assert not np.allclose(a[:, S - 7 :], b[:, S - 7 :], atol=1e-4)


def test_create_model_is_seeded(cfg, model):
    same = create_model(cfg, seed=0)
    other = create_model(cfg, seed=1)
    a, b, c = (jax.tree.leaves(nnx.state(m, nnx.Param)) for m in (model, same, other))
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))


def test_bad_inputs_are_refused(model):
    images, tokens, mask = _batch()
    with pytest.raises(InvalidInputError, match="images"):
        model(images[:, :16, :16], tokens, mask)
    with pytest.raises(InvalidInputError, match="token_mask"):
        model(images, tokens, mask[:, :-1])
    with pytest.raises(InvalidInputError, match="tokens"):
        model(images, tokens[0], mask[0])
