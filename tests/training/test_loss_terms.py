"""The train step's loss: hand-worked L1 / squared terms, each sample's own coefficient row, the L2 warm-up switch."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from mosvla_jax.data.batch import Batch
from mosvla_jax.data.loading import load_split
from mosvla_jax.training.state import create_train_state, learning_rate_schedule
from mosvla_jax.training.step import loss_terms, make_train_step, model_inputs
from tests.conftest import small_config


def fixed_basis(values: np.ndarray):
    """A stand-in model whose basis outputs are `values` (B, k, d_a) whatever the inputs."""
    return lambda images, tokens, mask: jnp.asarray(values)


def batch(actions: np.ndarray, dataset_id: list[int]) -> Batch:
    B = len(actions)
    return Batch(
        images=np.zeros((B, 2, 2, 3), np.uint8),
        tokens=np.zeros((B, 1), np.int32),
        token_mask=np.ones((B, 1), bool),
        actions=np.asarray(actions, np.float32),
        dataset_id=np.asarray(dataset_id, np.int32),
    )


# two samples, k = 2 basis functions, d_a = 2
BASIS = np.array([[[1.0, 0.0], [0.0, 1.0]], [[2.0, 0.0], [0.0, 2.0]]], np.float32)
TABLE = np.array([[1.0, 0.0], [0.0, 3.0]], np.float32)  # dataset 0 uses g_0, dataset 1 uses 3 * g_1


def test_l1_and_squared_terms_by_hand():
    # sample 0 (dataset 0): prediction (1, 0), target (0, 0) -> errors (1, 0)
    # sample 1 (dataset 1): prediction 3 * (0, 2) = (0, 6), target (0, 4) -> errors (0, 2)
    b = batch([[0.0, 0.0], [0.0, 4.0]], [0, 1])
    loss, metrics = loss_terms(fixed_basis(BASIS), b, TABLE, gram_weight=0.0)
    np.testing.assert_allclose(metrics["l1"], (1 + 0 + 0 + 2) / 4, rtol=1e-6)
    np.testing.assert_allclose(loss, 0.75, rtol=1e-6)
    loss_sq, metrics_sq = loss_terms(fixed_basis(BASIS), b, TABLE, gram_weight=0.0, squared_weight=1.0)
    np.testing.assert_allclose(loss_sq, (1 + 0 + 0 + 4) / 4, rtol=1e-6)  # the squared term drives the loss
    np.testing.assert_allclose(metrics_sq["l1"], 0.75, rtol=1e-6)  # ... and L1 is still what is reported


def test_each_sample_uses_its_own_datasets_row():
    b = batch([[0.0, 0.0], [0.0, 4.0]], [1, 0])  # swapped ids: predictions (0, 3) and (2, 0)
    _, metrics = loss_terms(fixed_basis(BASIS), b, TABLE, gram_weight=0.0)
    np.testing.assert_allclose(metrics["l1"], (0 + 3 + 2 + 4) / 4, rtol=1e-6)


def test_the_frozen_table_gets_no_gradient():
    """The coefficient table is fitted by LAD, not trained: the loss's gradient with respect to it is zero."""
    b = batch([[0.0, 0.0], [0.0, 4.0]], [0, 1])
    grad = jax.grad(lambda table: loss_terms(fixed_basis(BASIS), b, table, gram_weight=0.1)[0])(jnp.asarray(TABLE))
    np.testing.assert_array_equal(np.asarray(grad), np.zeros_like(TABLE))


def test_gram_term_adds_with_its_weight():
    b = batch([[0.0, 0.0], [0.0, 4.0]], [0, 1])
    # <g_i, g_j> = mean over samples: diag (1 + 4) / 2 = 2.5, off-diagonal 0 -> sum (2.5 - 1)^2 * 2 = 4.5
    loss, metrics = loss_terms(fixed_basis(BASIS), b, TABLE, gram_weight=0.1)
    np.testing.assert_allclose(metrics["gram"], 4.5, rtol=1e-6)
    np.testing.assert_allclose(loss, 0.75 + 0.45, rtol=1e-6)


@pytest.mark.slow  # compiles and runs the real train step for several steps
def test_train_step_switches_from_squared_to_l1_at_the_warmup_step(data_dir, tmp_path):
    config = small_config("mos_vla", data_dir, tmp_path)
    train_state = create_train_state(config)
    step = make_train_step(train_state.graphdef, 0.0, learning_rate_schedule(config.train), l2_warmup_steps=2)
    frames = load_split(config, ["lab_rot000_g10"], "train")[0]
    batch = jax.tree.map(jnp.asarray, frames.batch(np.arange(16)))
    coefficients = jnp.ones((1, config.model.head.num_basis)) / config.model.head.num_basis
    state = train_state.state
    squared = []
    for _ in range(3):  # optimizer steps 0 and 1 are warm-up, step 2 is not
        model, _ = nnx.merge(train_state.graphdef, jax.tree.map(jnp.copy, state))  # the step donates `state`
        basis = model(*model_inputs(batch))
        error = jnp.einsum("k,bkd->bd", coefficients[0], basis) - batch.actions
        state, metrics = step(state, batch, coefficients)
        squared.append(bool(np.isclose(metrics["loss"], jnp.mean(error**2), rtol=1e-4)))
        np.testing.assert_allclose(metrics["l1"], jnp.mean(jnp.abs(error)), rtol=1e-4)
    assert squared == [True, True, False]
