"""One process of a localhost multi-host training run (used by test_multihost.py).

    python tests/training/multihost_worker.py DATA_DIR WORKDIR DEVICES SOURCES [PROCESS_ID NUM_PROCESSES PORT]

Sets the fake CPU device count before jax starts, then trains the small test config once per data source in
SOURCES (comma-separated "memory" / "stream"; workdir WORKDIR/<source>) and prints "FINAL <source> <loss>".
Without PROCESS_ID the run is the one-process reference; its stream source then concatenates the two process
shares a two-process run streams, so both runs should see the same global batches; each prints a digest of
every share's batch ("BATCH <step> <share> <digest>").
"""

import hashlib
import os
import sys

data_dir, workdir, devices, sources = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4].split(",")
os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
os.environ["JAX_PLATFORMS"] = "cpu"
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from mosvla_jax.data.batch import Batch  # noqa: E402
from mosvla_jax.data.loading import dataset_names  # noqa: E402
from mosvla_jax.training.data_source import StreamData  # noqa: E402
from mosvla_jax.training.loop import train  # noqa: E402
from tests.conftest import small_config  # noqa: E402

SHARES = 2  # processes of the multi-host run


def digest(batch) -> str:
    """A short hash of a batch's arrays (to compare the batches two runs read)."""
    h = hashlib.sha1()
    for field in jax.tree.leaves(batch):
        h.update(np.ascontiguousarray(field).tobytes())
    return h.hexdigest()[:16]


class Shares:
    """The streamed batches of process shares `shares` (of SHARES): batch(step) is their batches in process
    order, and dataset d's calibration buffer comes from the share that hosts it (d % SHARES); prints
    "BATCH <step> <share> <digest>" for each share's batch. One share (a process of the multi-host run) is
    process-local; all of them (the one-process reference) make the global batch."""

    def __init__(self, config, shares):
        self.names = dataset_names(config.data, held_out=False)
        self.shares = {p: StreamData(config, self.names, p, SHARES) for p in shares}
        self.process_local = len(shares) < SHARES
        self.statistics = next(iter(self.shares.values())).statistics
        self.frame_sets = [
            self.shares[d % SHARES].frame_sets[d] if d % SHARES in self.shares else None for d in range(len(self.names))
        ]
        self.buffers = [
            self.shares[d % SHARES].buffers[d] if d % SHARES in self.shares else None for d in range(len(self.names))
        ]

    def batch(self, step):
        parts = {p: share.batch(step) for p, share in self.shares.items()}
        for p, part in parts.items():
            print("BATCH", step, p, digest(part), flush=True)
        return Batch.concatenate(list(parts.values()))


for source in sources:
    config = small_config("mos_vla", Path(data_dir), Path(workdir) / source)
    # calibrations at 0 and 4 (and after the last step); the streamed run stops at 4 (it is compared on its
    # batches, loss and table, see test_multihost.py)
    config.train.steps = 8 if source == "memory" else 4
    config.train.checkpoint_every = config.train.steps
    config.train.batch_size = 32
    config.calibration.every = 4
    config.calibration.buffer_size = 64
    config.calibration.forward_batch = 64
    # Least squares, not LAD: the two layouts forward the buffers in different batch shapes, so the basis differs
    # in the last bits, and LAD's optimum need not be unique where targets tie (binary gripper, zero rotations),
    # so HiGHS can return another optimal vertex. With LAD and 20-token prompts the two runs' tables ended 8%
    # apart after 8 steps (loss 6.5e-4 relative; at 32 tokens the rounding happened to agree). The least-squares
    # solution is unique and moves with its inputs, so the runs compare what the processes do.
    config.calibration.solver = "lstsq"
    # the cheaper schemes' multi-process path; the streamed run keeps the paper's. Stagger 8 refits one dataset
    # at step 4, which one process hosts: the other pads the gather without solving
    if source == "memory":
        config.calibration.samples, config.calibration.stagger, config.calibration.max_age = "recent", 8, 8
    config.data.source = source
    config.data.shuffle_buffer = 256
    config.data.statistics_cache = str(Path(workdir) / source / "statistics")
    reference = len(sys.argv) <= 5
    if not reference:
        config.distributed.process_id = int(sys.argv[5])
        config.distributed.num_processes = int(sys.argv[6])
        config.distributed.coordinator_address = f"127.0.0.1:{sys.argv[7]}"
    data = None
    if source == "stream":
        data = Shares(config, range(SHARES) if reference else [config.distributed.process_id])
    summary = train(config, data)
    print("FINAL", source, summary["final_metrics"]["loss"], summary["step"], flush=True)
