"""Helpers for the MAVLink tests (no tests here): free ports, simulator processes that
are always killed, raw packets. Everything on 127.0.0.1."""

from __future__ import annotations

import contextlib
import math
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from agent.geo import LocalFrame
from agent.mavlink.common import mavlink
from protocol.ports import free_port

LAT0, LON0 = 47.0, 8.0
FRAME = LocalFrame(LAT0, LON0)
PFLEET = Path(sys.executable).with_name("pfleet")
FAST = ["--time-scale", "10", "--max-speed", "3", "--cruise-speed", "3", "--accel", "1.5",
        "--decel", "2", "--turn-rate", "90"]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    return free_port(socket.SOCK_DGRAM)


class Sim:
    """A ``pfleet vehicle-sim`` process; ``stop()`` (or the context) always kills it."""

    def __init__(self, endpoint: str, log_path: Path, *extra: str, lat: float = LAT0,
                 lon: float = LON0, use_entry_point: bool = False) -> None:
        cmd = ([str(PFLEET), "vehicle-sim"] if use_entry_point
               else [sys.executable, "-m", "sim.vehicle_sim"])
        cmd += ["--id", "testboat", "--mavlink", endpoint, "--lat", str(lat), "--lon", str(lon),
                *extra]
        self.log_path = log_path
        self._log = open(log_path, "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT)

    def stop(self, hard: bool = False) -> None:
        """Terminate (or kill) and reap the process."""
        if self.proc.poll() is None:
            if hard:
                self.proc.kill()
            else:
                self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        self._log.close()

    def log_text(self) -> str:
        """Everything the simulator printed so far."""
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def __enter__(self) -> Sim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


@contextlib.contextmanager
def sims() -> Iterator[list]:
    """Collects Sim objects (and links) and kills / closes all of them on exit."""
    started: list = []
    try:
        yield started
    finally:
        for s in reversed(started):
            if isinstance(s, Sim):
                s.stop(hard=True)
            else:
                s.close()


def wait_for(cond: Callable[[], object], timeout_s: float, period_s: float = 0.05) -> object:
    """Poll ``cond`` until truthy; returns its value or None on timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(period_s)
    return None


def dist(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Euclidean distance."""
    return math.hypot(a[0] - b[0], a[1] - b[1])


def packer(sysid: int, compid: int = 1) -> mavlink.MAVLink:
    """A MAVLink 2 encoder with no file, for hand-made packets."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return mav


def heartbeat_bytes(sysid: int, custom_mode: int = 4) -> bytes:
    """A valid MAVLink 2 HEARTBEAT of an ArduPilot boat from ``sysid``."""
    mav = packer(sysid)
    msg = mav.heartbeat_encode(mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                               mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode,
                               mavlink.MAV_STATE_STANDBY)
    return bytes(msg.pack(mav))


def bad_crc(packet: bytes) -> bytes:
    """``packet`` with its checksum corrupted."""
    b = bytearray(packet)
    b[-1] ^= 0xFF
    return bytes(b)


@contextlib.contextmanager
def sim_and_link(log_path: Path, *sim_args: str, sim_listens: bool = False,
                 **link_kwargs: object) -> Iterator[tuple[Sim, object]]:
    """A simulator (started first) and a started VehicleLink to it; both closed after."""
    from agent.vehicle_link import VehicleLink

    port = free_udp_port()
    sim_ep, link_ep = ((f"udpin:127.0.0.1:{port}", f"udpout:127.0.0.1:{port}") if sim_listens
                       else (f"udpout:127.0.0.1:{port}", f"udpin:127.0.0.1:{port}"))
    with Sim(sim_ep, log_path, *sim_args) as sim, \
            VehicleLink(link_ep, FRAME, **link_kwargs) as link:
        sim.endpoint = sim_ep  # type: ignore[attr-defined]
        yield sim, link
