"""Two processes on localhost (jax.distributed, gloo CPU collectives, 2 fake devices each) train exactly as one
process with 4 devices: same losses, same parameters, same coefficient table, with each process calibrating
only its own datasets (d % 2 == its id) and the table gathered. Both data sources: in memory (every process
computes the global batch; calibrated with the "recent" pairs and staggered fits, so the replicated pairs, the
buffer fallback and a fit of one process's dataset alone are split too) and streamed (each process streams its
own share of the files; the one-process reference concatenates the two shares; the paper's fixed buffers)."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from flax import nnx

from mosvla_jax.training import checkpoints
from mosvla_jax.training.state import abstract_train_state

pytestmark = pytest.mark.slow  # two processes on localhost

WORKER = Path(__file__).with_name("multihost_worker.py")
REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _final(workdir: Path) -> dict[str, np.ndarray]:
    """{parameter path: value} of the run's last checkpoint, plus "table": the coefficient table.

    The key third of each ViT qkv bias is left out: attention is invariant to adding a constant to every key
    score of a query, so those biases get only rounding noise as gradient, which Adam scales up to full-size
    steps; the two runs' rounding differs, so these entries drift apart by design, not by a bug.
    """
    meta = checkpoints.read_meta(workdir)
    config = checkpoints.config_from_meta(meta)
    manager = checkpoints.make_manager(workdir, config.train, create=False)
    abstract = abstract_train_state(config)
    state, table, _ = checkpoints.restore(manager, manager.latest_step(), abstract.state)
    model, _ = nnx.merge(abstract.graphdef, state)
    out = {"table": np.asarray(table)}
    for path, value in nnx.to_flat_state(nnx.state(model, nnx.Param)):
        name, array = "/".join(map(str, path)), np.asarray(value[...])
        if name.endswith("attn/qkv/bias"):
            width = array.shape[-1] // 3
            array = np.concatenate([array[..., :width], array[..., 2 * width :]], axis=-1)
        out[name] = array
    return out


def _losses(output: str) -> dict[str, float]:
    """{source: final loss} from the worker's "FINAL <source> <loss> <step>" lines."""
    finals = [line.split() for line in output.splitlines() if line.startswith("FINAL")]
    return {source: float(loss) for _, source, loss, _ in finals}


def _batches(output: str) -> dict[tuple[int, int], str]:
    """{(step, share): digest} from the worker's "BATCH <step> <share> <digest>" lines (found anywhere in a line:
    the progress bar's carriage returns share them)."""
    return {
        (int(step), int(share)): digest for step, share, digest in re.findall(r"BATCH (\d+) (\d+) ([0-9a-f]+)", output)
    }


def _assert_same_parameters(two: Path, one: Path) -> None:
    a, b = _final(two), _final(one)
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_allclose(a[name], b[name], rtol=1e-4, atol=1e-5, err_msg=name)


def test_two_processes_train_like_one(data_dir: Path, tmp_path: Path) -> None:
    port, sources = _free_port(), "memory,stream"
    procs = [
        subprocess.Popen(
            [sys.executable, str(WORKER), str(data_dir), str(tmp_path / "two"), "2", sources, str(i), "2", str(port)],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    outputs = [p.communicate(timeout=900)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outputs[0][-3000:] + outputs[1][-3000:]
    one = subprocess.run(
        [sys.executable, str(WORKER), str(data_dir), str(tmp_path / "one"), "4", sources],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert one.returncode == 0, one.stdout[-3000:] + one.stderr[-3000:]
    losses, reference = [_losses(o) for o in outputs], _losses(one.stdout)
    for source in ("memory", "stream"):
        assert losses[0][source] == losses[1][source]  # the processes agree on the global metrics

    # in memory: every process computes the global batch; same losses, parameters and table as one process
    np.testing.assert_allclose(losses[0]["memory"], reference["memory"], rtol=1e-5)
    _assert_same_parameters(tmp_path / "two" / "memory", tmp_path / "one" / "memory")

    # streamed: process p read exactly share p of the reference's batches, and nothing else
    two_batches = [_batches(o) for o in outputs]
    expected = _batches(one.stdout)
    assert len(expected) == 2 * 4
    assert len({d for d in expected.values()}) == 8
    for p in range(2):
        assert two_batches[p] == {key: d for key, d in expected.items() if key[1] == p}
    # Numerics: Adam's first steps move near-zero-gradient entries (zero-initialised biases) by about
    # lr * sign(rounding noise), so on these batches even one process with 4 or with 2 devices differs by ~3% in
    # a few bias entries after 4 steps. Loss and table are compared just above that noise floor (measured: 1e-4
    # and 1e-3).
    np.testing.assert_allclose(losses[0]["stream"], reference["stream"], rtol=1e-3)
    np.testing.assert_allclose(
        _final(tmp_path / "two" / "stream")["table"], _final(tmp_path / "one" / "stream")["table"], atol=3e-3
    )
