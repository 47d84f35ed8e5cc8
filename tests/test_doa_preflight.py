"""`pfleet preflight`'s sensor check: the verdicts (pure) and a real KrakenSDR-style
HTTP server on 127.0.0.1 read through the real driver."""

from __future__ import annotations

import time

import pytest

from agent.config import parse_config
from agent.krakensdr import format_line
from agent.preflight import FAIL, PASS, SKIP, WARN, _gather_sensor, check_sensor
from tests.test_doa_drivers import Kraken
from tests.test_doa_parsing import BASE


def test_sensor_verdicts():
    assert check_sensor("simulated", "", [], {}, 3, 2).status == SKIP
    ok = check_sensor("krakensdr", "http://x/", [0.1, 0.2, 0.3], {"accepted": 3}, 3, 2)
    assert ok.status == PASS and ok.data["median_age_s"] == 0.2
    skew = check_sensor("krakensdr", "http://x/", [5.1, 5.2], {"accepted": 2}, 3, 2)
    assert skew.status == WARN and "chrony" in skew.fix
    down = check_sensor("krakensdr", "http://x/", [], {"polls": 30, "unreachable": 30}, 3, 2)
    assert down.status == FAIL and "cannot reach" in down.detail
    bad = check_sensor("krakensdr", "http://x/", [], {"polls": 30, "malformed": 30}, 3, 2)
    assert bad.status == FAIL and "Kraken App" in bad.fix
    quiet = check_sensor("krakensdr", "http://x/", [], {"polls": 30, "empty": 30}, 3, 2)
    assert quiet.status == WARN and "transmitter" in quiet.fix
    assert check_sensor("net", "udp:0.0.0.0:9", [], {}, 3, 2).status == WARN
    assert check_sensor("net", "udp:0.0.0.0:9", [], {}, 3, 2, "Address in use").status == FAIL


def _cfg(url: str):
    return parse_config({**BASE, "sensor": {"kind": "krakensdr", "url": url, "poll_hz": 20.0,
                                            "timeout_s": 0.3}})


def test_preflight_reads_a_real_krakensdr_server():
    srv = Kraken()
    try:
        url = f"http://127.0.0.1:{srv.port}/DOA_value.html"
        srv.body = b""
        assert _gather_sensor(_cfg(url), 0.4).status == WARN  # answers, no DoA result yet
        srv.body = format_line(time.time(), 90.0, 12.0, 433.92e6).encode()
        c = _gather_sensor(_cfg(url), 0.4)
        assert c.status == PASS and c.data["readings"] == 1, c
        assert c.data["median_age_s"] == pytest.approx(0.0, abs=0.5)
        port = srv.port
    finally:
        srv.close()
    c = _gather_sensor(_cfg(f"http://127.0.0.1:{port}/DOA_value.html"), 0.4)
    assert c.status == FAIL and "cannot reach" in c.detail
