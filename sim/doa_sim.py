"""`pfleet doa-sim`: simulated DoA receivers speaking the real drivers' formats.

For each agent it turns the fleet's published vehicle states into bearings (from the
agent's position to the target's, plus Gaussian noise, hull-relative with the agent's
published heading and the array's mounting offset) and serves them as a real receiver
would, so that ``pfleet loopback --sensor krakensdr|net`` runs every agent through the
real driver code (HTTP polling / sockets, parsing, time alignment):

* KrakenSDR: ``http://HOST:PORT/<agent>/DOA_value.html``, the latest line in the
  KrakenSDR DoA software's format (:func:`agent.krakensdr.format_line`);
* net: JSON lines (:func:`agent.netdoa.format_line`) sent by UDP to each agent's
  ``listen`` address (``--net a1=127.0.0.1:PORT``).

One reading per published agent state (stamped with the state's time: the pose it
was computed from; also while that agent's autopilot link is stale, as a real receiver
goes on measuring), none while the target's state is older than 1 s or stale. The noise is
seeded per agent (``--seed``). Zenoh: the same flags as ``pfleet base``.
"""

from __future__ import annotations

import argparse
import http.server
import logging
import math
import signal
import socket
import sys
import threading
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from agent.geo import bearing as geo_bearing
from agent.geo import coincident, global_to_relative_bearing
from agent.krakensdr import format_line as kraken_line
from agent.netdoa import format_line as net_line

log = logging.getLogger("pfleet.doa_sim")

#: No reading from a target state older than this (s).
MAX_TRUTH_AGE_S = 1.0


@dataclass(frozen=True)
class SimReading:
    """One simulated reading: hull-relative, in the array's frame, in degrees."""

    t: float
    doa_deg: float  # clockwise from the array's 0-degree axis, [0, 360)
    hull_deg: float  # clockwise from the bow, [0, 360)


def simulate(t: float, own: np.ndarray, heading: float, target: np.ndarray, sigma_deg: float,
             rng: np.random.Generator, array_offset_deg: float = 0.0) -> SimReading | None:
    """The noisy reading of an array at ``own`` (heading compass rad) of ``target`` (pure)."""
    if coincident(own, target):
        return None
    rel = global_to_relative_bearing(float(geo_bearing(own, target)), heading)
    hull = (math.degrees(rel) + sigma_deg * rng.standard_normal()) % 360.0
    return SimReading(t, (hull - array_offset_deg) % 360.0, hull)


class DoaSim:
    """The state -> reading loop and the two outputs (HTTP documents, UDP lines)."""

    def __init__(self, agents: list[str], target: str, sigma_deg: float, seed: int,
                 array_offset_deg: float = 0.0, frequency_hz: float = 433.92e6,
                 confidence: float = 15.0, net: dict[str, tuple[str, int]] | None = None
                 ) -> None:
        self.agents = set(agents)
        self.target = target
        self.sigma_deg = sigma_deg
        self.array_offset_deg = array_offset_deg
        self.frequency_hz = frequency_hz
        self.confidence = confidence
        self.net = net or {}
        self.rng = {a: np.random.default_rng([seed, zlib.crc32(a.encode())]) for a in agents}
        self.documents: dict[str, bytes] = {}
        self.lock = threading.Lock()
        self._truth: tuple[float, np.ndarray] | None = None
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if self.net else None
        self.sent = 0

    def on_state(self, vehicle: str, t: float, east: float, north: float, heading: float
                 ) -> SimReading | None:
        """One published state: the target's is the truth, an agent's gives a reading."""
        pos = np.array([east, north])
        if vehicle == self.target:
            self._truth = (t, pos)
            return None
        if vehicle not in self.agents or self._truth is None:
            return None
        t_truth, truth = self._truth
        if abs(t - t_truth) > MAX_TRUTH_AGE_S:
            return None
        r = simulate(t, pos, heading, truth, self.sigma_deg, self.rng[vehicle],
                     self.array_offset_deg)
        if r is None:
            return None
        line = kraken_line(t, round(r.doa_deg, 3), self.confidence, self.frequency_hz)
        with self.lock:
            self.documents[vehicle] = line.encode()
        addr = self.net.get(vehicle)
        if addr is not None and self._udp is not None:
            try:
                self._udp.sendto(net_line(t, r.hull_deg, "hull", sigma_deg=self.sigma_deg), addr)
                self.sent += 1
            except OSError as e:  # the agent is not listening yet
                log.debug("net send to %s failed: %s", vehicle, e)
        return r

    def document(self, path: str) -> bytes | None:
        """The body served at ``/<agent>/DOA_value.html`` (None: 404)."""
        parts = path.split("?")[0].strip("/").split("/")
        if len(parts) != 2 or parts[1] != "DOA_value.html" or parts[0] not in self.agents:
            return None
        with self.lock:
            return self.documents.get(parts[0], b"")

    def serve_http(self, host: str, port: int) -> http.server.ThreadingHTTPServer:
        """Start the KrakenSDR-style HTTP server (a daemon thread); returns it."""
        sim = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 (http.server's name)
                body = sim.document(self.path)
                self.send_response(404 if body is None else 200)
                body = body if body is not None else b"not found\n"
                self.send_header("Content-Type", "text/html")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *a: object) -> None:
                pass

        srv = http.server.ThreadingHTTPServer((host, port), Handler)
        srv.daemon_threads = True
        threading.Thread(target=srv.serve_forever, name="doa-http", daemon=True).start()
        return srv


