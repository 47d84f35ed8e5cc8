"""`pfleet loopback --sensor krakensdr`: the whole fleet through the real KrakenSDR driver
(HTTP polling of `pfleet doa-sim`, parsing, time alignment), within the tracking RMSE
bound of the simulated-sensor loopback (tests/test_loopback.py, docs/missions.md)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

import sim.missions
from agent.config import parse_config
from agent.replaylog import recorded_config, replay
from basestation.layout import with_agents
from protocol.log import read_log
from protocol.messages import Bearing, Health
from sim.loopback import plan

ROOT = Path(__file__).resolve().parents[1]
RMSE_BOUND_M = 6.0  # the simulated-sensor loopback's bound (tests/test_loopback.py)


@pytest.mark.parametrize("sensor", ["krakensdr", "net"])
def test_planned_configs_use_the_real_driver_and_one_doa_sim(tmp_path: Path, sensor: str):
    m = with_agents(sim.missions.load(1), 2)
    fleet = plan(m, tmp_path, seed=5, particles=500, view="none", duration=10.0,
                 sensor=sensor)
    sims = [p for p in fleet.procs if p.kind == "doa-sim"]
    assert len(sims) == 1 and sims[0].argv[3] == "doa-sim"
    for a in ("a1", "a2"):
        data = tomllib.loads((tmp_path / "config" / f"{a}.toml").read_text())
        cfg = parse_config(data, tmp_path / "config")
        assert cfg.sensor.kind == sensor and cfg.sensor.real is not None
        assert cfg.deprecations == ()  # the field form: the vehicle only
        # one reading per published state: the mission the base sends publishes at the
        # bearing rate
        assert fleet.mission.agent.state_hz == m.agent.bearing_hz
        where = cfg.sensor.real.url if sensor == "krakensdr" else cfg.sensor.real.address
        assert where.startswith("http://127.0.0.1:" if sensor == "krakensdr" else "127.0.0.1:")
        assert where.split(":")[-1].split("/")[0] in " ".join(sims[0].argv)
    t = tomllib.loads((tmp_path / "config" / "t.toml").read_text())
    assert "sensor" not in t


def _pids(run: Path) -> dict[str, int]:
    try:
        info = json.loads((run / "fleet.json").read_text())
    except (OSError, ValueError):
        return {}
    return {n: p["pid"] for n, p in info["processes"].items() if p["pid"]}


@pytest.mark.integration
def test_loopback_with_the_krakensdr_driver_tracks_within_the_simulated_bound(tmp_path: Path):
    """... and a1's autopilot frozen for 4 s mid-run (SIGSTOP of its simulator): its
    link goes stale after 2 s and the bearings of that spell are refused, not used."""
    run = tmp_path / "run"
    p = subprocess.Popen(
        [sys.executable, "-m", "pfleet_cli", "loopback", "--mission", "1", "--duration", "15",
         "--sensor", "krakensdr", "--run-dir", str(run), "--seed", "3", "--view", "plain",
         "--web", "off"],  # (not under test; the default port stays free for the others)
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 30
        while "base" not in _pids(run) and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(5.0)
        sim_a1 = _pids(run)["sim-a1"]
        os.kill(sim_a1, signal.SIGSTOP)
        t_stop = time.time()
        time.sleep(4.0)
        os.kill(sim_a1, signal.SIGCONT)
        t_cont = time.time()
        out, err = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, out + err
    s = json.loads((run / "summary.json").read_text())
    assert s["outcome"] == "done" and s["sensor"] == "krakensdr" and len(s["rows"]) == 8
    for row in s["rows"]:
        assert row["estimates"] > 100 and row["rmse"] < RMSE_BOUND_M, row
    for a in ("a1", "a2"):
        recs = list(read_log(run / f"{a}.mcap"))
        bearings = [r for r in recs if r.topic == f"local/{a}/bearing"]
        # ~10 Hz through the driver (15 s, a1 less its ~5 s stale spell), each at its own
        # (earlier) time, with the aligned pose
        assert len(bearings) > 50
        lat = np.array([r.log_time_ns / 1e9 - r.message.time for r in bearings])
        assert np.all(lat > 0) and np.median(lat) < 0.5
        assert all(isinstance(r.message, Bearing) and r.message.relative is not None
                   for r in bearings)
        health = [r.message for r in recs if isinstance(r.message, Health)
                  and r.message.process == a]
        c, st = health[-1].counters, health[-1].sensor
        assert c["sensor.krakensdr.accepted"] >= c["sensor.used"] > 50
        assert st["kind"] == "krakensdr" and st["connected"] and 0 < st["latency_mean_s"] < 0.5
        if a == "a1":
            # stale from t_stop + 2 s (stale_after_s) to about t_cont: ~20 readings refused
            assert c.get("sensor.stale_link", 0) >= 5, c
            used = [r.message.time for r in bearings]
            assert not any(t_stop + 2.5 < t < t_cont - 0.2 for t in used)
            assert any(t > t_cont + 1.0 for t in used)  # and used again after it
        else:
            # a2's autopilot never stalled: it went on using bearings through a1's stall
            # (a brief stale spell of its own, e.g. at start under load, is not a1's doing)
            used = [r.message.time for r in bearings]
            assert any(t_stop + 2.5 < t < t_cont - 0.2 for t in used), c
    # the recorded run replays bit for bit (bearings at their own time and pose), from
    # the config the log recorded, as `pfleet replay --as-recorded` does (it had failed
    # on a real sensor's settings, which are not recorded)
    path = run / "a1.mcap"
    cfg = recorded_config(path)
    assert cfg is not None and cfg.sensor.kind == "none"
    rec = [r.message for r in read_log(path, topics=["pfleet/a1/filter/pf/estimate"])]
    outs = [o for o in replay(path, cfg) if o.ready]
    assert len(rec) == len(outs) > 100
    assert all(np.array_equal(r.mean, o.filters[0].estimate.mean)
               for r, o in zip(rec, outs, strict=True))
