"""The vehicle link against real ``pfleet vehicle-sim`` processes over UDP on 127.0.0.1."""

from __future__ import annotations

import contextlib
import math
import os
import select
import socket
import threading
import time
from collections.abc import Iterator

import pytest
from pymavlink import mavutil

from agent.commands import execute
from agent.vehicle_link import VehicleLink, VehicleLinkError, Waypoint
from protocol import VehicleCommand
from protocol.ports import free_port
from tests.test_mavlink_support import (
    FAST,
    FRAME,
    Sim,
    dist,
    free_udp_port,
    heartbeat_bytes,
    sim_and_link,
    sims,
    wait_for,
)

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("sim_listens", [False, True], ids=["link-udpin", "sim-udpin"])
def test_link_and_sim_find_each_other(tmp_path, sim_listens: bool) -> None:
    port = free_udp_port()
    sim_ep, link_ep = ((f"udpin:127.0.0.1:{port}", f"udpout:127.0.0.1:{port}") if sim_listens
                       else (f"udpout:127.0.0.1:{port}", f"udpin:127.0.0.1:{port}"))
    lat, lon = FRAME.to_latlon(25.0, -40.0)
    with Sim(sim_ep, tmp_path / "sim.log", "--heading", "90", "--sysid", "7", lat=lat, lon=lon), \
            VehicleLink(link_ep, FRAME) as link:
        assert link.target_sysid == 7  # locked onto the first autopilot heartbeat
        s = wait_for(lambda: (st := link.state()) and st.fix_type == 3 and st, 5.0)
        assert s and not s.stale
        assert (s.east, s.north) == pytest.approx((25.0, -40.0), abs=0.05)
        assert (s.lat, s.lon) == pytest.approx((lat, lon), abs=1e-6)
        assert s.heading == pytest.approx(math.pi / 2, abs=0.01)
        assert s.mode == "HOLD" and not s.armed
        assert s.satellites == 12


def test_a_position_heard_before_the_frame_is_placed_once_the_frame_arrives(tmp_path):
    # before a mission a link has no datum (east/north 0); the latest position must not
    # keep that placeholder once the mission's frame is set (a target's (0, 0) went out
    # as its position for a moment, and a simulated bearing came 40 degrees off)
    port = free_udp_port()
    lat, lon = FRAME.to_latlon(25.0, -40.0)
    with Sim(f"udpout:127.0.0.1:{port}", tmp_path / "sim.log", lat=lat, lon=lon), \
            VehicleLink(f"udpin:127.0.0.1:{port}", None) as link:
        s = wait_for(lambda: (st := link.state()) and st.fix_type == 3 and st, 5.0)
        assert s and (s.east, s.north) == (0.0, 0.0)
        link.frame = FRAME
        s = link.state()
        assert (s.east, s.north) == pytest.approx((25.0, -40.0), abs=0.05)


def test_goto_reaches_acceptance_radius(tmp_path) -> None:
    with sim_and_link(tmp_path / "sim.log", *FAST, sysid=1, stream_hz=20) as (_sim, link):
        assert link.wait_state(5.0) is not None
        target = (40.0, -30.0)
        out = link.goto(target, speed=2.5)
        assert out.ok, out.detail
        assert [s.name for s in out.steps][-1] == "do_reposition"
        reached = wait_for(lambda: (s := link.state()) and dist(s.position, target) <= 2.0, 15)
        assert reached, f"boat at {link.state().position}, not near {target}"
        s = link.state()
        assert s.mode == "GUIDED" and s.armed
        time.sleep(1.0)  # it stays there (station keeping at the guided target)
        assert dist(link.state().position, target) <= 5.0


def test_three_waypoint_mission_is_flown(tmp_path) -> None:
    wps = [Waypoint(20.0, 0.0, accept_radius=1.5), Waypoint(20.0, 20.0, hold_s=2.0),
           Waypoint(0.0, 20.0)]
    with sim_and_link(tmp_path / "sim.log", *FAST, sysid=1, stream_hz=20) as (_sim, link):
        assert link.wait_state(5.0) is not None
        out = link.follow_waypoints(wps, speed=2.0)
        assert out.ok, out.detail
        assert out.steps[0].name == "mission_upload"
        closest = [math.inf] * 3
        seen_seq: set[int] = set()
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            s = link.state()
            for i, w in enumerate(wps):
                closest[i] = min(closest[i], dist(s.position, (w.east, w.north)))
            seen_seq.add(s.mission_seq)
            if s.last_reached_seq == 4 and s.mode == "HOLD":  # items: home, speed, 3 wps
                break
            time.sleep(0.02)
        else:
            pytest.fail(f"mission not finished: {link.state()}")
        # sampled at 20 Hz of wall time (2 m of track at 10x): generous margins
        assert closest[0] <= 1.5 + 1.5
        assert closest[1] <= 2.0 + 1.5 and closest[2] <= 2.0 + 1.5
        assert {3, 4} <= seen_seq  # MISSION_CURRENT followed the mission


