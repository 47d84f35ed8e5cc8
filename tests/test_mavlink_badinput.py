"""Bad input on both ends: garbage, bad CRC, other sysids, silent or refusing vehicles,
and MAVLink 2 signing. Real processes / sockets on 127.0.0.1 only."""

from __future__ import annotations

import random
import socket
import threading
import time

import pytest

from agent.mavlink.common import mavlink, mavutil
from agent.vehicle_link import VehicleLink, VehicleLinkTimeout
from tests.test_mavlink_support import (
    FRAME,
    LAT0,
    LON0,
    Sim,
    bad_crc,
    free_udp_port,
    heartbeat_bytes,
    packer,
    sim_and_link,
    wait_for,
)

pytestmark = pytest.mark.integration


def _garbage(seed: int) -> list[bytes]:
    rng = random.Random(seed)
    junk = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))) for _ in range(300)]
    hb = heartbeat_bytes(1)
    mav = packer(99)
    nan_goto = mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_REPOSITION, 0, -1, 1, 0, 0,
                                       float("nan"), float("nan"), 0)
    huge_goto = mav.command_int_encode(1, 1, 6, mavlink.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0,
                                       0, 2**31 - 1, 2**31 - 1, 0)
    spoof = packer(1).global_position_int_encode(0, 0, 0, 0, 0, 0, 0, 0, 0)
    # well-formed but unwelcome packets first: a stream parser may swallow the packet
    # that follows a truncated one (pymavlink parses UDP as a byte stream)
    valid_but_bad = [heartbeat_bytes(42), bytes(nan_goto.pack(mav)),
                     bytes(huge_goto.pack(mav)), bytes(spoof.pack(packer(1)))]
    return valid_but_bad + [bad_crc(hb), b"\xfd" * 50, b"\xfe\xff" + b"\x00" * 20, b""] + junk + [
        hb[:7], bad_crc(hb)]


def _spray(port: int, packets: list[bytes]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for p in packets:
            s.sendto(p, ("127.0.0.1", port))


def test_garbage_to_the_link_is_counted_and_survived(tmp_path) -> None:
    with sim_and_link(tmp_path / "sim.log", sysid=1) as (sim, link):
        assert link.wait_state(5.0) is not None
        port = int(link.endpoint.rsplit(":", 1)[1])
        _spray(port, _garbage(1))
        # the spray is read in order, so wait for every kind (not the first one alone)
        c = wait_for(lambda: (x := link.counters_snapshot()).get("bad_crc")
                     and x.get("bad_data") and x.get("other_sysid") and x, 5.0)
        assert c, link.counters_snapshot()
        assert wait_for(lambda: link.counters_snapshot().get("bad_position"), 2.0)
        s = link.wait_state(3.0)
        assert s is not None and not s.stale
        assert abs(s.lat - LAT0) < 1e-6 and abs(s.lon - LON0) < 1e-6  # spoof (0, 0) ignored
        assert link.target_sysid == 1
        assert link.goto((3.0, 4.0)).ok


def test_garbage_to_the_simulator_is_survived(tmp_path) -> None:
    with sim_and_link(tmp_path / "sim.log", sim_listens=True, sysid=1) as (sim, link):
        assert link.wait_state(5.0) is not None
        port = int(sim.endpoint.rsplit(":", 1)[1])
        _spray(port, _garbage(2))
        time.sleep(0.5)
        assert sim.proc.poll() is None, sim.log_text()
        out = link.arm()
        assert out.ok, out.detail
        assert wait_for(lambda: link.state().armed, 3.0)
        log = sim.log_text()
        assert "dropped bad input (bad_crc)" in log
        assert "dropped bad input (bad_data)" in log
        assert "MAV_CMD_DO_REPOSITION -> MAV_RESULT_DENIED" in log
        assert "Traceback" not in log
        # rate limiting: hundreds of bad packets, a handful of lines
        assert log.count("dropped bad input") < 20


class FakeAutopilot:
    """A minimal 'vehicle' that heartbeats and answers commands only as told."""

    def __init__(self, port: int, answers: dict[int, int]) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                               source_component=1)
        self.answers = answers
        self.received: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 0.2
                self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_SURFACE_BOAT,
                                             mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 4, 3)
                self.conn.mav.global_position_int_send(0, 470000000, 80000000, 0, 0, 0, 0, 0, 0)
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None:
                continue
            self.received.append(m)
            if m.get_type() == "COMMAND_LONG" and m.command in self.answers:
                self.conn.mav.command_ack_send(m.command, self.answers[m.command], 0, 0,
                                               m.get_srcSystem(), m.get_srcComponent())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.conn.close()


