"""The launchers of scripts/ (one GPU host, a SLURM job, a TPU pod slice) start their processes through the one
per-process launcher, scripts/launch_process.sh; their CPU dry run (MOSVLA_LAUNCH_LOCAL_PROCESSES=N) starts N
local processes of it that join one jax.distributed run. Checked here: every script parses, the fan-out gives
each process its id, the shared coordinator and the train.py flags, a failing process fails the launch, and a
dry run of two processes trains the tiny config to its last checkpoint."""

from __future__ import annotations

import os
import re
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mosvla_jax.training import checkpoints

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "scripts"
SHARED = SCRIPTS / "launch_process.sh"
HOST_KINDS = ("train_gpu_host.sh", "train_slurm.sbatch", "train_tpu_pod.sh")

# Stands in for python: prints what a process was started with (the -c call that picks the free port goes to the
# real interpreter); process 1 exits with FAKE_FAIL when it is set, and every process sleeps FAKE_SLEEP seconds.
FAKE_PYTHON = """#!/usr/bin/env bash
if [[ "$1" == -c ]]; then exec "{python}" "$@"; fi
echo "PROCESS id=$MOSVLA_PROCESS_ID count=$MOSVLA_NUM_PROCESSES address=$MOSVLA_COORDINATOR_ADDRESS \
platforms=$JAX_PLATFORMS args=$*"
if [[ "$MOSVLA_PROCESS_ID" == 1 && -n "${{FAKE_FAIL:-}}" ]]; then exit "$FAKE_FAIL"; fi
exec sleep "${{FAKE_SLEEP:-0}}"
"""


