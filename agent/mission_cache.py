"""The on-disk copy of the last accepted mission (the shell's side of :mod:`agent.applied`).

A vehicle that restarts without the base station goes on running the last mission it
accepted: the node stores the accepted :class:`protocol.Mission` message, exactly as
it is on the wire (:func:`protocol.codec.encode`), in ``AgentConfig.mission_cache_path``
(atomically: write a temporary file, fsync, rename) and hands the stored one to its
core at start. A missing cache is normal (first start); an unreadable or corrupt one is
reported and ignored (the vehicle then waits for the base station).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from protocol.codec import decode, encode
from protocol.errors import MessageError
from protocol.messages import Mission

#: A mission document is small (kilobytes); anything far larger is not ours.
MAX_CACHE_BYTES = 4 * 1024 * 1024


def load_cached(path: Path) -> tuple[Mission | None, str | None]:
    """``(mission, None)``, ``(None, None)`` if there is none, ``(None, why)`` if unusable."""
    try:
        if not path.exists():
            return None, None
        if path.stat().st_size > MAX_CACHE_BYTES:
            return None, f"{path}: larger than {MAX_CACHE_BYTES} bytes"
        msg = decode(path.read_bytes())
    except OSError as e:
        return None, f"{path}: cannot read: {e.strerror or e}"
    except MessageError as e:
        return None, f"{path}: not a mission: {e}"
    if not isinstance(msg, Mission):
        return None, f"{path}: holds a {type(msg).__name__}, not a Mission"
    return msg, None


def store(path: Path, msg: Mission) -> None:
    """Replace the cached mission with ``msg`` (atomic; raises OSError on failure)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(encode(msg))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
