"""Training from the streaming pipeline (config.data.source = "stream"): it trains, and a run stopped and
resumed starts the stream at its step to end with the same parameters as an uninterrupted one."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx

from mosvla_jax.training import checkpoints
from mosvla_jax.training.loop import train
from mosvla_jax.training.state import abstract_train_state
from tests.conftest import small_config

pytestmark = pytest.mark.slow  # trains from the streaming pipeline


def _stream_config(data_dir, workdir, steps: int):
    config = small_config("mos_vla", data_dir, workdir)
    config.data.source = "stream"
    config.data.shuffle_buffer = 256
    config.data.statistics_cache = str(workdir.parent / "statistics")
    config.train.steps = steps
    config.train.checkpoint_every = 4
    config.calibration.every = 4
    config.calibration.buffer_size = 64
    config.calibration.forward_batch = 64
    return config


def _params(workdir) -> list[np.ndarray]:
    manager = checkpoints.make_manager(workdir, _stream_config(workdir, workdir, 1).train, create=False)
    abstract = abstract_train_state(_stream_config(workdir, workdir, 1))
    state, table, _ = checkpoints.restore(manager, manager.latest_step(), abstract.state)
    model, _ = nnx.merge(abstract.graphdef, state)
    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model, nnx.Param))] + [table]


def test_stream_training_resumes_exactly(data_dir, tmp_path):
    whole = train(_stream_config(data_dir, tmp_path / "whole", 12))
    assert whole["step"] == 12
    assert np.isfinite(whole["final_metrics"]["loss"])
    # stop at a recalibration step: a run that finishes re-fits its table at the end, as the resumed one then does
    train(_stream_config(data_dir, tmp_path / "split", 8))
    longer = _stream_config(data_dir, tmp_path / "split", 12)
    longer.train.allow_config_change = True  # more steps than the checkpoint's run asked for
    resumed = train(longer)
    assert resumed["step"] == 12
    assert resumed["resumed_from"] == 8
    assert not resumed["already_complete"]
    for a, b in zip(_params(tmp_path / "whole"), _params(tmp_path / "split"), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