def _hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="pfleet doa-sim",
        description="Simulated DoA receivers: bearings from the fleet's published states, "
                    "served in the KrakenSDR HTTP format and/or sent as net JSON lines.")
    p.add_argument("--agents", required=True, help="comma-separated agent ids")
    p.add_argument("--target", required=True, help="the target's vehicle id")
    p.add_argument("--prefix", default="pfleet", help="fleet key prefix (default pfleet)")
    p.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect to")
    p.add_argument("--no-multicast-scouting", action="store_true")
    p.add_argument("--keys", default=None, metavar="DIR",
                   help="fleet keys with identity doa-sim (role observer); or --insecure")
    p.add_argument("--insecure", action="store_true", help="plain TCP (bench)")
    p.add_argument("--http", default=None, metavar="HOST:PORT",
                   help="serve /<agent>/DOA_value.html here (KrakenSDR format)")
    p.add_argument("--net", action="append", default=[], metavar="AGENT=HOST:PORT",
                   help="send net JSON lines by UDP to this agent's listen address")
    p.add_argument("--sigma-deg", type=float, default=5.0, help="bearing noise std (deg)")
    p.add_argument("--array-offset-deg", type=float, default=0.0,
                   help="the simulated array's 0-degree axis, clockwise from the bow")
    p.add_argument("--frequency-hz", type=float, default=433.92e6)
    p.add_argument("--confidence", type=float, default=15.0,
                   help="the confidence written on every KrakenSDR line")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-level", default="WARNING")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``pfleet doa-sim``; runs until SIGINT / SIGTERM."""
    a = parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        net = {}
        for item in a.net:
            agent, _, addr = item.partition("=")
            net[agent] = _hostport(addr)
        http_addr = _hostport(a.http) if a.http else None
    except ValueError as e:
        print(f"pfleet doa-sim: {e}", file=sys.stderr)
        return 2
    if http_addr is None and not net:
        print("pfleet doa-sim: give --http and/or --net", file=sys.stderr)
        return 2
    from protocol.inbox import Inbox
    from protocol.keys import Keys
    from protocol.mesh import Mesh
    from protocol.messages import VehicleState

    sim = DoaSim(a.agents.split(","), a.target, a.sigma_deg, a.seed, a.array_offset_deg,
                 a.frequency_hz, a.confidence, net)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    spec: dict[str, Any] = {"mode": "peer", "listen": a.listen, "connect": a.connect,
                            "multicast_scouting": not a.no_multicast_scouting}
    keys = Keys(a.prefix)
    from protocol.fleet_security import FleetSecurity, SecurityError

    try:
        conf = FleetSecurity("doa-sim", a.prefix, a.keys, None, a.insecure).zenoh_config(spec)
    except SecurityError as e:
        print(f"pfleet doa-sim: {e}", file=sys.stderr)
        return 2
    try:
        srv = sim.serve_http(*http_addr) if http_addr else None
    except OSError as e:
        print(f"pfleet doa-sim: cannot serve HTTP on {a.http}: {e.strerror or e}",
              file=sys.stderr)
        return 1
    inbox = Inbox(maxlen=10_000)
    try:
        with Mesh(conf, keys) as mesh:
            mesh.subscribe(keys.state(), inbox)
            while not stop.is_set():
                for item in inbox.drain(1000):
                    m = getattr(item, "message", None)
                    # a receiver keeps measuring while its boat's autopilot link is
                    # stale (the agent must refuse those readings); the truth must be fresh
                    if isinstance(m, VehicleState) and not (m.stale and m.vehicle == a.target):
                        sim.on_state(m.vehicle, m.time, m.east, m.north, m.heading)
                inbox.wait(0.1)
    finally:
        if srv is not None:
            srv.shutdown()
            srv.server_close()
    return 0


