"""LoRA: a fresh adapter changes nothing, merging preserves the function, training moves only LoRA and head,
and the frozen base can be stored in bf16."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from configs.tiny import get_config
from mosvla_jax.models import create_model
from mosvla_jax.models.lora import LoRALinear, merge_lora
from mosvla_jax.training.state import make_optimizer

pytestmark = pytest.mark.slow  # trains with LoRA


def _inputs(config):
    rng = np.random.default_rng(0)
    S, L = config.model.image_size, config.data.max_prompt_tokens
    tokens = rng.integers(4, config.model.llm.vocab_size, (2, L)).astype(np.int32)
    mask = np.arange(L)[None] < np.array([[20], [12]])
    return jnp.asarray(rng.uniform(0, 1, (2, S, S, 3)), jnp.float32), jnp.asarray(tokens), jnp.asarray(mask)


def _lora_config(rank=4):
    config = get_config()
    config.model.lora.rank, config.model.lora.alpha = rank, 8.0
    return config


def test_fresh_lora_model_equals_base_and_merge_preserves_outputs():
    config = _lora_config()
    inputs = _inputs(config)
    base = create_model(get_config().model, seed=0)
    adapted = create_model(config.model, seed=0)
    np.testing.assert_allclose(adapted(*inputs), base(*inputs), atol=1e-6)
    layers = [m for _, m in nnx.iter_modules(adapted) if isinstance(m, LoRALinear)]
    assert len(layers) == 20
    assert not any(isinstance(m, LoRALinear) for _, m in nnx.iter_modules(adapted.head))
    for i, layer in enumerate(layers):
        layer.lora_b[...] = 0.05 * jax.random.normal(jax.random.key(i), layer.lora_b.shape)
    before = adapted(*inputs)
    assert np.abs(np.asarray(before - base(*inputs))).max() > 1e-3
    merge_lora(adapted)
    np.testing.assert_allclose(adapted(*inputs), before, rtol=1e-4, atol=1e-5)


def test_training_moves_only_lora_factors_and_the_head():
    config = _lora_config()
    inputs = _inputs(config)
    model = create_model(config.model, seed=0)
    optimizer = make_optimizer(model, config)
    frozen = {
        jax.tree_util.keystr(p): np.asarray(v)
        for p, v in jax.tree_util.tree_leaves_with_path(nnx.state(model, nnx.Not(nnx.LoRAParam)))
    }

    def loss(m):
        return jnp.mean(m(*inputs) ** 2)

    for _ in range(2):  # the warm-up's learning rate is 0 at step 0
        grads = nnx.grad(loss, argnums=nnx.DiffState(0, optimizer.wrt))(model)
        optimizer.update(model, grads)
    after = {
        jax.tree_util.keystr(p): np.asarray(v)
        for p, v in jax.tree_util.tree_leaves_with_path(nnx.state(model, nnx.Not(nnx.LoRAParam)))
    }
    changed = {k for k in frozen if not np.array_equal(frozen[k], after[k])}
    assert changed
    assert all(k.startswith("['head']") for k in changed), sorted(changed)[:5]
    lora_b = [np.asarray(m.lora_b[...]) for _, m in nnx.iter_modules(model) if isinstance(m, LoRALinear)]
    assert any(np.abs(b).max() > 0 for b in lora_b)


def test_frozen_base_stored_in_bf16_keeps_the_trained_parameters_float32():
    config = _lora_config()
    config.model.lora.frozen_dtype = "bfloat16"
    inputs = _inputs(config)
    model = create_model(config.model, seed=0)
    trainable = make_optimizer(model, config).wrt
    frozen = nnx.state(model, nnx.All(nnx.Param, nnx.Not(trainable)))
    trained = nnx.state(model, trainable)
    assert {x.dtype for x in jax.tree.leaves(frozen)} == {jnp.dtype("bfloat16")}
    assert {x.dtype for x in jax.tree.leaves(trained)} == {jnp.dtype("float32")}
    assert any("head" in jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(trained))
    # the same weights rounded to bf16: outputs agree to bf16 precision, and are not bit-identical
    full = create_model(_lora_config().model, seed=0)
    difference = np.abs(np.asarray(model(*inputs) - full(*inputs)))
    scale = np.abs(np.asarray(full(*inputs))).max()
    assert 0 < difference.max() < 2e-2 * scale
    # merging keeps the stored dtype
    merge_lora(model)
    assert {x.dtype for x in jax.tree.leaves(nnx.state(model, nnx.All(nnx.Param, nnx.Not(trainable))))} == {
        jnp.dtype("bfloat16")
    }


def test_lora_layer_is_the_base_plus_alpha_over_rank_times_the_factors():
    """x W + b + (alpha / r) x A B written out, and merge_lora's W + (alpha / r) A B."""
    rng = np.random.default_rng(0)
    base = nnx.Linear(5, 3, rngs=nnx.Rngs(0))
    layer = LoRALinear(base, rank=2, alpha=8.0, rngs=nnx.Rngs(1))
    W, b = np.asarray(base.kernel[...]), np.asarray(base.bias[...])
    A, B = rng.normal(size=(5, 2)).astype(np.float32), rng.normal(size=(2, 3)).astype(np.float32)
    layer.lora_a[...], layer.lora_b[...] = jnp.asarray(A), jnp.asarray(B)
    x = rng.normal(size=(4, 5)).astype(np.float32)
    np.testing.assert_allclose(layer(jnp.asarray(x)), x @ W + b + 4.0 * (x @ A) @ B, rtol=1e-5, atol=1e-5)
    merge_lora(layer)
    np.testing.assert_allclose(layer.kernel[...], W + 4.0 * A @ B, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(layer.lora_b[...], np.zeros_like(B))
