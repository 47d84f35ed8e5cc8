"""The peer tracker (protocol/peers.py): silence, liveliness and transports, live and offline."""

from __future__ import annotations

from protocol import Health, Keys, VehicleState, decode, encode
from protocol.inbox import LivelinessEvent, Received, TransportChange
from protocol.peers import (
    MAX_PEERS,
    SLOW_SILENT_AFTER_S,
    Outage,
    PeerTracker,
    PeerWatch,
    outages,
)


def _heard_every(tr: PeerTracker, peer: str, t0: float, t1: float, dt: float = 0.2) -> None:
    for i in range(round((t1 - t0) / dt)):
        tr.heard(peer, round(t0 + i * dt, 9))


def test_a_silent_peer_is_lost_on_tick_and_regained_with_its_window() -> None:
    tr = PeerTracker("a2", silent_after_s=1.0)
    _heard_every(tr, "a1", 0.0, 5.0)  # last heard at 4.8
    assert tr.tick(5.5) == []  # 0.7 s of silence: still up
    assert tr.snapshot(5.5)["a1"]["up"] is True  # heard 0.7 s ago
    lost = tr.tick(5.9)
    assert [(e.peer, e.kind, e.source) for e in lost] == [("a1", "lost", "silence")]
    assert abs(lost[0].since - 4.8) < 1e-9
    assert tr.tick(7.0) == []  # reported once
    snap = tr.snapshot(7.0)["a1"]
    assert snap["up"] is False and snap["lost"] == 1 and abs(snap["down_since"] - 4.8) < 1e-9
    back = tr.heard("a1", 9.0)
    assert [(e.kind, e.source) for e in back] == [("regained", "silence")]
    assert tr.windows == [Outage("a1", "a2", 4.8, 9.0)]
    assert tr.counters()["peers.lost"] == 1 and tr.counters()["peers.regained"] == 1
    assert tr.snapshot(9.1)["a1"]["up"] is True


def test_snapshot_up_follows_the_silence_threshold() -> None:
    tr = PeerTracker("a2", silent_after_s=1.0)
    tr.heard("a1", 10.0)
    assert tr.snapshot(10.5)["a1"]["up"] is True
    assert tr.snapshot(11.0)["a1"]["up"] is False


def test_a_peer_heard_only_through_its_1_hz_health_is_not_lost_between_two() -> None:
    # measured: the base station (Health only, 1 Hz) was "lost" and "regained" once a
    # second at every agent, its next Health arriving ms after the 1 s threshold
    tr = PeerTracker("a2", silent_after_s=1.0)
    events = []
    for i in range(10):
        events += tr.heard("base", i * 1.004, "health") + tr.tick(i * 1.004 + 1.002)
    assert events == [] and tr.snapshot(10.0)["base"]["up"] is True
    assert [e.kind for e in tr.tick(9 * 1.004 + SLOW_SILENT_AFTER_S)] == ["lost"]
    # a vehicle that sends its 5 Hz state keeps the 1 s threshold, even after a Health
    tr.heard("a1", 20.0, "state")
    tr.heard("a1", 20.1, "health")
    assert [e.peer for e in tr.tick(21.1)] == ["a1"]
    # offline, the same: a Health-only sender 1.004 s apart has no outage
    assert outages([(i * 1.004, "base", "health") for i in range(10)], "a2", 1.0) == []
    assert len(outages([(i * 1.004, "base", "state") for i in range(10)], "a2", 1.0)) == 9


def test_offline_gaps_without_ticks_give_the_same_windows() -> None:
    heard = [(t / 5, "a1") for t in range(0, 25)] + [(t / 5, "a1") for t in range(50, 60)]
    heard += [(t / 5, "t") for t in range(0, 60)]  # t was heard throughout
    got = outages(sorted(heard), "a2", 1.0)
    assert len(got) == 1 and got[0].sender == "a1" and got[0].receiver == "a2"
    assert abs(got[0].start - 4.8) < 1e-9 and abs(got[0].end - 10.0) < 1e-9


def test_an_outage_open_at_the_end_counts_only_if_it_began_well_before() -> None:
    heard = [(t / 5, "a1") for t in range(0, 25)] + [(t / 5, "t") for t in range(0, 150)]
    got = outages(heard, "a2", 1.0, end=29.8, open_min_s=5.0)
    assert got == [Outage("a1", "a2", 4.8, None)]
    # a peer that stopped 2 s before the receiver's end is just a process stopping
    heard = [(t / 5, "a1") for t in range(0, 140)]
    assert outages(heard, "a2", 1.0, end=29.8, open_min_s=5.0) == []


def test_liveliness_first_sight_is_not_a_return_then_lost_and_regained() -> None:
    tr = PeerTracker("a2")
    assert tr.liveliness("a1", True, 1.0) == []
    assert tr.liveliness("a1", True, 1.5) == []  # no change
    ev = tr.liveliness("a1", False, 5.0)
    assert [(e.kind, e.source) for e in ev] == [("lost", "liveliness")]
    assert tr.snapshot(5.0)["a1"]["alive"] is False
    assert [e.kind for e in tr.liveliness("a1", True, 9.0)] == ["regained"]
    assert tr.counters()["liveliness.lost"] == 1 and tr.counters()["liveliness.regained"] == 1


def test_transports_are_counted_and_own_id_and_too_many_peers_ignored() -> None:
    tr = PeerTracker("a2")
    tr.transport("z1", True, 0.0)
    tr.transport("z2", True, 0.0)
    tr.transport("z1", False, 1.0)
    c = tr.counters()
    assert c["zenoh.transports"] == 1 and c["zenoh.transports_opened"] == 2
    assert c["zenoh.transports_closed"] == 1
    tr.heard("a2", 0.0)  # itself
    assert "a2" not in tr.snapshot(0.0)
    for i in range(MAX_PEERS + 10):
        tr.heard(f"p{i}", 0.0)
    assert len(tr.snapshot(0.0)) == MAX_PEERS and tr.counters()["peers.untracked"] == 10


def test_peer_watch_feeds_on_inbox_items_records_and_fills_health() -> None:
    keys = Keys("pfleet")
    records: list[tuple[str, dict, int]] = []
    w = PeerWatch("a2", keys, lambda n, d, t: records.append((n, d, t)), silent_after_s=1.0)
    st = VehicleState("a1", "agent", 0.0, 1.0, 2.0, 42.0, -71.0, 0.0, 0.0, 0.0, 3, False)
    w.on_item(Received(keys.state("a1"), encode(st), st, 0), 0)
    w.on_item(Received(keys.vehicle_command("a2"), b"", None, 0, "bad"), 0)  # ignored
    w.on_item(LivelinessEvent(keys.liveliness("a1", "agent"), True, 0,
                              keys.parse(keys.liveliness("a1", "agent"))), 0)
    w.on_item(TransportChange("abc", True, 0, "peer"), 0)
    counters, peers = w.health(3_000_000_000)
    assert peers["a1"]["up"] is False and peers["a1"]["alive"] is True
    assert counters["peers.lost"] == 1 and counters["zenoh.transports"] == 1
    assert [r[0] for r in records] == ["transport", "peer"]
    assert records[1][1] == {"peer": "a1", "event": "lost", "source": "silence", "since": 0.0}
    # the Health message carries the peers map on the wire; an old payload decodes
    h = Health("a2", "agent", 3.0, counters, peers=peers)
    back = decode(encode(h))
    assert back.peers == peers
    old = Health("a2", "agent", 3.0, counters)
    assert decode(encode(old)).peers == {}
