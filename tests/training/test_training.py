"""Short real training runs: the loss goes down, checkpoints restore exactly, a finished run resumes as done."""

from pathlib import Path

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.util import tensor_util

from mosvla_jax.data.loading import load_split
from mosvla_jax.policy.trained_run import load_trained_run
from mosvla_jax.training import checkpoints
from mosvla_jax.training.loop import train
from mosvla_jax.training.state import create_train_state
from mosvla_jax.training.step import make_basis_fn

pytestmark = pytest.mark.slow  # trains both methods (the session fixture)


def logged_scalars(workdir: str, tag: str) -> list[float]:
    """The values of one TensorBoard scalar written by the training loop, in step order."""
    events = EventAccumulator(str(Path(workdir) / "tensorboard"), size_guidance={"tensors": 0})
    events.Reload()
    return [float(tensor_util.make_ndarray(e.tensor_proto)) for e in events.Tensors(tag)]


def test_loss_goes_down_and_is_logged(trained_runs):
    for method, run in trained_runs.items():
        loss, l1 = logged_scalars(run["workdir"], "loss"), logged_scalars(run["workdir"], "l1")
        assert len(l1) == len(loss) == run["config"].train.steps // run["config"].train.log_every
        assert loss[-1] < 0.8 * loss[0], f"{method}: loss did not go down: {loss}"
        assert l1[-1] < 0.95 * l1[0], f"{method}: L1 did not go down: {l1}"
        assert np.isfinite(run["final_metrics"]["grad_norm"])
    residuals = logged_scalars(trained_runs["mos_vla"]["workdir"], "calibration_residual/lab_rot000_g10")
    assert len(residuals) == trained_runs["mos_vla"]["config"].train.steps // 16
    assert 0 < residuals[-1] < 1


def _batch(run):
    config = run["config"]
    frames = load_split(config, ["lab_rot000_g10"], "train")[0]
    return frames.batch(np.arange(8))


def test_checkpoint_restores_identical_outputs(trained_runs):
    run = trained_runs["mos_vla"]
    config = run["config"]
    batch = _batch(run)
    restored, again = load_trained_run(run["workdir"]), load_trained_run(run["workdir"])
    assert restored.step == config.train.steps
    np.testing.assert_array_equal(np.asarray(restored.basis(batch)), np.asarray(again.basis(batch)))
    fresh = create_train_state(config)
    fresh_out = make_basis_fn(fresh.graphdef)(fresh.state, batch)
    assert not np.allclose(np.asarray(fresh_out), np.asarray(restored.basis(batch)), atol=1e-3)
    assert restored.coefficients.shape == (len(restored.datasets), config.model.head.num_basis)
    assert np.isfinite(restored.coefficients).all()
    kept = sorted(int(p.name) for p in checkpoints.checkpoint_dir(run["workdir"]).iterdir() if p.name.isdigit())
    assert kept == [40, 80]


def test_finished_run_resumes_without_training(trained_runs):
    run = trained_runs["baseline"]
    batch = _batch(run)
    before = np.asarray(load_trained_run(run["workdir"]).basis(batch))
    summary = train(run["config"])
    assert summary["step"] == summary["resumed_from"] == run["config"].train.steps
    assert summary["already_complete"]
    np.testing.assert_array_equal(before, np.asarray(load_trained_run(run["workdir"]).basis(batch)))
