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

import io
import json
import math
import os
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import NoReturn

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


# bytes per element of the whole-byte safetensors dtypes, for checking each tensor's byte range (a dtype not
# listed, e.g. a packed sub-byte one of a newer safetensors, is left for the reader to refuse when it is read)
DTYPE_BYTES = {
    "BOOL": 1,
    "U8": 1,
    "I8": 1,
    "F8_E5M2": 1,
    "F8_E4M3": 1,
    "I16": 2,
    "U16": 2,
    "F16": 2,
    "BF16": 2,
    "I32": 4,
    "U32": 4,
    "F32": 4,
    "I64": 8,
    "U64": 8,
    "F64": 8,
}
MAX_HEADER_BYTES = 100_000_000  # the safetensors library's own limit on the JSON header
DAMAGED_HINT = "the file is damaged or not a safetensors file; download the checkpoint again"


def read_header(path: str | Path) -> tuple[dict[str, dict], int]:
    """The safetensors header of file `path` ({name: {"dtype", "shape", "data_offsets"}}, metadata dropped)
    and the byte offset where the tensor data starts.

    Raises InvalidInputError naming the file and the problem when the header is not a valid safetensors header:
    a length past the end of the file (checked before anything is allocated), not a UTF-8 JSON object, an entry
    without a dtype name, a shape of integers >= 0 or data_offsets [begin, end] inside the data, byte ranges
    that overlap or do not hold shape x dtype bytes.
    """
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed by the with below
    except OSError as error:
        raise InvalidInputError(f"{path} cannot be read ({error.strerror or error})") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        prefix = f.read(8)
        if len(prefix) != 8:
            raise InvalidInputError(f"{path} is not a safetensors file (shorter than its header length)")
        (length,) = struct.unpack("<Q", prefix)
        if length > min(size - 8, MAX_HEADER_BYTES):
            raise InvalidInputError(
                f"{path} claims a {length}-byte safetensors header but the file has {size} bytes "
                f"(the limit is {MAX_HEADER_BYTES}); {DAMAGED_HINT}"
            )
        raw = f.read(length)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (ValueError, RecursionError) as error:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise InvalidInputError(f"{path} is not a safetensors file (its header is not JSON: {error})") from None
    if not isinstance(header, dict):
        raise InvalidInputError(
            f"{path} is not a safetensors file (its header is a JSON {type(header).__name__}, not an object)"
        )
    header.pop("__metadata__", None)
    _check_entries(path, header, size - 8 - length)
    return header, 8 + length


def _check_entries(path: str | Path, header: dict, data_bytes: int) -> None:
    """Raise InvalidInputError for the first entry of `header` that is not a valid tensor description within
    `data_bytes` bytes of data, or for two tensors whose byte ranges overlap."""

    def fail(name: str, problem: str) -> NoReturn:
        raise InvalidInputError(f"{path}: the header entry of tensor {name!r} {problem}; {DAMAGED_HINT}")

    def is_int(value: object) -> bool:
        return isinstance(value, int) and not isinstance(value, bool) and value >= 0

    ranges = []
    for name, info in header.items():
        if not isinstance(info, dict):
            fail(name, f"is a JSON {type(info).__name__}, not an object")
        missing = [key for key in ("dtype", "shape", "data_offsets") if key not in info]
        if missing:
            fail(name, f"lacks {missing}")
        dtype, shape, offsets = info["dtype"], info["shape"], info["data_offsets"]
        if not isinstance(dtype, str) or not dtype:
            fail(name, f"has dtype {dtype!r}, not a safetensors dtype name such as 'BF16'")
        if not isinstance(shape, list) or not all(is_int(d) for d in shape):
            fail(name, f"has shape {shape!r}, not a list of integers >= 0")
        if not isinstance(offsets, list) or len(offsets) != 2 or not all(is_int(o) for o in offsets):
            fail(name, f"has data_offsets {offsets!r}, not [begin, end] integers >= 0")
        begin, end = offsets
        if begin > end:
            fail(name, f"has data_offsets {offsets} that end before they begin")
        if end > data_bytes:
            raise InvalidInputError(
                f"{path} is truncated: tensor {name!r} ends at byte {end} of the data, which holds only "
                f"{data_bytes} bytes; the download is incomplete, fetch the file again"
            )
        expected = math.prod(shape) * DTYPE_BYTES.get(dtype, 0)
        if dtype in DTYPE_BYTES and end - begin != expected:
            fail(name, f"has {end - begin} bytes for shape {shape} of {dtype} ({expected} bytes)")
        ranges.append((begin, end, name))
    previous_end, previous = 0, ""
    for begin, end, name in sorted(r for r in ranges if r[1] > r[0]):  # an empty tensor overlaps nothing
        if begin < previous_end:
            fail(name, f"has bytes [{begin}, {end}) that overlap those of tensor {previous!r}")
        previous_end, previous = end, name


