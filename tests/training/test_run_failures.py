"""Run-level failure handling: a diverged run stops with its last good checkpoint intact, skipped steps are
counted, calibration.on_restore re-fits the table on resume, and MOSVLA_* variables configure a multi-host run."""

from __future__ import annotations

import shutil

import jax
import numpy as np
import pytest

from mosvla_jax.data.loading import dataset_names
from mosvla_jax.errors import TrainingDivergedError
from mosvla_jax.policy.trained_run import load_trained_run
from mosvla_jax.training import checkpoints
from mosvla_jax.training.data_source import InMemoryData
from mosvla_jax.training.distributed import resolve_distributed
from mosvla_jax.training.loop import train
from tests.conftest import small_config

pytestmark = pytest.mark.slow  # trains and resumes runs


class NanFromStep(InMemoryData):
    """The in-memory training data, with NaN actions in the batches of `bad_steps`."""

    def __init__(self, config, bad_steps):
        super().__init__(config, dataset_names(config.data, held_out=False))
        self.bad_steps = set(bad_steps)

    def batch(self, step):
        batch = super().batch(step)
        if step in self.bad_steps:
            batch = batch.replace(actions=np.full_like(batch.actions, np.nan))
        return batch


def _config(data_dir, workdir, steps, **train_fields):
    config = small_config("mos_vla", data_dir, workdir)
    config.train.steps, config.train.log_every, config.train.checkpoint_every = steps, 1, 2
    config.calibration.every = 4
    for key, value in train_fields.items():
        config.train[key] = value
    return config


def test_a_diverged_run_stops_and_keeps_its_last_good_checkpoint(data_dir, tmp_path):
    config = _config(data_dir, tmp_path, 12, max_bad_steps_in_a_row=2, keep_checkpoints=5)
    data = NanFromStep(config, bad_steps=range(5, 12))
    with pytest.raises(TrainingDivergedError, match=r"3 steps in a row .* \(at step 7\).* \(step 6\)"):
        train(config, data=data)
    assert checkpoints.checkpoint_steps(tmp_path) == [6, 4, 2]
    run = load_trained_run(tmp_path)
    assert run.step == 6
    assert np.isfinite(run.coefficients).all()
    state = checkpoints.restore(checkpoints.make_manager(tmp_path, config.train, create=False), 6, _abstract(config))[0]
    assert all(np.isfinite(np.asarray(leaf)).all() for leaf in jax.tree.leaves(state))


def _abstract(config):
    from mosvla_jax.training.state import abstract_train_state

    return abstract_train_state(config).state


def test_skipped_steps_are_counted_and_the_run_goes_on(data_dir, tmp_path):
    config = _config(data_dir, tmp_path, 8)
    logged = {}
    summary = train(
        config,
        data=NanFromStep(config, bad_steps={2, 3, 6}),
        log_callback=lambda step, metrics: logged.setdefault(step, metrics),
    )
    assert summary["step"] == 8
    assert [logged[s]["skipped"] for s in range(1, 9)] == [0, 0, 1, 1, 0, 0, 1, 0]
    assert [logged[s]["skipped_steps_total"] for s in (2, 4, 6, 8)] == [0, 2, 2, 3]


def test_on_restore_refits_the_table_on_resume(data_dir, tmp_path):
    """Resumed from the mid-run checkpoint of step 6 (the next recalibration is due at 8): the saved table is
    the one in use, so without on_restore the run ends exactly as the uninterrupted one; with on_restore the
    table is re-fitted at step 6 and the run ends elsewhere."""
    train(_config(data_dir, tmp_path / "whole", 8))
    for name in ("kept", "refit"):
        shutil.copytree(tmp_path / "whole", tmp_path / name)
        shutil.rmtree(checkpoints.checkpoint_dir(tmp_path / name) / "8")
    assert train(_config(data_dir, tmp_path / "kept", 8))["resumed_from"] == 6
    refit_config = _config(data_dir, tmp_path / "refit", 8, allow_config_change=True)
    refit_config.calibration.on_restore = True
    assert train(refit_config)["resumed_from"] == 6
    kept, refit, whole = (load_trained_run(tmp_path / n) for n in ("kept", "refit", "whole"))
    np.testing.assert_allclose(kept.coefficients, whole.coefficients, rtol=1e-4, atol=1e-5)
    assert np.abs(refit.coefficients - whole.coefficients).max() > 1e-4


def test_mosvla_environment_variables_configure_the_processes(monkeypatch):
    config = small_config("mos_vla", "data", "run")
    assert resolve_distributed(config) == (0, "", -2)
    monkeypatch.setenv("MOSVLA_NUM_PROCESSES", "4")
    monkeypatch.setenv("MOSVLA_COORDINATOR_ADDRESS", "localhost:7777")
    monkeypatch.setenv("MOSVLA_PROCESS_ID", "3")
    assert resolve_distributed(config) == (4, "localhost:7777", 3)
    config.distributed.num_processes, config.distributed.process_id = 2, 1  # the config wins where it is set
    assert resolve_distributed(config) == (2, "localhost:7777", 1)
