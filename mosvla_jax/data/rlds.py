"""Open RLDS/TFDS datasets from a local data_dir and read whole episodes as numpy arrays."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf import json_format

from mosvla_jax.data.data_dir import GENERATE_HINT, require_data_dir
from mosvla_jax.data.tf_setup import tf, tfds
from mosvla_jax.errors import DataNotFoundError, InvalidInputError

METADATA_FILES = ("dataset_info.json", "features.json")  # what TFDS rebuilds a dataset's builder from
# what TFDS raises on metadata it cannot parse (protobuf's json_format.Error for dataset_info.json)
_PARSE_ERRORS = (ValueError, TypeError, KeyError, AttributeError, IndexError, RecursionError, json_format.Error)


def dataset_path(data_dir: str | Path, name: str) -> Path:
    """Return `data_dir/name/<version>` (the highest version present).

    Raises:
      DataNotFoundError naming the path tried when the data_dir, the dataset or its files are missing.
    """
    root = require_data_dir(data_dir)
    folder = root / name
    versions = sorted(
        (p for p in folder.glob("*") if (p / "dataset_info.json").exists()),
        key=lambda p: tuple(int(x) if x.isdigit() else 0 for x in p.name.split(".")),
    )
    if not versions:
        present = sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
        raise DataNotFoundError(
            f"no TFDS dataset {name!r} under {str(root)!r} (looked for "
            f"{folder!s}/<version>/dataset_info.json); present: {present}. "
            f"For the default labs, {GENERATE_HINT}"
        )
    return versions[-1]


def open_builder(data_dir: str | Path, name: str) -> tfds.core.DatasetBuilder:
    """Return the read-only TFDS builder of dataset `name` in `data_dir`.

    Raises:
      DataNotFoundError as `dataset_path`; InvalidInputError naming the file when dataset_info.json or
      features.json is missing, unreadable, not JSON, or not what TFDS writes (garbage, wrong types).
    """
    folder = dataset_path(data_dir, name)
    for file_name in METADATA_FILES:
        _check_metadata_file(folder / file_name)
    try:
        tfds.features.FeatureConnector.from_config(str(folder))
    except _PARSE_ERRORS as error:
        raise damaged_metadata_error(folder / "features.json", error) from None
    try:
        builder = tfds.builder_from_directory(str(folder))
        for split in builder.info.splits.values():  # parsed now, so that a damaged split list fails here
            split.filenames  # noqa: B018
    except _PARSE_ERRORS as error:
        raise damaged_metadata_error(folder / "dataset_info.json", error) from None
    return builder


def check_datasets(data_dir: str | Path, names: Sequence[str]) -> None:
    """Open the builder of each dataset of `names` (`open_builder`): a missing dataset or a damaged metadata file
    is reported before any dataset's long statistics pass or data read begins."""
    for name in names:
        open_builder(data_dir, name)


def damaged_metadata_error(path: Path, problem: object) -> InvalidInputError:
    """The InvalidInputError for a dataset metadata file (`path`) that TFDS cannot use, saying what to do."""
    detail = " ".join(str(problem).split())[:200] or type(problem).__name__
    return InvalidInputError(
        f"dataset metadata file {str(path)!r} is damaged ({detail}); regenerate the dataset (for the generated "
        "labs: python -m mosvla_jax.data.world.generate --config ...) or copy it again from its source"
    )


def _check_metadata_file(path: Path) -> None:
    """Raise damaged_metadata_error unless metadata file `path` holds a JSON object (UTF-8, as TFDS writes)."""
    try:
        value = json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise damaged_metadata_error(path, "the file is missing") from None
    except OSError as error:
        raise damaged_metadata_error(path, f"cannot be read: {error.strerror or error}") from None
    except (ValueError, RecursionError) as error:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise damaged_metadata_error(path, f"not JSON: {error}") from None
    if not isinstance(value, dict):
        raise damaged_metadata_error(path, f"a JSON {type(value).__name__}, not an object")


def read_episodes(builder: tfds.core.DatasetBuilder, split: str) -> list[dict]:
    """Read every episode of `split`, each as a nested dict of numpy arrays with a leading time axis.

    Returns:
      One dict per episode, shaped like the RLDS `steps` feature, e.g. `ep["action"]` (T, 7),
      `ep["observation"]["image"]` (T, H, W, 3) uint8, `ep["language_instruction"]` (T,) bytes.
    """
    if split not in builder.info.splits:
        raise DataNotFoundError(
            f"dataset {builder.name!r} has no split {split!r}; it has {sorted(builder.info.splits)}"
        )
    # the wrapt stubs drop `split` from the signature of the decorated as_dataset
    ds = builder.as_dataset(split=split, shuffle_files=False)  # pyright: ignore[reportCallIssue]
    ds = ds.map(
        lambda episode: episode["steps"].batch(1 << 20).get_single_element(),
        num_parallel_calls=tf.data.AUTOTUNE,
        deterministic=True,
    )
    return [_to_numpy(ep) for ep in tfds.as_numpy(ds)]


def _to_numpy(tree: Any) -> Any:
    """A nested dict of tensors -> the same nesting of numpy arrays."""
    if isinstance(tree, dict):
        return {k: _to_numpy(v) for k, v in tree.items()}
    return np.asarray(tree)
