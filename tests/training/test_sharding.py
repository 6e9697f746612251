"""Sharding: the mesh and the placement rule, and a run on 8 fake CPU devices that matches a 1-device run."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from ml_collections import ConfigDict

from mosvla_jax.data.loading import load_split
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.policy.trained_run import load_trained_run
from mosvla_jax.training.loop import train
from mosvla_jax.training.sharding import array_spec, mesh_shape
from tests.conftest import small_config
from tests.training.test_training import logged_scalars

pytestmark = pytest.mark.slow  # 8 simulated devices in subprocesses

ROOT = Path(__file__).resolve().parents[2]

# Run inside the child process: train through train.py's code path, then check that fsdp really split a weight.
CHILD = """
import sys
from absl import flags
from ml_collections import config_flags
config_flags.DEFINE_config_file("config", "configs/tiny.py")
flags.FLAGS(sys.argv)
import jax
import numpy as np
from mosvla_jax.training import loop
from mosvla_jax.training.sharding import make_mesh, state_shardings
from mosvla_jax.training.state import abstract_train_state, create_train_state
config = flags.FLAGS.config
assert jax.device_count() == config.mesh.data * config.mesh.fsdp, jax.device_count()
state = create_train_state(config).state  # on the default device
specs = state_shardings(abstract_train_state(config).state, make_mesh(config), config.mesh.min_shard_size)
split = [s for s in jax.tree.leaves(specs) if not s.is_fully_replicated]
assert split or config.mesh.fsdp == 1, "no array was sharded over fsdp"
print("sharded arrays:", len(split), "of", len(jax.tree.leaves(specs)))
placed = create_train_state(config, specs).state  # initialised straight into the shardings
for a, b, spec in zip(jax.tree.leaves(state), jax.tree.leaves(placed), jax.tree.leaves(specs), strict=True):
    assert b.sharding == spec, (b.sharding, spec)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
loop.train(config)
"""


OVERRIDES = {
    "train.steps": 20,
    "train.batch_size": 16,
    "train.log_every": 4,
    "train.checkpoint_every": 20,
    "calibration.every": 8,
    "calibration.buffer_size": 32,
    "calibration.forward_batch": 32,
    "mesh.min_shard_size": 1024,
    "model.llm.depth": 1,
    "model.head.num_blocks": 1,  # less to compile
    "train.l2_warmup_steps": 0,
    "train.l2_blend_steps": 0,
    "train.gram_weight": 1e-2,  # small_config's recipe
    "calibration.one_hot_warmup_steps": 0,
    # small_config's calibration (the paper's): the child starts from configs/tiny.py, whose scheme is cheaper
    "calibration.samples": "buffers",
    "calibration.stagger": 1,
    # timm's position init: with the tiny default's std 1.0 the float differences of the 8-device and 1-device
    # programs grow to 1.7e-3 (relative loss) by step 20 (measured), more than the 1e-4 this comparison asks
    "model.vision.dino.pos_embed_init_std": 0.02,
    "model.vision.siglip.pos_embed_init_std": 0.02,
}


def _run_on_eight_fake_devices(data_dir: Path, workdir: Path) -> None:
    overrides = {**OVERRIDES, "data.data_dir": data_dir, "workdir": workdir, "mesh.data": 4, "mesh.fsdp": 2}
    flags = [f"--config.{key}={value}" for key, value in overrides.items()]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    result = subprocess.run(
        [sys.executable, "-c", CHILD, "--config", "configs/tiny.py", *flags],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]


def test_eight_fake_devices_match_one_device(data_dir, tmp_path):
    one, eight = tmp_path / "one", tmp_path / "eight"
    _run_on_eight_fake_devices(data_dir, eight)
    # the reference runs in this process (one CPU device) on a one-device mesh
    config = small_config("mos_vla", data_dir, one)
    for key, value in OVERRIDES.items():
        *sections, field = key.split(".")
        node = config
        for section in sections:
            node = node[section]
        node[field] = value
    config.mesh.data = config.mesh.fsdp = 1
    with jax.default_device(jax.devices()[0]):
        train(config)
    for tag in ("loss", "l1", "gram", "grad_norm", "calibration_residual/lab_rot000_g10"):
        a, b = logged_scalars(str(one), tag), logged_scalars(str(eight), tag)
        assert len(a) == len(b) > 0, tag
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6, err_msg=tag)
    assert len(logged_scalars(str(one), "calibration_residual/lab_rot000_g10")) == 3  # steps 0, 8, 16
    a, b = load_trained_run(one), load_trained_run(eight)
    assert a.step == b.step == 20
    batch = load_split(config, ["lab_rot090_g06"], "val")[0].batch(np.arange(8))
    np.testing.assert_allclose(np.asarray(a.basis(batch)), np.asarray(b.basis(batch)), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(a.coefficients, b.coefficients, rtol=1e-3, atol=1e-4)


def test_mesh_shape_fills_one_axis_and_names_the_fields_on_error():
    assert mesh_shape(ConfigDict({"data": -1, "fsdp": 2}), 8) == (4, 2)
    assert mesh_shape(ConfigDict({"data": 2, "fsdp": -1}), 8) == (2, 4)
    assert mesh_shape(ConfigDict({"data": -1, "fsdp": 1}), jax.device_count()) == (jax.device_count(), 1)
    with pytest.raises(InvalidInputError, match=r"config.mesh.data"):
        mesh_shape(ConfigDict({"data": 3, "fsdp": 2}), 8)
    with pytest.raises(InvalidInputError, match=r"config.mesh.fsdp"):
        mesh_shape(ConfigDict({"data": -1, "fsdp": -1}), 8)


def test_large_arrays_split_on_their_largest_divisible_axis():
    assert array_spec((448, 128), 2, 1024) == jax.sharding.PartitionSpec("fsdp", None)
    assert array_spec((64, 384), 2, 1024) == jax.sharding.PartitionSpec(None, "fsdp")
    assert array_spec((7, 384), 4, 1024) == jax.sharding.PartitionSpec(None, "fsdp")
    assert array_spec((128,), 2, 1024) == jax.sharding.PartitionSpec()  # small: replicated
    assert array_spec((33, 35), 2, 1024) == jax.sharding.PartitionSpec()  # nothing divides
    assert array_spec((448, 128), 1, 1024) == jax.sharding.PartitionSpec()  # no fsdp axis
