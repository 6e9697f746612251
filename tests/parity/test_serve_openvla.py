"""The policy server with a converted OpenVLA (the parity tests' tiny random checkpoint): started by its one
command, it acts with a dataset of the checkpoint's statistics as the skill, each row of a shared batch in its
own dataset's units equal to PretrainedPolicy.predict_action, and refuses to adapt."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from mosvla_jax.policy.openvla import PretrainedPolicy
from mosvla_jax.serving.client import PolicyClient, ServerError
from mosvla_jax.serving.servable import ServedOpenVLA
from mosvla_jax.serving.server import PolicyServer, ServerThread
from tests.parity.conftest import Parity

pytestmark = pytest.mark.slow  # PyTorch reference models build the checkpoint
ROOT = Path(__file__).resolve().parents[2]
INSTRUCTION = "pick up the red block"


@pytest.fixture(scope="module")
def two_lab_checkpoint(parity: Parity, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The converted checkpoint with a second dataset in its statistics ("other_lab": wider q01..q99)."""
    checkpoint = tmp_path_factory.mktemp("served") / "openvla-tiny"
    shutil.copytree(parity.converted, checkpoint)
    path = checkpoint / "dataset_statistics.json"
    statistics = json.loads(path.read_text())
    other = json.loads(json.dumps(statistics["tiny_lab"]))
    other["action"]["q01"] = [3 * q for q in other["action"]["q01"]]
    other["action"]["q99"] = [3 * q + 1 for q in other["action"]["q99"]]
    statistics["other_lab"] = other
    path.write_text(json.dumps(statistics))
    return checkpoint


def _images() -> np.ndarray:
    return np.random.default_rng(3).integers(0, 256, (2, 48, 64, 3), dtype=np.uint8)


def test_the_command_serves_a_converted_openvla(two_lab_checkpoint: Path, tmp_path: Path) -> None:
    command = [sys.executable, "-m", "mosvla_jax.serving", "--openvla", str(two_lab_checkpoint), "--port", "0"]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert process.stdout is not None
        url = next(m.group(1) for line in process.stdout if (m := re.search(r"on (ws://\S+)", line)))
        policy = PretrainedPolicy.load(two_lab_checkpoint)
        with PolicyClient(url) as client:
            info = client.hello()
            assert (info["method"], info["num_basis"], info["action_dim"]) == ("openvla", 0, 7)
            assert info["datasets"] == ["other_lab", "tiny_lab"]
            image = _images()[0]
            np.testing.assert_allclose(
                client.act(image, INSTRUCTION, "tiny_lab"),
                policy.predict_action(image[None], [INSTRUCTION], unnorm_key="tiny_lab")[0],
                atol=1e-5,
            )
            with pytest.raises(ServerError, match="no basis to adapt"):
                client.adapt(_images(), INSTRUCTION, np.zeros((2, 7), np.float32))
            with pytest.raises(ServerError, match="unknown skill id or dataset name 'bridge_orig'"):
                client.act(image, INSTRUCTION, "bridge_orig")
    finally:
        process.terminate()
        process.wait(timeout=60)
    assert not (two_lab_checkpoint / "skills").exists()  # nothing is written into the checkpoint


def test_two_robots_share_a_decode_each_in_its_own_datasets_units(two_lab_checkpoint: Path, tmp_path: Path) -> None:
    """Both decodes are compiled first: a robot that waited over a second (a compile) for its first action is no
    longer counted as active (serving/batcher.py), and the other's batch would not wait for it."""
    served = ServedOpenVLA.load(two_lab_checkpoint)
    images, results = _images(), {}
    for rows in (1, 2):
        served.act(images[:1].repeat(rows, axis=0), [INSTRUCTION] * rows, "tiny_lab")
    running = ServerThread(PolicyServer(served, tmp_path / "skills", max_wait_ms=300.0))
    try:
        keys = ["tiny_lab", "other_lab"]
        barrier = threading.Barrier(2)

        def robot(index: int) -> None:
            with PolicyClient(running.url) as client:
                client.act(images[0], INSTRUCTION, keys[index])  # compiles, and makes the robot known
                barrier.wait()
                results[index] = client.act(images[0], INSTRUCTION, keys[index])

        threads = [threading.Thread(target=robot, args=(i,)) for i in range(2)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=300)
        assert running.server.batcher.stats.largest == 2
    finally:
        running.stop()
    for index, key in enumerate(keys):
        alone = served.policy.predict_action(images[:1], [INSTRUCTION], unnorm_key=key)[0]
        np.testing.assert_allclose(results[index], alone, atol=1e-5)
    assert not np.allclose(results[0], results[1])  # the same image: only the statistics differ
