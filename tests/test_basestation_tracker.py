"""Reliable command tracking and the dropout schedule (basestation.tracker): pure."""

from __future__ import annotations

import pytest

import sim.missions
from agent.layout import with_agents
from agent.mission import from_dict, to_document
from basestation.tracker import CommandTracker, Outbox, receivers
from protocol import CommandAck, LinkCommand, VehicleCommand, decode, encode
from protocol import Mission as MissionMsg


def _tr(m, **kw) -> CommandTracker:
    """A tracker whose mission clock starts at t0 (what most tests here are not about)."""
    return CommandTracker(m, start_timeout_s=0.0, **kw)


def _by_type(out, cls):
    return [(k, m) for k, m in out if isinstance(m, cls)]


def _cid(m) -> str:
    return m.command_id if hasattr(m, "command_id") else ""


def test_document_round_trips_and_goes_on_the_wire() -> None:
    for n in (1, 2, 3, 4):
        m = with_agents(sim.missions.load(n), 6)
        assert from_dict(to_document(m)) == m
    tr = _tr(sim.missions.load(1), t0=0.0)
    (key, msg), *_ = _by_type(tr.tick(0.0), MissionMsg)
    assert decode(encode(msg)) == msg and key.endswith("/cmd/mission")


def test_everyone_gets_mission_and_first_command_resent_until_acked() -> None:
    tr = _tr(sim.missions.load(1), t0=0.0)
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
    tr = _tr(sim.missions.load(1), t0=0.0, resend_s=1.0, retry_s=3.0)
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
    tr = _tr(sim.missions.load(1), t0=0.0, version=7)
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


def test_an_autopilot_reboot_resends_current_mission_and_command() -> None:
    """A vehicle's ``autopilot_reboots`` growing (its node still running, its autopilot
    back disarmed in HOLD) is handled as a restart: mission and current command again.
    The first report, a repeated count and a count that restarts from 0 with a new node
    process (its liveliness came back) send nothing."""
    tr = _tr(sim.missions.load(1), t0=0.0, version=7)
    for k, m in tr.tick(0.0):
        cid = m.command_id if isinstance(m, VehicleCommand) else f"{m.mission_id}.v7"
        tr.on_ack(CommandAck(cid, k.split("/")[1], True), 0.1)
    tr.on_alive("a2", True, 0.2)
    tr.on_autopilot_reboots("a2", 0, 0.3)
    tr.on_autopilot_reboots("a2", 0, 1.0)
    assert tr.tick(5.0) == []
    tr.on_autopilot_reboots("a2", 1, 6.0)
    again = tr.tick(6.0)
    assert sorted(type(m).__name__ for _, m in again) == ["Mission", "VehicleCommand"]
    assert all(k.startswith("pfleet/a2/") for k, _ in again)
    assert any("a2: autopilot rebooted" in line for line in tr.outbox.log)
    for _, m in again:
        cid = m.command_id if isinstance(m, VehicleCommand) else f"{m.mission_id}.v7"
        tr.on_ack(CommandAck(cid, "a2", True), 6.1)
    tr.on_autopilot_reboots("a2", 1, 6.5)  # the same count again: nothing new
    assert tr.tick(12.0) == []
    tr.on_alive("a2", False, 13.0)
    tr.on_alive("a2", True, 14.0)  # a new node process: its count starts from 0
    for _, m in tr.tick(14.0):
        cid = m.command_id if isinstance(m, VehicleCommand) else f"{m.mission_id}.v7"
        tr.on_ack(CommandAck(cid, "a2", True), 14.1)
    tr.on_autopilot_reboots("a2", 0, 14.2)
    assert tr.tick(20.0) == []


def test_late_vehicle_gets_commands_as_soon_as_it_appears() -> None:
    tr = _tr(sim.missions.load(1), t0=0.0, resend_s=10.0)
    tr.tick(0.0)
    assert tr.tick(0.5) == []
    tr.on_alive("t", True, 0.6)  # first appearance: no need to wait for the re-send slot
    assert {k.split("/")[1] for k, _ in tr.tick(0.6)} == {"t"}


def test_plan_advances_when_complete() -> None:
    m = sim.missions.load(1)
    tr = _tr(m, t0=0.0)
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
    tr = _tr(m, t0=100.0)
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
    tr = _tr(sim.missions.load(1), t0=0.0)
    links = _by_type(tr.tick(30.0), LinkCommand)  # 5 s into the first 10 s window
    assert links and all(x.spec["duration"] == pytest.approx(5.0) for _, x in links)
    tr2 = _tr(sim.missions.load(1), t0=0.0)
    assert not _by_type(tr2.tick(50.0), LinkCommand)


