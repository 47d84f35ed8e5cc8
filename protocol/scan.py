"""Structural pre-scan of msgpack bytes: bound a payload's cost before building objects.

``msgpack.unpackb`` allocates every container as it is announced (an array header
claiming 10 000 elements costs 80 kB before a single element is read), so a small
hostile payload can expand a hundredfold in memory. :func:`scan` walks the bytes with
no allocation beyond a counter and rejects, with :class:`MessageError`, any payload
that has more than ``MAX_WIRE_NODES`` objects, nests deeper than ``MAX_WIRE_DEPTH``,
announces a str, bin, array or map longer than the limits of :mod:`protocol.limits`,
uses ext types, or does not end exactly where its one top-level object ends.
Its cost is bounded by ``MAX_WIRE_NODES`` loop turns whatever the input.
"""

from __future__ import annotations

import struct

from .errors import MessageError
from .limits import (
    MAX_ARRAY_LEN,
    MAX_BIN_BYTES,
    MAX_MAP_LEN,
    MAX_STR_BYTES,
    MAX_WIRE_DEPTH,
    MAX_WIRE_NODES,
)

# fixed-size scalars: type byte -> payload bytes after it
_FIXED = {0xC0: 0, 0xC2: 0, 0xC3: 0, 0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4,
          0xCF: 8, 0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8}
# sized: type byte -> (kind, width of the length field)
_SIZED = {0xD9: ("str", 1), 0xDA: ("str", 2), 0xDB: ("str", 4), 0xC4: ("bin", 1),
          0xC5: ("bin", 2), 0xC6: ("bin", 4), 0xDC: ("array", 2), 0xDD: ("array", 4),
          0xDE: ("map", 2), 0xDF: ("map", 4)}
_LIMIT = {"str": MAX_STR_BYTES, "bin": MAX_BIN_BYTES, "array": MAX_ARRAY_LEN,
          "map": MAX_MAP_LEN}
_UINT = {1: struct.Struct(">B"), 2: struct.Struct(">H"), 4: struct.Struct(">I")}


def _action(b: int) -> tuple[int, int]:
    """What byte ``b`` starts: (kind, n) with kind 0 skip n bytes, 1 open a container of
    n children, 2 a str/bin/array/map whose length is a big-endian uint of n bytes,
    3 not allowed."""
    if b <= 0x7F or b >= 0xE0:  # fixint
        return (0, 0)
    if b <= 0x8F:  # fixmap: keys and values
        return (1, (b & 0x0F) * 2)
    if b <= 0x9F:  # fixarray
        return (1, b & 0x0F)
    if b <= 0xBF:  # fixstr
        return (0, b & 0x1F)
    if b in _FIXED:
        return (0, _FIXED[b])
    if b in _SIZED:
        return (2, _SIZED[b][1])
    return (3, 0)  # 0xC1 (never used) and the ext types


#: _action() of every byte value, looked up once per object
_ACTIONS = tuple(_action(b) for b in range(256))


def scan(data: bytes) -> int:
    """Check ``data``'s structure against the limits; returns the number of objects."""
    n = len(data)
    pos = 0
    nodes = 0
    actions = _ACTIONS
    # stack of remaining child counts of the open containers
    stack: list[int] = [1]
    while stack:
        if stack[-1] == 0:
            stack.pop()
            continue
        stack[-1] -= 1
        nodes += 1
        if nodes > MAX_WIRE_NODES:
            raise MessageError(f"more than {MAX_WIRE_NODES} msgpack objects")
        if pos >= n:
            raise MessageError("truncated msgpack")
        b = data[pos]
        pos += 1
        kind, k = actions[b]
        if kind == 0:
            pos += k
            continue
        if kind == 1:
            if k:
                if len(stack) > MAX_WIRE_DEPTH:
                    raise MessageError(f"msgpack nested deeper than {MAX_WIRE_DEPTH}")
                stack.append(k)
            continue
        if kind == 3:
            raise MessageError(f"msgpack type 0x{b:02x} not allowed")
        what = _SIZED[b][0]
        if pos + k > n:
            raise MessageError("truncated msgpack")
        length = _UINT[k].unpack_from(data, pos)[0]
        pos += k
        if length > _LIMIT[what]:
            raise MessageError(f"msgpack {what} of {length} > {_LIMIT[what]}")
        if what in ("str", "bin"):
            pos += length
        elif length:
            if len(stack) > MAX_WIRE_DEPTH:
                raise MessageError(f"msgpack nested deeper than {MAX_WIRE_DEPTH}")
            stack.append(length * 2 if what == "map" else length)
    if pos != n:
        raise MessageError("truncated msgpack" if pos > n else "trailing bytes after msgpack")
    return nodes
