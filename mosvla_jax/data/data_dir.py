"""The data directory's presence, checked without TensorFlow (train.py checks it before the training loop loads)."""

from __future__ import annotations

from pathlib import Path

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
