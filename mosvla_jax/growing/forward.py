"""The jitted forwards of growing: the parent's features and basis for the demonstrations, and the grown basis.

A grown model reads the parent's trunk once: the flattened action hidden states feed both the parent's basis
head (its k functions, computed by the same operations as the parent's own forward) and the new head (m more).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from mosvla_jax.data.batch import Batch
from mosvla_jax.training.step import model_inputs


def _trunk_and_head(graphdef: nnx.GraphDef, treedef: Any, flat: list[jax.Array], batch: Batch):
    model, _ = nnx.merge(graphdef, jax.tree.unflatten(treedef, flat))  # a train state is (model, optimizer)
    hidden = model.action_hidden_states(*model_inputs(batch))
    features = hidden.reshape(hidden.shape[0], -1)
    return features, model.head(features)


def bind_features_fn(graphdef: nnx.GraphDef, state: nnx.State) -> Callable[[Batch], tuple[jax.Array, jax.Array]]:
    """jit(forward) of a train state (graphdef, state) with the state bound: batch -> (features (B, d_a * width)
    float32, the parent's basis (B, k, d_a) float32). The features are what the basis head reads."""
    leaves, treedef = jax.tree.flatten(state)

    def forward(flat: list[jax.Array], batch: Batch) -> tuple[jax.Array, jax.Array]:
        features, basis = _trunk_and_head(graphdef, treedef, flat, batch)
        return features.astype(jnp.float32), basis

    jitted = jax.jit(forward)
    return lambda batch: jitted(leaves, batch)


def bind_grown_basis_fn(
    graphdef: nnx.GraphDef, state: nnx.State, head_graphdef: nnx.GraphDef, head_state: nnx.State
) -> Callable[[Batch], jax.Array]:
    """jit(basis) of a grown model with both states bound: batch -> (B, k + m, d_a) float32, the parent's k
    functions first (the parent's own operations on the same trunk), then the new head's m (growing.new_head:
    a module of the features and the parent's functions)."""
    leaves, treedef = jax.tree.flatten(state)
    head_leaves, head_treedef = jax.tree.flatten(head_state)

    def basis(flat: list[jax.Array], head_flat: list[jax.Array], batch: Batch) -> jax.Array:
        features, parent = _trunk_and_head(graphdef, treedef, flat, batch)
        head = nnx.merge(head_graphdef, jax.tree.unflatten(head_treedef, head_flat))
        return jnp.concatenate([parent, head(features, parent)], axis=1)

    jitted = jax.jit(basis)
    return lambda batch: jitted(leaves, head_leaves, batch)
