"""Warm-up tables of the training loop: calibration.one_hot_warmup_steps trains with the identity table (lab d uses
basis function d), then the loop switches to LAD calibration; calibration.warmup_dim_weights_steps weighs the
action dimensions of the fit. Each run is replayed step by step outside the loop."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mosvla_jax.data.loading import dataset_names
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.training.calibration import calibrate_table
from mosvla_jax.training.data_source import InMemoryData
from mosvla_jax.training.loop import train
from mosvla_jax.training.state import create_train_state, learning_rate_schedule
from mosvla_jax.training.step import make_basis_fn, make_train_step
from tests.conftest import small_config

pytestmark = pytest.mark.slow  # trains several short runs

STEPS = 4


def _config(data_dir, workdir):
    config = small_config("mos_vla", data_dir, workdir)
    config.train.steps = STEPS
    config.train.log_every = 1
    config.train.checkpoint_every = 1000
    return config


def _replay(config, tables) -> list[float]:
    """The L1 of each step when step s trains with tables(s, state, data) (D, k), as the loop should."""
    names = dataset_names(config.data, held_out=False)
    data = InMemoryData(config, names)
    train_state = create_train_state(config)
    step_fn = make_train_step(train_state.graphdef, config.train.gram_weight, learning_rate_schedule(config.train))
    basis_fn = make_basis_fn(train_state.graphdef)
    state, l1 = train_state.state, []
    for s in range(STEPS):
        table = tables(s, partial(basis_fn, state), data)
        state, metrics = step_fn(state, jax.tree.map(jnp.asarray, data.batch(s)), jnp.asarray(table))
        l1.append(float(metrics["l1"]))
    return l1


def _lad(config, basis, data, weights=None):
    return calibrate_table(
        basis,
        data.frame_sets,
        data.buffers,
        solver=config.calibration.solver,
        batch_size=config.calibration.forward_batch,
        dim_weights=weights,
    )[0]


def test_one_hot_warmup_uses_the_identity_table_then_lad(data_dir, tmp_path):
    config = _config(data_dir, tmp_path)
    config.calibration.one_hot_warmup_steps = 2
    logged = []
    train(config, log_callback=lambda step, metrics: logged.append(metrics["l1"]))
    fitted = {}

    def tables(s, basis, data):
        if s < 2:
            return np.eye(len(data.names), config.model.head.num_basis, dtype=np.float32)
        fitted.setdefault("table", _lad(config, basis, data))  # fitted at step 2, kept (every = 16)
        return fitted["table"]

    np.testing.assert_allclose(logged, _replay(config, tables), rtol=1e-4)
    uniform = _replay(config, lambda s, basis, data: np.ones((len(data.names), 16), np.float32))
    assert not np.allclose(logged[:2], uniform[:2], rtol=1e-3)  # the identity table is not the ones table


def test_weighted_fit_warmup_then_the_plain_fit(data_dir, tmp_path):
    config = _config(data_dir, tmp_path)
    config.calibration.every = 2
    config.calibration.warmup_dim_weights_steps = 2
    weights = (1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    config.calibration.warmup_dim_weights = weights
    logged = []
    train(config, log_callback=lambda step, metrics: logged.append(metrics["l1"]))
    fitted = {}

    def tables(s, basis, data):
        if s % 2 == 0:  # step 0 weighted, step 2 plain
            fitted["table"] = _lad(config, basis, data, np.asarray(weights) if s < 2 else None)
        return fitted["table"]

    np.testing.assert_allclose(logged, _replay(config, tables), rtol=1e-4)


def test_weights_of_the_wrong_length_are_refused(data_dir, tmp_path):
    config = _config(data_dir, tmp_path)
    config.calibration.warmup_dim_weights_steps = 2
    config.calibration.warmup_dim_weights = (1.0, 1.0)
    with pytest.raises(InvalidInputError, match=r"warmup_dim_weights=\(1.0, 1.0\) is not valid: it must be 7 finite"):
        train(config)
