"""Malformed safetensors headers and index files: one InvalidInputError naming the file and the problem, never
another exception (nor an allocation of the size a damaged header claims)."""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors import safe_open

from mosvla_jax.convert.safetensors_io import (
    INDEX_NAME,
    NUMPY_DTYPES,
    SINGLE_NAME,
    iter_tensors,
    read_header,
    tensor_locations,
    tensor_shapes,
    write_sharded,
)
from mosvla_jax.errors import InvalidInputError

GOOD = {
    "a": {"dtype": "F32", "shape": [2, 3], "data_offsets": [0, 24]},
    "b": {"dtype": "I8", "shape": [4], "data_offsets": [24, 28]},
}


def write_raw(path: Path, header: object, data: bytes = bytes(28), length: int | None = None) -> Path:
    """A safetensors-like file: 8-byte length (`length`, default the true one), `header` (JSON unless bytes)
    and `data`."""
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(raw) if length is None else length) + raw + data)
    return path


def with_entry(name: str, **fields: object) -> dict:
    """GOOD with the fields of entry `name` replaced (a field given as None is removed)."""
    header = json.loads(json.dumps(GOOD))
    for key, value in fields.items():
        if value is None:
            del header[name][key]
        else:
            header[name][key] = value
    return header


def test_a_valid_hand_written_header_reads(tmp_path):
    header, start = read_header(write_raw(tmp_path / SINGLE_NAME, GOOD))
    assert header == GOOD
    assert start == 8 + len(json.dumps(GOOD).encode())


@pytest.mark.parametrize(
    ("header", "length", "needle"),
    [
        (GOOD, 2**60, "claims a 1152921504606846976-byte safetensors header"),
        (GOOD, 10_000, "claims a 10000-byte"),
        (b"\xff\xfe{not json", None, "not JSON"),
        (b'{"a": ', None, "not JSON"),
        (b"[" * 100_000, None, "not JSON"),  # nesting deeper than the JSON parser recurses
        ([1, 2], None, "a JSON list, not an object"),
        ("text", None, "a JSON str, not an object"),
        ({"a": [1]}, None, "'a' is a JSON list"),
        (with_entry("a", dtype=None), None, "lacks ['dtype']"),
        (with_entry("a", shape=None), None, "lacks ['shape']"),
        (with_entry("b", data_offsets=None), None, "lacks ['data_offsets']"),
        (with_entry("a", dtype=4), None, "has dtype 4"),
        (with_entry("a", dtype=""), None, "has dtype ''"),
        (with_entry("a", shape="2,3"), None, "has shape '2,3'"),
        (with_entry("a", shape=[2.0, 3]), None, "has shape [2.0, 3]"),
        (with_entry("a", shape=[-2, -3]), None, "has shape [-2, -3]"),
        (with_entry("a", shape=[True, 6]), None, "has shape [True, 6]"),
        (with_entry("a", data_offsets=[0]), None, "has data_offsets [0]"),
        (with_entry("a", data_offsets={"begin": 0}), None, "has data_offsets {'begin': 0}"),
        (with_entry("a", data_offsets=[0, "24"]), None, "has data_offsets [0, '24']"),
        (with_entry("a", data_offsets=[24, 0]), None, "end before they begin"),
        (with_entry("b", data_offsets=[24, 2**62]), None, "is truncated: tensor 'b' ends at byte"),
        (with_entry("a", data_offsets=[0, 20]), None, "has 20 bytes for shape [2, 3] of F32 (24 bytes)"),
        (with_entry("b", data_offsets=[20, 24]), None, "overlap those of tensor 'a'"),
    ],
)
def test_a_malformed_header_is_one_clear_error(tmp_path, header, length, needle):
    path = write_raw(tmp_path / SINGLE_NAME, header, length=length)
    with pytest.raises(InvalidInputError) as caught:
        tensor_shapes(tmp_path)
    assert needle in str(caught.value)
    assert str(path) in str(caught.value)


def test_a_dtype_the_reader_does_not_know_is_refused_when_read(tmp_path):
    """A dtype name outside the whole-byte ones (a newer safetensors' packed F4, or a damaged name) leaves the
    other tensors readable; reading that tensor is one error naming the file."""
    path = write_raw(tmp_path / SINGLE_NAME, with_entry("a", dtype="F4"))
    assert tensor_shapes(tmp_path)["a"] == ((2, 3), "F4")
    assert [name for name, _ in iter_tensors(tmp_path, ["b"])] == ["b"]
    with pytest.raises(InvalidInputError, match=re.escape(f"tensor a in {path} has dtype F4, which the reader")):
        list(iter_tensors(tmp_path, ["a"]))