def test_inject_targets_receivers_only() -> None:
    tr = _tr(with_agents(sim.missions.load(1), 3), t0=0.0)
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


def _ack_missions(tr: CommandTracker, out, now: float, who=None) -> None:
    for k, msg in _by_type(out, MissionMsg):
        vid = k.split("/")[1]
        if who is None or vid in who:
            tr.on_ack(CommandAck(msg.mission_id, vid, True), now)


def test_mission_clock_starts_when_every_vehicle_acked_the_mission() -> None:
    m = sim.missions.load(1)
    tr = CommandTracker(m, t0=0.0)
    out = tr.tick(0.0)
    assert not _by_type(out, VehicleCommand) and len(_by_type(out, MissionMsg)) == 3
    assert tr.mission_time(0.0) == 0.0 and "waits for mission acks from a1, a2, t" in \
        tr.clock_note(0.0)
    _ack_missions(tr, out, 2.0, {"a1", "t"})
    assert not _by_type(tr.tick(2.0), VehicleCommand)
    assert tr.status("a1") == "mission ok, waiting for the clock"
    assert tr.status("a2") == "waiting for the mission ack"
    _ack_missions(tr, tr.tick(3.0), 3.5, {"a2"})
    cmds = _by_type(tr.tick(4.0), VehicleCommand)
    assert {c.target for _, c in cmds} == {"a1", "a2", "t"}
    assert tr.started == 4.0 and tr.mission_time(10.0) == 6.0 and tr.clock_note(10.0) == ""
    # the dropout schedule runs on the mission clock: first window at 25 s of it
    assert not _by_type(tr.tick(28.9), LinkCommand) and _by_type(tr.tick(29.0), LinkCommand)


def test_mission_clock_starts_on_the_timeout_naming_who_did_not_ack() -> None:
    tr = CommandTracker(sim.missions.load(1), t0=100.0, start_timeout_s=30.0)
    _ack_missions(tr, tr.tick(100.0), 101.0, {"a1", "t"})
    assert not _by_type(tr.tick(129.0), VehicleCommand)
    assert {c.target for _, c in _by_type(tr.tick(131.0), VehicleCommand)} == {"a1", "a2", "t"}
    assert tr.started == 130.0  # the clock started at the timeout, not at the late tick
    assert tr.clock_note(131.0) == "clock: timeout after 30 s, no mission ack from a2"
    assert "mission clock started: timeout" in " ".join(tr.outbox.log)


def test_restarted_vehicle_resumes_its_plan_where_the_mission_clock_is() -> None:
    """Mission 1's target: 2 round trips of 60 m at 1 m/s, then a hold. Restarted 75 s
    into the clock, it goes on from the leg it should be on, not from the list's start."""
    m = sim.missions.load(1)
    tr = _tr(m, t0=0.0)
    out = tr.tick(0.0)
    _ack_missions(tr, out, 0.1)
    (first,) = [c for _, c in _by_type(out, VehicleCommand) if c.target == "t"]
    tr.on_ack(CommandAck(first.command_id, "t", True), 0.1)
    tr.on_alive("t", True, 0.2)
    tr.on_alive("t", False, 70.0)
    tr.on_alive("t", True, 75.0)
    (again,) = [c for _, c in _by_type(tr.tick(75.0), VehicleCommand) if c.target == "t"]
    assert again.command_id != first.command_id and again.kind == "waypoints"
    pts = [tuple(m.frame.to_local(*p)) for p in again.params["points"]]
    # 75 s = one 60 m leg out + 15 m back: on the 2nd leg (b -> a), 3 points to go
    assert len(pts) == 3 and len(first.params["points"]) == 5
    assert pts[0] == pytest.approx((-5.0, 45.0), abs=1e-6)
    assert tr.progress["t"].current_from == pytest.approx((40.0, 45.0))
    # a station keep with a duration resumes with what is left of it
    from basestation.plan import StationKeep, resume

    cmds = [StationKeep(0.0, 0.0, 2.0, 10.0), StationKeep(5.0, 5.0, 2.0, None)]
    assert resume(cmds, (0.0, 0.0), 4.0) == (0, StationKeep(0.0, 0.0, 2.0, 6.0), (0.0, 0.0))
    assert resume(cmds, (0.0, 0.0), 40.0)[0] == 1
