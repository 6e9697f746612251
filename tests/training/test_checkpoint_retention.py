"""Checkpoint retention: the last K plus every P-th step survive."""

import numpy as np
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
    assert table.shape == (2, 4) and meta["step"] == 4
