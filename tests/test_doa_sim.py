"""sim/doa_sim.py: the simulated receivers' pure parts (readings, documents, paths)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.krakensdr import Parser, relative_bearing
from agent.netdoa import parse_line as parse_net
from sim.doa_sim import DoaSim, simulate


def test_simulated_reading_is_the_hull_relative_bearing_in_the_array_frame():
    rng = np.random.default_rng(0)
    # target due north of a boat heading east: 90 deg to port = 270 clockwise from bow
    r = simulate(5.0, np.array([0.0, 0.0]), math.pi / 2, np.array([0.0, 50.0]), 1e-9, rng,
                 array_offset_deg=30.0)
    assert r.hull_deg == pytest.approx(270.0) and r.doa_deg == pytest.approx(240.0)
    assert relative_bearing(r.doa_deg, 30.0) == pytest.approx(-math.pi / 2)
    assert simulate(5.0, np.zeros(2), 0.0, np.zeros(2), 1.0, rng) is None
    errs = [simulate(0.0, np.zeros(2), 0.0, np.array([0.0, 10.0]), 2.0, rng).hull_deg
            for _ in range(2000)]
    errs = (np.array(errs) + 180.0) % 360.0 - 180.0
    assert np.std(errs) == pytest.approx(2.0, rel=0.1)  # 2,000 draws: std within ~3 %


def test_documents_follow_published_states_and_parse_back():
    sim = DoaSim(["a1", "a2"], "t", sigma_deg=1e-9, seed=1, net={})
    assert sim.on_state("a1", 10.0, 0.0, 0.0, 0.0) is None  # no truth yet
    sim.on_state("t", 10.0, 10.0, 0.0, 0.0)  # target due east
    assert sim.on_state("a1", 12.0, 0.0, 0.0, 0.0) is None  # truth 2 s old: none
    r = sim.on_state("a1", 10.5, 0.0, 0.0, 0.0)
    assert r is not None and r.hull_deg == pytest.approx(90.0)
    body = sim.document("/a1/DOA_value.html")
    out, counts = Parser().parse(body.decode(), arrival=11.0)
    assert counts["accepted"] == 1 and out[0].t == 10.5
    assert out[0].relative == pytest.approx(math.pi / 2)
    assert sim.document("/a2/DOA_value.html") == b""  # known agent, nothing yet
    assert sim.document("/zz/DOA_value.html") is None and sim.document("/a1/x") is None
    assert sim.document("/../a1/DOA_value.html") is None


def test_net_lines_are_sent_to_the_agents_udp_port():
    import socket

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    try:
        sim = DoaSim(["a1"], "t", sigma_deg=2.0, seed=1, net={"a1": rx.getsockname()})
        sim.on_state("t", 1.0, 0.0, 10.0, 0.0)
        sim.on_state("a1", 1.1, 0.0, 0.0, 0.0)
        r = parse_net(rx.recv(4096))
        assert r.relative and r.t == 1.1 and r.sigma == pytest.approx(math.radians(2.0))
    finally:
        rx.close()
