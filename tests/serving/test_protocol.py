"""The server's wire format (serving/protocol.py): arrays and maps round-trip exactly, anything else a client
can send (random bytes, mutated messages, pickles, oversized or deep messages, wrong fields) comes back as one
ProtocolError, never another exception."""

from __future__ import annotations

import contextlib
import pickle

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mosvla_jax.serving.protocol import (
    ARRAY_EXT,
    DTYPES,
    MAX_DEPTH,
    ProtocolError,
    decode,
    encode,
    error_reply,
    parse_request,
    reply,
)

arrays = st.sampled_from(DTYPES).flatmap(
    lambda dtype: hnp.arrays(np.dtype(dtype), hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5))
)
scalars = st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats(allow_nan=False) | st.text()
values = st.recursive(scalars | arrays, lambda inner: st.lists(inner, max_size=3), max_leaves=8)


def _equal(a, b) -> bool:
    if isinstance(a, np.ndarray):
        same = isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        return same and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b


@settings(max_examples=150, deadline=None)
@given(st.dictionaries(st.text(max_size=8), values, max_size=4))
def test_messages_round_trip_exactly(message):
    """Every array keeps its dtype, shape and values (NaN included) and comes back writeable and native-order."""
    back = decode(encode(message))
    assert back.keys() == message.keys()
    for key, value in message.items():
        assert _equal(value, back[key]), key
        if isinstance(value, np.ndarray):
            assert back[key].flags.writeable
            assert back[key].dtype.isnative


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_are_a_protocol_error_or_a_map(data):
    with contextlib.suppress(ProtocolError):
        assert isinstance(decode(data), dict)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_mutated_requests_are_a_protocol_error_or_a_map(data):
    """A valid act request with bytes flipped, cut or appended anywhere, the array's header included."""
    raw = bytearray(encode({"verb": "act", "image": np.zeros((4, 4, 3), np.uint8), "instruction": "pick"}))
    for _ in range(data.draw(st.integers(1, 4))):
        position = data.draw(st.integers(0, len(raw) - 1))
        raw[position] = data.draw(st.integers(0, 255))
    raw = raw[: data.draw(st.integers(0, len(raw)))] + data.draw(st.binary(max_size=8))
    try:
        message = decode(bytes(raw))
    except ProtocolError:
        return
    with contextlib.suppress(ProtocolError):
        parse_request(message)


def test_pickles_objects_and_unknown_extensions_are_refused():
    with pytest.raises(ProtocolError, match="dtype object"):
        encode({"x": np.array([1, "a"], dtype=object)})
    with pytest.raises(ProtocolError, match="cannot send a"):
        encode({"x": object()})
    with pytest.raises(ProtocolError, match=r"not a msgpack message|must be a msgpack map"):
        decode(pickle.dumps({"verb": "hello"}))
    with pytest.raises(ProtocolError, match="unknown msgpack extension"):
        decode(msgpack.packb({"x": msgpack.ExtType(7, b"\x00")}))
    lying = msgpack.ExtType(ARRAY_EXT, msgpack.packb(["float32", [1000]]) + b"\x00" * 8)
    with pytest.raises(ProtocolError, match="needs 4 bytes per value"):
        decode(msgpack.packb({"x": lying}))
    with pytest.raises(ProtocolError, match="header must be"):
        decode(msgpack.packb({"x": msgpack.ExtType(ARRAY_EXT, msgpack.packb(["object", [1]]) + b"\x00")}))


def test_size_text_and_depth_limits():
    message = encode({"verb": "hello", "pad": b"\x00" * 1000})
    with pytest.raises(ProtocolError, match="over the server's limit of 100 bytes"):
        decode(message, max_bytes=100)
    assert decode(message, max_bytes=len(message))["verb"] == "hello"
    with pytest.raises(ProtocolError, match="binary frame"):
        decode('{"verb": "hello"}')
    deep: list = []
    for _ in range(MAX_DEPTH + 2):
        deep = [deep]
    with pytest.raises(ProtocolError, match="nest"):
        decode(encode({"deep": deep}))
    with pytest.raises(ProtocolError, match="must be a msgpack map"):
        decode(msgpack.packb([1, 2]))


def test_requests_are_checked_field_by_field():
    demo = {
        "verb": "adapt",
        "images": np.zeros((5, 8, 8, 3), np.uint8),
        "actions": np.zeros((5, 7), np.float32),
        "instruction": "pick up the cup",
        "id": 3,
    }
    request = parse_request(decode(encode(demo)))
    assert (request.verb, request.id, request.token) == ("adapt", 3, None)
    assert request.fields["images"].shape == (5, 8, 8, 3)
    assert parse_request({"verb": "hello", "token": "s3cret"}).token == "s3cret"
    bad = {
        "unknown verb 'fly'": {"verb": "fly"},
        "field 'images'": {**demo, "images": np.zeros((8, 8, 3), np.uint8)},
        "field 'actions' must have 2 dims of kind 'f'": {**demo, "actions": np.zeros((5, 7), np.int32)},
        "field 'instruction'": {**demo, "instruction": "  "},
        "field 'skill'": {"verb": "act", "image": np.zeros((8, 8, 3), np.uint8), "instruction": "pick"},
        "field 'token'": {"verb": "hello", "token": 7},
    }
    for expected, message in bad.items():
        with pytest.raises(ProtocolError, match=expected):
            parse_request(message)


def test_replies_carry_the_request_id():
    assert decode(reply(5, action=np.ones(7, np.float32)))["id"] == 5
    failed = decode(error_reply("unknown skill 'x'", "r1"))
    assert failed == {"ok": False, "id": "r1", "error": "unknown skill 'x'"}
