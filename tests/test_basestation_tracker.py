"""Reliable command tracking and the dropout schedule (basestation.tracker): pure."""

from __future__ import annotations

import pytest

import sim.missions
from agent.layout import with_agents
from agent.mission import from_dict, to_document
from basestation.tracker import CommandTracker, Outbox, receivers
from protocol import CommandAck, LinkCommand, VehicleCommand, decode, encode
from protocol import Mission as MissionMsg


def _by_type(out, cls):
    return [(k, m) for k, m in out if isinstance(m, cls)]


def _cid(m) -> str:
    return m.command_id if hasattr(m, "command_id") else ""


def test_document_round_trips_and_goes_on_the_wire() -> None:
    for n in (1, 2, 3, 4):
        m = with_agents(sim.missions.load(n), 6)
        assert from_dict(to_document(m)) == m
    tr = CommandTracker(sim.missions.load(1), t0=0.0)
    (key, msg), *_ = _by_type(tr.tick(0.0), MissionMsg)
    assert decode(encode(msg)) == msg and key.endswith("/cmd/mission")


def test_everyone_gets_mission_and_first_command_resent_until_acked() -> None:
    tr = CommandTracker(sim.missions.load(1), t0=0.0)
    out = tr.tick(0.0)
    cmds = _by_type(out, VehicleCommand)
    assert {m.target for _, m in cmds} == {"a1", "a2", "t"}
    assert len(_by_type(out, MissionMsg)) == 3
    ((_, tcmd),) = [(k, m) for k, m in cmds if m.target == "t"]
    assert tcmd.kind == "waypoints" and tcmd.params["speed"] == 1.0
    assert tr.tick(0.5) == []  # not yet time to re-send
    again = tr.tick(1.0)
    assert len(again) == 6  # nothing acked: everything again
    tr.on_ack(CommandAck(tcmd.command_id, "t", True), 1.1)
    out2 = tr.tick(2.1)
    assert tcmd.command_id not in {_cid(m) for _, m in out2}
    assert len(out2) == 5
    assert tr.status("t") == "1/2 wpts x5 ok" and tr.status("a1") == "1/1 hold r2 sent x3"


def test_refused_command_retried_later_as_a_fresh_command() -> None:
    tr = CommandTracker(sim.missions.load(1), t0=0.0, resend_s=1.0, retry_s=3.0)
    out = tr.tick(0.0)
    ((_, c),) = [(k, m) for k, m in _by_type(out, VehicleCommand) if m.target == "a1"]
    tr.on_ack(CommandAck(c.command_id, "a1", False, "not armed"), 0.2)
    assert "REFUSED, retrying: not armed" in tr.status("a1")
    assert not [m for _, m in _by_type(tr.tick(1.5), VehicleCommand) if m.target == "a1"]
    (again,) = [m for _, m in _by_type(tr.tick(3.3), VehicleCommand) if m.target == "a1"]
    assert again.command_id != c.command_id and again.params == c.params
    tr.on_ack(CommandAck(again.command_id, "a1", True), 3.4)
    assert tr.status("a1") == "1/1 hold r2 ok"


def test_restart_via_liveliness_resends_current_mission_and_command() -> None:
    tr = CommandTracker(sim.missions.load(1), t0=0.0, version=7)
    out = tr.tick(0.0)
    for k, m in out:
        who = k.split("/")[1]
        cid = m.command_id if isinstance(m, VehicleCommand) else f"{m.mission_id}.v7"
        tr.on_ack(CommandAck(cid, who, True), 0.1)
    tr.on_alive("a2", True, 0.2)
    assert tr.tick(5.0) == []  # all acked: quiet
    assert tr.mission_acked("a2")
    tr.on_alive("a2", False, 6.0)
    tr.on_alive("a2", True, 7.0)  # came back: restarted
    again = tr.tick(7.0)
    assert sorted(type(m).__name__ for _, m in again) == ["Mission", "VehicleCommand"]
    assert all(k.startswith("pfleet/a2/") for k, _ in again)
    assert not tr.mission_acked("a2")


