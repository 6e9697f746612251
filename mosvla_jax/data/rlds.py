"""Open RLDS/TFDS datasets from a local data_dir and read whole episodes as numpy arrays."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mosvla_jax.data.tf_setup import tf, tfds
from mosvla_jax.errors import DataNotFoundError

GENERATE_HINT = "generate the default dataset with `make data` (python -m mosvla_jax.data.world.generate --config ...)"


def require_data_dir(data_dir: str | Path) -> Path:
    """Return `data_dir` as a Path; raise DataNotFoundError (saying how to fill it) if it is missing or empty."""
    root = Path(data_dir)
    if not root.is_dir() or not any(root.iterdir()):
        raise DataNotFoundError(
            f"data directory {str(root)!r} is missing or empty; {GENERATE_HINT}, "
            "or point config.data.data_dir at a TFDS data_dir"
        )
    return root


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
    """Return the read-only TFDS builder of dataset `name` in `data_dir`."""
    return tfds.builder_from_directory(str(dataset_path(data_dir, name)))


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