def test_a_looped_waypoints_command_is_flown_again_and_again(tmp_path) -> None:
    cmd = VehicleCommand("c1", "a1", "waypoints", {
        "points": [[15.0, 0.0], [15.0, 15.0]], "loop": True, "speed": 3.0,
        "accept_radius": 1.5})
    with sim_and_link(tmp_path / "sim.log", *FAST, sysid=1, stream_hz=20) as (_sim, link):
        assert link.wait_state(5.0) is not None
        ok, detail = execute(link, FRAME, cmd)  # the wire command, as the agent runs it
        assert ok and "looped" in detail, detail
        # items: home 0, speed 1, waypoints 2 and 3, DO_JUMP 4 -> 2; reached seqs in order
        reached: list[int] = []
        deadline = time.monotonic() + 25
        while time.monotonic() < deadline and reached.count(3) < 3:
            r = link.state().last_reached_seq
            if r in (2, 3) and (not reached or reached[-1] != r):
                reached.append(r)
            time.sleep(0.02)
        assert reached[:6] == [2, 3, 2, 3, 2, 3], reached  # round and round, not HOLD
        assert link.state().mode == "AUTO"


@contextlib.contextmanager
def _serial_line_to(udp_port: int) -> Iterator[str]:
    """A pseudo-terminal (a serial line, as a boat's /dev/ttyACM0) whose far end is
    bridged to a simulator listening on UDP ``udp_port``; yields the tty's path."""
    master, slave = os.openpty()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(("127.0.0.1", udp_port))
    stop = threading.Event()

    def pump() -> None:
        while not stop.is_set():
            ready, _, _ = select.select([master, sock], [], [], 0.1)
            try:
                if master in ready:
                    sock.send(os.read(master, 4096))
                if sock in ready:
                    os.write(master, sock.recv(65536))
            except OSError:  # the link closed its end, or the simulator is not up yet
                time.sleep(0.05)

    bridge = threading.Thread(target=pump, daemon=True)
    bridge.start()
    try:
        yield os.ttyname(slave)
    finally:
        stop.set()
        bridge.join(timeout=2)
        sock.close()
        os.close(master)
        os.close(slave)


def test_a_serial_autopilot_is_read_and_commanded(tmp_path) -> None:
    # the field path: "/dev/ttyACM0,115200" (device and baud) through pyserial
    port = free_udp_port()
    with Sim(f"udpin:127.0.0.1:{port}", tmp_path / "sim.log", *FAST), \
            _serial_line_to(port) as tty_path, \
            VehicleLink(f"{tty_path},115200", FRAME, stream_hz=20) as link:
        assert link.target_sysid == 1
        s = link.wait_state(5.0)
        assert s is not None and s.fix_type == 3
        target = (20.0, 10.0)
        out = link.goto(target, speed=2.5)
        assert out.ok, out.detail
        assert wait_for(lambda: dist(link.state().position, target) <= 2.0, 15), \
            f"boat at {link.state().position}, not near {target}"


def test_a_serial_autopilot_that_vanishes_and_comes_back_is_heard_again(tmp_path) -> None:
    # an autopilot on USB re-enumerates when it reboots: /dev/serial/by-id/... vanishes
    # and comes back (a new device behind the same name): here a symlink re-pointed
    # from one pseudo-terminal to a new one
    port = free_udp_port()
    name = tmp_path / "ttyAP"
    with Sim(f"udpin:127.0.0.1:{port}", tmp_path / "sim.log", *FAST):
        with _serial_line_to(port) as first:
            name.symlink_to(first)
            link = VehicleLink(f"{name},115200", FRAME, stream_hz=20).start()
            assert link.wait_state(5.0) is not None
        try:
            assert wait_for(lambda: link.state().stale, 5.0)  # unplugged
            with _serial_line_to(port) as second:
                name.unlink()
                name.symlink_to(second)
                # measured ~2 s (pymavlink's autoreconnect reopens the name); 5 s bound
                assert wait_for(lambda: not link.state().stale, 5.0), link.counters_snapshot()
                assert link.counters_snapshot()["link_recovered"] == 1
        finally:
            link.close()


