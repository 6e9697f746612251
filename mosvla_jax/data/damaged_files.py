"""Name the damaged file when TensorFlow reports lost data ("truncated record", "corrupted record").

TF's DataLossError names neither the dataset nor the file of a mixture. On that (rare) path the record framing
of every tfrecord file of the datasets involved is walked (8-byte length, 4-byte length CRC, data, 4-byte data
CRC; headers only, so it is quick even for large files) to find the files that end inside a record.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from pathlib import Path

from mosvla_jax.errors import InvalidInputError

HEADER = 12  # uint64 length + uint32 masked CRC of the length
FOOTER = 4  # uint32 masked CRC of the data


def is_truncated(path: str | Path) -> bool:
    """True if the tfrecord file at `path` ends inside a record (its last record was cut short)."""
    size = Path(path).stat().st_size
    position = 0
    with open(path, "rb") as handle:
        while position < size:
            if size - position < HEADER:
                return True
            handle.seek(position)
            (length,) = struct.unpack("<Q", handle.read(8))
            position += HEADER + length + FOOTER
    return position != size


def tfrecord_files(data_dir: str | Path, name: str) -> list[Path]:
    """The tfrecord files of dataset `name` under the TFDS `data_dir` (every version, every split)."""
    return sorted(p for p in (Path(data_dir) / name).rglob("*.tfrecord*") if p.is_file())


def data_loss_error(error: Exception, data_dir: str | Path, names: Sequence[str]) -> InvalidInputError:
    """One InvalidInputError for a tf DataLossError met while reading datasets `names`: it names the damaged
    file(s) when the framing walk finds them, else the datasets that were being read."""
    detail = str(getattr(error, "message", error)).strip().splitlines()[0][:200]
    damaged = [(name, path) for name in names for path in tfrecord_files(data_dir, name) if is_truncated(path)]
    if damaged:
        listing = "; ".join(f"dataset {name!r}: {str(path)!r}" for name, path in damaged)
        return InvalidInputError(
            f"truncated data file(s) ({listing}): TensorFlow reports {detail!r}. Copy or "
            "regenerate the dataset again (python -m mosvla_jax.data.world.generate for the "
            "generated labs)"
        )
    return InvalidInputError(
        f"a data file of dataset(s) {list(names)} under {str(data_dir)!r} is damaged: "
        f"TensorFlow reports {detail!r}. Copy or regenerate the dataset again"
    )
