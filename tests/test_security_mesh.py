"""Real Zenoh sessions on 127.0.0.1 with the fleet's mutual TLS and generated access control.

One victim session (a1) with the roster's ``access_control``; every other member connects
to it with its own fleet certificate. Checks what reaches a1 from whom, that a host without
a fleet certificate gets nothing, and that the installed Zenoh accepts every key we write
(Ed25519 certificates in rustls, ``access_control`` fields, the rx size cap).
"""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

from protocol.acl import access_control
from protocol.limits import ZENOH_RX_MAX_MESSAGE_SIZE
from protocol.mesh import make_config
from protocol.mesh_security import use_tls
from protocol.pki import init_ca, issue
from protocol.ports import free_port

ROSTER = {"base": "base", "a1": "agent", "a2": "agent", "t": "target", "tool": "tool",
          "obs": "observer"}
P = "pfleet"


def _port() -> int:
    return free_port()


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet")
    init_ca(d)
    for i, r in ROSTER.items():
        issue(d, i, r)
    issue(d, "intruder", "agent")  # a valid fleet cert whose id is not in the roster
    return d


def _conf(keys, who, listen=None, connect=(), acl=True, cert=True):
    conf = make_config({"mode": "peer", "listen": [f"tcp/127.0.0.1:{listen}"] if listen else [],
                        "connect": [f"tcp/127.0.0.1:{p}" for p in connect],
                        "multicast_scouting": False})
    use_tls(conf, keys / "ca.pem", keys / f"{who}.pem", keys / f"{who}.key")
    if not cert:
        for k in ("listen_private_key", "listen_certificate", "connect_private_key",
                  "connect_certificate"):
            conf.insert_json5(f"transport/link/tls/{k}", "null")
    if acl:
        conf.insert_json5("access_control", json.dumps(access_control(P, ROSTER)))
    return conf


def test_installed_zenoh_accepts_every_key_we_write(keys):
    conf = _conf(keys, "a1", listen=_port())
    assert json.loads(conf.get_json("transport/link/rx/max_message_size")) == \
        ZENOH_RX_MAX_MESSAGE_SIZE
    assert json.loads(conf.get_json("access_control/enabled")) is True
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    with zenoh.open(conf):
        pass  # opening validates the whole document (ACL rules, TLS files)


def test_only_the_roster_acting_in_its_role_reaches_a_vehicle(keys):
    port = _port()
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on(s):
        with lock:
            got.append((str(s.key_expr), s.payload.to_bytes()))

    attempts = [  # (who, key, should arrive)
        ("base", f"{P}/a1/cmd/vehicle", True),
        ("base", f"{P}/all/cmd/mission", True),
        ("tool", f"{P}/a1/cmd/link", True),
        ("tool", f"{P}/a1/cmd/vehicle", False),  # a tool only injects link loss
        ("a2", f"{P}/a1/cmd/vehicle", False),  # a member commanding another vehicle
        ("a2", f"{P}/all/cmd/vehicle", False),
        ("a2", f"{P}/a1/state", False),  # publishing under another id
        ("a2", f"{P}/a1/ack", False),  # acking for another vehicle
        ("a2", f"{P}/base/filter/pf/particles", False),
        ("a2", f"{P}/a2/filter/pf/particles", True),
        ("a2", f"{P}/a2/state", True),
        ("t", f"{P}/t/state", True),
        ("t", f"{P}/t/bearing", False),  # the target: only its state (and acks, health)
        ("t", f"{P}/t/filter/pf/particles", False),
        ("obs", f"{P}/obs/state", False),  # an observer only listens
        ("obs", f"{P}/a1/cmd/link", False),
        ("intruder", f"{P}/intruder/state", False),  # fleet CA, but not in the roster
        ("intruder", f"{P}/a1/cmd/vehicle", False),
    ]
    senders = sorted({w for w, _, _ in attempts})
    with zenoh.open(_conf(keys, "a1", listen=port)) as a1:
        a1.declare_subscriber(f"{P}/**", on)
        sessions = {w: zenoh.open(_conf(keys, w, connect=[port])) for w in senders}
        try:
            deadline = time.time() + 10
            probe = f"{P}/base/health"
            while time.time() < deadline and not any(k == probe for k, _ in got):
                sessions["base"].put(probe, b"probe")  # wait until the links are up
                time.sleep(0.1)
            assert any(k == probe for k, _ in got), "base never reached a1 over mTLS"
            time.sleep(0.5)  # every other session connected meanwhile (same start time)
            for n, (who, key, _) in enumerate(attempts):
                sessions[who].put(key, f"{n}".encode())
            time.sleep(1.0)  # loopback delivers in ms; the allowed ones below prove arrival
        finally:
            for s in sessions.values():
                s.close()
    arrived = {int(p) for k, p in got if p != b"probe"}
    for n, (who, key, ok) in enumerate(attempts):
        assert (n in arrived) == ok, f"{who} put on {key}: arrived={n in arrived}"


def test_a_host_without_a_fleet_certificate_receives_and_delivers_nothing(keys):
    port = _port()
    got, heard = [], []
    with zenoh.open(_conf(keys, "a1", listen=port)) as a1, \
            zenoh.open(_conf(keys, "a2", connect=[port], cert=False)) as stranger:
        a1.declare_subscriber(f"{P}/**", lambda s: got.append(1),
                              allowed_origin=zenoh.Locality.REMOTE)
        stranger.declare_subscriber(f"{P}/**", lambda s: heard.append(1),
                                    allowed_origin=zenoh.Locality.REMOTE)
        for _ in range(15):  # 1.5 s: fleet members connect within 0.2 s on loopback
            stranger.put(f"{P}/a1/cmd/vehicle", b"forged")
            a1.put(f"{P}/a1/state", b"secret")
            time.sleep(0.1)
    assert got == [] and heard == []
