"""Checkpoints are never lost to a setting, a second process or a damaged file; a resumed run keeps its config.

Each behaviour of train.py / eval.py is checked through the real CLI as a subprocess: exit status 2 with one
`error:` line and no traceback for a user error, and the checkpoints left as they were.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mosvla_jax.errors import WorkdirLockedError
from mosvla_jax.file_digest import DIGEST_FILE
from mosvla_jax.policy import MoSVLAPolicy
from mosvla_jax.policy.trained_run import load_trained_run
from mosvla_jax.training import checkpoints
from mosvla_jax.training.config_changes import config_differences
from mosvla_jax.training.workdir_lock import WorkdirLock
from tests.test_cli_errors import assert_clear_error

pytestmark = pytest.mark.slow  # trains and resumes runs

ROOT = Path(__file__).resolve().parents[2]
STEPS = 8


def _overrides(data_dir: Path, workdir: Path, **changes) -> list[str]:
    settings = {
        "data.data_dir": data_dir,
        "workdir": workdir,
        "train.steps": STEPS,
        "train.batch_size": 16,
        "train.checkpoint_every": 4,
        "train.keep_checkpoints": 3,
        "train.log_every": 4,
        "calibration.every": 4,
        "calibration.buffer_size": 32,
        "calibration.forward_batch": 32,
        "calibration.one_hot_warmup_steps": 0,
        "train.l2_warmup_steps": 0,
        "train.l2_blend_steps": 0,
    }
    settings.update(changes)
    return [f"--config.{key}={value}" for key, value in settings.items()]


def train_cli(data_dir: Path, workdir: Path, **changes) -> subprocess.CompletedProcess:
    command = [sys.executable, "train.py", "--config", "configs/tiny.py", *_overrides(data_dir, workdir, **changes)]
    return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def finished_run(data_dir: Path, tmp_path_factory) -> Path:
    """A MoS-VLA run of STEPS steps trained through train.py (checkpoints at 4 and 8)."""
    workdir = tmp_path_factory.mktemp("finished") / "run"
    result = train_cli(data_dir, workdir)
    assert result.returncode == 0, result.stderr[-3000:]
    return workdir


def _copy(run: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    return copy


def _snapshot(workdir: Path) -> dict[str, bytes]:
    folder = checkpoints.checkpoint_dir(workdir)
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_keep_checkpoints_below_one_is_refused_and_nothing_is_deleted(finished_run, data_dir, tmp_path):
    run = _copy(finished_run, tmp_path)
    before = _snapshot(run)
    result = train_cli(data_dir, run, **{"train.steps": STEPS + 2, "train.keep_checkpoints": 0})
    assert_clear_error(result, "config.train.keep_checkpoints=0")
    assert _snapshot(run) == before


def test_a_finished_run_says_so_and_exits_0(finished_run, data_dir, tmp_path):
    run = _copy(finished_run, tmp_path)
    before = _snapshot(run)
    result = train_cli(data_dir, run)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "already complete" in result.stdout
    assert "nan" not in result.stdout
    assert _snapshot(run) == before


@pytest.mark.parametrize("steps", [STEPS + 4, STEPS])  # a run that trains on, and one already finished
def test_resuming_with_another_architecture_is_refused_with_the_fields(finished_run, data_dir, tmp_path, steps):
    """Named as a config change (not as checkpoints that do not restore, with advice to train from scratch),
    also for a finished run, which is restored into the new config's architecture to be reported."""
    run = _copy(finished_run, tmp_path)
    before = _snapshot(run)
    result = train_cli(
        data_dir,
        run,
        **{"train.steps": steps, "model.head.hidden": 64, "seed": 3, "train.allow_config_change": True},
    )
    assert_clear_error(result, "cannot change on resume", "model.head.hidden: 128 -> 64", "seed: 0 -> 3")
    assert "train.steps" not in result.stderr  # compatible with the flag: not listed among the refused
    assert "restores" not in result.stderr
    assert _snapshot(run) == before


def test_compatible_changes_need_the_flag_and_are_recorded(finished_run, data_dir, tmp_path):
    run = _copy(finished_run, tmp_path)
    changes = {"train.steps": STEPS + 4, "train.learning_rate": 5e-4}
    refused = train_cli(data_dir, run, **changes)
    assert_clear_error(
        refused, "train.steps: 8 -> 12", "train.learning_rate: 0.001 -> 0.0005", "allow_config_change=True"
    )
    accepted = train_cli(data_dir, run, **changes, **{"train.allow_config_change": True})
    assert accepted.returncode == 0, accepted.stderr[-3000:]
    assert f"resumed from {checkpoints.checkpoint_dir(run)} at step {STEPS}" in accepted.stdout + accepted.stderr
    meta = checkpoints.read_meta(run)
    assert meta["step"] == STEPS + 4
    assert meta["config_history"] == [
        {"step": STEPS, "changes": {"train.learning_rate": [1e-3, 5e-4], "train.steps": [STEPS, STEPS + 4]}}
    ]


