"""Fleet identities (protocol.pki) and signed commands/acks (protocol.auth), pure parts."""

from __future__ import annotations

import dataclasses
import stat

import msgpack
import pytest

from protocol.auth import (
    CommandGate,
    ReplayGuard,
    SequenceCounter,
    sign_ack,
    sign_command,
    signed_bytes,
    verify_ack,
)
from protocol.codec import decode, encode
from protocol.messages import CommandAck, LinkCommand, Mission, VehicleCommand
from protocol.pki import PkiError, Verifier, credentials_in, init_ca, issue, list_identities


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys")
    init_ca(d)
    for i, role in (("base", "base"), ("a1", "agent"), ("a2", "agent"), ("t", "target"),
                    ("tool", "tool")):
        issue(d, i, role)
    return d


def test_keys_layout_modes_and_roles(fleet):
    for name in ("ca.key", "a1.key", "a1.mavlink.key", "base.key"):
        assert stat.S_IMODE((fleet / name).stat().st_mode) == 0o600, name
    assert not (fleet / "base.mavlink.key").exists()  # only vehicles drive an autopilot
    assert len(bytes.fromhex((fleet / "a1.mavlink.key").read_text().strip())) == 32
    assert {i.id: i.role for i in list_identities(fleet)} == {
        "base": "base", "a1": "agent", "a2": "agent", "t": "target", "tool": "tool"}
    with pytest.raises(PkiError, match="already exists"):
        issue(fleet, "a1", "agent")
    with pytest.raises(PkiError, match="role"):
        issue(fleet, "x9", "admin")


def test_certificate_of_another_ca_is_refused(fleet, tmp_path):
    init_ca(tmp_path)
    issue(tmp_path, "base", "base")
    alien = credentials_in(tmp_path, "base")
    with pytest.raises(PkiError, match="fleet CA"):
        Verifier(credentials_in(fleet, "a1").ca).identity(alien.cert_der)


def _gate(fleet, path=None):
    ca = credentials_in(fleet, "a1").ca
    return CommandGate(Verifier(ca), ReplayGuard(path))


def test_signed_command_round_trips_and_is_accepted_once(fleet, tmp_path):
    base = credentials_in(fleet, "base")
    cmd = sign_command(VehicleCommand("c1", "a1", "stop"), base, seq=5, now=1000.0)
    data = encode(cmd)
    assert decode(data) == cmd
    gate = _gate(fleet, tmp_path / "seen.json")
    assert gate.check(data, cmd, now=1001.0) is None
    assert gate.check(data, cmd, now=1001.0) == "replayed"
    # after a restart (a new gate reading the same state file) the old one is still a replay
    assert _gate(fleet, tmp_path / "seen.json").check(data, cmd, now=1002.0) == "replayed"


def test_refusals_name_their_reason(fleet):
    base, a2, tool = (credentials_in(fleet, i) for i in ("base", "a2", "tool"))
    gate = _gate(fleet)
    now = 1000.0

    def verdict(msg):
        return gate.check(encode(msg), msg, now=now)

    stop = VehicleCommand("c1", "a1", "stop")
    assert verdict(stop) == "unsigned"
    assert verdict(sign_command(stop, a2, 1, now)) == "wrong_role"  # a vehicle commanding
    assert verdict(sign_command(stop, tool, 2, now)) == "wrong_role"  # tool: link only
    assert verdict(sign_command(LinkCommand("l1", {"links": ["*"], "model": "dropout"}),
                                tool, 3, now)) is None
    assert verdict(sign_command(stop, base, 4, now - 100, ttl=30)) == "expired"
    assert verdict(sign_command(stop, base, 5, now + 60)) == "not_yet_valid"
    assert verdict(sign_command(stop, base, 6, now, ttl=3600)) == "expired"  # too long-lived
    good = sign_command(stop, base, 7, now)
    tampered = dataclasses.replace(good, kind="goto", params={"east": 1.0, "north": 2.0})
    assert verdict(tampered) == "bad_signature"
    forged_issuer = dataclasses.replace(good, issuer="a2")
    assert verdict(forged_issuer) == "bad_signature"  # issuer is covered by the signature
    assert verdict(sign_command(Mission("m", 1, {}), base, 8, now)) is None
    assert verdict(good) is None


def test_ack_must_be_signed_by_its_sender(fleet):
    a1, a2 = credentials_in(fleet, "a1"), credentials_in(fleet, "a2")
    v = Verifier(a1.ca)
    ack = sign_ack(CommandAck("c1", "a1", True, "ok"), a1, now=5.0)
    assert verify_ack(encode(ack), ack, v) is None
    unsigned = CommandAck("c1", "a1", True, "ok")
    assert verify_ack(encode(unsigned), unsigned, v) == "unsigned"
    other = sign_ack(CommandAck("c1", "a1", True, "ok"), a2)  # a2 acking for a1
    assert verify_ack(encode(other), other, v) == "issuer_mismatch"
    base_ack = sign_ack(CommandAck("c1", "base", True), credentials_in(fleet, "base"))
    assert verify_ack(encode(base_ack), base_ack, v) == "wrong_role"


def test_third_party_can_verify_from_the_readme_rules(fleet):
    """protocol/README.md's recipe, written independently of protocol.auth."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
    from cryptography.x509 import load_der_x509_certificate

    base = credentials_in(fleet, "base")
    wire = msgpack.unpackb(encode(sign_command(VehicleCommand(
        "c9", "a1", "goto", {"north": 3, "east": 2.5, "speed": 1.0}), base, 42)), raw=False)
    sig = wire.pop("sig")

    def canon(x):
        if isinstance(x, dict):
            return {k: canon(x[k]) for k in sorted(x, key=lambda k: k.encode())}
        return [canon(e) for e in x] if isinstance(x, list) else x

    body = b"pfleet-sig-v2\x00" + msgpack.packb(canon(wire), use_bin_type=True)
    key = load_der_x509_certificate(wire["cert"]).public_key()
    assert isinstance(key, Ed25519PublicKey)
    key.verify(sig, body)  # raises if the recipe is wrong
    assert body == signed_bytes({**wire, "sig": sig})


def test_replay_window_and_sequence_counter(tmp_path):
    g = ReplayGuard()
    assert g.check("base", 10) and g.check("base", 8)  # out of order, within the window
    assert not g.check("base", 8) and not g.check("base", 10)
    assert not g.check("base", 10 - 64)  # too old
    c = SequenceCounter(tmp_path / "seq")
    a, b = c.next(), c.next()
    assert b > a
    assert SequenceCounter(tmp_path / "seq").next() > b  # increasing across a restart
