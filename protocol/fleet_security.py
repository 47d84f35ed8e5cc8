"""One process's security: credentials, the secured Zenoh config, signing and checking.

:class:`FleetSecurity` is what the agent, the base station and ``pfleet dropout`` hold:

* secure (the default): loads ``<keys_dir>/{ca.pem, <id>.pem, <id>.key, roster.json}``;
  :meth:`zenoh_config` switches every endpoint to mutual TLS and adds the roster's
  deny-by-default ``access_control``; commands it issues are signed with a persisted
  sequence, acks it sends are signed, and :meth:`check_command` / :meth:`check_ack`
  verify what it receives;
* ``insecure=True`` (a bench): none of that, a loud warning at start, and the
  process reports ``insecure`` in its Health so the base station's view shows it.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from .acl import access_control, load_roster
from .auth import CommandGate, ReplayGuard, SequenceCounter, sign_ack, sign_command, verify_ack
from .messages import CommandAck, Message
from .pki import ROSTER_FILE, PkiError, Verifier, credentials_in

log = logging.getLogger("pfleet.security")

INSECURE_WARNING = ("INSECURE MODE: plain TCP, no access control, commands and acks are "
                    "neither signed nor verified: anyone on the network can command this "
                    "fleet (bench use only; docs/security.md)")


class SecurityError(ValueError):
    """Missing or bad security settings (the message says what to do)."""


class FleetSecurity:
    """Security of process ``id_`` (see module docstring)."""

    def __init__(self, id_: str, prefix: str, keys_dir: Path | str | None,
                 state_dir: Path | str | None = None, insecure: bool = False,
                 command_sequence: bool = False) -> None:
        self.id, self.prefix, self.insecure = id_, prefix, insecure
        self.creds = None
        self.roster: dict[str, str] = {}
        self.gate: CommandGate | None = None
        self.verifier: Verifier | None = None
        self.sequence: SequenceCounter | None = None
        if insecure:
            log.warning("%s: %s", id_, INSECURE_WARNING)
            return
        if keys_dir is None:
            raise SecurityError(
                f"{id_}: no fleet keys configured (agent config [security] keys_dir, or "
                "--keys DIR); make them with `pfleet keys`, or run a bench with "
                "insecure = true / --insecure")
        d = Path(keys_dir)
        try:
            self.creds = credentials_in(d, id_)
            self.roster = load_roster(d / ROSTER_FILE)
        except (PkiError, ValueError) as e:
            raise SecurityError(f"{id_}: {e}") from None
        if self.roster.get(id_) != self.creds.identity.role:
            raise SecurityError(f"{id_}: not in {d / ROSTER_FILE} with role "
                                f"{self.creds.identity.role!r}")
        self.keys_dir = d
        self.verifier = Verifier(self.creds.ca)
        state = Path(state_dir) if state_dir is not None else None
        self.gate = CommandGate(self.verifier, ReplayGuard(
            state / f"{id_}.replay.json" if state else None))
        if command_sequence:
            self.sequence = SequenceCounter(state / f"{id_}.seq" if state else None)

    @property
    def role(self) -> str | None:
        """The role in this process's certificate (None when insecure)."""
        return self.creds.identity.role if self.creds else None

    # ------------------------------------------------------------------ mesh
    def zenoh_config(self, spec: Any) -> Any:
        """A ``zenoh.Config`` from a :func:`protocol.mesh.make_config` spec, secured."""
        from .mesh import make_config
        from .mesh_security import use_tls

        conf = make_config(spec)
        if self.insecure:
            return conf
        d = self.keys_dir
        use_tls(conf, d / "ca.pem", d / f"{self.id}.pem", d / f"{self.id}.key")
        conf.insert_json5("access_control", json.dumps(access_control(self.prefix, self.roster)))
        return conf

    # ------------------------------------------------------------------ sending
    def sign_command(self, msg: Message, now: float | None = None) -> Message:
        """A command as sent: signed with the next sequence (unchanged when insecure)."""
        if self.creds is None:
            return msg
        assert self.sequence is not None, "made without command_sequence=True"
        return sign_command(msg, self.creds, self.sequence.next(), now)

    def sign_ack(self, ack: CommandAck, now: float | None = None) -> CommandAck:
        """An ack as sent: time-stamped and signed (unchanged when insecure)."""
        return ack if self.creds is None else sign_ack(ack, self.creds, now)

    # ------------------------------------------------------------------ receiving
    def check_command(self, payload: bytes, msg: Message, now: float | None = None) -> str | None:
        """None if a received command may run, else the refusal code (protocol.auth)."""
        return None if self.gate is None else self.gate.check(payload, msg, now)

    def check_ack(self, payload: bytes, ack: CommandAck) -> str | None:
        """None if an ack is genuinely from ``ack.sender``, else why not."""
        return None if self.verifier is None else verify_ack(payload, ack, self.verifier)