def test_a_serial_autopilot_not_there_at_start_is_opened_when_it_appears(tmp_path) -> None:
    # a companion computer boots faster than its USB autopilot: the node's link
    # (start(wait=False)) says why it cannot open the port and tries again every 2 s,
    # instead of the agent dying at start (it did: VehicleLinkError out of on_open)
    port = free_udp_port()
    name = tmp_path / "ttyAP"
    link = VehicleLink(f"{name},115200", FRAME, stream_hz=20).start(wait=False)
    try:
        assert link.open_error is not None and str(name) in link.open_error
        assert link.state() is None and link.counters_snapshot()["open_failed"] == 1
        with pytest.raises(VehicleLinkError, match="cannot open MAVLink endpoint"):
            VehicleLink(f"{name},115200", FRAME).start(wait=True)  # preflight's: at once
        with Sim(f"udpin:127.0.0.1:{port}", tmp_path / "sim.log", *FAST), \
                _serial_line_to(port) as tty_path:
            name.symlink_to(tty_path)
            # the next attempt is at most OPEN_RETRY_S (2 s) away; 6 s bound
            assert link.wait_state(6.0) is not None and not link.state().stale
            assert link.open_error is None
            assert link.counters_snapshot()["open_failed"] >= 1
    finally:
        link.close()


def test_an_autopilot_over_tcp_is_read_and_commanded(tmp_path) -> None:
    # mavlink-router and SITL also offer TCP (tcpin on the vehicle side)
    port = free_port()
    with Sim(f"tcpin:127.0.0.1:{port}", tmp_path / "sim.log", *FAST) as sim:
        link = wait_for(lambda: _started_or_none(VehicleLink(f"tcp:127.0.0.1:{port}", FRAME,
                                                             stream_hz=20)), 10.0)
        assert link, sim.log_text()
        try:
            assert link.wait_state(5.0) is not None
            out = link.goto((-15.0, 10.0), speed=2.5)
            assert out.ok, out.detail
            assert wait_for(lambda: dist(link.state().position, (-15.0, 10.0)) <= 2.0, 15)
        finally:
            link.close()


def _started_or_none(link: VehicleLink) -> VehicleLink | None:
    """``link`` started, or None while the simulator's TCP port is not listening yet."""
    try:
        return link.start(timeout_s=5.0)
    except VehicleLinkError:
        return None


def test_station_keeping_holds_within_radius(tmp_path) -> None:
    centre, radius = (10.0, 10.0), 6.0
    with sim_and_link(tmp_path / "sim.log", *FAST, "--current", "0.3", "--current-dir", "60",
                      sysid=1, stream_hz=20) as (_sim, link):
        assert link.wait_state(5.0) is not None
        out = link.station_keep(centre, radius)
        assert out.ok, out.detail
        assert wait_for(lambda: dist(link.state().position, centre) < radius, 10)
        worst, t_end = 0.0, time.monotonic() + 6.0  # 60 s of simulated time
        while time.monotonic() < t_end:
            worst = max(worst, dist(link.state().position, centre))
            time.sleep(0.02)
        assert link.state().mode == "AUTO"
        assert worst <= radius
        assert worst > 0.5 * radius  # it really drifted with the current and came back


def _link_to_a_restartable_sim(started: list, log_path) -> tuple[VehicleLink, str]:
    """A simulator sending to a free port and a started link listening on it (both
    closed with ``started``, a :func:`sims` list); returns the link and the simulator's
    endpoint, to start another simulator on after killing this one."""
    port = free_udp_port()
    ep = f"udpout:127.0.0.1:{port}"
    started.append(Sim(ep, log_path))
    link = VehicleLink(f"udpin:127.0.0.1:{port}", FRAME, sysid=1, stale_after_s=2.0,
                       command_timeout_s=0.3)
    started.append(link)  # closed with the simulators
    link.start()
    assert link.wait_state(5.0) is not None
    return link, ep