def _read_tensor(f: io.BufferedReader, info: dict, data_start: int, name: str) -> np.ndarray:
    if info["dtype"] not in NUMPY_DTYPES:
        raise InvalidInputError(
            f"tensor {name} in {f.name} has dtype {info['dtype']}, which the reader does not know "
            f"(it reads {sorted(NUMPY_DTYPES)})"
        )
    begin, end = info["data_offsets"]
    out = np.empty(end - begin, np.uint8)
    f.seek(data_start + begin)
    if f.readinto(out.data) != end - begin:
        raise InvalidInputError(f"tensor {name} is truncated in {f.name}; the download is incomplete")
    return out.view(NUMPY_DTYPES[info["dtype"]]).reshape(info["shape"])


def read_index(index: Path) -> dict[str, str]:
    """The weight_map ({tensor name: shard file name}) of the index file `index`.

    Raises InvalidInputError naming the file when it is not a UTF-8 JSON object with a non-empty "weight_map"
    object of string shard names, each a file name in the index's own directory.
    """
    try:
        value = json.loads(index.read_bytes().decode("utf-8"))
    except OSError as error:
        raise InvalidInputError(f"{index} cannot be read ({error.strerror or error})") from None
    except (ValueError, RecursionError) as error:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise InvalidInputError(f"{index} is not JSON ({error}); download the checkpoint's index again") from None
    weight_map = value.get("weight_map") if isinstance(value, dict) else None
    if not isinstance(weight_map, dict) or not weight_map:
        raise InvalidInputError(
            f"{index} has no weight_map object naming the shard of each tensor; download the checkpoint's index again"
        )
    for name, shard in weight_map.items():
        if not isinstance(shard, str) or not shard or Path(shard).name != shard or shard in (".", ".."):
            raise InvalidInputError(
                f"{index} maps tensor {name!r} to {shard!r}, not the name of a shard file beside it; download "
                "the checkpoint's index again"
            )
    return weight_map


def tensor_locations(checkpoint_dir: str | Path) -> dict[str, Path]:
    """Map every tensor name of a checkpoint directory to the safetensors file that holds it.

    Takes the directory; returns {name: file path}. Raises InvalidInputError when the directory has neither
    an index nor a single `model.safetensors`, when the index is malformed (`read_index`), or when it names a
    shard that is not there.
    """
    root = Path(checkpoint_dir)
    index = root / INDEX_NAME
    if index.is_file():
        weight_map = read_index(index)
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
            path = locations.get(name)
            if path is None:
                raise InvalidInputError(f"tensor {name} is not in the checkpoint {checkpoint_dir}")
            if path != current or handle is None:
                if handle is not None:
                    handle.close()
                header, data_start = read_header(path)
                handle = open(path, "rb")  # noqa: SIM115 - kept open across the tensors of one shard, closed below
                current = path
            if name not in header:
                raise InvalidInputError(f"the index puts tensor {name} in {path}, which does not hold it")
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
