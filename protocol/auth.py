"""Signed commands and acknowledgements (pure: no I/O but the optional state files).

Wire rules (protocol/README.md, "Signed commands", schema v2):

* The signed bytes of a message are ``b"pfleet-sig-v2\\0"`` followed by the
  *canonical msgpack* of its wire map without the ``sig`` key: maps with keys sorted by
  their UTF-8 bytes (recursively), every float as float64, every int in its shortest
  form, str as str, bytes as bin. The signature is Ed25519 (RFC 8032) by the key of the
  certificate in ``cert``, which the fleet CA issued to ``issuer`` (its CN).
* A Mission, VehicleCommand or LinkCommand carries ``issuer``, ``issued``, ``seq``,
  ``expires``, ``cert`` and ``sig``; a CommandAck carries ``time``, ``cert``, ``sig``.

:func:`sign_command` / :func:`sign_ack` make signed messages; :class:`CommandGate`
verifies a received command's payload (certificate, signature, role, time, sequence)
and names the refusal; :func:`verify_ack` checks an acknowledgement.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import msgpack
from cryptography.exceptions import InvalidSignature

from .codec import to_wire, unpack
from .errors import MessageError
from .messages import CommandAck, LinkCommand, Message, Mission, VehicleCommand
from .pki import Credentials, Identity, PkiError, Verifier

DOMAIN = b"pfleet-sig-v2\x00"
#: Which issuer roles may send which command type.
ISSUER_ROLES: dict[type[Message], tuple[str, ...]] = {
    Mission: ("base",), VehicleCommand: ("base",), LinkCommand: ("base", "tool"),
}
#: Roles whose acknowledgements the base station and tools accept.
ACK_ROLES = ("agent", "target")
#: Lifetime given to a command when it is signed, s (the base re-signs every re-send).
DEFAULT_TTL_S = 30.0
#: Longest lifetime an agent accepts, s (a command valid for longer is refused).
MAX_TTL_S = 600.0
#: Clock difference tolerated between issuer and receiver, s.
CLOCK_SKEW_S = 5.0
#: Refusal codes (CommandAck.reason and the ``auth.refused.<code>`` counters).
REASONS = ("unsigned", "bad_certificate", "issuer_mismatch", "bad_signature", "wrong_role",
           "expired", "not_yet_valid", "replayed")
#: Sequences of one issuer accepted out of order (within this many of the highest).
REPLAY_WINDOW = 64


def _canonical(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _canonical(x[k]) for k in sorted(x, key=lambda k: str(k).encode())}
    if isinstance(x, list | tuple):
        return [_canonical(e) for e in x]
    return x


def signed_bytes(wire: dict[str, Any]) -> bytes:
    """The bytes a signature covers: DOMAIN + canonical msgpack of ``wire`` minus ``sig``."""
    body = {k: v for k, v in wire.items() if k != "sig"}
    return DOMAIN + msgpack.packb(_canonical(body), use_bin_type=True)


def _sign(msg: Message, creds: Credentials) -> Message:
    unsigned = dataclasses.replace(msg, sig=b"")  # type: ignore[type-var]
    sig = creds.private_key.sign(signed_bytes(to_wire(unsigned)))
    return dataclasses.replace(unsigned, sig=sig)


def sign_command(msg: Message, creds: Credentials, seq: int, now: float | None = None,
                 ttl: float = DEFAULT_TTL_S) -> Message:
    """``msg`` (Mission, VehicleCommand or LinkCommand) signed by ``creds`` with ``seq``."""
    if type(msg) not in ISSUER_ROLES:
        raise TypeError(f"{type(msg).__name__} is not a command")
    now = time.time() if now is None else now
    m = dataclasses.replace(msg, issuer=creds.identity.id, issued=now, seq=seq,  # type: ignore
                            expires=now + ttl, cert=creds.cert_der)
    return _sign(m, creds)


def sign_ack(ack: CommandAck, creds: Credentials, now: float | None = None) -> CommandAck:
    """``ack`` stamped with the time and signed by the acknowledging vehicle."""
    now = time.time() if now is None else now
    return _sign(dataclasses.replace(ack, time=now, cert=creds.cert_der), creds)  # type: ignore


def _verify_payload(payload: bytes, verifier: Verifier) -> tuple[dict[str, Any], Identity]:
    """Check the signature of a payload; (wire map, signer) or MessageError(reason)."""
    wire = unpack(payload)
    if not isinstance(wire, dict):
        raise MessageError("unsigned")
    sig, cert = wire.get("sig"), wire.get("cert")
    if not isinstance(sig, bytes) or not sig or not isinstance(cert, bytes) or not cert:
        raise MessageError("unsigned")
    try:
        who = verifier.identity(cert)
    except PkiError:
        raise MessageError("bad_certificate") from None
    try:
        who.public_key.verify(sig, signed_bytes(wire))
    except InvalidSignature:
        raise MessageError("bad_signature") from None
    return wire, who


def verify_ack(payload: bytes, ack: CommandAck, verifier: Verifier) -> str | None:
    """None if ``ack`` (decoded from ``payload``) is signed by vehicle ``ack.sender``; else why."""
    try:
        _, who = _verify_payload(payload, verifier)
    except MessageError as e:
        return str(e)
    if who.id != ack.sender:
        return "issuer_mismatch"
    if who.role not in ACK_ROLES:
        return "wrong_role"
    return None


class ReplayGuard:
    """Per-issuer sequence memory: a sequence is accepted once, and after a restart
    only above the highest accepted before it (persisted in ``path`` when given)."""

    def __init__(self, path: Path | str | None = None, window: int = REPLAY_WINDOW) -> None:
        self.path = Path(path) if path is not None else None
        self.window = window
        self.high: dict[str, int] = {}
        if self.path is not None and self.path.exists():
            try:
                data = json.loads(self.path.read_text())
                self.high = {str(k): int(v) for k, v in data.items()}
            except (ValueError, OSError, AttributeError) as e:
                raise ValueError(f"{self.path}: unreadable replay state ({e})") from e
        self._floor = dict(self.high)  # nothing at or below this was seen by this process
        self._seen: dict[str, set[int]] = {}

    def check(self, issuer: str, seq: int) -> bool:
        """Whether ``seq`` of ``issuer`` is new (and then remember it)."""
        high = self.high.get(issuer, -1)
        seen = self._seen.setdefault(issuer, set())
        if seq <= self._floor.get(issuer, -1) or seq in seen or seq <= high - self.window:
            return False
        seen.add(seq)
        if seq > high:
            self.high[issuer] = seq
            self._seen[issuer] = {s for s in seen if s > seq - self.window}
            self._save()
        return True

    def _save(self) -> None:
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        with open(tmp, "w") as f:  # atomic, survives a crash of the process; no fsync:
            json.dump(self.high, f)  # one per new command blocked the loop (K = 16), and
        os.replace(tmp, self.path)  # after a power cut the 30 s expiry has passed


class SequenceCounter:
    """An issuer's strictly increasing sequence, also across restarts.

    ``next()`` = max(last + 1, Unix time in ms): increasing even if the state file is
    lost, as long as the clock does not go back. The file reserves blocks of ``block``
    so it is written once per ``block`` commands, not for every one.
    """

    def __init__(self, path: Path | str | None = None, block: int = 1000) -> None:
        self.path = Path(path) if path is not None else None
        self.block = block
        self._last = 0
        self._reserved = 0
        if self.path is not None and self.path.exists():
            try:
                self._last = self._reserved = int(self.path.read_text().strip() or 0)
            except (ValueError, OSError) as e:
                raise ValueError(f"{self.path}: unreadable sequence state ({e})") from e

    def next(self) -> int:
        """The next sequence number."""
        self._last = max(self._last + 1, int(time.time() * 1000))
        if self._last > self._reserved:
            self._reserved = self._last + self.block
            if self.path is not None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                tmp = self.path.with_suffix(".tmp")
                with open(tmp, "w") as f:
                    f.write(str(self._reserved))
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, self.path)
        return self._last


class CommandGate:
    """The agent's check of received commands: :meth:`check` returns None or a reason."""

    def __init__(self, verifier: Verifier, guard: ReplayGuard,
                 skew_s: float = CLOCK_SKEW_S) -> None:
        self.verifier, self.guard, self.skew_s = verifier, guard, skew_s

    def check(self, payload: bytes, msg: Message, now: float | None = None) -> str | None:
        """None if the command in ``payload`` may run; else a code from :data:`REASONS`."""
        roles = ISSUER_ROLES.get(type(msg))
        if roles is None:
            raise TypeError(f"{type(msg).__name__} is not a command")
        try:
            _, who = _verify_payload(payload, self.verifier)
        except MessageError as e:
            return str(e)
        m: Any = msg
        if who.id != m.issuer:
            return "issuer_mismatch"
        if who.role not in roles:
            return "wrong_role"
        now = time.time() if now is None else now
        if m.issued > now + self.skew_s:
            return "not_yet_valid"
        if now > m.expires + self.skew_s or m.expires - m.issued > MAX_TTL_S:
            return "expired"
        if not self.guard.check(who.id, m.seq):
            return "replayed"
        return None
