"""Checkpoint retention: the last K plus every P-th step survive, and the newest sealed one until a newer is
sealed."""

import numpy as np
import pytest
from ml_collections import ConfigDict

from mosvla_jax.errors import CheckpointError
from mosvla_jax.training import checkpoints


def test_keeps_last_k_and_every_pth(tmp_path):
    saver = checkpoints.CheckpointWriter(tmp_path, ConfigDict({"keep_checkpoints": 1, "keep_every": 2}))
    for step in range(1, 6):
        saver.save(step, {"w": np.full(3, step, np.float32)}, np.zeros((2, 4)), {"step": step})
        saver.finish()
    kept = sorted(int(p.name) for p in checkpoints.checkpoint_dir(tmp_path).iterdir() if p.name.isdigit())
    assert kept == [2, 4, 5]
    assert all(checkpoints.is_sealed(tmp_path, step) for step in kept)
    state, table, meta = checkpoints.restore(saver.manager, 4, {"w": np.zeros(3, np.float32)})
    np.testing.assert_array_equal(state["w"], [4, 4, 4])
    assert table.shape == (2, 4)
    assert meta["step"] == 4


@pytest.mark.slow  # writes and restores a real orbax checkpoint
def test_a_restore_gives_back_exactly_what_was_saved(tmp_path):
    """Every array of a real train state (parameters, Adam moments, step count), the coefficient table and the
    metadata come back bit for bit, compared with the in-memory values at save time."""
    import jax

    from configs.tiny import get_config
    from mosvla_jax.training.state import abstract_train_state, create_train_state

    config = get_config()
    state = create_train_state(config).state
    table = np.random.default_rng(0).normal(size=(8, config.model.head.num_basis)).astype(np.float32)
    meta = {"step": 7, "datasets": ["a", "b"], "config": config.to_json()}
    saver = checkpoints.CheckpointWriter(tmp_path, config.train, asynchronous=False)
    saver.save(7, state, table, meta)
    saver.finish()
    assert checkpoints.is_sealed(tmp_path, 7)
    restored, restored_table, restored_meta = checkpoints.restore(saver.manager, 7, abstract_train_state(config).state)
    saved_leaves, restored_leaves = jax.tree.leaves(state), jax.tree.leaves(restored)
    assert len(saved_leaves) == len(restored_leaves) > 50
    for saved, back in zip(saved_leaves, restored_leaves, strict=True):
        assert saved.dtype == back.dtype
        np.testing.assert_array_equal(np.asarray(saved), np.asarray(back))
    np.testing.assert_array_equal(restored_table, table)
    assert restored_meta == meta
    assert jax.tree.structure(state) == jax.tree.structure(restored)


def test_the_newest_sealed_checkpoint_outlives_newer_unsealed_ones(tmp_path):
    """keep_checkpoints=1: a newer checkpoint whose run stopped before sealing it (saved, no digest) does not
    push out the sealed one; the next sealed save does."""
    settings = ConfigDict({"keep_checkpoints": 1, "keep_every": 0})
    saver = checkpoints.CheckpointWriter(tmp_path, settings, asynchronous=False)
    saver.save(1, {"w": np.ones(3, np.float32)}, np.zeros((2, 4)), {"step": 1})
    saver.finish()
    checkpoints.save(saver.manager, 2, {"w": np.ones(3, np.float32)}, np.zeros((2, 4)), {"step": 2})  # unsealed
    assert checkpoints.apply_retention(tmp_path, 1, 0) == []
    assert checkpoints.checkpoint_steps(tmp_path) == [2, 1]
    assert checkpoints.newest_sealed_step(tmp_path) == 1
    saver.save(3, {"w": np.ones(3, np.float32)}, np.zeros((2, 4)), {"step": 3})
    saver.finish()
    assert checkpoints.checkpoint_steps(tmp_path) == [3]


@pytest.mark.parametrize("where", ["state", "table", "calibration_state"])
def test_a_state_with_nan_or_inf_is_never_saved(tmp_path, where):
    saver = checkpoints.CheckpointWriter(tmp_path, ConfigDict({"keep_checkpoints": 2, "keep_every": 0}))
    state, table, extra = {"w": np.ones(3, np.float32)}, np.zeros((2, 4), np.float32), {"pairs": np.ones(2)}
    {"state": state["w"], "table": table, "calibration_state": extra["pairs"]}[where][1] = np.inf
    with pytest.raises(CheckpointError, match="NaN/inf; not saved"):
        saver.save(1, state, table, {"step": 1}, extra)
    saver.finish()
    assert checkpoints.checkpoint_steps(tmp_path) == []
