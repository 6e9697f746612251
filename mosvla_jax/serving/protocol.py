"""The policy server's wire format: one msgpack map per websocket message, numpy arrays carried as a msgpack
extension (dtype name, shape, little-endian raw bytes), never pickle, with a size limit checked before parsing.

Requests are maps with a "verb" ("hello", "health", "adapt", "act") and that verb's fields; an optional "id" is
echoed in the reply. The server reads a request in two steps: `peek` walks the map's top level without decoding
any value (an `Envelope`: where each field lies, an array's declared dtype and shape from its header alone), so
the token and the camera images' declared size (`ImageLimit`) are checked before anything is allocated for a
field's payload; then `decode` builds the values. `parse_request` checks a decoded request's fields (types,
array ranks and dtypes) and raises one ProtocolError that names the field; what the policy checks itself (NaN,
a known skill) it reports through its own InvalidInputError.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import msgpack
import numpy as np

from mosvla_jax.errors import InvalidInputError

ARRAY_EXT = 42  # the msgpack extension code of a numpy array
DTYPES = ("bool", "uint8", "int32", "int64", "float32", "float64")  # what an array in a message may be
MAX_DIMS = 6
MAX_DEPTH = 8  # nesting of maps and lists
DEFAULT_MAX_MESSAGE_BYTES = 128 * 2**20  # the most any message may take (a client's replies; a server's cap)
# A server's own limit comes from its model (`max_message_bytes_for_model`): a demonstration of this many frames at
# the model's resolution, within [MIN_MESSAGE_BYTES, DEFAULT_MAX_MESSAGE_BYTES]. Every byte a server accepts is
# copied and unmasked by websockets on its event loop before anyone looks at it (~5 ms per MB on 2 busy cores), so
# a limit far above what the model can use lets one client stall every robot (benchmarks/README.md, "Policy server").
DEMO_FRAMES_PER_MESSAGE = 512
MIN_MESSAGE_BYTES = 8 * 2**20
VERBS = ("hello", "health", "adapt", "act")
MAX_REQUEST_VALUES = 1024  # values in one request, nested ones included (its fields are arrays, strings, numbers)
MAX_SMALL_FIELD_BYTES = 4096  # the most a verb, id or token may take: `Envelope.field` decodes nothing larger
ARRAY_HEADER_BYTES = 128  # an array's [dtype, shape] header fits in these (MAX_DIMS ints, a short dtype name)
IMAGE_SIDE_FACTOR = 16  # a camera image's side may be at most this many times the model's resolution
IMAGE_PIXEL_FACTOR = 64  # ... and its pixels at most this many times the model's (an 8x8 times larger square)


class ProtocolError(InvalidInputError):
    """A message the server cannot take: not msgpack, too large, or a request with a missing or wrong field."""


def _packb(value: Any, **options: Any) -> bytes:
    packed = msgpack.packb(value, **options)
    assert packed is not None  # the stubs allow None, which packb never returns without a stream
    return packed


def _pack_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if not isinstance(value, np.ndarray):
        raise ProtocolError(f"cannot send a {type(value).__name__}: use numbers, strings, lists, maps or arrays")
    if value.dtype.name not in DTYPES:
        raise ProtocolError(f"cannot send an array of dtype {value.dtype}; use one of {DTYPES}")
    if value.ndim > MAX_DIMS:
        raise ProtocolError(f"cannot send an array of {value.ndim} dims (at most {MAX_DIMS})")
    little = np.ascontiguousarray(value, dtype=value.dtype.newbyteorder("<"))
    header = _packb([value.dtype.name, list(value.shape)])
    return msgpack.ExtType(ARRAY_EXT, header + little.tobytes())


@dataclasses.dataclass(frozen=True)
class ArrayHeader:
    """An array's declared dtype and shape, and where its raw bytes start in the extension's payload."""

    dtype: np.dtype
    shape: tuple[int, ...]
    offset: int

    @property
    def nbytes(self) -> int:
        """The bytes its values take: what the payload after the header must hold."""
        return math.prod(self.shape) * self.dtype.itemsize


def array_header(payload: bytes | memoryview) -> ArrayHeader:
    """The [dtype, shape] header at the start of an array extension's payload, read from its first
    ARRAY_HEADER_BYTES alone (nothing proportional to the array is read or allocated). Raises ProtocolError for
    a header that does not parse, an unknown dtype or a bad shape."""
    unpacker = msgpack.Unpacker(max_buffer_size=ARRAY_HEADER_BYTES, max_array_len=MAX_DIMS + 1, max_str_len=16)
    unpacker.feed(bytes(payload[:ARRAY_HEADER_BYTES]))
    try:
        header = unpacker.unpack()
    except Exception as error:
        raise ProtocolError(f"an array's header does not parse ({error})") from None
    if not (isinstance(header, list) and len(header) == 2 and header[0] in DTYPES and isinstance(header[1], list)):
        raise ProtocolError(f"an array's header must be [dtype, shape] with dtype one of {DTYPES}")
    dtype, shape = np.dtype(header[0]).newbyteorder("<"), header[1]
    if len(shape) > MAX_DIMS or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise ProtocolError(f"an array's shape must be at most {MAX_DIMS} non-negative ints, got {shape}")
    return ArrayHeader(dtype, tuple(shape), unpacker.tell())


def _unpack_ext(code: int, payload: bytes) -> np.ndarray:
    if code != ARRAY_EXT:
        raise ProtocolError(f"unknown msgpack extension {code}; only numpy arrays ({ARRAY_EXT}) are accepted")
    header = array_header(payload)
    data = memoryview(payload)[header.offset :]
    if len(data) != header.nbytes:
        raise ProtocolError(
            f"an array of {header.dtype.name} {header.shape} needs {header.dtype.itemsize} bytes per value"
        )
    return np.frombuffer(data, header.dtype).reshape(header.shape).astype(header.dtype.newbyteorder("="))


def encode(message: dict[str, Any]) -> bytes:
    """A message (a map of str keys to numbers, strings, bytes, lists, maps and numpy arrays of DTYPES) ->
    its bytes. Raises ProtocolError for anything else (an object array, a class instance)."""
    if not isinstance(message, dict):
        raise ProtocolError(f"a message is a map, got {type(message).__name__}")
    return _packb(message, default=_pack_default, use_bin_type=True)


def _depth(value: Any, level: int = 0) -> int:
    if level > MAX_DEPTH:
        return level
    if isinstance(value, dict):
        return max((_depth(v, level + 1) for v in value.values()), default=level + 1)
    if isinstance(value, list):
        return max((_depth(v, level + 1) for v in value), default=level + 1)
    return level


def _check_frame(data: Any, max_bytes: int) -> None:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError("a message must be a binary frame of msgpack, not text")
    if len(data) > max_bytes:
        raise ProtocolError(
            f"a message of {len(data)} bytes is over the server's limit of {max_bytes} bytes; send camera images "
            "at the model's resolution (hello's image_size), or start the server with a larger --max_message_mb"
        )


def decode(data: Any, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> dict[str, Any]:
    """The bytes of one message -> the map it holds, arrays as numpy arrays. Raises ProtocolError (and nothing
    else) for text instead of bytes, more than `max_bytes`, bytes that are not one msgpack map with str keys,
    an unknown extension, a bad array, or nesting deeper than MAX_DEPTH."""
    _check_frame(data, max_bytes)
    try:
        message = msgpack.unpackb(bytes(data), ext_hook=_unpack_ext, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except Exception as error:  # msgpack raises several types (ExtraData, FormatError, StackError, ValueError...)
        raise ProtocolError(f"not a msgpack message ({type(error).__name__}: {error})") from None
    if not isinstance(message, dict):
        raise ProtocolError(f"a message must be a msgpack map, got {type(message).__name__}")
    if _depth(message) > MAX_DEPTH:
        raise ProtocolError(f"a message may nest maps and lists at most {MAX_DEPTH} deep")
    return message


# The msgpack formats by first byte (msgpack spec): a value of fixed length; a str / bin / ext whose length
# field of n bytes follows (ext: then a type byte); an array / map whose count field of n bytes follows.
_FIXED_LENGTH = {0xCA: 5, 0xCB: 9, 0xCC: 2, 0xCD: 3, 0xCE: 5, 0xCF: 9, 0xD0: 2, 0xD1: 3, 0xD2: 5, 0xD3: 9}
_FIXED_LENGTH |= {0xD4: 3, 0xD5: 4, 0xD6: 6, 0xD7: 10, 0xD8: 18}  # fixext 1, 2, 4, 8, 16 (+ marker, type)
_SIZED = {0xC4: (1, 0), 0xC5: (2, 0), 0xC6: (4, 0), 0xD9: (1, 0), 0xDA: (2, 0), 0xDB: (4, 0)}  # bin, str
_SIZED |= {0xC7: (1, 1), 0xC8: (2, 1), 0xC9: (4, 1)}  # ext 8, 16, 32: length bytes, then the type byte
_COUNTED = {0xDC: (2, 1), 0xDD: (4, 1), 0xDE: (2, 2), 0xDF: (4, 2)}  # array 16/32, map 16/32 (2 values an entry)
_EXT_MARKERS = {0xC7: 2, 0xC8: 3, 0xC9: 5, 0xD4: 1, 0xD5: 1, 0xD6: 1, 0xD7: 1, 0xD8: 1}  # bytes before the type


def _length(data: memoryview, start: int, size: int) -> int:
    if start + size > len(data):
        raise ProtocolError("not a msgpack message (it ends inside a value)")
    return int.from_bytes(data[start : start + size], "big")


def _head(data: memoryview, pos: int) -> tuple[int, int]:
    """The value starting at data[pos]: (where its own bytes end, how many values it holds: 0 but for an array
    or map, whose values follow)."""
    if pos >= len(data):
        raise ProtocolError("not a msgpack message (it ends inside a value)")
    first = data[pos]
    if first <= 0x7F or first >= 0xE0 or first in (0xC0, 0xC2, 0xC3):  # fixints, nil, false, true
        end, values = pos + 1, 0
    elif first <= 0x8F:  # fixmap
        end, values = pos + 1, 2 * (first & 0x0F)
    elif first <= 0x9F:  # fixarray
        end, values = pos + 1, first & 0x0F
    elif first <= 0xBF:  # fixstr
        end, values = pos + 1 + (first & 0x1F), 0
    elif first in _FIXED_LENGTH:
        end, values = pos + _FIXED_LENGTH[first], 0
    elif first in _SIZED:
        size, extra = _SIZED[first]
        end, values = pos + 1 + size + extra + _length(data, pos + 1, size), 0
    elif first in _COUNTED:
        size, per_entry = _COUNTED[first]
        end, values = pos + 1 + size, per_entry * _length(data, pos + 1, size)
    else:  # 0xC1, never used
        raise ProtocolError(f"not a msgpack message (byte {first:#x} at {pos})")
    if end > len(data):
        raise ProtocolError("not a msgpack message (it ends inside a value)")
    return end, values


def _skip(data: memoryview, pos: int, budget: int) -> tuple[int, int]:
    """Where the value at data[pos] (nested values included) ends, and what is left of `budget` (values that
    may still be read); nothing is decoded. Raises ProtocolError past MAX_DEPTH or the budget."""
    remaining = [1]  # values still to read at each open level
    while remaining:
        if not remaining[-1]:
            remaining.pop()
            continue
        remaining[-1] -= 1
        budget -= 1
        if budget < 0:
            raise ProtocolError(f"a request may hold at most {MAX_REQUEST_VALUES} values (its fields are arrays)")
        pos, values = _head(data, pos)
        if values:
            if len(remaining) > MAX_DEPTH:
                raise ProtocolError(f"a message may nest maps and lists at most {MAX_DEPTH} deep")
            remaining.append(values)
    return pos, budget


@dataclasses.dataclass(frozen=True)
class Envelope:
    """A message's top-level map read without decoding its values: `spans` maps each str key to where its
    value's bytes lie in `data` (a view of `message`, the bytes received). `field` decodes one small value;
    `array` reads an array field's header alone; `decode` decodes the whole message."""

    message: Any
    data: memoryview
    spans: dict[str, tuple[int, int]]
    max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES

    def field(self, key: str, max_bytes: int = MAX_SMALL_FIELD_BYTES) -> Any:
        """The value of `key` decoded alone (None when absent). Raises ProtocolError when it takes more than
        `max_bytes` (a verb, id or token is short) or does not decode."""
        if key not in self.spans:
            return None
        start, end = self.spans[key]
        if end - start > max_bytes:
            raise ProtocolError(f"field {key!r} takes {end - start} bytes; at most {max_bytes} are read")
        try:
            return msgpack.unpackb(self.data[start:end], ext_hook=_unpack_ext, raw=False, strict_map_key=True)
        except ProtocolError:
            raise
        except Exception as error:
            raise ProtocolError(f"field {key!r} does not decode ({type(error).__name__}: {error})") from None

    def array(self, key: str) -> ArrayHeader | None:
        """The declared dtype and shape of field `key` when it is an array (None when absent or not an array
        extension: `parse_request` says what is wrong with it), from its header alone. Raises ProtocolError for
        a bad header or a payload that does not hold the values the header declares."""
        if key not in self.spans:
            return None
        start, end = self.spans[key]
        first = self.data[start]
        if first not in _EXT_MARKERS:
            return None
        begin = start + _EXT_MARKERS[first]  # the extension's type byte; its payload follows
        if self.data[begin] != ARRAY_EXT:
            return None  # `decode` refuses the unknown extension
        header = array_header(self.data[begin + 1 : end])
        if end - (begin + 1 + header.offset) != header.nbytes:
            raise ProtocolError(
                f"field {key!r}: an array of {header.dtype.name} {header.shape} needs {header.dtype.itemsize} "
                "bytes per value"
            )
        return header

    def decode(self) -> dict[str, Any]:
        """The whole message decoded (`decode`)."""
        return decode(self.message, self.max_bytes)