if __name__ == "__main__":
    sys.exit(main())


# --------------------------------------------------------------------------- loopback
SENSOR_CHOICES = ("simulated", "krakensdr", "net")


@dataclass
class LoopbackSensor:
    """How ``pfleet loopback --sensor krakensdr|net`` wires agents to one doa-sim."""

    kind: str
    sigma_deg: float
    bearing_hz: float
    http_port: int | None = None
    udp_ports: dict[str, int] | None = None
    confidence: float = 15.0

    @classmethod
    def plan(cls, kind: str, agents: list[str], sigma_deg: float, bearing_hz: float,
             free_port: Any) -> LoopbackSensor:
        """Ports for ``kind`` (``free_port(socket kind)`` picks a free one)."""
        if kind == "krakensdr":
            return cls(kind, sigma_deg, bearing_hz, http_port=free_port(socket.SOCK_STREAM))
        return cls(kind, sigma_deg, bearing_hz,
                   udp_ports={a: free_port(socket.SOCK_DGRAM) for a in agents})

    def configure(self, cfg: dict[str, Any], vid: str) -> dict[str, Any]:
        """Agent ``vid``'s config with the real driver as its sensor (its state is published
        at the bearing rate: the mission's ``state_hz``, set by ``pfleet loopback``)."""
        cfg = dict(cfg)
        sensor: dict[str, Any] = {"kind": self.kind, "sigma_deg": self.sigma_deg,
                                  "max_age_s": 1.0}
        if self.kind == "krakensdr":
            # polled at twice the update rate: the document holds only the latest line
            sensor.update(url=f"http://127.0.0.1:{self.http_port}/{vid}/DOA_value.html",
                          poll_hz=min(100.0, 2.0 * self.bearing_hz), timeout_s=0.5,
                          frequency_hz=433.92e6,
                          confidence_sigma=[[self.confidence, self.sigma_deg]])
        else:
            assert self.udp_ports is not None
            sensor.update(protocol="udp", listen=f"127.0.0.1:{self.udp_ports[vid]}")
        cfg["sensor"] = sensor
        return cfg

    def args(self, target: str, agents: list[str], prefix: str, listen: str,
             connect: list[str], seed: int) -> list[str]:
        """The ``pfleet doa-sim`` arguments."""
        out = ["--agents", ",".join(agents), "--target", target, "--prefix", prefix,
               "--listen", listen, "--no-multicast-scouting", "--sigma-deg",
               f"{self.sigma_deg:g}", "--confidence", f"{self.confidence:g}",
               "--seed", str(seed)]
        for e in connect:
            out += ["--connect", e]
        if self.http_port is not None:
            out += ["--http", f"127.0.0.1:{self.http_port}"]
        for a, port in (self.udp_ports or {}).items():
            out += ["--net", f"{a}=127.0.0.1:{port}"]
        return out
