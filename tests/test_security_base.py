"""The base station's side of security, driven without a network: forged acks are thrown
away and counted, the view shows insecure processes, refusals and forged acks."""

from __future__ import annotations

from pathlib import Path

import pytest

from agent.mission import load
from basestation.main import BaseStation
from protocol.auth import sign_ack
from protocol.codec import encode
from protocol.fleet_security import FleetSecurity, SecurityError
from protocol.inbox import Inbox, Received
from protocol.keys import Keys
from protocol.messages import CommandAck, Health
from protocol.pki import credentials_in, init_ca, issue

MISSION1 = Path(__file__).resolve().parents[1] / "sim" / "missions" / "mission1.toml"


class _Log:
    def write(self, *args, **kwargs) -> None:
        pass


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys")
    init_ca(d)
    for i, r in (("base", "base"), ("a1", "agent"), ("a2", "agent"), ("t", "target")):
        issue(d, i, r)
    return d


def _base(keys, insecure=False):
    m = load(MISSION1)
    sec = FleetSecurity("base", m.prefix, None if insecure else keys, None, insecure,
                        command_sequence=True)
    return BaseStation(m, Keys(m.prefix), Inbox(), 0.0, security=sec, log=_Log())


def test_only_acks_signed_by_the_named_vehicle_count(keys):
    base = _base(keys)
    # a1's mission (until every vehicle acked it the mission clock waits: no plan commands)
    entry = next(e for e in base.tracker.outbox.entries.values() if e.recipient == "a1")
    assert entry.aliases
    k = base.keys.ack("a1")

    def hear(ack: CommandAck) -> None:
        base.handle(Received(k, encode(ack), ack, 0), now=1.0)

    hear(CommandAck(entry.command_id, "a1", True))  # unsigned: anyone could send it
    hear(sign_ack(CommandAck(entry.command_id, "a1", True), credentials_in(keys, "a2")))
    assert not entry.acked
    assert base.auth_counters == {"auth.bad_ack.unsigned": 1, "auth.bad_ack.issuer_mismatch": 1}
    hear(sign_ack(CommandAck(entry.command_id, "a1", True), credentials_in(keys, "a1")))
    assert entry.acked and entry.ok
    frame = base.frame(2.0)
    assert "acks thrown away: issuer_mismatch 1, unsigned 1" in frame
    assert "INSECURE" not in frame


def test_heard_link_commands_show_only_when_a_vehicle_would_accept_them(keys):
    from protocol.auth import sign_command
    from protocol.messages import LinkCommand

    base = _base(keys)
    k = base.keys.link_command("a1")
    spec = {"links": ["*"], "model": "dropout", "duration": 5.0}
    forged = sign_command(LinkCommand("x.a1", spec), credentials_in(keys, "a2"), 1)
    base.handle(Received(k, encode(forged), forged, 0), now=1.0)
    assert base.external == {} and base.auth_counters == {"auth.bad_link.wrong_role": 1}
    genuine = sign_command(LinkCommand("d.a1", spec), credentials_in(keys, "base"), 2)
    base.handle(Received(k, encode(genuine), genuine, 0), now=1.0)
    assert "d" in base.external
    assert "links thrown away: wrong_role 1" in base.frame(2.0)


def test_view_flags_insecure_processes_and_refusals(keys):
    base = _base(keys, insecure=True)
    h = Health("a1", "agent", 1.0, {"auth.refused.replayed": 2, "auth.refused.unsigned": 1},
               insecure=True)
    base.monitor.on_message(base.keys.health("a1"), h, 1.0)
    frame = base.frame(2.0)
    assert "!! INSECURE (no TLS, unsigned commands): a1, base" in frame
    assert "refused commands: a1 replayed 2,unsigned 1" in frame


def test_secure_by_default_needs_keys(keys, tmp_path):
    with pytest.raises(SecurityError, match="pfleet keys"):
        FleetSecurity("base", "pfleet", None)
    with pytest.raises(SecurityError, match="a9"):
        FleetSecurity("a9", "pfleet", keys)  # no such identity
