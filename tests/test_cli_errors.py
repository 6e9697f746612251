"""Bad input to the CLIs gives one clear line (exit status 2), not a traceback from deep inside."""

import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytestmark = pytest.mark.slow  # each case runs a CLI in a subprocess

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def assert_clear_error(result: subprocess.CompletedProcess, *needles: str) -> None:
    assert result.returncode == 2, result.stderr[-2000:]
    assert "Traceback" not in result.stderr, result.stderr[-2000:]
    for needle in needles:
        assert needle in result.stderr, result.stderr[-2000:]


def test_missing_data_dir_says_how_to_generate(tmp_path):
    result = run_cli(
        "train.py",
        "--config",
        "configs/tiny.py",
        f"--config.data.data_dir={tmp_path / 'nothing'}",
        f"--config.workdir={tmp_path / 'run'}",
    )
    assert_clear_error(result, "missing or empty", "make data")
    assert not (tmp_path / "run" / "checkpoints").exists() or not any((tmp_path / "run" / "checkpoints").iterdir())


def test_unknown_config_key_names_it():
    result = run_cli("train.py", "--config", "configs/tiny.py", "--config.train.stepz=3")
    assert_clear_error(result, "unknown config key", "train.stepz", "steps")


def test_unknown_config_key_after_a_valid_one_names_the_unknown_one():
    """absl itself blames the first --config.* override; the error must name the one the config lacks."""
    result = run_cli("train.py", "--config", "configs/tiny.py", "--config.train.steps=3", "--config.data.augmnet=False")
    assert_clear_error(result, "unknown config key", "data.augmnet", "data.augment")
    assert "train.steps" not in result.stderr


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


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("--config.model.head.num_basis=0", "config.model.head.num_basis=0"),
        ("--config.data.source=bogus", "config.data.source='bogus'"),
        ("--config.train.steps=0", "config.train.steps=0"),
    ],
)
def test_a_bad_value_is_refused_before_anything_is_written(tmp_path, override, needle):
    result = run_cli(
        "train.py",
        "--config",
        "configs/tiny.py",
        override,
        f"--config.workdir={tmp_path / 'run'}",
        f"--config.data.data_dir={tmp_path / 'no_data'}",
    )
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


def test_generator_and_param_count_refuse_bad_values(tmp_path):
    result = run_cli(
        "-m",
        "mosvla_jax.data.world.generate",
        "--config.data.generator.train_episodes=-1",
        f"--data_dir={tmp_path / 'data'}",
    )
    assert_clear_error(result, "config.data.generator.train_episodes=-1")
    assert not (tmp_path / "data").exists()
    result = run_cli("-m", "mosvla_jax.models.param_count", "--config.model.llm.heads=3")
    assert_clear_error(result, "config.model.llm.heads=3")


RUN_FIELDS = (
    "train.steps",
    "train.batch_size",
    "calibration.every",
    "calibration.buffer_size",
    "train.log_every",
    "train.checkpoint_every",
    "model.head.num_basis",
    "calibration.forward_batch",
    "train.keep_checkpoints",
    "mesh.data",
    "calibration.one_hot_warmup_steps",
    "train.warmup_steps",
)


@settings(max_examples=4, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(field=st.sampled_from(RUN_FIELDS), value=st.one_of(st.integers(-2, 3), st.sampled_from(["x", "1.5", "-0"])))
def test_garbage_in_a_field_is_exit_2_or_a_run_never_a_traceback(data_dir, tmp_path_factory, field, value):
    """The real CLI on the test data, 2 steps: a value is refused with one line (exit 2) or the run trains."""
    workdir = tmp_path_factory.mktemp("garbage") / "run"
    base = {
        "train.steps": 2,
        "train.batch_size": 8,
        "calibration.buffer_size": 16,
        "calibration.forward_batch": 16,
        "calibration.one_hot_warmup_steps": 0,
        "train.log_every": 1,
    }
    flags = [f"--config.{k}={v}" for k, v in {**base, field: value}.items()]
    result = run_cli(
        "train.py",
        "--config",
        "configs/tiny.py",
        f"--config.data.data_dir={data_dir}",
        f"--config.workdir={workdir}",
        *flags,
    )
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    assert result.returncode in (0, 2), result.stderr[-3000:]
    if result.returncode == 2:
        assert result.stderr.strip().splitlines()[-1].startswith("error:")
    else:
        assert "trained mos_vla" in result.stdout or "already complete" in result.stdout


def test_a_batch_too_large_for_memory_is_refused_before_any_data(tmp_path):
    """The batch is checked against the machine's memory right after start-up, before the data is opened (the data
    directory here does not even exist) or the workdir written."""
    result = run_cli(
        "train.py",
        "--config",
        "configs/tiny.py",
        "--config.train.batch_size=100000000",
        f"--config.workdir={tmp_path / 'run'}",
        f"--config.data.data_dir={tmp_path / 'no_data'}",
    )
    assert_clear_error(result, "config.train.batch_size=100000000", "cannot fit in memory", "GiB", "smaller value")
    assert not (tmp_path / "run").exists()


def test_no_shipped_config_is_refused_by_the_batch_memory_check():
    """The check is a lower bound: the configs of configs/ fit in 4 GiB even with the activations in host memory;
    a batch over the memory is refused with the largest batch that the estimate allows."""
    import importlib

    from mosvla_jax.errors import InvalidInputError
    from mosvla_jax.training.config_checks import batch_bytes_per_sample, check_batch_memory

    for module in sorted(p.stem for p in (ROOT / "configs").glob("*.py") if p.stem not in ("__init__", "common")):
        for method in ("mos_vla", "baseline"):
            config = importlib.import_module(f"configs.{module}").get_config(method)
            check_batch_memory(config, host_memory=4 * 1024**3, devices_share_host_memory=True)
    config = importlib.import_module("configs.tiny").get_config()
    config.train.batch_size = 4096
    host, device = batch_bytes_per_sample(config)
    memory = 4096 * host  # the images of the batch, and not a byte more
    check_batch_memory(config, host_memory=memory, devices_share_host_memory=False)  # accelerators: images only
    fits = memory // (host + device)
    with pytest.raises(InvalidInputError, match=rf"config.train.batch_size=4096 .* at most about {fits}$"):
        check_batch_memory(config, host_memory=memory, devices_share_host_memory=True)


def test_a_damaged_features_json_is_one_error_line_naming_it(data_dir, tmp_path):
    """train.py on a copy of the test data whose features.json is garbage: one line naming the file."""
    import shutil

    copy = tmp_path / "data"
    shutil.copytree(data_dir, copy)
    features = next(copy.glob("lab_rot000_g10/*/features.json"))
    features.write_bytes(b"\x00 garbage")
    result = run_cli(
        "train.py",
        "--config",
        "configs/tiny.py",
        f"--config.data.data_dir={copy}",
        f"--config.workdir={tmp_path / 'run'}",
    )
    assert_clear_error(result, str(features), "regenerate the dataset")
