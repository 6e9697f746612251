"""Training with the cheaper calibration schemes: the "recent" pairs are the training forwards' own outputs,
they travel in the checkpoints, and a run resumed from a periodic checkpoint (as after a crash) ends exactly
like the uninterrupted one, staggered groups included."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mosvla_jax.data.loading import load_split
from mosvla_jax.policy.trained_run import load_trained_run
from mosvla_jax.training import checkpoints
from mosvla_jax.training.loop import train
from mosvla_jax.training.recent_pairs import STATE_KEYS
from mosvla_jax.training.state import abstract_train_state
from tests.conftest import small_config

pytestmark = pytest.mark.slow  # three short training runs

STEPS, SAVE_AT = 36, 18


def _config(data_dir: Path, workdir: Path):
    config = small_config("mos_vla", data_dir, workdir)
    config.train.steps, config.train.checkpoint_every, config.train.keep_checkpoints = STEPS, SAVE_AT, 5
    config.calibration.samples, config.calibration.stagger = "recent", 2
    config.calibration.every, config.calibration.max_age = 6, 12
    config.calibration.buffer_size, config.calibration.forward_batch = 32, 32
    return config


def _calibration_state(workdir: Path, step: int) -> dict[str, np.ndarray]:
    config = checkpoints.config_from_meta(checkpoints.read_meta(workdir, step))
    manager = checkpoints.make_manager(workdir, config.train, create=False)
    return checkpoints.restore_with_calibration_state(manager, step, abstract_train_state(config).state)[3]


def test_a_run_resumed_from_a_periodic_checkpoint_ends_like_the_uninterrupted_one(data_dir, tmp_path):
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    train(_config(data_dir, whole))
    saved = _calibration_state(whole, SAVE_AT)
    assert set(saved) == set(STATE_KEYS)
    assert saved["recent_steps"].max() == SAVE_AT - 1  # the pairs of every step before the save
    assert (saved["recent_steps"] >= 0).sum() == min(SAVE_AT * 32, 8 * 32)  # batch 32, rings of 32 for 8 datasets

    shutil.copytree(whole / "checkpoints" / str(SAVE_AT), resumed / "checkpoints" / str(SAVE_AT))
    summary = train(_config(data_dir, resumed))
    assert summary["resumed_from"] == SAVE_AT
    a, b = load_trained_run(whole), load_trained_run(resumed)
    np.testing.assert_array_equal(a.coefficients, b.coefficients)
    for key, value in _calibration_state(whole, STEPS).items():
        np.testing.assert_array_equal(value, _calibration_state(resumed, STEPS)[key], err_msg=key)
    batch = load_split(small_config("mos_vla", data_dir, tmp_path), ["lab_rot090_g06"], "val")[0].batch(np.arange(8))
    np.testing.assert_array_equal(np.asarray(a.basis(batch)), np.asarray(b.basis(batch)))


def test_the_recent_pairs_are_the_basis_of_the_frames_they_were_computed_on(data_dir, tmp_path):
    """Each pair, against the saved parameters' basis on the frame it came from: with a learning rate of
    1e-12 the parameters barely move, so every step's pairs are the final basis's outputs (to float rounding)."""
    config = _config(data_dir, tmp_path)
    config.train.steps, config.train.learning_rate = 8, 1e-12
    config.data.augment = False  # the pairs' frames can then be forwarded again exactly
    train(config)
    state = _calibration_state(tmp_path, 8)
    run = load_trained_run(tmp_path)
    names = run.datasets
    frames = load_split(config, names, "train")
    for d in (0, 3):
        fresh = state["recent_steps"][d] >= 0
        targets = state["recent_actions"][d][fresh]
        basis = state["recent_basis"][d][fresh]
        # each pair's action is a training frame of dataset d; the basis beside it is that frame's output
        for g, y in list(zip(basis, targets, strict=True))[:4]:
            matches = np.flatnonzero(np.all(np.isclose(frames[d].actions, y, atol=1e-7), axis=1))
            assert len(matches) > 0
            outputs = np.asarray(run.basis(frames[d].batch(matches, d)))
            assert np.min(np.abs(outputs - g).max(axis=(1, 2))) < 1e-4