def peek(data: Any, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> Envelope:
    """The Envelope of one message: its size checked as `decode` does and its top-level map walked, at most
    MAX_REQUEST_VALUES values and MAX_DEPTH levels, with nothing decoded or copied. Raises ProtocolError for
    text, more than `max_bytes`, or bytes that are not one msgpack map."""
    _check_frame(data, max_bytes)
    try:
        view = memoryview(data).cast("B")
    except TypeError as error:  # a memoryview that is not one contiguous run of bytes
        raise ProtocolError(f"a message must be one contiguous run of bytes ({error})") from None
    pos, entries = _head(view, 0)
    first = view[0]
    if not (0x80 <= first <= 0x8F or first in (0xDE, 0xDF)):
        raise ProtocolError("a message must be a msgpack map")
    budget, spans = MAX_REQUEST_VALUES, {}
    for _ in range(entries // 2):
        key_start = pos
        pos, budget = _skip(view, pos, budget)
        value_start = pos
        pos, budget = _skip(view, pos, budget)
        key = view[key_start]
        if 0xA0 <= key <= 0xBF or key in (0xD9, 0xDA, 0xDB):  # a str key (anything else: `decode` decides)
            try:
                name = msgpack.unpackb(view[key_start:value_start], raw=False)
            except Exception as error:
                raise ProtocolError(f"not a msgpack message (a key does not decode: {error})") from None
            spans[name] = (value_start, pos)
    if pos != len(view):
        raise ProtocolError(f"not a msgpack message ({len(view) - pos} bytes after the map)")
    return Envelope(data, view, spans, max_bytes)


def max_message_bytes_for_model(image_size: int) -> int:
    """The default message limit of a server whose model sees image_size x image_size images: room for a
    DEMO_FRAMES_PER_MESSAGE-frame demonstration at that resolution (and 1 MiB of the rest), clipped to
    [MIN_MESSAGE_BYTES, DEFAULT_MAX_MESSAGE_BYTES]. 8 MiB for a 32 px model, ~74 MiB for a 224 px one."""
    need = DEMO_FRAMES_PER_MESSAGE * int(image_size) ** 2 * 3 + 2**20
    return int(min(max(need, MIN_MESSAGE_BYTES), DEFAULT_MAX_MESSAGE_BYTES))


@dataclasses.dataclass(frozen=True)
class ImageLimit:
    """The largest camera image a server takes, derived from the model's resolution (`for_model`): at most
    `max_side` pixels a side and `max_pixels` in all. The model sees image_size x image_size whatever it gets,
    so a larger image only costs the server its resizing (and every other robot its wait)."""

    image_size: int
    max_side: int
    max_pixels: int

    @classmethod
    def for_model(cls, image_size: int, max_side: int | None = None, max_pixels: int | None = None) -> ImageLimit:
        """IMAGE_SIDE_FACTOR x image_size a side and IMAGE_PIXEL_FACTOR x image_size ** 2 pixels, or the given
        limits."""
        return cls(
            image_size,
            max_side or IMAGE_SIDE_FACTOR * image_size,
            max_pixels or IMAGE_PIXEL_FACTOR * image_size**2,
        )

    def check(self, envelope: Envelope, key: str, ndim: int) -> None:
        """Raise ProtocolError unless field `key`, when an array, declares `ndim` dims whose (H, W) (the 3rd
        and 2nd last) are within the limit: read from its header, before anything is decoded."""
        header = envelope.array(key)
        if header is None:
            return
        if len(header.shape) != ndim:
            raise ProtocolError(f"field {key!r} must have {ndim} dims, got shape {header.shape}")
        height, width = header.shape[-3], header.shape[-2]
        if max(height, width) > self.max_side or height * width > self.max_pixels:
            size = f"{self.image_size} x {self.image_size}"
            raise ProtocolError(
                f"field {key!r}: a camera image of {height} x {width} pixels is over this server's limit of "
                f"{self.max_side} pixels a side and {self.max_pixels} pixels an image (the model sees {size}); "
                f"resize it on the robot, e.g. to {size}, and send that"
            )


@dataclasses.dataclass(frozen=True)
class Request:
    """One checked request: verb, its fields, and the client's id (echoed in the reply) and token."""

    verb: str
    fields: dict[str, Any]
    id: Any = None
    token: str | None = None


def _array(message: dict, key: str, ndim: int, kinds: str) -> np.ndarray:
    value = message.get(key)
    if not isinstance(value, np.ndarray):
        raise ProtocolError(f"field {key!r} must be a numpy array of {ndim} dims")
    if value.ndim != ndim or value.dtype.kind not in kinds:
        raise ProtocolError(f"field {key!r} must have {ndim} dims of kind {kinds!r}, got {value.dtype} {value.shape}")
    return value


def _text(message: dict, key: str) -> str:
    value = message.get(key)
    if not isinstance(value, str) or not value.strip():
        raise ProtocolError(f"field {key!r} must be a non-empty string")
    return value


def parse_request(message: dict[str, Any]) -> Request:
    """Check a decoded request. adapt: images (T, H, W, 3) uint8, actions (T, d_a) float, instruction; optional
    statistics (a dataset name). act: image (H, W, 3) uint8, instruction, skill (a skill id or dataset name).
    hello / health: nothing. Raises ProtocolError naming the verb or field."""
    verb = message.get("verb")
    if verb not in VERBS:
        raise ProtocolError(f"unknown verb {verb!r}; use one of {VERBS}")
    token = message.get("token")
    if token is not None and not isinstance(token, str):
        raise ProtocolError("field 'token' must be a string")
    fields: dict[str, Any] = {}
    if verb == "adapt":
        fields["images"] = _array(message, "images", 4, "u")
        fields["actions"] = _array(message, "actions", 2, "f")
        fields["instruction"] = _text(message, "instruction")
        if message.get("statistics") is not None:
            fields["statistics"] = _text(message, "statistics")
    elif verb == "act":
        fields["image"] = _array(message, "image", 3, "u")
        fields["instruction"] = _text(message, "instruction")
        fields["skill"] = _text(message, "skill")
    return Request(verb, fields, message.get("id"), token)


def reply(request_id: Any = None, **fields: Any) -> bytes:
    """An "ok" reply's bytes: {"ok": True, "id": request_id, **fields}."""
    return encode({"ok": True, "id": request_id, **fields})


def error_reply(error: str, request_id: Any = None) -> bytes:
    """An error reply's bytes: {"ok": False, "id": request_id, "error": the message}."""
    return encode({"ok": False, "id": request_id, "error": str(error)})
