"""Checkpoint retention: the last K plus every P-th step survive."""

import numpy as np
import pytest
from ml_collections import ConfigDict

from mosvla_jax.training import checkpoints


def test_keeps_last_k_and_every_pth(tmp_path):
    manager = checkpoints.make_manager(tmp_path, ConfigDict({"keep_checkpoints": 1, "keep_every": 2}))
    for step in range(1, 6):
        checkpoints.save(manager, step, {"w": np.full(3, step, np.float32)}, np.zeros((2, 4)), {"step": step})
    manager.wait_until_finished()
    kept = sorted(int(p.name) for p in checkpoints.checkpoint_dir(tmp_path).iterdir() if p.name.isdigit())
    assert kept == [2, 4, 5]
    state, table, meta = checkpoints.restore(manager, 4, {"w": np.zeros(3, np.float32)})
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
    manager = checkpoints.make_manager(tmp_path, config.train, asynchronous=False)
    checkpoints.save(manager, 7, state, table, meta)
    restored, restored_table, restored_meta = checkpoints.restore(manager, 7, abstract_train_state(config).state)
    saved_leaves, restored_leaves = jax.tree.leaves(state), jax.tree.leaves(restored)
    assert len(saved_leaves) == len(restored_leaves) > 50
    for saved, back in zip(saved_leaves, restored_leaves, strict=True):
        assert saved.dtype == back.dtype
        np.testing.assert_array_equal(np.asarray(saved), np.asarray(back))
    np.testing.assert_array_equal(restored_table, table)
    assert restored_meta == meta
    assert jax.tree.structure(state) == jax.tree.structure(restored)
