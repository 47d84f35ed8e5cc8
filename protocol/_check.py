"""Validation/coercion helpers shared by the message types.

Each helper returns the normalised value or raises :class:`MessageError` naming the
field. Integers are accepted where floats are expected (other encoders may write
``5`` for ``5.0``); booleans are never accepted as numbers.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from .errors import MessageError
from .limits import MAX_DEPTH, MAX_ID, MAX_NODES, MAX_TEXT

_ID_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")
_INT64 = (-(2**63), 2**63 - 1)


def ident(name: str, v: Any) -> str:
    """An identifier usable as one key-expression chunk: ``[A-Za-z0-9_.-]{1,64}``."""
    if not isinstance(v, str) or not (1 <= len(v) <= MAX_ID) or not _ID_RE.match(v):
        raise MessageError(
            f"{name}: expected an id matching [A-Za-z0-9_.-]{{1,{MAX_ID}}}, got {v!r:.80}"
        )
    return v


def text(name: str, v: Any, max_len: int = MAX_TEXT) -> str:
    """A free-text string of at most ``max_len`` characters."""
    if not isinstance(v, str):
        raise MessageError(f"{name}: expected str, got {type(v).__name__}")
    if len(v) > max_len:
        raise MessageError(f"{name}: string longer than {max_len}")
    return v


def choice(name: str, v: Any, allowed: tuple[str, ...]) -> str:
    """One of ``allowed``."""
    if not isinstance(v, str) or v not in allowed:
        raise MessageError(f"{name}: expected one of {allowed}, got {v!r:.80}")
    return v


def real(name: str, v: Any, lo: float | None = None, hi: float | None = None) -> float:
    """A finite float (ints accepted), optionally within ``[lo, hi]``."""
    if type(v) is float:  # what msgpack decodes: skip the isinstance chain (every message)
        f = v
    elif isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
        raise MessageError(f"{name}: expected a number, got {type(v).__name__}")
    else:
        try:
            f = float(v)
        except OverflowError as e:  # huge int
            raise MessageError(f"{name}: number out of range") from e
    if not math.isfinite(f):
        raise MessageError(f"{name}: not finite ({f})")
    if lo is not None and f < lo:
        raise MessageError(f"{name}: {f} < {lo}")
    if hi is not None and f > hi:
        raise MessageError(f"{name}: {f} > {hi}")
    return f


def opt_real(name: str, v: Any, lo: float | None = None, hi: float | None = None) -> float | None:
    """``None`` or a finite float."""
    return None if v is None else real(name, v, lo, hi)


def integer(name: str, v: Any, lo: int | None = None, hi: int | None = None) -> int:
    """An int (not bool) within int64 and optionally ``[lo, hi]``."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise MessageError(f"{name}: expected an int, got {type(v).__name__}")
    i = int(v)
    lo = _INT64[0] if lo is None else lo
    hi = _INT64[1] if hi is None else hi
    if not lo <= i <= hi:
        raise MessageError(f"{name}: {i} outside [{lo}, {hi}]")
    return i


def boolean(name: str, v: Any) -> bool:
    """A bool (ints are not accepted)."""
    if not isinstance(v, (bool, np.bool_)):
        raise MessageError(f"{name}: expected a bool, got {type(v).__name__}")
    return bool(v)


def _numeric(v: Any, ndim: int) -> bool:
    """Whether every element of a nested list/array ``v`` (``ndim`` deep) is a number."""
    if isinstance(v, np.ndarray):
        return v.dtype.kind in "iuf"
    if ndim == 0:
        return not isinstance(v, (bool, np.bool_)) and isinstance(
            v, (int, float, np.integer, np.floating))
    return isinstance(v, (list, tuple)) and all(_numeric(x, ndim - 1) for x in v)


def _finite_floats(v: Any, shape: tuple[int, ...]) -> bool:
    """Whether ``v`` is a list (of lists) of exactly ``shape`` holding only finite
    Python floats: what msgpack decodes, checked without numpy's per-call costs."""
    if type(v) is not list or len(v) != shape[0]:
        return False
    if len(shape) == 1:
        return all(type(x) is float and x - x == 0.0 for x in v)  # inf - inf, nan: nan
    return all(_finite_floats(x, shape[1:]) for x in v)


