"""A checkpoint's bytes are checked before they are read and its values after: every flipped file is found, a
NaN never restores, and a resumed run that learns nothing saves nothing."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from ml_collections import ConfigDict

from mosvla_jax import file_digest
from mosvla_jax.errors import CheckpointError, TrainingDivergedError
from mosvla_jax.training import checkpoints

RETENTION = ConfigDict({"keep_checkpoints": 3, "keep_every": 0})


def flip_bytes(path: Path, count: int = 16) -> None:
    """Invert `count` bytes in the middle of `path` (all of them for a shorter file)."""
    data = bytearray(path.read_bytes())
    start = max(0, len(data) // 2 - count // 2)
    for i in range(start, min(len(data), start + count)):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


@settings(max_examples=25, deadline=None)
@given(
    contents=st.lists(st.binary(min_size=1, max_size=64), min_size=1, max_size=5),
    which=st.integers(0, 4),
    position=st.integers(0, 63),
    damage=st.sampled_from(["flip", "truncate", "remove", "add"]),
)
def test_a_digest_finds_any_change_to_any_file(tmp_path_factory, contents, which, position, damage):
    folder = tmp_path_factory.mktemp("folder")
    for i, content in enumerate(contents):
        (folder / "sub" if i % 2 else folder).mkdir(exist_ok=True)
        (folder / ("sub" if i % 2 else ".") / f"f{i}").write_bytes(content)
    file_digest.write_digest(folder, {"finite": True})
    assert file_digest.verify_digest(folder) == {"finite": True}
    i = which % len(contents)
    target = folder / ("sub" if i % 2 else ".") / f"f{i}"
    if damage == "flip":
        data = bytearray(target.read_bytes())
        data[position % len(data)] ^= 0x01
        target.write_bytes(bytes(data))
    elif damage == "truncate":
        target.write_bytes(target.read_bytes()[:-1])
    elif damage == "remove":
        target.unlink()
    else:
        (folder / "sub").mkdir(exist_ok=True)
        (folder / "sub" / "new").write_bytes(b"x")
    with pytest.raises(file_digest.DigestMismatchError):
        file_digest.verify_digest(folder)


def _save_two(workdir: Path, state, table) -> None:
    saver = checkpoints.CheckpointWriter(workdir, RETENTION, asynchronous=False)
    for step in (1, 2):
        saver.save(step, state, table, {"step": step})
        saver.finish()
    saver.close()


@pytest.fixture(scope="module")
def sealed_run(tmp_path_factory):
    """A run folder with two sealed checkpoints (steps 1 and 2) of the tiny config's real train state."""
    from configs.tiny import get_config
    from mosvla_jax.training.state import abstract_train_state, create_train_state

    config = get_config()
    workdir = tmp_path_factory.mktemp("sealed") / "run"
    table = np.random.default_rng(0).normal(size=(8, config.model.head.num_basis)).astype(np.float32)
    _save_two(workdir, create_train_state(config).state, table)
    return workdir, abstract_train_state(config).state, config


@pytest.mark.slow  # restores a real train state once per file of a checkpoint
def test_every_flipped_file_of_a_checkpoint_is_found_and_the_older_one_restores(sealed_run, tmp_path, capsys):
    workdir, abstract, config = sealed_run
    folder = checkpoints.checkpoint_dir(workdir) / "2"
    files = sorted(p.relative_to(folder) for p in folder.rglob("*") if p.is_file())
    array_files = [f for f in files if "/d/" in f"/{f.as_posix()}"]
    assert len(array_files) >= 5, files  # the state's and the table's array files are all among them
    for number, relative in enumerate(files):
        if relative.name == file_digest.DIGEST_FILE:
            continue
        copy = tmp_path / f"copy{number}"
        shutil.copytree(workdir, copy)
        flip_bytes(checkpoints.checkpoint_dir(copy) / "2" / relative)
        skipped: dict[int, str] = {}
        restored = checkpoints.restore_newest_intact(copy, config.train, abstract, on_skip=skipped.__setitem__)
        assert restored is not None, relative
        assert restored.step == 1, relative
        assert list(skipped) == [2], relative
        assert "damaged" in skipped[2], (relative, skipped)
        shutil.rmtree(copy)


def test_a_damaged_digest_is_a_damaged_checkpoint(tmp_path):
    _save_two(tmp_path, {"w": np.ones(3, np.float32)}, np.zeros((2, 4), np.float32))
    flip_bytes(checkpoints.checkpoint_dir(tmp_path) / "2" / file_digest.DIGEST_FILE, count=4)
    manager = checkpoints.make_manager(tmp_path, RETENTION, create=False)
    with pytest.raises(CheckpointError, match="checkpoint step 2 is damaged"):
        checkpoints.restore(manager, 2, {"w": np.zeros(3, np.float32)})
    restored = checkpoints.restore_newest_intact(
        tmp_path, RETENTION, {"w": np.zeros(3, np.float32)}, on_skip=lambda *_: None
    )
    assert restored is not None
    assert restored.step == 1


@pytest.mark.parametrize("where", ["state", "table"])
def test_an_unsealed_checkpoint_holding_nan_does_not_restore(tmp_path, capsys, where):
    """A checkpoint written without the writer's checks (an older version, another tool) and holding a NaN is
    damaged; its lack of a digest is said."""
    manager = checkpoints.make_manager(tmp_path, RETENTION, asynchronous=False)
    state, table = {"w": np.ones(3, np.float32)}, np.zeros((2, 4), np.float32)
    (state["w"] if where == "state" else table)[0] = np.nan
    checkpoints.save(manager, 5, state, table, {"step": 5})
    with pytest.raises(CheckpointError, match="NaN/inf"):
        checkpoints.restore(manager, 5, {"w": np.zeros(3, np.float32)})
    assert "has no digest" in capsys.readouterr().err


@pytest.mark.slow  # trains, then resumes on batches that are all non-finite
def test_a_resumed_run_whose_steps_are_all_non_finite_saves_nothing(data_dir, tmp_path):
    from mosvla_jax.training.data_source import make_training_data
    from mosvla_jax.training.loop import train
    from tests.conftest import small_config

    config = small_config("mos_vla", data_dir, tmp_path / "run")
    config.train.steps, config.train.checkpoint_every, config.train.log_every = 8, 4, 4
    config.train.max_bad_steps_in_a_row = 100  # the guard's own limit is not what this test is about
    config.calibration.every = 4
    train(config)
    before = {p: p.read_bytes() for p in checkpoints.checkpoint_dir(config.workdir).rglob("*") if p.is_file()}

    class NonFinite:
        """The run's own data, with every batch's actions NaN."""

        def __init__(self, data):
            self.data = data

        def __getattr__(self, name):
            return getattr(self.data, name)

        def batch(self, step):
            batch = self.data.batch(step)
            return batch.replace(actions=np.full_like(np.asarray(batch.actions), np.nan))

    config.train.steps, config.train.allow_config_change = 16, True
    with pytest.raises(TrainingDivergedError, match=r"every one of the 4 steps .* nothing saved"):
        train(config, data=NonFinite(make_training_data(config, 0, 1, 8)))
    after = {p: p.read_bytes() for p in checkpoints.checkpoint_dir(config.workdir).rglob("*") if p.is_file()}
    assert after == before
    assert checkpoints.newest_sealed_step(config.workdir) == 8
