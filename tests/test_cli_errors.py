"""Bad input to the CLIs gives one clear line (exit status 2), not a traceback from deep inside."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def assert_clear_error(result: subprocess.CompletedProcess, *needles: str) -> None:
    assert result.returncode == 2, result.stderr[-2000:]
    assert "Traceback" not in result.stderr, result.stderr[-2000:]
    for needle in needles:
        assert needle in result.stderr, result.stderr[-2000:]


def test_missing_data_dir_says_how_to_generate(tmp_path):
    result = run_cli("train.py", "--config", "configs/tiny.py", f"--config.data.data_dir={tmp_path / 'nothing'}",
                     f"--config.workdir={tmp_path / 'run'}")
    assert_clear_error(result, "missing or empty", "make data")
    assert not (tmp_path / "run" / "checkpoints").exists() or not any((tmp_path / "run" / "checkpoints").iterdir())


def test_unknown_config_key_names_it():
    result = run_cli("train.py", "--config", "configs/tiny.py", "--config.train.stepz=3")
    assert_clear_error(result, "unknown config key", "train.stepz", "steps")


def test_checkpoint_dir_without_checkpoint(tmp_path):
    result = run_cli("eval.py", f"--workdirs={tmp_path}")
    assert_clear_error(result, "no checkpoint in")


@pytest.mark.usefixtures("trained_runs")
def test_unknown_dataset_lists_known_ones(trained_runs):
    result = run_cli("eval.py", f"--workdirs={trained_runs['mos_vla']['workdir']}", "--datasets=lab_on_mars")
    assert_clear_error(result, "lab_on_mars", "heldout_rot45", "lab_rot000_g10")


def test_missing_config_file_is_named():
    result = run_cli("train.py", "--config", "configs/no_such_config.py")
    assert_clear_error(result, "cannot load the config file", "configs/no_such_config.py")


@pytest.mark.parametrize("override,needle", [
    ("--config.model.head.num_basis=0", "config.model.head.num_basis=0"),
    ("--config.data.source=bogus", "config.data.source='bogus'"),
    ("--config.train.steps=0", "config.train.steps=0"),
])
def test_a_bad_value_is_refused_before_anything_is_written(tmp_path, override, needle):
    result = run_cli("train.py", "--config", "configs/tiny.py", override, f"--config.workdir={tmp_path / 'run'}",
                     f"--config.data.data_dir={tmp_path / 'no_data'}")
    assert_clear_error(result, needle)
    assert not (tmp_path / "run").exists()


def test_a_workdir_that_is_a_file_or_unwritable_is_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    result = run_cli("train.py", "--config", "configs/tiny.py", f"--config.workdir={tmp_path / 'file'}")
    assert_clear_error(result, "is a file, not a directory")
    # /sys refuses new folders even to root (permissions alone would not stop a test running as root)
    result = run_cli("train.py", "--config", "configs/tiny.py", "--config.workdir=/sys/mosvla_jax_test_run")
    assert_clear_error(result, "cannot be written")


def test_closed_loop_without_demonstrations_is_refused(tmp_path):
    result = run_cli("eval.py", f"--workdirs={tmp_path}", "--calibration=samples", "--closed_loop")
    assert_clear_error(result, "closed loop acts with one-shot coefficients")