def test_a_short_file_and_an_unreadable_one_are_named(tmp_path):
    (tmp_path / SINGLE_NAME).write_bytes(b"\x01\x02")
    with pytest.raises(InvalidInputError, match="shorter than its header length"):
        tensor_shapes(tmp_path)
    (tmp_path / SINGLE_NAME).unlink()
    (tmp_path / SINGLE_NAME).mkdir()  # is_file() is False: no single file, no index
    with pytest.raises(InvalidInputError, match="has neither"):
        tensor_shapes(tmp_path)
    with pytest.raises(InvalidInputError, match="cannot be read"):
        read_header(tmp_path / SINGLE_NAME)


@pytest.mark.parametrize(
    ("index", "needle"),
    [
        (b"\x00garbage", "is not JSON"),
        (b"", "is not JSON"),
        (b"[1, 2]", "has no weight_map"),
        (b'{"metadata": {}}', "has no weight_map"),
        (b'{"weight_map": []}', "has no weight_map"),
        (b'{"weight_map": {}}', "has no weight_map"),
        (b'{"weight_map": {"a": 3}}', "maps tensor 'a' to 3"),
        (b'{"weight_map": {"a": ""}}', "maps tensor 'a' to ''"),
        (b'{"weight_map": {"a": "../model.safetensors"}}', "maps tensor 'a' to '../model.safetensors'"),
        (b'{"weight_map": {"a": "model-00002-of-00002.safetensors"}}', "the download is incomplete"),
    ],
)
def test_a_malformed_index_is_one_clear_error(tmp_path, index, needle):
    write_sharded(tmp_path, [("a", np.arange(6, dtype=np.float32))])
    (tmp_path / INDEX_NAME).write_bytes(index)
    with pytest.raises(InvalidInputError) as caught:
        tensor_locations(tmp_path)
    assert needle in str(caught.value)
    assert INDEX_NAME in str(caught.value)


def test_an_index_naming_a_tensor_its_shard_lacks_is_named_by_every_reader(tmp_path):
    write_sharded(tmp_path, [("a", np.arange(6, dtype=np.float32))])
    index = json.loads((tmp_path / INDEX_NAME).read_text())
    index["weight_map"]["ghost"] = index["weight_map"]["a"]
    (tmp_path / INDEX_NAME).write_text(json.dumps(index))
    with pytest.raises(InvalidInputError, match="which does not hold it"):
        tensor_shapes(tmp_path)
    with pytest.raises(InvalidInputError, match="which does not hold it"):
        list(iter_tensors(tmp_path, ["ghost"]))
    with pytest.raises(InvalidInputError, match="tensor nothing is not in the checkpoint"):
        list(iter_tensors(tmp_path, ["nothing"]))


@pytest.fixture(scope="module")
def valid_file(tmp_path_factory) -> bytes:
    """The bytes of a valid one-shard file of three small tensors (as the converter reads them)."""
    root = tmp_path_factory.mktemp("valid")
    rng = np.random.default_rng(0)
    tensors = [
        ("w", rng.standard_normal((3, 2)).astype(np.float32)),
        ("b", np.arange(5, dtype=np.int64)),
        ("m", np.array([True, False, True])),
    ]
    (shard,) = write_sharded(root, tensors)
    return shard.read_bytes()


@settings(max_examples=150, deadline=None)
@given(
    flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), max_size=4),
    cut=st.one_of(st.none(), st.floats(0, 1)),
)
def test_random_corruption_of_a_header_reads_correctly_or_is_refused(valid_file, tmp_path_factory, flips, cut):
    """Bytes flipped in the length or the header (or the file cut anywhere): the reader either returns the
    tensors the corrupted header declares (as the safetensors library reads them, when it reads them too) or
    raises InvalidInputError; never another exception."""
    length = struct.unpack("<Q", valid_file[:8])[0]
    corrupted = bytearray(valid_file)
    for where, mask in flips:
        corrupted[int(where * (8 + length))] ^= mask
    if cut is not None:
        corrupted = corrupted[: int(cut * len(corrupted))]
    root = tmp_path_factory.mktemp("corrupted")
    (root / SINGLE_NAME).write_bytes(bytes(corrupted))
    try:
        shapes = tensor_shapes(root)
        arrays = dict(iter_tensors(root, sorted(shapes)))
    except InvalidInputError as error:
        message = str(error)
    else:
        message = None
    if message is not None:
        assert SINGLE_NAME in message  # the file is named
        return
    for name, array in arrays.items():
        assert array.shape == shapes[name][0]
        assert array.dtype == np.dtype(NUMPY_DTYPES[shapes[name][1]])
    try:
        with safe_open(root / SINGLE_NAME, framework="numpy") as f:
            reference = {name: f.get_tensor(name) for name in f.keys()}  # noqa: SIM118 - safe_open has no __iter__
    except Exception:  # the library is stricter (e.g. holes between tensors): nothing to compare with
        return
    assert set(reference) == set(arrays)
    for name, array in arrays.items():
        np.testing.assert_array_equal(array, reference[name])