def test_late_vehicle_gets_commands_as_soon_as_it_appears() -> None:
    tr = CommandTracker(sim.missions.load(1), t0=0.0, resend_s=10.0)
    tr.tick(0.0)
    assert tr.tick(0.5) == []
    tr.on_alive("t", True, 0.6)  # first appearance: no need to wait for the re-send slot
    assert {k.split("/")[1] for k, _ in tr.tick(0.6)} == {"t"}


def test_plan_advances_when_complete() -> None:
    m = sim.missions.load(1)
    tr = CommandTracker(m, t0=0.0)
    out = tr.tick(0.0)
    ((_, c),) = [(k, x) for k, x in _by_type(out, VehicleCommand) if x.target == "t"]
    tr.on_ack(CommandAck(c.command_id, "t", True), 1.0)
    tr.on_state("t", -5.0, 45.0)  # back at the start = end of the list, but too early
    assert not [x for _, x in _by_type(tr.tick(2.0), VehicleCommand) if x.target == "t"]
    tr.on_state("t", -4.0, 45.5)
    later = [x for _, x in _by_type(tr.tick(240.0), VehicleCommand) if x.target == "t"]
    assert len(later) == 1 and later[0].kind == "station_keep"
    # one frame on the wire: latitude/longitude from the mission's datum
    lat, lon = m.frame.to_latlon(-5.0, 45.0)
    assert later[0].params == {"lat": lat, "lon": lon, "radius": 3.0}
    wp = [x for _, x in _by_type(out, VehicleCommand) if x.target == "t"][0]
    assert wp.params["frame"] == "global"
    assert m.frame.to_local(*wp.params["points"][0]) == pytest.approx(m.target.start, abs=1e-6)
    tr.on_state_latlon("t", *m.frame.to_latlon(3.0, 4.0))
    assert tr.progress["t"].position == pytest.approx((3.0, 4.0), abs=1e-6)


def test_schedule_sends_link_commands_with_remaining_duration() -> None:
    m = sim.missions.load(1)
    tr = CommandTracker(m, t0=100.0)
    assert not _by_type(tr.tick(124.9), LinkCommand)
    links = _by_type(tr.tick(125.0), LinkCommand)
    assert sorted(k for k, _ in links) == ["pfleet/a1/cmd/link", "pfleet/a2/cmd/link"]
    assert all(
        x.spec["duration"] == pytest.approx(10.0) and x.spec["model"] == "dropout" for _, x in links
    )
    tr.on_ack(CommandAck(links[0][1].command_id, "a1", True), 125.1)
    resent = _by_type(tr.tick(129.0), LinkCommand)
    assert [k for k, _ in resent] == ["pfleet/a2/cmd/link"]
    assert resent[0][1].spec["duration"] == pytest.approx(6.0)
    assert len(tr.active_windows(130.0)) == 1
    assert not _by_type(tr.tick(135.5), LinkCommand)  # window over: expired, not re-sent
    assert tr.active_windows(135.5) == []


def test_schedule_entry_already_past_is_skipped_partial_is_shortened() -> None:
    tr = CommandTracker(sim.missions.load(1), t0=0.0)
    links = _by_type(tr.tick(30.0), LinkCommand)  # 5 s into the first 10 s window
    assert links and all(x.spec["duration"] == pytest.approx(5.0) for _, x in links)
    tr2 = CommandTracker(sim.missions.load(1), t0=0.0)
    assert not _by_type(tr2.tick(50.0), LinkCommand)


def test_inject_targets_receivers_only() -> None:
    tr = CommandTracker(with_agents(sim.missions.load(1), 3), t0=0.0)
    spec = {
        "links": ["a1>a2", "a3>a2"],
        "model": "bernoulli",
        "params": {"p": 0.5},
        "start": 0.0,
        "duration": 4.0,
    }
    ids = tr.inject(spec, 10.0, "cli")
    assert len(ids) == 1
    ((k, msg),) = _by_type(tr.tick(10.0), LinkCommand)
    assert k == "pfleet/a2/cmd/link" and msg.spec["params"] == {"p": 0.5}
    assert receivers(["*"], ["a1", "a2"]) == ["a1", "a2"]


def test_outbox_ignores_unknown_acks() -> None:
    ob = Outbox()
    assert ob.ack(CommandAck("x", "y", True), 0.0) is None