def test_a_second_training_process_on_a_workdir_is_refused(data_dir, tmp_path):
    workdir = tmp_path / "run"
    first = subprocess.Popen(
        [
            sys.executable,
            "train.py",
            "--config",
            "configs/tiny.py",
            *_overrides(data_dir, workdir, **{"train.steps": 100_000}),
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        lock_file, deadline = workdir / ".train-lock.0", time.time() + 300
        while not (lock_file.is_file() and lock_file.read_text()) and time.time() < deadline:
            assert first.poll() is None, "the first run ended early"
            time.sleep(0.1)
        second = train_cli(data_dir, workdir, **{"seed": 1})
        assert_clear_error(second, "is in use by a training run", f"pid {first.pid}")
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()


def test_a_lock_left_by_a_killed_process_is_taken_over(tmp_path):
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; "
            "from mosvla_jax.training.workdir_lock import WorkdirLock; "
            f"lock = WorkdirLock({str(tmp_path)!r}).acquire(); print('held', flush=True); "
            "time.sleep(600)",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(WorkdirLockedError, match=f"pid {holder.pid}"):
        WorkdirLock(tmp_path).acquire()
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    lock = WorkdirLock(tmp_path).acquire()
    try:
        assert lock.previous_holder is not None
        assert lock.previous_holder["pid"] == holder.pid
        with pytest.raises(WorkdirLockedError):
            WorkdirLock(tmp_path).acquire()  # held again, by this process now
    finally:
        lock.release()
    WorkdirLock(tmp_path).acquire().release()  # released: free for the next run, with no stale holder
    assert WorkdirLock(tmp_path).acquire().previous_holder is None


def _damage(workdir: Path, step: int, how: str = "removed") -> None:
    """Remove the state's array folder of checkpoint `step`, or flip 16 bytes in the middle of its largest array
    file (which orbax alone restores without an error, as other numbers)."""
    arrays = checkpoints.checkpoint_dir(workdir) / str(step) / "state" / "ocdbt.process_0"
    if how == "removed":
        shutil.rmtree(arrays)
        return
    largest = max((arrays / "d").iterdir(), key=lambda p: p.stat().st_size)
    data = bytearray(largest.read_bytes())
    for i in range(len(data) // 2, len(data) // 2 + 16):
        data[i] ^= 0xFF
    largest.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["removed", "flipped"])
def test_eval_falls_back_to_the_newest_checkpoint_that_restores(finished_run, tmp_path, capsys, how):
    run = _copy(finished_run, tmp_path)
    _damage(run, STEPS, how)
    restored = MoSVLAPolicy.load(run).run
    assert restored.step == STEPS // 2
    warning = capsys.readouterr().err
    assert f"checkpoint step {STEPS} in" in warning
    assert "does not restore" in warning
    if how == "flipped":
        assert "changed after it was written" in warning
    manager = checkpoints.make_manager(run, restored.config.train, create=False)
    from mosvla_jax.training.state import abstract_train_state

    _, table, _ = checkpoints.restore(manager, STEPS // 2, abstract_train_state(restored.config).state)
    np.testing.assert_array_equal(restored.coefficients, table)


@pytest.mark.parametrize("sealed", [True, False])
def test_eval_past_a_flipped_checkpoint_warns_once_and_no_traceback(finished_run, tmp_path, sealed):
    """The issue's case: eval.py past a checkpoint with 16 flipped bytes printed the right warning, then 118
    "Exception ignored" tracebacks. Through the real CLI, for a sealed checkpoint (its digest finds the flip
    before orbax reads anything, and eval falls back to the older checkpoint with one warning) and for one without
    a digest (an older run's: one warning that it is not verified), eval evaluates and prints no traceback."""
    run = _copy(finished_run, tmp_path)
    _damage(run, STEPS, "flipped")
    if not sealed:
        (checkpoints.checkpoint_dir(run) / str(STEPS) / DIGEST_FILE).unlink()
    name = next(iter(load_trained_run(finished_run).config.data.datasets))
    command = [sys.executable, "eval.py", f"--workdirs={run}", f"--datasets={name}", "--calibration=samples"]
    result = subprocess.run(
        [*command, f"--output_dir={tmp_path / 'eval'}"], cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    assert "Exception ignored" not in result.stderr, result.stderr[-3000:]
    if sealed:
        assert result.stderr.count(f"checkpoint step {STEPS} in") == 1, result.stderr[-3000:]
        assert "does not restore" in result.stderr, result.stderr[-3000:]
    else:
        # Without a digest nothing can tell the flip apart from other numbers unless it lands on an exponent and
        # makes a NaN: where in the array file the 16 bytes fall depends on how orbax packed it, so the restore
        # either finds the NaN and falls back (CI saw that) or evaluates the changed numbers (seen here). Either
        # way: the one "has no digest" line, at most one fallback line, no traceback.
        assert result.stderr.count("has no digest") == 1, result.stderr[-3000:]
        assert result.stderr.count("does not restore") <= 1, result.stderr[-3000:]
    assert (tmp_path / "eval" / "results.csv").is_file()


@pytest.mark.parametrize("how", ["removed", "flipped"])
def test_resume_skips_a_damaged_checkpoint_and_ends_like_the_uninterrupted_run(finished_run, data_dir, tmp_path, how):
    run = _copy(finished_run, tmp_path)
    _damage(run, STEPS, how)
    result = train_cli(data_dir, run)
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"checkpoint step {STEPS}" in result.stderr
    assert "does not restore" in result.stderr
    assert f"at step {STEPS // 2}" in result.stdout + result.stderr
    assert (run / checkpoints.DAMAGED_DIR / str(STEPS) / "meta").is_dir()  # kept aside for inspection
    again, original = load_trained_run(run), load_trained_run(finished_run)
    assert again.step == original.step == STEPS
    np.testing.assert_allclose(again.coefficients, original.coefficients, rtol=1e-4, atol=1e-5)


def test_no_restorable_checkpoint_is_one_clear_error(finished_run, data_dir, tmp_path):
    run = _copy(finished_run, tmp_path)
    for step in checkpoints.checkpoint_steps(run):
        _damage(run, step)
    result = train_cli(data_dir, run)
    assert_clear_error(result, "restores", f"step {STEPS}:", f"step {STEPS // 2}:")


def test_a_failed_asynchronous_save_stops_the_run(data_dir, tmp_path):
    """The background part of the step-16 save fails (as on a full disk: orbax's final rename raises): the run
    stops with one line as soon as that is known, before the next save (step 24) and the end (step 40); the
    step-8 checkpoint stays intact."""
    workdir = tmp_path / "run"
    command = [sys.executable, "-c", _SAVE_FAILS, str(data_dir), str(workdir)]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert_clear_error(result, "saving a checkpoint to", "No space left on device", "training stopped")
    steps = [int(line.split()[2]) for line in result.stdout.splitlines() if line.startswith("at step ")]
    assert 16 <= max(steps) < 24, steps
    assert checkpoints.checkpoint_steps(workdir) == [8]


# train() through the CLI wrapper, with orbax's commit of the step-16 checkpoint made to fail in its thread
_SAVE_FAILS = """
import sys
from pathlib import Path
from orbax.checkpoint._src.path import atomicity
from mosvla_jax.cli import run_main
from mosvla_jax.training.loop import train
from tests.conftest import small_config

commit = atomicity.AtomicRenameTemporaryPath.finalize

async def full_disk(self, *args, **kwargs):
    if self._final_path.name == "16":
        raise OSError(28, "No space left on device")
    return await commit(self, *args, **kwargs)

atomicity.AtomicRenameTemporaryPath.finalize = full_disk
config = small_config("mos_vla", Path(sys.argv[1]), Path(sys.argv[2]))
config.train.steps, config.train.checkpoint_every, config.train.log_every = 40, 8, 1
config.train.keep_checkpoints = 5
run_main(lambda argv: train(config, log_callback=lambda step, _: print(f"at step {step}", flush=True)))([])
"""


def test_config_differences_ignore_where_the_run_lives():
    from configs.tiny import get_config

    stored, moved = get_config(), get_config()
    moved.workdir, moved.distributed.process_id = "elsewhere", 3
    assert config_differences(stored.to_json(), moved) == {}
    moved.train.steps = 7
    assert config_differences(stored.to_json(), moved) == {"train.steps": (stored.train.steps, 7)}
    assert json.loads(stored.to_json())["train"]["steps"] == stored.train.steps


def test_a_resumed_run_trains_only_the_steps_after_its_checkpoint(data_dir, tmp_path):
    """Resume evidence, not end states only: the second call restores step 6 and runs steps 7-9 alone (a loop
    that retrained from step 0 would log 9 steps); its end equals an uninterrupted 9-step run's."""
    from mosvla_jax.training.loop import train
    from tests.conftest import small_config

    def config(workdir: Path, steps: int):
        c = small_config("mos_vla", data_dir, workdir)
        c.train.steps, c.train.log_every, c.train.checkpoint_every, c.calibration.every = steps, 1, 3, 3
        c.train.allow_config_change = True
        return c

    first = train(config(tmp_path / "split", 6))
    assert first["resumed_from"] is None
    assert first["step"] == 6
    logged: list[int] = []
    second = train(config(tmp_path / "split", 9), log_callback=lambda step, _: logged.append(step))
    assert second["resumed_from"] == 6
    assert logged == [7, 8, 9]
    whole = train(config(tmp_path / "whole", 9))
    a, b = load_trained_run(tmp_path / "split"), load_trained_run(tmp_path / "whole")
    np.testing.assert_allclose(a.coefficients, b.coefficients, rtol=1e-4, atol=1e-5)
    assert whole["step"] == 9
