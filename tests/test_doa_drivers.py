"""The real DoA drivers against a real HTTP server and real sockets on 127.0.0.1:
sample lines, malformed lines, stalls, a server that disappears and returns."""

from __future__ import annotations

import http.server
import math
import socket
import threading
import time
from collections.abc import Callable

import pytest

from agent.doa_drivers import KrakenSdrDriver, NetDoaDriver
from agent.krakensdr import KrakenFilter, format_line
from agent.netdoa import format_line as net_line
from agent.sensor import DoaReading

FREQ = 433.92e6


def wait_for(cond: Callable[[], bool], timeout: float = 5.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.02)


class Kraken:
    """A tiny HTTP server standing in for the KrakenSDR DoA software's web server."""

    def __init__(self, port: int = 0) -> None:
        self.body = b""
        self.status = 200
        self.delay = 0.0
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 (http.server's name)
                if outer.delay:
                    time.sleep(outer.delay)
                self.send_response(outer.status)
                self.send_header("Content-Length", str(len(outer.body)))
                self.end_headers()
                self.wfile.write(outer.body)

            def log_message(self, *a: object) -> None:
                pass

        class Server(http.server.ThreadingHTTPServer):
            def handle_error(self, *a: object) -> None:
                pass  # the client abandoned a stalled request: expected here

        self.server = Server(("127.0.0.1", port), Handler)
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def collect(driver, until: Callable[[list[DoaReading]], bool], timeout: float = 5.0):
    got: list[DoaReading] = []

    def ok() -> bool:
        got.extend(driver.poll(time.time()))
        return until(got)

    wait_for(ok, timeout)
    return got


def test_krakensdr_driver_reads_refuses_survives_stalls_and_outages(caplog):
    srv = Kraken()
    url = f"http://127.0.0.1:{srv.port}/DOA_value.html"
    d = KrakenSdrDriver(url, poll_hz=20.0, timeout_s=0.3,
                        rules=KrakenFilter(array_offset_deg=90.0, frequency_hz=FREQ,
                                           min_confidence=3.0))
    try:
        t0 = time.time()
        srv.body = (format_line(t0, 270.0, 12.0, FREQ) + format_line(t0, 10.0, 12.0, 868e6)
                    ).encode()
        got = collect(d, lambda g: len(g) >= 1)
        r = got[0]
        assert r.relative and r.bearing == pytest.approx(0.0) and r.t == pytest.approx(t0, abs=1e-3)
        assert r.confidence == 12.0 and 0 < r.sigma < math.radians(10)
        wait_for(lambda: d.counters().get("unchanged", 0) >= 2)  # polled again, not re-read
        assert d.poll(time.time()) == []
        c = d.counters()
        assert c["accepted"] == 1 and c["wrong_frequency"] >= 1 and d.status()["connected"]
        assert d.status()["receiver_latency_ms"] == 26  # the line's own latency field

        srv.body = b"<html>not a doa line</html>\n" + format_line(t0 + 1, 5.0, 1.0, FREQ).encode()
        wait_for(lambda: d.counters().get("low_confidence", 0) >= 1)
        wait_for(lambda: d.counters().get("malformed", 0) >= 1)
        wait_for(lambda: "refused (malformed)" in caplog.text)  # logged (rate-limited)
        assert caplog.text.count("refused (malformed)") == 1

        srv.status = 500
        wait_for(lambda: d.counters().get("http_errors", 0) >= 1)
        assert not d.status()["connected"]
        srv.status = 200

        srv.delay = 1.0  # a stalled server: the poll is abandoned, the agent never waits
        wait_for(lambda: d.counters().get("timeouts", 0) >= 1)
        t = time.monotonic()
        d.poll(time.time())
        assert time.monotonic() - t < 0.05
        srv.delay = 0.0

        port = srv.port
        srv.close()  # the server disappears ...
        wait_for(lambda: d.counters().get("unreachable", 0) >= 1)
        assert "unreachable" in d.status()["last_error"]
        srv = Kraken(port)  # ... and returns
        srv.body = format_line(t0 + 2, 90.0, 15.0, FREQ).encode()  # newer than t0 + 1
        got = collect(d, lambda g: len(g) >= 1)
        assert got[0].bearing == pytest.approx(math.pi) and d.status()["connected"]
    finally:
        d.close()
        srv.close()
    assert not d._thread.is_alive()


def test_net_udp_driver_lines_malformed_oversize():
    d = NetDoaDriver("udp", "127.0.0.1:0")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        addr = ("127.0.0.1", d.port)
        tx.sendto(net_line(100.0, 45.0, "hull", sigma_deg=3.0), addr)
        tx.sendto(net_line(100.1, 0.0, "true") + b"not json\n" + net_line(100.2, 90.0), addr)
        tx.sendto(b'{"time": 1, "bearing_deg": 3, "pad": "' + b"x" * 5000 + b'"}', addr)
        got = collect(d, lambda g: len(g) >= 3)
        assert [r.relative for r in got] == [True, False, True]
        assert got[0].bearing == pytest.approx(math.radians(45.0))
        assert got[1].bearing == pytest.approx(math.pi / 2)  # true north = math 90 deg
        wait_for(lambda: d.counters().get("oversize", 0) == 1)
        assert d.counters()["malformed"] == 1 and d.counters()["readings"] == 3
    finally:
        tx.close()
        d.close()


def test_net_tcp_driver_reconnects_and_reassembles_lines():
    srv = socket.create_server(("127.0.0.1", 0))
    srv.settimeout(5.0)
    port = srv.getsockname()[1]
    d = NetDoaDriver("tcp", f"127.0.0.1:{port}")
    try:
        conn, _ = srv.accept()
        line = net_line(200.0, 30.0, sigma_deg=2.0)
        conn.sendall(line[:10])  # a line split over two segments
        time.sleep(0.05)
        conn.sendall(line[10:] + b"{broken\n" + b"y" * 5000 + b"\n" + net_line(200.1, 31.0))
        got = collect(d, lambda g: len(g) >= 2)
        assert [round(math.degrees(r.bearing)) for r in got] == [30, 31]
        assert d.counters()["malformed"] == 1 and d.counters()["oversize"] == 1
        conn.close()  # the sender goes away: the driver reconnects
        wait_for(lambda: d.counters().get("disconnects", 0) == 1)
        conn, _ = srv.accept()
        conn.sendall(net_line(201.0, 32.0))
        got = collect(d, lambda g: len(g) >= 1)
        assert got[0].t == 201.0 and d.counters()["connects"] == 2
        conn.close()
    finally:
        d.close()
        srv.close()


def test_net_tcp_driver_counts_refused_connections():
    port = socket.create_server(("127.0.0.1", 0))
    n = port.getsockname()[1]
    port.close()  # nothing listens there
    d = NetDoaDriver("tcp", f"127.0.0.1:{n}")
    try:
        wait_for(lambda: d.counters().get("connect_errors", 0) >= 2)
        assert d.poll(time.time()) == [] and not d.status()["connected"]
    finally:
        d.close()


@pytest.mark.parametrize("mode", ["udp", "tcp"])
def test_the_documented_example_sender_feeds_the_net_driver(mode: str):
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "agent" / "examples" / "net_doa_sender.py"
    if mode == "udp":
        d = NetDoaDriver("udp", "127.0.0.1:0")
        args = ["--udp", f"127.0.0.1:{d.port}"]
    else:
        s = socket.create_server(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()
        args = ["--tcp-serve", f"127.0.0.1:{port}"]
    p = subprocess.Popen([sys.executable, str(script), *args], stdout=subprocess.DEVNULL)
    try:
        if mode == "tcp":
            d = NetDoaDriver("tcp", f"127.0.0.1:{port}")  # retries until the sender listens
        got = collect(d, lambda g: len(g) >= 3, timeout=10.0)
        assert all(r.relative and r.sigma == pytest.approx(math.radians(4.0)) for r in got)
        assert abs(got[-1].t - time.time()) < 2.0
        assert not any(k in d.counters() for k in ("malformed", "absurd"))
    finally:
        p.kill()
        p.wait()
        d.close()


def test_krakensdr_driver_never_shows_url_credentials_and_refuses_other_schemes():
    d = KrakenSdrDriver("http://user:secret@127.0.0.1:1/DOA_value.html", poll_hz=1.0,
                        timeout_s=0.2)
    try:
        assert d.status()["where"] == "http://127.0.0.1:1/DOA_value.html"
    finally:
        d.close()
    with pytest.raises(ValueError):
        KrakenSdrDriver("file:///etc/passwd")
