"""Sharded safetensors checkpoints (the Hugging Face layout), read and written one tensor at a time.

A checkpoint directory holds either one `model.safetensors`, or shards `model-00001-of-0000N.safetensors` with a
`model.safetensors.index.json` whose `weight_map` names the shard of every tensor. Reading never loads more
than one tensor; writing holds at most one shard.

Tensors are read with plain file reads at the offsets of the safetensors header (an 8-byte little-endian
header length, a JSON header {name: {"dtype", "shape", "data_offsets": [begin, end]}}, then the data), not
through a memory map: a mapped shard keeps every page it touched resident until it is closed, so resident
memory would grow to the size of the shard being read.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path

import ml_dtypes
import numpy as np
from safetensors.numpy import save_file

from mosvla_jax.errors import InvalidInputError

INDEX_NAME = "model.safetensors.index.json"
SINGLE_NAME = "model.safetensors"
NUMPY_DTYPES = {
    "BF16": ml_dtypes.bfloat16,
    "F16": np.float16,
    "F32": np.float32,
    "F64": np.float64,
    "I64": np.int64,
    "I32": np.int32,
    "I16": np.int16,
    "I8": np.int8,
    "U8": np.uint8,
    "BOOL": np.bool_,
}


def read_header(path: str | Path) -> tuple[dict[str, dict], int]:
    """The safetensors header of file `path` ({name: {"dtype", "shape", "data_offsets"}}, metadata dropped)
    and the byte offset where the tensor data starts."""
    with open(path, "rb") as f:
        prefix = f.read(8)
        if len(prefix) != 8:
            raise InvalidInputError(f"{path} is not a safetensors file (shorter than its header length)")
        (length,) = struct.unpack("<Q", prefix)
        try:
            header = json.loads(f.read(length))
        except ValueError as error:
            raise InvalidInputError(f"{path} is not a safetensors file (its header is not JSON)") from error
    header.pop("__metadata__", None)
    return header, 8 + length


def _read_tensor(f, info: dict, data_start: int, name: str) -> np.ndarray:
    if info["dtype"] not in NUMPY_DTYPES:
        raise InvalidInputError(f"tensor {name} has dtype {info['dtype']}, which the reader does not know")
    begin, end = info["data_offsets"]
    out = np.empty(end - begin, np.uint8)
    f.seek(data_start + begin)
    if f.readinto(out.data) != end - begin:
        raise InvalidInputError(f"tensor {name} is truncated in {f.name}; the download is incomplete")
    return out.view(NUMPY_DTYPES[info["dtype"]]).reshape(info["shape"])


def tensor_locations(checkpoint_dir: str | Path) -> dict[str, Path]:
    """Map every tensor name of a checkpoint directory to the safetensors file that holds it.

    Takes the directory; returns {name: file path}. Raises InvalidInputError when the directory has neither
    an index nor a single `model.safetensors`, or when the index names a shard that is not there.
    """
    root = Path(checkpoint_dir)
    index = root / INDEX_NAME
    if index.is_file():
        weight_map = json.loads(index.read_text())["weight_map"]
        files = {shard: root / shard for shard in set(weight_map.values())}
        missing = sorted(shard for shard, path in files.items() if not path.is_file())
        if missing:
            raise InvalidInputError(
                f"{index} lists shards that are not in {root}: {missing}; the download is "
                "incomplete, fetch the missing files"
            )
        return {name: files[shard] for name, shard in weight_map.items()}
    single = root / SINGLE_NAME
    if single.is_file():
        return {name: single for name in read_header(single)[0]}
    raise InvalidInputError(
        f"{root} has neither {INDEX_NAME} nor {SINGLE_NAME}; point SRC at the directory of "
        "an OpenVLA Hugging Face checkpoint"
    )


def tensor_shapes(checkpoint_dir: str | Path) -> dict[str, tuple[tuple[int, ...], str]]:
    """Shape and safetensors dtype name ("BF16", "F32", ...) of every tensor, read from the headers only.

    Takes the checkpoint directory; returns {name: (shape, dtype)}.
    """
    locations = tensor_locations(checkpoint_dir)
    headers = {path: read_header(path)[0] for path in set(locations.values())}
    shapes = {}
    for name, path in locations.items():
        if name not in headers[path]:
            raise InvalidInputError(f"the index puts tensor {name} in {path.name}, which does not hold it")
        info = headers[path][name]
        shapes[name] = (tuple(int(d) for d in info["shape"]), info["dtype"])
    return shapes


def iter_tensors(checkpoint_dir: str | Path, names: Iterable[str]) -> Iterator[tuple[str, np.ndarray]]:
    """Yield (name, array) for `names` in the given order, reading one tensor at a time.

    Takes the checkpoint directory and tensor names; arrays keep the stored dtype (bf16 as ml_dtypes.bfloat16).
    Files are opened once per run of consecutive names in the same file.
    """
    locations = tensor_locations(checkpoint_dir)
    current: Path | None = None
    handle = None
    header: dict[str, dict] = {}
    data_start = 0
    try:
        for name in names:
            path = locations[name]
            if path != current:
                if handle is not None:
                    handle.close()
                header, data_start = read_header(path)
                handle = open(path, "rb")  # noqa: SIM115 - kept open across the tensors of one shard, closed below
                current = path
            yield name, _read_tensor(handle, header[name], data_start, name)
    finally:
        if handle is not None:
            handle.close()


def write_sharded(
    checkpoint_dir: str | Path, tensors: Iterable[tuple[str, np.ndarray]], max_shard_bytes: int = 2 * 1024**3
) -> list[Path]:
    """Write tensors as Hugging Face safetensors shards plus `model.safetensors.index.json`.

    Takes the output directory, an iterable of (name, array) (consumed lazily: at most one shard is held in
    memory) and the shard size limit in bytes. Returns the shard paths. Shards are named
    `model-0000i-of-0000N.safetensors` once N is known.
    """
    root = Path(checkpoint_dir)
    root.mkdir(parents=True, exist_ok=True)
    temp_paths: list[Path] = []
    weight_map: dict[str, int] = {}
    shard: dict[str, np.ndarray] = {}
    size = 0
    total = 0

    def flush() -> None:
        nonlocal shard, size
        if shard:
            path = root / f"shard-{len(temp_paths):05d}.tmp"
            save_file(shard, str(path), metadata={"format": "pt"})
            temp_paths.append(path)
            shard, size = {}, 0

    for name, array in tensors:
        array = np.ascontiguousarray(array)
        if shard and size + array.nbytes > max_shard_bytes:
            flush()
        shard[name] = array
        weight_map[name] = len(temp_paths)
        size += array.nbytes
        total += array.nbytes
    flush()
    n = len(temp_paths)
    final = [root / f"model-{i + 1:05d}-of-{n:05d}.safetensors" for i in range(n)]
    for tmp, path in zip(temp_paths, final, strict=True):
        tmp.rename(path)
    index = {"metadata": {"total_size": total}, "weight_map": {k: final[i].name for k, i in weight_map.items()}}
    (root / INDEX_NAME).write_text(json.dumps(index, indent=2))
    return final