def _launch(script: str, args: list[str], env: dict[str, str], timeout: float) -> subprocess.CompletedProcess:
    """Run scripts/<script> with bash from the repository root, the environment extended by `env`."""
    return subprocess.run(
        ["bash", str(SCRIPTS / script), *args],
        cwd=REPO,
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture
def fake_python(tmp_path: Path) -> Path:
    """An executable that stands in for the interpreter (FAKE_PYTHON)."""
    path = tmp_path / "python"
    path.write_text(FAKE_PYTHON.format(python=sys.executable))
    path.chmod(0o755)
    return path


@pytest.mark.parametrize("script", [SHARED.name, *HOST_KINDS])
def test_script_parses_and_is_executable(script: str) -> None:
    """`bash -n` accepts the script, it starts with `set -euo pipefail` after its comments, and it is executable."""
    path = SCRIPTS / script
    subprocess.run(["bash", "-n", str(path)], check=True)
    code = [line for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
    assert code[0] == "set -euo pipefail"
    assert path.stat().st_mode & stat.S_IXUSR


def test_host_kinds_go_through_the_shared_launcher() -> None:
    """Each host-kind script hands over to launch_process.sh; the SLURM job runs it under srun, one task per node."""
    for script in HOST_KINDS:
        assert "launch_process.sh" in (SCRIPTS / script).read_text(), script
    sbatch = (SCRIPTS / "train_slurm.sbatch").read_text()
    assert re.search(r"^srun .*\"\$launcher\" \"\$@\"$", sbatch, re.MULTILINE)
    assert 'launcher="$root/scripts/launch_process.sh"' in sbatch
    for option in ("--nodes=", "--ntasks-per-node=1", "--gpus-per-node=", "--time="):
        assert f"#SBATCH {option}" in sbatch, option


@pytest.mark.parametrize("script", HOST_KINDS)
def test_dry_run_starts_each_process_with_its_id(script: str, fake_python: Path) -> None:
    """The dry run starts 3 processes with ids 0, 1, 2, the count 3, one coordinator on 127.0.0.1, the CPU platform
    and train.py with the flags verbatim (a flag with a space stays one argument)."""
    args = ["--config", "configs/tiny.py", "--config.workdir=runs/a b"]
    env = {"MOSVLA_LAUNCH_LOCAL_PROCESSES": "3", "MOSVLA_PYTHON": str(fake_python)}
    result = _launch(script, args, env, timeout=60)
    assert result.returncode == 0, result.stderr
    lines = sorted(line for line in result.stdout.splitlines() if line.startswith("PROCESS"))
    assert len(lines) == 3, result.stdout
    addresses = set()
    for process_id, line in enumerate(lines):
        fields = dict(re.findall(r"(\w+)=(\S*)", line.split(" args=")[0]))
        assert (fields["id"], fields["count"], fields["platforms"]) == (str(process_id), "3", "cpu")
        assert re.fullmatch(r"127\.0\.0\.1:\d+", fields["address"])
        addresses.add(fields["address"])
        assert line.split(" args=")[1] == f"{REPO / 'train.py'} {' '.join(args)}"
    assert len(addresses) == 1


def test_a_failing_process_fails_the_launch_and_stops_the_others(fake_python: Path) -> None:
    """One process exiting with status 3 makes the dry run exit 3 at once: the other processes (sleeping 60 s) are
    stopped, not waited for."""
    env = {"MOSVLA_LAUNCH_LOCAL_PROCESSES": "2", "MOSVLA_PYTHON": str(fake_python), "FAKE_FAIL": "3"}
    start = time.time()
    result = _launch("train_gpu_host.sh", [], {**env, "FAKE_SLEEP": "60"}, timeout=50)
    assert result.returncode == 3, result.stderr
    assert time.time() - start < 30
    assert "stopping the others" in result.stderr


def test_a_bad_process_count_is_refused(fake_python: Path) -> None:
    """MOSVLA_LAUNCH_LOCAL_PROCESSES that is not a positive count exits 2 with one error line and starts nothing."""
    result = _launch(
        "train_tpu_pod.sh", [], {"MOSVLA_LAUNCH_LOCAL_PROCESSES": "0", "MOSVLA_PYTHON": str(fake_python)}, 30
    )
    assert result.returncode == 2
    assert result.stderr.startswith("error: MOSVLA_LAUNCH_LOCAL_PROCESSES=0")
    assert "PROCESS" not in result.stdout


@pytest.mark.slow  # two training processes
def test_two_process_dry_run_trains_to_the_last_checkpoint(data_dir: Path, tmp_path: Path) -> None:
    """Two processes started by the SLURM launcher's dry run train the tiny config together: the launch exits 0,
    the run's checkpoint is at its last step, and each process held the workdir lock of its own jax process index.
    The mesh asks for 2 devices while each process has one CPU device, so the run passes its checks only when both
    processes joined one jax.distributed run."""
    workdir = tmp_path / "run"
    steps = 2
    overrides = {
        "data.data_dir": data_dir,
        "data.statistics_cache": tmp_path / "statistics",
        "workdir": workdir,
        "mesh.data": 2,
        "train.steps": steps,
        "train.batch_size": 8,
        "train.checkpoint_every": steps,
        "train.log_every": 1,
        "calibration.buffer_size": 16,
        "calibration.forward_batch": 16,
    }
    args = ["--config", "configs/tiny.py:mos_vla", *(f"--config.{key}={value}" for key, value in overrides.items())]
    env = {
        "MOSVLA_LAUNCH_LOCAL_PROCESSES": "2",
        "MOSVLA_PYTHON": sys.executable,
        "XLA_FLAGS": "--xla_force_host_platform_device_count=1",
    }
    result = _launch("train_slurm.sbatch", args, env, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert f"trained mos_vla for {steps} steps" in result.stdout
    config = checkpoints.config_from_meta(checkpoints.read_meta(workdir))
    manager = checkpoints.make_manager(workdir, config.train, create=False)
    assert manager.latest_step() == steps
    assert sorted(p.name for p in workdir.glob(".train-lock.*")) == [".train-lock.0", ".train-lock.1"]
