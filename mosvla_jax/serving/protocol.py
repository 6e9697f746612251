"""The policy server's wire format: one msgpack map per websocket message, numpy arrays carried as a msgpack
extension (dtype name, shape, little-endian raw bytes), never pickle, with a size limit checked before parsing.

Requests are maps with a "verb" ("hello", "health", "adapt", "act") and that verb's fields; an optional "id" is
echoed in the reply. `parse_request` checks a decoded request's fields (types, array ranks and dtypes) and
raises one ProtocolError that names the field; what the policy checks itself (NaN, image sizes, a known
skill) it reports through its own InvalidInputError.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import msgpack
import numpy as np

from mosvla_jax.errors import InvalidInputError

ARRAY_EXT = 42  # the msgpack extension code of a numpy array
DTYPES = ("bool", "uint8", "int32", "int64", "float32", "float64")  # what an array in a message may be
MAX_DIMS = 6
MAX_DEPTH = 8  # nesting of maps and lists
DEFAULT_MAX_MESSAGE_BYTES = 128 * 2**20  # a 300-step demonstration of 256 x 256 images is ~60 MB
VERBS = ("hello", "health", "adapt", "act")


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


def _unpack_ext(code: int, payload: bytes) -> np.ndarray:
    if code != ARRAY_EXT:
        raise ProtocolError(f"unknown msgpack extension {code}; only numpy arrays ({ARRAY_EXT}) are accepted")
    unpacker = msgpack.Unpacker(max_buffer_size=len(payload), max_array_len=MAX_DIMS + 1, max_str_len=16)
    unpacker.feed(payload)
    try:
        header = unpacker.unpack()
    except Exception as error:
        raise ProtocolError(f"an array's header does not parse ({error})") from None
    if not (isinstance(header, list) and len(header) == 2 and header[0] in DTYPES and isinstance(header[1], list)):
        raise ProtocolError(f"an array's header must be [dtype, shape] with dtype one of {DTYPES}")
    dtype, shape = np.dtype(header[0]).newbyteorder("<"), header[1]
    if len(shape) > MAX_DIMS or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise ProtocolError(f"an array's shape must be at most {MAX_DIMS} non-negative ints, got {shape}")
    data = payload[unpacker.tell() :]
    if len(data) != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize:
        raise ProtocolError(f"an array of {dtype.name} {tuple(shape)} needs {dtype.itemsize} bytes per value")
    return np.frombuffer(data, dtype).reshape(shape).astype(dtype.newbyteorder("="))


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


def decode(data: Any, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> dict[str, Any]:
    """The bytes of one message -> the map it holds, arrays as numpy arrays. Raises ProtocolError (and nothing
    else) for text instead of bytes, more than `max_bytes`, bytes that are not one msgpack map with str keys,
    an unknown extension, a bad array, or nesting deeper than MAX_DEPTH."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError("a message must be a binary frame of msgpack, not text")
    if len(data) > max_bytes:
        raise ProtocolError(f"a message of {len(data)} bytes is over the server's limit of {max_bytes} bytes")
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
