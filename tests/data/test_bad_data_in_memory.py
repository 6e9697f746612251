"""The in-memory source honours config.data.on_bad_data and the image size features.json declares, and a
truncated data file is named, with its dataset, in one clear error."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mosvla_jax.data.damaged_files import is_truncated, tfrecord_files
from mosvla_jax.data.frames import load_frames
from mosvla_jax.data.prompts import Tokenizer
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.training.lab_data import load_split
from tests.conftest import small_config
from tests.data.stream.small_rlds import episode, write_dataset

GOOD = np.tile(np.array([[0.1, -0.1, 0.0, 0.0, 0.0, 0.0, 1.0]], np.float32), (5, 1))


@pytest.fixture(scope="module")
def tokenizer(data_dir: Path) -> Tokenizer:
    return Tokenizer(data_dir / "tokenizer.model")


def _nan_lab(root: Path) -> None:
    nan = GOOD.copy()
    nan[2, 1] = np.nan
    write_dataset(
        root,
        "lab_nan",
        {"train": [episode(GOOD, "pick", seed=0), episode(nan, "pick", seed=1), episode(GOOD * 2, "pick", seed=2)]},
    )


def _mis_sized_lab(root: Path) -> None:
    # features.json declares 8 x 8, one episode stores 6 x 6 images (the 48-over-64 case of the issue)
    write_dataset(
        root,
        "lab_sizes",
        {"train": [episode(GOOD, "pick", image_side=6, seed=3), episode(GOOD * 3, "pick", image_side=8, seed=4)]},
        image_shape=(None, None, 3),
        declare_image_shape=(8, 8, 3),
    )


def test_non_finite_episode_fails_or_is_skipped(tmp_path: Path, tokenizer: Tokenizer) -> None:
    _nan_lab(tmp_path)
    load = dict(image_size=8, max_tokens=32, tokenizer=tokenizer)
    with pytest.raises(InvalidInputError, match=r"dataset 'lab_nan': an episode has NaN/inf actions"):
        load_frames(tmp_path, "lab_nan", "train", **load)
    frames = load_frames(tmp_path, "lab_nan", "train", on_bad_data="skip", **load)
    np.testing.assert_array_equal(frames.actions, np.concatenate([GOOD, GOOD * 2]))
    np.testing.assert_array_equal(frames.episode_ids, np.repeat([0, 1], 5))


def test_mis_sized_images_fail_or_are_skipped(tmp_path: Path, tokenizer: Tokenizer) -> None:
    _mis_sized_lab(tmp_path)
    load = dict(image_size=8, max_tokens=32, tokenizer=tokenizer)
    with pytest.raises(InvalidInputError, match=r"dataset 'lab_sizes' declares \(H, W\) \(8, 8\), got \(6, 6\)"):
        load_frames(tmp_path, "lab_sizes", "train", **load)
    frames = load_frames(tmp_path, "lab_sizes", "train", on_bad_data="skip", **load)
    np.testing.assert_array_equal(frames.actions, GOOD * 3)  # only the episode of the declared size


def test_load_split_passes_on_bad_data_from_the_config(data_dir: Path, tmp_path: Path) -> None:
    _nan_lab(tmp_path)
    shutil.copy(data_dir / "tokenizer.model", tmp_path / "tokenizer.model")
    config = small_config("mos_vla", tmp_path, tmp_path / "run")
    config.data.labs = {"lab_nan": dict(held_out=False, weight=1.0)}
    config.model.image_size = 8
    with pytest.raises(InvalidInputError, match="on_bad_data='skip'"):
        load_split(config, ["lab_nan"], "train")
    config.data.on_bad_data = "skip"
    assert len(load_split(config, ["lab_nan"], "train")[0]) == 10


def test_truncated_file_is_found_and_named(tmp_path: Path, tokenizer: Tokenizer) -> None:
    write_dataset(tmp_path, "lab_cut", {"train": [episode(GOOD, "pick", seed=s) for s in range(4)]})
    files = tfrecord_files(tmp_path, "lab_cut")
    assert files
    assert not any(is_truncated(f) for f in files)
    damaged = files[0]
    damaged.write_bytes(damaged.read_bytes()[:-7])
    assert is_truncated(damaged)
    assert not any(is_truncated(f) for f in files[1:])
    with pytest.raises(InvalidInputError, match=rf"truncated data file.*dataset 'lab_cut': '{damaged}'"):
        load_frames(tmp_path, "lab_cut", "train", image_size=8, max_tokens=32, tokenizer=tokenizer)
