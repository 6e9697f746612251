"""The non-finite guard skips bad batches; a run killed with SIGKILL and restarted ends where an uninterrupted
run ends."""

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from mosvla_jax.data.loading import load_split
from mosvla_jax.policy.trained_run import load_trained_run
from mosvla_jax.training.state import create_train_state, learning_rate_schedule
from mosvla_jax.training.step import make_train_step
from tests.conftest import small_config

pytestmark = pytest.mark.slow  # runs killed and resumed

ROOT = Path(__file__).resolve().parents[2]


def _params(state):
    return [np.asarray(x) for x in jax.tree.leaves(state)]


def test_guard_skips_a_non_finite_batch(data_dir, tmp_path):
    config = small_config("mos_vla", data_dir, tmp_path)
    train_state = create_train_state(config)
    step = make_train_step(train_state.graphdef, config.train.gram_weight, learning_rate_schedule(config.train))
    frames = load_split(config, ["lab_rot000_g10"], "train")[0]
    good = jax.tree.map(jnp.asarray, frames.batch(np.arange(16)))
    bad = good.replace(actions=good.actions.at[3, 0].set(jnp.nan))
    coefficients = jnp.ones((1, config.model.head.num_basis)) / config.model.head.num_basis
    before = _params(train_state.state)
    state, metrics = step(jax.tree.map(jnp.copy, train_state.state), bad, coefficients)
    assert float(metrics["skipped"]) == 1.0
    for a, b in zip(before, _params(state), strict=True):
        np.testing.assert_array_equal(a, b)
    state, metrics = step(state, good, coefficients)
    assert float(metrics["skipped"]) == 0.0
    assert any(not np.array_equal(a, b) for a, b in zip(before, _params(state), strict=True))
    _model, optimizer = nnx.merge(train_state.graphdef, state)
    assert int(optimizer.step.value) == 1  # the skipped step did not count


def _train_command(data_dir: Path, workdir: Path) -> list[str]:
    overrides = {
        "data.data_dir": data_dir,
        "workdir": workdir,
        "train.steps": 48,
        "train.batch_size": 16,
        "train.checkpoint_every": 16,
        "train.keep_checkpoints": 5,
        "train.log_every": 16,
        "calibration.buffer_size": 64,
        "calibration.forward_batch": 64,
        "calibration.one_hot_warmup_steps": 0,
    }
    flags = [f"--config.{key}={value}" for key, value in overrides.items()]
    return [sys.executable, "train.py", "--config", "configs/tiny.py", *flags]


def test_sigkill_and_restart_ends_like_an_uninterrupted_run(data_dir, tmp_path):
    reference, killed = tmp_path / "reference", tmp_path / "killed"
    subprocess.run(_train_command(data_dir, reference), cwd=ROOT, check=True, capture_output=True, timeout=600)

    process = subprocess.Popen(
        _train_command(data_dir, killed), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.time() + 300
    while not (killed / "checkpoints" / "16").is_dir() and process.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert process.poll() is None, "the run ended before it could be killed"
    process.send_signal(signal.SIGKILL)
    process.wait()
    finished = sorted(p.name for p in (killed / "checkpoints").iterdir() if p.name.isdigit())
    assert "48" not in finished

    restart = subprocess.run(
        _train_command(data_dir, killed), cwd=ROOT, check=True, capture_output=True, text=True, timeout=600
    )
    resumed_at = int(re.search(r"resumed from \S+ at step (\d+)", restart.stdout + restart.stderr).group(1))
    assert resumed_at in (16, 32)  # from a checkpoint the killed run wrote, not from scratch
    a, b = load_trained_run(reference), load_trained_run(killed)
    assert a.step == b.step == 48
    config = small_config("mos_vla", data_dir, tmp_path)
    batch = load_split(config, ["lab_rot090_g06"], "val")[0].batch(np.arange(8))
    np.testing.assert_allclose(np.asarray(a.basis(batch)), np.asarray(b.basis(batch)), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.coefficients, b.coefficients, rtol=1e-4, atol=1e-5)