def test_silent_and_refusing_vehicle_give_clear_outcomes() -> None:
    port = free_udp_port()
    link = VehicleLink(f"udpin:127.0.0.1:{port}", FRAME, sysid=1, command_timeout_s=0.2,
                       command_retries=2, stream_refresh_s=0.5)
    fake = FakeAutopilot(port, {mavlink.MAV_CMD_DO_SET_MODE: mavlink.MAV_RESULT_ACCEPTED,
                                mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                                    mavlink.MAV_RESULT_TEMPORARILY_REJECTED})
    try:
        link.start(timeout_s=5)
        assert link.wait_state(3.0) is not None
        out = link.goto((10.0, 0.0))
        assert not out.ok and out.result == "temporarily_rejected"
        assert [s.result for s in out.steps] == ["accepted", "temporarily_rejected"]
        fake.answers.pop(mavlink.MAV_CMD_DO_SET_MODE)  # now it never answers a mode change
        t0 = time.monotonic()
        out = link.set_mode("LOITER")
        assert not out.ok and out.result == "timeout" and out.attempts == 3
        assert time.monotonic() - t0 < 3.0
        assert "no COMMAND_ACK" in out.detail
        c = link.counters_snapshot()
        assert c["command_refused"] == 1 and c["command_timeout"] == 1
        time.sleep(1.2)
        hbs = [m for m in fake.received if m.get_type() == "HEARTBEAT"]
        assert hbs and all(m.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER for m in hbs)
        assert {m.get_srcComponent() for m in hbs} == {191}
        stream_reqs = [m for m in fake.received if m.get_type() == "COMMAND_LONG"
                       and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
                       and int(m.param1) == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT]
        assert len(stream_reqs) >= 2  # re-requested periodically
        retries = [m.confirmation for m in fake.received if m.get_type() == "COMMAND_LONG"
                   and m.command == mavlink.MAV_CMD_DO_SET_MODE]
        assert retries[-3:] == [0, 1, 2]
    finally:
        link.close()
        fake.close()


def test_signing_rejects_unsigned_and_wrongly_signed_commands(tmp_path) -> None:
    key, wrong = tmp_path / "key", tmp_path / "wrong"
    key.write_text("lake passphrase\n")
    wrong.write_bytes(bytes(range(32)))
    with sim_and_link(tmp_path / "sim.log", "--signing-key-file", str(key), sim_listens=True,
                      sysid=1, signing_key_file=str(key)) as (sim, good):
        assert good.wait_state(5.0) is not None
        sim_ep = sim.endpoint.replace("udpin:", "udpout:")
        for signer in (None, wrong):  # unsigned, then signed with the wrong key
            raw = mavutil.mavlink_connection(sim_ep, source_system=250, source_component=190)
            if signer is not None:
                raw.setup_signing(signer.read_bytes(), sign_outgoing=True)
            for _ in range(3):
                raw.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1,
                                          0, 0, 0, 0, 0, 0)
            raw.close()
        time.sleep(1.5)
        assert not good.state().armed
        assert "bad_signature" in sim.log_text()
        out = good.arm()  # the right key works
        assert out.ok, out.detail
        assert wait_for(lambda: good.state().armed, 3.0)
    # a link with the wrong key rejects the signed vehicle and says so
    port = free_udp_port()
    wrong_link = VehicleLink(f"udpin:127.0.0.1:{port}", FRAME, sysid=1,
                             signing_key_file=str(wrong))
    with Sim(f"udpout:127.0.0.1:{port}", tmp_path / "sim2.log", "--signing-key-file", str(key)), \
            pytest.raises(VehicleLinkTimeout, match="key"):
        wrong_link.start(timeout_s=2.5)
    assert wrong_link.counters_snapshot().get("bad_signature", 0) > 0
