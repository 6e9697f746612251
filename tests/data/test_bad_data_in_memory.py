"""The in-memory source honours config.data.on_bad_data and the image size features.json declares, and a
truncated data file is named, with its dataset, in one clear error."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mosvla_jax.data.damaged_files import is_truncated, tfrecord_files
from mosvla_jax.data.frame_set import FrameSet, materialise
from mosvla_jax.data.loading import load_split
from mosvla_jax.data.pipeline.config import PipelineConfig
from mosvla_jax.data.prompts import PromptEncoder, Tokenizer
from mosvla_jax.errors import InvalidInputError
from tests.conftest import small_config
from tests.data.pipeline.small_rlds import episode, write_dataset

GOOD = np.tile(np.array([[0.1, -0.1, 0.0, 0.0, 0.0, 0.0, 1.0]], np.float32), (5, 1))


@pytest.fixture(scope="module")
def tokenizer(data_dir: Path) -> Tokenizer:
    return Tokenizer(data_dir / "tokenizer.model")


def _load(root: Path, name: str, tokenizer: Tokenizer, on_bad_data: str = "error") -> FrameSet:
    """The train split of `name` held in memory at 8 x 8 pixels and 32 prompt tokens."""
    cfg = PipelineConfig(str(root), ((name, 1.0),), image_size=8, batch_size=1, on_bad_data=on_bad_data)
    return materialise(cfg, name, "train", PromptEncoder(tokenizer, 32))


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
    with pytest.raises(InvalidInputError, match=r"dataset 'lab_nan': an episode has NaN/inf actions"):
        _load(tmp_path, "lab_nan", tokenizer)
    frames = _load(tmp_path, "lab_nan", tokenizer, on_bad_data="skip")
    np.testing.assert_array_equal(frames.actions, np.concatenate([GOOD, GOOD * 2]))
    np.testing.assert_array_equal(frames.episode_ids, np.repeat([0, 1], 5))


def test_mis_sized_images_fail_or_are_skipped(tmp_path: Path, tokenizer: Tokenizer) -> None:
    _mis_sized_lab(tmp_path)
    with pytest.raises(InvalidInputError, match=r"dataset 'lab_sizes' declares \(H, W\) \(8, 8\), got \(6, 6\)"):
        _load(tmp_path, "lab_sizes", tokenizer)
    frames = _load(tmp_path, "lab_sizes", tokenizer, on_bad_data="skip")
    np.testing.assert_array_equal(frames.actions, GOOD * 3)  # only the episode of the declared size


def test_load_split_passes_on_bad_data_from_the_config(data_dir: Path, tmp_path: Path) -> None:
    _nan_lab(tmp_path)
    shutil.copy(data_dir / "tokenizer.model", tmp_path / "tokenizer.model")
    config = small_config("mos_vla", tmp_path, tmp_path / "run")
    config.data.datasets = {"lab_nan": dict(held_out=False, weight=1.0)}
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
        _load(tmp_path, "lab_cut", tokenizer)
