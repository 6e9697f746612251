"""Calibrate and train a tiny MoS-VLA on the real BridgeData V2 sample (shared/data), actions normalised with the
statistics of the shared pipeline, which are saved with the checkpoint."""

from __future__ import annotations

import numpy as np
import pytest

from mosvla_jax.data.world.generate import write_tokenizer
from mosvla_jax.data.world.labs import lab
from mosvla_jax.training import checkpoints
from mosvla_jax.training.loop import train
from mosvla_jax.training.state import abstract_train_state
from tests.conftest import small_config
from tests.data.test_bridge_and_statistics import BRIDGE, needs_bridge

pytestmark = pytest.mark.slow  # trains on the real Bridge sample


@needs_bridge
def test_tiny_model_trains_and_calibrates_on_real_bridge(tmp_path):
    config = small_config("mos_vla", BRIDGE, tmp_path / "run")
    write_tokenizer(tmp_path, config.data.tokenizer_vocab_size)
    config.data.tokenizer = str(tmp_path / "tokenizer.model")
    config.data.datasets = {"bridge_dataset": lab()}
    config.data.max_prompt_tokens = 160
    config.data.normalize_actions = True
    config.data.statistics_cache = str(tmp_path / "statistics")  # never write into shared/data
    config.train.steps = 24
    config.train.checkpoint_every = 24
    config.calibration.every = 8
    config.train.log_every = 4
    l1 = []
    summary = train(config, log_callback=lambda step, metrics: l1.append(metrics["l1"]))
    assert summary["step"] == 24
    assert len(l1) == 6
    assert np.mean(l1[-2:]) < l1[0]  # it learns from the real frames
    table = checkpoints.restore(
        checkpoints.make_manager(config.workdir, config.train, create=False), 24, abstract_train_state(config).state
    )[1]
    assert table.shape == (1, config.model.head.num_basis)
    assert not np.allclose(table, 1.0)
    meta = checkpoints.read_meta(config.workdir)
    stats = meta["dataset_statistics"]["bridge_dataset"]
    assert stats["num_trajectories"] == 50
    assert stats["action"]["mask"] == [True] * 6 + [False]
    assert list((tmp_path / "statistics" / "bridge_dataset").glob("dataset_statistics_*.json"))