def small_vector(name: str, v: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A small fixed-shape float64 array (finite), read-only."""
    if _finite_floats(v, shape):  # a decoded message: no need for the general checks
        a = np.array(v, dtype=np.float64)
        a.setflags(write=False)
        return a
    try:
        a = np.array(v, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as e:
        raise MessageError(f"{name}: not a numeric array of shape {shape}") from e
    if a.shape != shape:
        raise MessageError(f"{name}: expected shape {shape}, got {a.shape}")
    if not _numeric(v, len(shape)):  # np.array() above also turns "1.5", True, b"1" into floats
        raise MessageError(f"{name}: expected numbers (not str or bool)")
    if not np.isfinite(a).all():
        raise MessageError(f"{name}: not finite")
    a.setflags(write=False)
    return a


def bulk_array(
    name: str, v: Any, dtype: str, shape: tuple[int | None, ...], max_rows: int, min_rows: int = 0
) -> np.ndarray:
    """A bulk array coerced to ``dtype`` with ``shape`` (None = any length), read-only.

    Float arrays must be finite after the cast (float64 values overflowing float32
    become inf and are rejected). Integer arrays must not change value in the cast.
    """
    if not isinstance(v, np.ndarray):
        try:
            v = np.asarray(v)
        except (TypeError, ValueError) as e:
            raise MessageError(f"{name}: not an array") from e
    if v.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, v.shape, strict=True)
    ):
        raise MessageError(f"{name}: expected shape {shape}, got {v.shape}")
    if not min_rows <= v.shape[0] <= max_rows:
        raise MessageError(f"{name}: {v.shape[0]} rows, allowed {min_rows}..{max_rows}")
    target = BULK_DTYPES[dtype]
    if v.dtype.kind not in "biuf" or v.dtype.kind == "b":
        raise MessageError(f"{name}: expected a numeric array, got dtype {v.dtype}")
    if target.kind == "f":
        if v.dtype == target:  # no cast (every array decoded from the wire)
            a = np.ascontiguousarray(v)
        else:
            with np.errstate(over="ignore", invalid="ignore"):
                a = np.ascontiguousarray(v, dtype=target)
        if not np.isfinite(a).all():
            raise MessageError(f"{name}: not finite")
    else:
        if v.dtype.kind == "f" and not np.isfinite(v).all():
            raise MessageError(f"{name}: not finite")
        info = np.iinfo(target)
        if v.size and (v.min() < info.min or v.max() > info.max):
            raise MessageError(f"{name}: values outside {target}")
        a = np.ascontiguousarray(v, dtype=target)
        if v.dtype.kind == "f" and not np.array_equal(a, v):
            raise MessageError(f"{name}: non-integer values")
    if a is v and not _views_bytes(v):  # a view of immutable bytes needs no copy
        a = a.copy()
    a.setflags(write=False)
    return a


#: the bulk dtypes by wire name
BULK_DTYPES = {name: np.dtype(name) for name in ("<f4", "<u4")}


def _views_bytes(a: np.ndarray) -> bool:
    """Whether ``a``'s memory is an immutable ``bytes`` object (a decoded wire array)."""
    base: Any = a
    while isinstance(base, np.ndarray):
        base = base.base
    return isinstance(base, bytes)


def plain(name: str, v: Any) -> Any:
    """A document of plain types: None, bool, int (int64), finite float, str, list, dict[str, ...].

    Returns a normalised copy (tuples become lists). Depth and node count are limited.
    """
    count = [0]

    def walk(x: Any, depth: int, path: str) -> Any:
        count[0] += 1
        if count[0] > MAX_NODES:
            raise MessageError(f"{name}: more than {MAX_NODES} nodes")
        if depth > MAX_DEPTH:
            raise MessageError(f"{name}: nested deeper than {MAX_DEPTH}")
        if x is None or isinstance(x, (bool, str)):
            if isinstance(x, str) and len(x) > MAX_TEXT:
                raise MessageError(f"{path}: string longer than {MAX_TEXT}")
            return x
        if isinstance(x, (int, np.integer)):
            return integer(path, x)
        if isinstance(x, (float, np.floating)):
            return real(path, x)
        if isinstance(x, (list, tuple)):
            return [walk(e, depth + 1, f"{path}[{i}]") for i, e in enumerate(x)]
        if isinstance(x, dict):
            out = {}
            for k, e in x.items():
                if not isinstance(k, str):
                    raise MessageError(f"{path}: non-string key {k!r:.40}")
                out[k] = walk(e, depth + 1, f"{path}.{k}")
            return out
        raise MessageError(f"{path}: {type(x).__name__} is not a plain type")

    return walk(v, 0, name)


def plain_dict(name: str, v: Any) -> dict:
    """A plain document whose top level is a dict."""
    if not isinstance(v, dict):
        raise MessageError(f"{name}: expected a map, got {type(v).__name__}")
    return plain(name, v)


def counters(name: str, v: Any) -> dict[str, int]:
    """A flat map of str -> non-negative int."""
    if not isinstance(v, dict):
        raise MessageError(f"{name}: expected a map, got {type(v).__name__}")
    if len(v) > 10_000:
        raise MessageError(f"{name}: too many counters")
    out: dict[str, int] = {}
    for k, c in v.items():
        out[text(f"{name} key", k, 256)] = integer(f"{name}.{k}", c, lo=0)
    return out


def blob(name: str, v: Any, max_len: int) -> bytes:
    """A byte string (msgpack bin) of at most ``max_len`` bytes."""
    if isinstance(v, (bytearray, memoryview)):
        v = bytes(v)
    if not isinstance(v, bytes):
        raise MessageError(f"{name}: expected bin, got {type(v).__name__}")
    if len(v) > max_len:
        raise MessageError(f"{name}: {len(v)} bytes > {max_len}")
    return v
