"""encode/decode: msgpack payloads with a schema version and a message type.

Wire layout (see README.md): a msgpack map ``{"v": 1, "t": <type>, <field>: <value>...}``.
Bulk arrays are maps ``{"dtype": "<f4"|"<u4", "shape": [..], "data": <bin>}``
(little-endian, C order); small vectors/matrices are msgpack arrays of floats.
Unknown fields are ignored; missing fields with a default take the default;
unknown schema versions and message types are rejected.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import msgpack
import numpy as np

from ._check import BULK_DTYPES
from .errors import MessageError
from .limits import (
    MAX_ARRAY_LEN,
    MAX_BIN_BYTES,
    MAX_MAP_LEN,
    MAX_PAYLOAD_BYTES,
    MAX_STR_BYTES,
)
from .messages import MESSAGE_TYPES, Message
from .scan import scan

#: Schema version written by ``encode``.
SCHEMA_VERSION = 2
#: Schema versions ``decode`` accepts (v2 adds the signed-command fields; README.md).
SUPPORTED_VERSIONS = frozenset({1, 2})
_FIELDS = {cls: dataclasses.fields(cls) for cls in MESSAGE_TYPES.values()}  # type: ignore[arg-type]
#: per type, (name, bulk dtype or None, required) of each field: to_wire's and
#: from_wire's loops
_SPECS = {cls: tuple((f.name, f.metadata.get("bulk"),
                      f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
                     for f in fields) for cls, fields in _FIELDS.items()}


def _array_to_wire(a: np.ndarray, dtype: str) -> dict[str, Any]:
    # a message's bulk arrays are C-contiguous arrays of their dtype already
    # (protocol._check.bulk_array): tobytes() is the C-order data with no cast
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def _array_from_wire(name: str, w: Any, dtype: str) -> np.ndarray:
    if not isinstance(w, dict):
        raise MessageError(f"{name}: expected an array map {{dtype, shape, data}}")
    if w.get("dtype") != dtype:
        raise MessageError(f"{name}: dtype must be {dtype!r}, got {w.get('dtype')!r:.20}")
    shape, data = w.get("shape"), w.get("data")
    if not isinstance(shape, list) or not 1 <= len(shape) <= 4 or not all(
        isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**32 for s in shape
    ):
        raise MessageError(f"{name}: bad shape")
    if not isinstance(data, bytes):
        raise MessageError(f"{name}: data must be bin")
    n = 1
    for s in shape:
        n *= s
    dt = BULK_DTYPES[dtype]
    if n * dt.itemsize != len(data):
        raise MessageError(f"{name}: {len(data)} bytes do not match shape {shape}")
    a = np.frombuffer(data, dtype=dt)
    return a if len(shape) == 1 else a.reshape(shape)


def _value_to_wire(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, tuple):
        return list(v)
    return v


def to_wire(msg: Message) -> dict[str, Any]:
    """The msgpack-ready map of a message (envelope included)."""
    out: dict[str, Any] = {"v": SCHEMA_VERSION, "t": msg.TYPE}
    for name, dt, _ in _SPECS[type(msg)]:
        v = getattr(msg, name)
        if dt:
            if v is not None:  # an optional bulk field not set: absent from the wire
                out[name] = _array_to_wire(v, dt)
        else:
            out[name] = _value_to_wire(v)
    return out


def encode(msg: Message) -> bytes:
    """Serialise a message to its wire bytes."""
    if not isinstance(msg, Message) or type(msg) not in _FIELDS:
        raise MessageError(f"not a protocol message: {type(msg).__name__}")
    return msgpack.packb(to_wire(msg), use_bin_type=True)


def from_wire(d: Any, expected_type: type | tuple[type, ...] | None = None) -> Message:
    """Build a message from an unpacked map (envelope checked, fields validated)."""
    if not isinstance(d, dict):
        raise MessageError(f"payload is not a map but {type(d).__name__}")
    v = d.get("v")
    if isinstance(v, bool) or not isinstance(v, int):
        raise MessageError("missing or non-integer schema version 'v'")
    if v not in SUPPORTED_VERSIONS:
        raise MessageError(f"unsupported schema version {v}")
    t = d.get("t")
    cls = MESSAGE_TYPES.get(t) if isinstance(t, str) else None
    if cls is None:
        raise MessageError(f"unknown message type {t!r:.40}")
    if expected_type is not None and not issubclass(cls, expected_type):
        raise MessageError(f"expected {_names(expected_type)}, got {t!r}")
    kwargs: dict[str, Any] = {}
    for name, dt, required in _SPECS[cls]:
        if name not in d:
            if required:
                raise MessageError(f"{t}: missing field {name!r}")
            continue
        kwargs[name] = _array_from_wire(name, d[name], dt) if dt else d[name]
    return cls(**kwargs)


def _names(t: type | tuple[type, ...]) -> str:
    ts = t if isinstance(t, tuple) else (t,)
    return "/".join(getattr(x, "TYPE", x.__name__) for x in ts)


def unpack(data: bytes | bytearray | memoryview) -> Any:
    """msgpack bytes to plain objects, within :mod:`protocol.limits` (MessageError if not).

    :func:`protocol.scan.scan` bounds the structure first (object count, depth, every
    container's length), then msgpack's own per-container limits apply as well.
    """
    data = bytes(data)
    if len(data) > MAX_PAYLOAD_BYTES:
        raise MessageError(f"payload of {len(data)} bytes > {MAX_PAYLOAD_BYTES}")
    scan(data)
    try:
        return msgpack.unpackb(
            data, raw=False, use_list=True, strict_map_key=True, max_bin_len=MAX_BIN_BYTES,
            max_str_len=MAX_STR_BYTES, max_array_len=MAX_ARRAY_LEN, max_map_len=MAX_MAP_LEN,
            max_ext_len=0)
    except Exception as e:  # msgpack raises many types for garbage
        raise MessageError(f"not msgpack: {type(e).__name__}: {e!s:.80}") from e


def decode(
    data: bytes | bytearray | memoryview, expected_type: type | tuple[type, ...] | None = None
) -> Message:
    """Parse and validate wire bytes; raises :class:`MessageError` for anything bad.

    ``expected_type``: a message class (or tuple of them) the payload must be.
    Never raises any other exception for any input bytes.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f"payload must be bytes, got {type(data).__name__}")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise MessageError(f"payload of {len(data)} bytes > {MAX_PAYLOAD_BYTES}")
    d = unpack(data)
    try:
        return from_wire(d, expected_type)
    except MessageError:
        raise
    except Exception as e:  # defence in depth: nothing but MessageError leaves decode
        raise MessageError(f"invalid message: {type(e).__name__}: {e!s:.80}") from e
