"""Shared MAVLink plumbing for the vehicle link and the vehicle simulator.

* :data:`mavutil` / :data:`mavlink`: pymavlink forced to MAVLink 2 and the
  ``ardupilotmega`` dialect *before* any connection is opened (otherwise pymavlink
  switches dialect objects when it sees its first v2 byte, dropping signing state).
* :func:`load_signing_key`: a 32-byte MAVLink 2 signing key from a file.
* :class:`RateLimitedLog` and :class:`Counters` (the process shell's,
  :mod:`protocol.shell`): bad input is counted and logged, at most one line per key
  per interval.
* :func:`classify_bad_data`: which counter a pymavlink ``BAD_DATA`` belongs to.
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

from protocol.shell import Counters, RateLimiter  # noqa: E402  (the shell's, shared)

mavutil.set_dialect("ardupilotmega")
mavlink = mavutil.mavlink

__all__ = [
    "Counters",
    "RateLimitedLog",
    "SigningKeyError",
    "classify_bad_data",
    "load_signing_key",
    "mavlink",
    "mavutil",
    "open_connection",
]


class SigningKeyError(ValueError):
    """The signing key file is missing or unusable."""


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """Read a MAVLink 2 signing key (32 bytes) from ``path``.

    Accepted contents: exactly 32 raw bytes; 64 hex digits; or any other text, used as
    a passphrase and hashed with SHA-256 (what MAVProxy's ``signing setup`` and
    Mission Planner do), surrounding whitespace stripped.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"cannot read signing key file {p}: {exc}") from exc
    if len(raw) == 32:
        return raw
    text = raw.strip()
    if not text:
        raise SigningKeyError(f"signing key file {p} is empty")
    try:
        if len(text) == 64:
            return bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        pass
    return hashlib.sha256(text).digest()


def classify_bad_data(reason: str) -> str:
    """Counter name for a pymavlink BAD_DATA ``reason``."""
    r = reason.lower()
    if "signature" in r:
        return "bad_signature"
    if "crc" in r:
        return "bad_crc"
    return "bad_data"


class RateLimitedLog:
    """Logs at most one line per key every ``interval_s``; says how many were skipped
    (:class:`protocol.shell.RateLimiter` bound to a logger)."""

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self._limiter = RateLimiter(interval_s)

    def log(self, key: str, level: int, msg: str, *args: object) -> None:
        """Log ``msg % args`` under ``key`` unless one was logged recently."""
        self._limiter.log(self.logger, key, level, msg, *args)


def open_connection(endpoint: str, source_system: int, source_component: int,
                    baud: int = 57600, signing_key: bytes | None = None,
                    allow_unsigned: bool = False) -> mavutil.mavfile:
    """Open any pymavlink connection string, MAVLink 2, optionally signed.

    ``endpoint`` examples: ``udpin:127.0.0.1:14550``, ``udpout:127.0.0.1:14550``,
    ``tcp:127.0.0.1:5760``, ``tcpin:0.0.0.0:5760``, ``/dev/ttyUSB0`` (with ``baud``),
    or ``/dev/ttyUSB0,921600``. With a signing key, outgoing messages are signed and
    incoming unsigned or wrongly signed ones are rejected unless ``allow_unsigned``.
    """
    device, sep, rate = endpoint.partition(",")
    if sep and rate.isdigit():
        baud = int(rate)
    conn = mavutil.mavlink_connection(device, baud=baud, source_system=source_system,
                                      source_component=source_component, autoreconnect=True)
    conn.mav.robust_parsing = True
    if signing_key is not None:
        conn.setup_signing(signing_key, sign_outgoing=True,
                           allow_unsigned_callback=(lambda _mav, _msgid: True)
                           if allow_unsigned else None)
    return conn
