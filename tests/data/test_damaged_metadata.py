"""A dataset whose dataset_info.json or features.json is garbage, truncated or of the wrong types gives one
InvalidInputError naming the file and saying to regenerate or copy the dataset again, before any long pass over
the data; never a traceback from deep inside TFDS."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mosvla_jax.data.pipeline.batches import build_mixture
from mosvla_jax.data.pipeline.config import PipelineConfig
from mosvla_jax.data.pipeline.reader import image_features, read_trajectories
from mosvla_jax.data.pipeline.trajectories import dataset_statistics
from mosvla_jax.data.pipeline.validate import numpy_items
from mosvla_jax.data.rlds import METADATA_FILES, open_builder
from mosvla_jax.errors import InvalidInputError, MosVlaError
from tests.data.pipeline.small_rlds import episode, write_dataset

ACTIONS = np.tile(np.array([[0.1, -0.1, 0.0, 0.0, 0.0, 0.0, 1.0]], np.float32), (4, 1))


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    """A data_dir with two small datasets, lab_a and lab_b (never modified: tests work on copies)."""
    root = tmp_path_factory.mktemp("pristine")
    for name in ("lab_a", "lab_b"):
        write_dataset(
            root, name, {"train": [episode(ACTIONS, "pick", seed=i) for i in range(2)], "val": [episode(ACTIONS, "x")]}
        )
    return root


def copy_of(pristine: Path, target: Path) -> Path:
    shutil.copytree(pristine, target)
    return target


def _config(root: Path, *names: str) -> PipelineConfig:
    return PipelineConfig(str(root), tuple((n, 1.0) for n in names or ("lab_a",)), image_size=8, batch_size=2)


def _corrupt(text: str, file_name: str, how: str) -> bytes:
    """`text` (the good file) damaged as `how` says."""
    if how == "garbage":
        return b"\x89PNG\r\n\x1a\n\xff\xfe not json"
    if how == "truncated":
        return text.encode()[: len(text) // 2]
    if how == "empty":
        return b""
    if how == "list":
        return b"[1, 2, 3]"
    if how == "empty object":
        return b"{}"
    spec = json.loads(text)  # "wrong types": a field TFDS reads holds a value of another type
    if file_name == "features.json":
        spec["featuresDict"]["features"]["steps"] = 5
    else:
        spec["splits"] = "train"
    return json.dumps(spec).encode()


@pytest.mark.parametrize("file_name", METADATA_FILES)
@pytest.mark.parametrize("how", ["garbage", "truncated", "empty", "list", "empty object", "wrong types"])
def test_damaged_metadata_is_one_clear_error_naming_the_file(pristine, tmp_path, file_name, how):
    root = copy_of(pristine, tmp_path / "data")
    path = root / "lab_a" / "1.0.0" / file_name
    path.write_bytes(_corrupt(path.read_text(), file_name, how))
    for open_it in (lambda: open_builder(root, "lab_a"), lambda: dataset_statistics(_config(root), "lab_a")):
        with pytest.raises(InvalidInputError) as caught:
            open_it()
        message = str(caught.value)
        assert str(path) in message
        assert "regenerate the dataset" in message
        assert "copy it again" in message


def test_a_dataset_info_naming_absent_files_is_named(pristine, tmp_path):
    root = copy_of(pristine, tmp_path / "data")
    info = root / "lab_a" / "1.0.0" / "dataset_info.json"
    spec = json.loads(info.read_text())
    spec["name"] = "another_name"  # its files are then looked for as another_name-train.tfrecord-...
    info.write_text(json.dumps(spec))
    with pytest.raises(InvalidInputError, match=r"dataset_info.json' is damaged \(it names files of split 'train'"):
        read_trajectories(root, "lab_a", "train")
    spec = json.loads((pristine / "lab_a" / "1.0.0" / "dataset_info.json").read_text())
    spec["splits"][0]["shardLengths"] = []
    info.write_text(json.dumps(spec))
    with pytest.raises(InvalidInputError, match=r"it gives split '\w+' no data files"):
        read_trajectories(root, "lab_a", "all")


def test_features_without_rlds_steps_are_named(pristine, tmp_path):
    root = copy_of(pristine, tmp_path / "data")
    features = root / "lab_a" / "1.0.0" / "features.json"
    spec = json.loads(features.read_text())
    steps = spec["featuresDict"]["features"].pop("steps")
    spec["featuresDict"]["features"]["stepz"] = steps
    features.write_text(json.dumps(spec))
    with pytest.raises(InvalidInputError, match=r"features.json' is damaged \(no RLDS steps/observation"):
        image_features(open_builder(root, "lab_a"))


def test_every_dataset_is_checked_before_any_statistics_pass(pristine, tmp_path):
    """A damaged second dataset of a mixture is reported before the first one's statistics are computed."""
    root = copy_of(pristine, tmp_path / "data")
    (root / "lab_b" / "1.0.0" / "features.json").write_text("garbage")
    with pytest.raises(InvalidInputError, match="lab_b"):
        build_mixture(_config(root, "lab_a", "lab_b"), progress=False)
    assert not list((root / "lab_a" / "1.0.0").glob("dataset_statistics_*.json"))


def _leaves(tree: Any, path: tuple = ()) -> list[tuple]:
    """Paths of every value (not the root) of a JSON tree."""
    found = []
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list) else []
    for key, value in items:
        found.append((*path, key))
        found.extend(_leaves(value, (*path, key)))
    return found


JSON_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-3, 3),
    st.sampled_from(["", "x", "1.0.0", "tfrecord", "int64", "uint8"]),
    st.just([]),
    st.just({}),
    st.just([1, "a"]),
)


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(file_name=st.sampled_from(METADATA_FILES), pick=st.floats(0, 1, exclude_max=True), value=JSON_VALUES)
def test_any_value_of_the_metadata_replaced_reads_or_is_refused(pristine, tmp_path_factory, file_name, pick, value):
    """One value anywhere in dataset_info.json or features.json replaced (None: removed): opening the dataset and
    reading its episodes works or raises a MosVlaError, never another exception."""
    root = copy_of(pristine, tmp_path_factory.mktemp("mutated") / "data")
    path = root / "lab_a" / "1.0.0" / file_name
    spec = json.loads(path.read_text())
    where = _leaves(spec)[int(pick * len(_leaves(spec)))]
    node = spec
    for key in where[:-1]:
        node = node[key]
    if value is None and isinstance(node, dict):
        del node[where[-1]]
    else:
        node[where[-1]] = value
    path.write_text(json.dumps(spec))
    try:
        image_features(open_builder(root, "lab_a"))
        trajectories, _ = read_trajectories(root, "lab_a", "train")
        for _ in numpy_items(trajectories, (str(root), ["lab_a"])):
            pass
    except MosVlaError:
        pass
