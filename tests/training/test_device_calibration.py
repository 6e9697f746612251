"""calibration.on_device: the basis forward over every buffer and the irls solve as one jitted computation give
what the host path gives with the same solver, close to the exact (HiGHS) optimum; and a short run trains with
it."""

from __future__ import annotations

import numpy as np
import pytest

from mosvla_jax.data.loading import load_split
from mosvla_jax.data.samples import calibration_indices
from mosvla_jax.policy.trained_run import load_trained_run
from mosvla_jax.training.calibration import calibrate_table
from mosvla_jax.training.calibrators import DeviceCalibrator
from mosvla_jax.training.data_source import InMemoryData
from mosvla_jax.training.loop import train
from mosvla_jax.training.sharding import make_mesh, state_shardings
from mosvla_jax.training.state import create_train_state
from mosvla_jax.training.step import make_basis_fn
from tests.conftest import small_config

pytestmark = pytest.mark.slow  # trains with on-device calibration


def test_on_device_calibration_matches_the_host_path(data_dir, tmp_path):
    config = small_config("mos_vla", data_dir, tmp_path)
    config.calibration.solver = "irls"
    data = InMemoryData(config, ["lab_rot000_g10", "lab_rot090_g06", "lab_rot180_g10_inv"])
    state = create_train_state(config)
    mesh = make_mesh(config)
    shardings = state_shardings(state.state, mesh, config.mesh.min_shard_size)
    device = DeviceCalibrator(config, state.graphdef, shardings, mesh, data.frame_sets, data.buffers)
    coefficients, diagnostics = device.fit(state.state, None, 0, [0, 1, 2])  # first fit: no warm start
    basis_fn = make_basis_fn(state.graphdef)
    host, host_diagnostics = calibrate_table(
        lambda b: basis_fn(state.state, b),
        data.frame_sets,
        data.buffers,
        solver="irls",
        batch_size=config.calibration.forward_batch,
    )
    _, exact = calibrate_table(
        lambda b: basis_fn(state.state, b),
        data.frame_sets,
        data.buffers,
        solver="highs",
        batch_size=config.calibration.forward_batch,
    )
    np.testing.assert_allclose(diagnostics["objective"], host_diagnostics["objective"], rtol=1e-4)
    np.testing.assert_allclose(coefficients, host, rtol=1e-3, atol=1e-4)
    # an untrained basis is nearly degenerate: 5 irls iterations stop within 1% of the optimum there
    assert np.all(diagnostics["objective"] >= exact["objective"] * (1 - 1e-6))
    np.testing.assert_allclose(diagnostics["objective"], exact["objective"], rtol=1e-2)


def test_training_with_on_device_calibration(data_dir, tmp_path):
    config = small_config("mos_vla", data_dir, tmp_path)
    config.calibration.solver = "irls"
    config.calibration.on_device = True
    config.train.steps = 8
    config.calibration.every = 4
    summary = train(config)
    assert summary["step"] == 8
    assert np.isfinite(summary["final_metrics"]["loss"])
    # the saved table is the on-device LAD fit of the saved parameters: on the buffers, its L1 objective is
    # within 1% of the exact optimum (HiGHS) of each dataset (LAD minimisers need not be unique, so the
    # objective is compared, not the coefficients)
    run = load_trained_run(tmp_path)
    frames = load_split(config, run.datasets, "train")
    buffers = [calibration_indices(f, config.calibration.buffer_size, config.seed) for f in frames]
    _, exact = calibrate_table(run.basis, frames, buffers, solver="highs", batch_size=64)
    for d, (f, (indices, _)) in enumerate(zip(frames, buffers, strict=True)):
        g = np.asarray(run.basis(f.batch(indices)))
        objective = np.abs(np.einsum("k,nkd->nd", run.coefficients[d], g) - f.actions[indices]).sum()
        assert objective <= 1.01 * exact["objective"][d] + 1e-6, (d, objective, exact["objective"][d])
    assert not np.allclose(run.coefficients, 1.0)
