"""The server's wire format (serving/protocol.py): arrays and maps round-trip exactly, anything else a client
can send (random bytes, mutated messages, pickles, oversized or deep messages, wrong fields) comes back as one
ProtocolError, never another exception; the envelope (peek) reads the top level as decode does, and the image
limit is checked from an array's header alone."""

from __future__ import annotations

import contextlib
import pickle
import tracemalloc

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
    MAX_REQUEST_VALUES,
    ImageLimit,
    ProtocolError,
    decode,
    encode,
    error_reply,
    parse_request,
    peek,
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


@settings(max_examples=150, deadline=None)
@given(st.dictionaries(st.text(max_size=8), values, max_size=4))
def test_the_envelope_reads_the_top_level_as_decode_does(message):
    """peek finds every field where decode does: each decodes alone to the same value, an array's header gives
    its dtype and shape, and anything else is not taken for an array."""
    envelope = peek(encode(message))
    assert envelope.spans.keys() == message.keys()
    for key, value in message.items():
        assert _equal(value, envelope.field(key, max_bytes=2**20)), key
        header = envelope.array(key)
        if isinstance(value, np.ndarray):
            assert header is not None
            assert (header.dtype.name, header.shape) == (value.dtype.name, value.shape)
        else:
            assert header is None


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_are_a_protocol_error_or_a_map(data):
    with contextlib.suppress(ProtocolError):
        assert isinstance(decode(data), dict)
    with contextlib.suppress(ProtocolError):
        envelope = peek(data)
        for key in envelope.spans:
            with contextlib.suppress(ProtocolError):
                envelope.field(key)
                envelope.array(key)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_mutated_requests_are_a_protocol_error_or_a_map(data):
    """A valid act request with bytes flipped, cut or appended anywhere, the array's header included."""
    raw = bytearray(encode({"verb": "act", "image": np.zeros((4, 4, 3), np.uint8), "instruction": "pick"}))
    for _ in range(data.draw(st.integers(1, 4))):
        position = data.draw(st.integers(0, len(raw) - 1))
        raw[position] = data.draw(st.integers(0, 255))
    raw = raw[: data.draw(st.integers(0, len(raw)))] + data.draw(st.binary(max_size=8))
    with contextlib.suppress(ProtocolError):
        envelope = peek(bytes(raw))
        for key in envelope.spans:
            with contextlib.suppress(ProtocolError):
                envelope.field(key)
                ImageLimit.for_model(32).check(envelope, key, 3)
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


def test_the_envelope_bounds_its_work_and_small_fields():
    """A request of more than MAX_REQUEST_VALUES values is refused by peek; field() decodes nothing larger than
    its limit; a payload that does not hold what its header declares is refused from the header."""
    with pytest.raises(ProtocolError, match=f"at most {MAX_REQUEST_VALUES} values"):
        peek(encode({"verb": "hello", "pad": list(range(MAX_REQUEST_VALUES + 1))}))
    envelope = peek(encode({"verb": "hello", "id": "x" * 5000, "token": "s3cret"}))
    assert envelope.field("token") == "s3cret"
    assert envelope.field("absent") is None
    with pytest.raises(ProtocolError, match="field 'id' takes 5003 bytes; at most 4096"):
        envelope.field("id")
    lying = msgpack.ExtType(ARRAY_EXT, msgpack.packb(["uint8", [1, 1000, 3]]) + b"\x00" * 8)
    with pytest.raises(ProtocolError, match="needs 1 bytes per value"):
        peek(msgpack.packb({"image": lying})).array("image")
    with pytest.raises(ProtocolError, match="bytes after the map"):
        peek(encode({"verb": "hello"}) + b"\x00")


def test_the_image_limit_is_checked_from_the_header_without_allocating():
    """An act image of 1 x 4,000,000 pixels (12 MB; the issue's was 1 x 40,000,000) is refused by the limit of a
    32-pixel model (16 x 32 a side, 64 x 32 ** 2 pixels) with the limit and the fix in the message, and checking
    it allocates under 64 KB: nothing of the payload is copied or decoded. Images within the limit pass."""
    limit = ImageLimit.for_model(32)
    assert (limit.max_side, limit.max_pixels) == (512, 65536)
    message = encode({"verb": "act", "image": np.zeros((1, 4_000_000, 3), np.uint8), "instruction": "go"})
    tracemalloc.start()
    try:
        envelope = peek(message)
        with pytest.raises(ProtocolError, match=r"1 x 4000000 pixels is over .* 512 pixels a side .* resize it"):
            limit.check(envelope, "image", 3)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 64 * 1024
    for shape, allowed in (((256, 256, 3), True), ((512, 8, 3), True), ((513, 8, 3), False), ((300, 300, 3), False)):
        envelope = peek(encode({"image": np.zeros(shape, np.uint8)}))
        if allowed:
            limit.check(envelope, "image", 3)
        else:
            with pytest.raises(ProtocolError, match="over this server's limit"):
                limit.check(envelope, "image", 3)
    with pytest.raises(ProtocolError, match="must have 4 dims"):
        limit.check(peek(encode({"images": np.zeros((8, 8, 3), np.uint8)})), "images", 4)
    limit.check(peek(encode({"image": "not an array"})), "image", 3)  # parse_request names that
    assert ImageLimit.for_model(32, max_side=1024, max_pixels=10**6).max_side == 1024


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


@given(st.integers(1, 200))
def test_a_connection_refused_again_and_again_is_read_ever_more_slowly(refused: int) -> None:
    """The pause before the server reads a connection's next message: REFUSAL_PAUSE_S after one refusal,
    doubling with each refusal in a row, never more than MAX_REFUSAL_PAUSE_S (which ten refusals reach)."""
    from mosvla_jax.serving.server import MAX_REFUSAL_PAUSE_S, REFUSAL_PAUSE_S, refusal_pause_s

    assert refusal_pause_s(1) == REFUSAL_PAUSE_S
    assert refusal_pause_s(refused) <= refusal_pause_s(refused + 1) <= MAX_REFUSAL_PAUSE_S
    assert refusal_pause_s(refused) == min(MAX_REFUSAL_PAUSE_S, REFUSAL_PAUSE_S * 2 ** (refused - 1))
    assert refusal_pause_s(10) == MAX_REFUSAL_PAUSE_S
