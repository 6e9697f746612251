"""A small robosuite dataset and config, shared by the robosuite tests (skipped without the sim extra)."""

from __future__ import annotations

from pathlib import Path

import pytest
from ml_collections import ConfigDict

from configs.robosuite import get_config
from mosvla_jax.sim.robosuite.settings import default_settings

SMALL_SETTINGS = ("rs_rot000_g10", "rs_rot090_g10_inv", "heldout_rot45")


def small_robosuite_config(method: str, data_dir: Path, workdir: Path) -> ConfigDict:
    """configs/robosuite.py shrunk for tests: three settings, both tasks, a few episodes, a short training."""
    config = get_config(method)
    everything = default_settings()
    config.data.datasets = ConfigDict({name: everything[name] for name in SMALL_SETTINGS})
    config.data.data_dir = str(data_dir)
    config.data.generator.train_episodes = 2
    config.data.generator.val_episodes = 2
    config.data.generator.workers = 1
    config.workdir = str(workdir)
    config.train.steps = 12
    config.train.batch_size = 16
    config.train.log_every = 6
    config.train.checkpoint_every = 12
    config.train.l2_warmup_steps = 0
    config.train.l2_blend_steps = 0
    config.calibration.one_hot_warmup_steps = 4 if method == "mos_vla" else 0
    config.calibration.every = 4
    config.calibration.buffer_size = 32
    config.calibration.forward_batch = 32
    config.eval.batch_size = 32
    config.eval.closed_loop_episodes = 2
    config.eval.closed_loop_max_steps = 4
    return config


def require_robosuite() -> None:
    """Skip the calling test, with the reason, when robosuite cannot be imported."""
    from mosvla_jax.errors import SimulatorNotInstalledError
    from mosvla_jax.sim.robosuite.install import import_robosuite

    try:
        import_robosuite()
    except SimulatorNotInstalledError as error:
        pytest.skip(f"robosuite is not installed: {error}")


@pytest.fixture(scope="module")
def robosuite_data(tmp_path_factory) -> Path:
    """The three small settings written once per module."""
    require_robosuite()
    from mosvla_jax.sim.robosuite.generate import generate_robosuite_datasets

    root = tmp_path_factory.mktemp("robosuite_data")
    generate_robosuite_datasets(small_robosuite_config("mos_vla", root, root).data)
    return root
