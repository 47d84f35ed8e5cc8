"""Reconnection tuning (protocol/reconnect.py): in every config we build and every one we ship.

* every shipped ``deploy/zenoh/*.json5`` carries the tuned connect retry, lease and
  keep-alive, and the installed Zenoh accepts it (parsed by Zenoh itself, then a session
  opened with its endpoints moved to 127.0.0.1);
* ``make_config`` adds the tuning to dicts and to files that do not set it, and keeps a
  file's own choice;
* on 127.0.0.1, a peer whose listener goes away and comes back is reconnected within
  the retry's maximum period (Zenoh's default back-off would take up to 4 s).
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import pytest
import zenoh

from protocol.mesh import make_config
from protocol.ports import free_port
from protocol.reconnect import (
    CONNECT_RETRY,
    KEEP_ALIVE,
    LEASE_MS,
    LOOPBACK_OPEN_TIMEOUT_MS,
    OPEN_TIMEOUT_MS,
    on_loopback,
    peer_lost_within_s,
    tuned,
)

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "deploy" / "zenoh").glob("*.json5"))
WANT = {"connect/retry": CONNECT_RETRY, "transport/link/tx/lease": LEASE_MS,
        "transport/link/tx/keep_alive": KEEP_ALIVE,
        "transport/unicast/open_timeout": OPEN_TIMEOUT_MS}


def _free_port() -> int:
    return free_port()


def test_the_tuning_is_what_the_issue_measured() -> None:
    # one dialler per pair (protocol/dialling.py): to a peer whose packets vanish an
    # attempt starts every open timeout + period, which must fit the 0.5 s heal budget
    # with the handshake (protocol/reconnect.py; the lab: docs/reconnect.md)
    assert CONNECT_RETRY == {"period_init_ms": 100, "period_max_ms": 150,
                             "period_increase_factor": 1.5}
    assert OPEN_TIMEOUT_MS + CONNECT_RETRY["period_max_ms"] <= 450
    assert LEASE_MS < 10_000 and KEEP_ALIVE >= 3  # shorter than Zenoh's default lease
    # bounded, yet long enough for TCP + TLS + Zenoh's handshake (4-5 round trips of
    # up to ~60 ms) and shorter than TCP's 1 s SYN resend (an attempt is one SYN)
    assert 300 <= OPEN_TIMEOUT_MS < 1000
    assert peer_lost_within_s() == pytest.approx(3.75)


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_config_carries_the_tuning(path: Path) -> None:
    assert len(SHIPPED) >= 3  # peer-wifi (TLS), peer-multicast, router-base
    conf = zenoh.Config.from_file(str(path))  # Zenoh's own parser: unknown keys raise
    assert tuned(conf) == WANT
    # make_config keeps it as it is (nothing to add)
    assert tuned(make_config(path)) == WANT


@pytest.mark.integration
@pytest.mark.parametrize("path", [p for p in SHIPPED if "tls" not in p.name],
                         ids=lambda p: p.name)
def test_a_session_opens_with_every_shipped_config(path: Path) -> None:
    """The installed eclipse-zenoh opens a session with the file (endpoints on loopback)."""
    text = path.read_text()
    text = re.sub(r'"tcp/192\.168\.50\.\d+:7447",?\s*', "", text)
    text = text.replace("tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{_free_port()}")
    text = text.replace('interface: "auto"', 'interface: "lo"')
    conf = zenoh.Config.from_json5(text)
    conf.insert_json5("scouting/multicast/enabled", "false")  # never onto a real network
    with zenoh.open(make_config(conf)) as s:
        assert str(s.info.zid())


def test_make_config_tunes_dicts_and_untuned_files_and_keeps_a_files_own(tmp_path) -> None:
    assert tuned(make_config({})) == WANT
    # a peer connecting to loopback but listening on every interface (its default)
    assert tuned(make_config({"connect": ["tcp/127.0.0.1:7447"]})) == WANT
    plain = tmp_path / "plain.json5"
    plain.write_text('{ mode: "peer" }')
    assert tuned(make_config(plain)) == WANT
    own = tmp_path / "own.json5"
    own.write_text('{ connect: { retry: { period_init_ms: 50, period_max_ms: 100, '
                   'period_increase_factor: 2 } }, transport: { link: { tx: { lease: 6000 } } } }')
    got = tuned(make_config(own))
    assert got["connect/retry"] == {"period_init_ms": 50, "period_max_ms": 100,
                                    "period_increase_factor": 2.0}
    assert got["transport/link/tx/lease"] == 6000


def test_on_one_machine_the_open_timeout_bounds_only_a_live_handshake() -> None:
    """Every endpoint on loopback (loopback fleets, benches, tests): a gone peer refuses
    at once there, so the open timeout is long enough for a loaded machine's TLS
    handshakes (300 ms left a K = 16 fleet's base station linked to 1-2 vehicles)."""
    key = "transport/unicast/open_timeout"
    local = {"listen": ["tls/127.0.0.1:7447"],
             "connect": ["tls/127.0.0.1:7448", "tcp/localhost:7449", "tcp/[::1]:7450"]}
    assert tuned(make_config(local))[key] == LOOPBACK_OPEN_TIMEOUT_MS >= 3000
    assert tuned(make_config({"mode": "client", "connect": ["tcp/127.0.0.1:7447"]}))[key] \
        == LOOPBACK_OPEN_TIMEOUT_MS
    # listening on every interface, or no endpoint at all: the radio's value
    assert tuned(make_config({"connect": ["tcp/127.0.0.1:7447"]}))[key] == OPEN_TIMEOUT_MS
    assert tuned(make_config({}))[key] == OPEN_TIMEOUT_MS
    assert on_loopback("tcp/127.0.0.1:1#iface=lo") and on_loopback("udp/127.1.2.3:9")
    assert not on_loopback("tcp/10.0.0.1:7447") and not on_loopback("tcp/[::]:0")
    assert not on_loopback("tcp/0.0.0.0:7447")


@pytest.mark.integration
def test_a_returning_peer_is_reconnected_within_the_retry_period() -> None:
    """b connects to a; a goes away for 3.5 s and comes back on the same port: b's session
    is back within period_max_ms plus the handshake (default back-off: 3.5 s here)."""
    ep = f"tcp/127.0.0.1:{_free_port()}"
    listen = make_config({"listen": [ep], "multicast_scouting": False,
                          "gossip_scouting": False})
    b_conf = make_config({"connect": [ep], "listen": [], "multicast_scouting": False,
                          "gossip_scouting": False})
    opened: list[float] = []

    def on_event(ev: zenoh.TransportEvent) -> None:
        if ev.kind == zenoh.SampleKind.PUT:
            opened.append(time.monotonic())

    with zenoh.open(b_conf) as b:
        b.info.declare_transport_events_listener(on_event, history=False)
        with zenoh.open(listen):
            deadline = time.monotonic() + 5
            while not opened and time.monotonic() < deadline:
                time.sleep(0.01)
            assert opened, "b never connected"
        time.sleep(3.5)  # b retries every <= 0.15 s meanwhile (default: at 1, 3, 7 s)
        with zenoh.open(json_copy(listen)):
            back = time.monotonic()
            deadline = back + 5
            while len(opened) < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert len(opened) == 2, "b did not reconnect"
            heal = opened[1] - back
    # 0.15 s retry period + handshake; the default (3.5 s here) fails this; 2-core CI slack
    assert heal < 1.0, heal


def json_copy(conf: zenoh.Config) -> zenoh.Config:
    """A fresh Config with the same settings (a Config is consumed by ``zenoh.open``)."""
    return zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "listen": {"endpoints": json.loads(conf.get_json("listen/endpoints"))},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}))