def test_stale_within_3s_of_kill_and_recovery_on_same_endpoint(tmp_path) -> None:
    with sims() as started:
        link, ep = _link_to_a_restartable_sim(started, tmp_path / "a.log")
        started[0].stop(hard=True)
        t_kill = time.monotonic()
        assert wait_for(lambda: link.state().stale, 3.0, 0.02), "not stale 3 s after the kill"
        assert time.monotonic() - t_kill <= 3.0
        t0 = time.monotonic()
        out = link.goto((5.0, 5.0))  # nobody answers: a clear timeout, bounded
        assert not out.ok and out.result == "timeout"
        assert time.monotonic() - t0 < 10
        lat, lon = FRAME.to_latlon(-15.0, 8.0)
        started.append(Sim(ep, tmp_path / "b.log", lat=lat, lon=lon))
        s = wait_for(lambda: (st := link.state()) and not st.stale and st, 8.0)
        assert s, "link did not recover"
        assert (s.east, s.north) == pytest.approx((-15.0, 8.0), abs=0.05)
        c = link.counters_snapshot()
        assert c.get("link_lost", 0) >= 1 and c.get("link_recovered", 0) >= 1


def test_no_heartbeat_times_out_naming_the_endpoint() -> None:
    from agent.vehicle_link import VehicleLinkTimeout

    ep = f"udpin:127.0.0.1:{free_udp_port()}"
    link = VehicleLink(ep, FRAME, sysid=3)
    t0 = time.monotonic()
    with pytest.raises(VehicleLinkTimeout, match=ep):
        link.start(timeout_s=0.5)
    assert time.monotonic() - t0 < 5
    out = link.goto((1.0, 1.0))
    assert not out.ok and out.result == "no_vehicle"


def test_refused_and_invalid_commands_have_clear_outcomes(tmp_path, caplog) -> None:
    with sim_and_link(tmp_path / "sim.log", sysid=1) as (_sim, link):
        assert link.wait_state(5.0) is not None
        out = link.set_mode("AUTO")  # no mission loaded: ArduPilot refuses
        assert not out.ok and out.result == "failed"
        assert "mode AUTO" in out.detail
        assert link.counters_snapshot()["command_refused"] == 1
        bad = link.goto((math.nan, 0.0))
        assert not bad.ok and bad.result == "invalid"
        assert link.set_mode("NOSUCHMODE").result == "invalid"
        assert link.stop().ok


def test_an_autopilot_restarted_on_the_same_endpoint_is_counted_as_a_reboot(tmp_path) -> None:
    """A simulator killed and started again on the same endpoint is an autopilot reboot:
    its clock (``time_boot_ms``) starts from 0, the link counts it (``reboots`` in the
    state, ``autopilot_reboot`` counter) and sees it disarmed in HOLD again."""
    with sims() as started:
        link, ep = _link_to_a_restartable_sim(started, tmp_path / "a.log")
        assert link.goto((5.0, 5.0)).ok
        # the clock has run past the 1 s a reordered message may go back
        assert wait_for(lambda: link.state().time_boot_ms > 1500, 5.0)
        assert link.state().armed and link.state().reboots == 0
        started[0].stop(hard=True)
        started.append(Sim(ep, tmp_path / "b.log"))
        s = wait_for(lambda: (st := link.state()) and st.reboots == 1 and not st.stale and st,
                     8.0)
        assert s, "the restarted autopilot was not seen as a reboot"
        assert not s.armed
        assert link.counters_snapshot().get("autopilot_reboot") == 1


def _source_system_after_lock_on(port: int, link: VehicleLink, sysid: int = 7) -> int | None:
    """A hand-made autopilot ``sysid`` on ``udpin:port`` answers the link's heartbeats;
    returns the source system of the first link heartbeat sent after its lock-on."""
    ap = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid)
    try:
        link.start(wait=False)
        deadline = time.monotonic() + 8.0
        while time.monotonic() < deadline:
            msg = ap.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is None:
                continue
            if link.target_sysid == sysid:  # locked on; the next heartbeat is sent after it
                nxt = ap.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0)
                return None if nxt is None else nxt.get_srcSystem()
            ap.write(heartbeat_bytes(sysid))  # udpin answers the address it heard from
        return None
    finally:
        link.close()
        ap.close()


def test_a_link_takes_the_autopilots_sysid_as_source_unless_told_one() -> None:
    port = free_udp_port()
    link = VehicleLink(f"udpout:127.0.0.1:{port}", FRAME)
    assert _source_system_after_lock_on(port, link) == 7  # companion-computer convention
    assert link.source_system == 7
    port = free_udp_port()
    link = VehicleLink(f"udpout:127.0.0.1:{port}", FRAME, source_system=1)
    assert _source_system_after_lock_on(port, link) == 1  # explicit 1 kept (was overridden)
