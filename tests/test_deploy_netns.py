"""The multi-host test: the reference field setup on Linux network namespaces.

One namespace per vehicle (a1, a2, t) and one for the base station, joined by veth pairs
to a bridge (:mod:`tests.netns_lab`, only the lab's own 10.231.N.0/24 addresses). In each
vehicle namespace run, as on a companion computer, a real ``pfleet vehicle-sim`` on that
namespace's own 127.0.0.1 (the autopilot) and ``pfleet agent`` with the shipped
``deploy/config/<id>.toml``; the base station namespace runs ``pfleet base`` with
``deploy/config/mission.toml``. Every process uses ``deploy/zenoh/peer-wifi.json5`` with the
reference addresses (192.168.50.10-13) replaced by the lab's. Test-only edits: the autopilot
endpoint (udpin on 127.0.0.1:14550, what mavlink-router would feed), small particle counts,
and a short dropout schedule.

What it proves, from the processes' own run logs (MCAP):

1. the mesh forms across hosts: each agent records the other agent's gossip and the
   target's state, and the base station records every vehicle's state; each namespace's
   loopback has its own MAVLink port 14550, so the hosts are really apart;
2. the agents track: their estimates are within a few metres of the target's ground truth;
3. the base station injects dropout: its mission's dropout window reaches the agents as
   a LinkCommand, acknowledged, and their consensus-receive counters
   (``consensus_in.particles``) stop for its duration, then resume;
4. ``pfleet preflight`` on a1's host sees the fleet (every endpoint reachable, a2, t and
   base on the mesh, their clock offsets measured);
5. with the base station's namespace torn down (its veth and namespace deleted), the
   agents keep gossiping (counters keep rising, the other agent's particles keep coming)
   and tracking.
"""

from __future__ import annotations

import json
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.netns_lab import (
    NetnsLab,
    Procs,
    deploy_vehicle_config,
    deploy_zenoh_config,
    estimate_errors,
    fleet_keys,
    read_records,
    unavailable_reason,
)

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
HOSTS = ["base", "a1", "a2", "t"]  # lab addresses .10 .. .13, as the reference .10 .. .13
REFERENCE = {"base": "192.168.50.10", "a1": "192.168.50.11", "a2": "192.168.50.12",
             "t": "192.168.50.13"}
AGENTS = ("a1", "a2")
FILTER = "pf-spread"
NUM_PARTICLES = 2000  # the shipped mission's, unchanged
DROP_START, DROP_LEN = 12.0, 6.0  # mission clock (s from every vehicle's mission ack)
TEARDOWN_AT = 24.0  # mission clock
AFTER_S = 10.0  # how long the fleet runs without the base station
TRACK_M = 8.0  # "on the target": the area is 120 m x 80 m; the fix is good to ~1-3 m


def _mission() -> str:
    text = (DEPLOY / "config" / "mission.toml").read_text()
    text = text.replace("num_particles = 2000", f"num_particles = {NUM_PARTICLES}")
    return text[: text.index("[[dropout]]")] + (
        f"\n[[dropout]]\nstart = {DROP_START}\nduration = {DROP_LEN}\n"
        'links = ["*"]\nmodel = "dropout"\n')


def _health(recs: list, vid: str) -> list[tuple[float, dict[str, int]]]:
    """(time, counters) of ``vid``'s own Health messages, as recorded by ``vid``."""
    return [(r.message.time, dict(r.message.counters)) for r in recs
            if r.topic == f"pfleet/{vid}/health" and r.message is not None]


def _counter_at(health: list[tuple[float, dict[str, int]]], t: float, name: str,
                before: bool) -> tuple[float, int]:
    """The counter in the last Health at/before ``t`` (or the first at/after it)."""
    rows = [h for h in health if (h[0] <= t if before else h[0] >= t)]
    assert rows, f"no health {'before' if before else 'after'} {t}"
    ht, c = rows[-1] if before else rows[0]
    return ht, c.get(name, 0)


def _topics_from(recs: list, pattern: str, t_from: float = 0.0) -> set[str]:
    rx = re.compile(pattern)
    return {r.topic for r in recs if rx.fullmatch(r.topic) and r.log_time_ns / 1e9 >= t_from}


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_field_setup_across_network_namespaces(tmp_path: Path) -> None:
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(f"network namespaces unavailable: {reason}")
    from agent.geo import LocalFrame
    from agent.mission import parse as parse_mission

    mission_text = _mission()
    mission = parse_mission(mission_text)
    frame = LocalFrame(*mission.datum)
    run_dir = tmp_path / "runs"
    with NetnsLab(HOSTS) as lab:
        procs = Procs(lab, tmp_path)
        try:
            keys = fleet_keys(tmp_path)
            (tmp_path / "zenoh.json5").write_text(deploy_zenoh_config(lab, keys))
            (tmp_path / "mission.toml").write_text(mission_text)
            for vid in ("t", *AGENTS):
                (tmp_path / f"{vid}.toml").write_text(deploy_vehicle_config(
                    vid, NUM_PARTICLES, lab, keys, tmp_path / "state",
                    cache=tmp_path / "cache" / f"{vid}.mission"))
                v = mission.vehicle(vid)
                lat, lon = (float(x) for x in frame.to_latlon(*v.start))
                procs.start(f"sim-{vid}", vid, [
                    "vehicle-sim", "--id", vid, "--sysid", str(v.sysid), "--mavlink",
                    "udpout:127.0.0.1:14550", "--lat", f"{lat:.9f}", "--lon", f"{lon:.9f}",
                    "--heading", str(v.heading_deg),
                    "--signing-key-file", str(keys / f"{vid}.mavlink.key")])
                procs.start(vid, vid, ["agent", "--config", str(tmp_path / f"{vid}.toml"),
                                       "--run-dir", str(run_dir / vid)])
            deadline = time.monotonic() + 30
            while not all((run_dir / v / f"{v}.mcap").exists() for v in ("t", *AGENTS)):
                assert time.monotonic() < deadline, {n: procs.log(n) for n in ("a1", "t")}
                assert all(procs.alive().values()), procs.alive()
                time.sleep(0.2)
            time.sleep(2.0)
            procs.start("base", "base", ["base", "--mission", str(tmp_path / "mission.toml"),
                                         "--keys", str(keys), "--listen",
                                         f"tls/{lab.address['base']}:7447",
                                         "--zenoh-config", str(tmp_path / "zenoh.json5"),
                                         "--view", "none", "--run-dir", str(run_dir / "base")])
            # the vehicles hold only themselves: the mission (and its clock) starts once
            # every one of them accepted what the base station sent (cached on disk)
            deadline = time.monotonic() + 30
            while not all((tmp_path / "cache" / f"{v}.mission").exists() for v in HOSTS[1:]):
                assert time.monotonic() < deadline, {n: procs.log(n) for n in ("a1", "base")}
                time.sleep(0.1)
            t_clock = time.time()
            time.sleep(3.0)
            # preflight on a1's host, next to the running fleet (its autopilot port is
            # the agent's, so only the mesh, clock and disk checks)
            pre = subprocess.run(lab.command("a1", [
                sys.executable, "-m", "pfleet_cli", "preflight", "--config",
                str(tmp_path / "a1.toml"), "--json", "--skip", "heartbeat", "--skip", "gps",
                "--listen-for", "2", "--expect", "a2,t,base", "--run-dir", str(run_dir)]),
                capture_output=True, text=True, timeout=60, cwd=tmp_path,
                env={**os.environ, "PYTHONPATH": str(ROOT)})
            time.sleep(max(0.0, t_clock + TEARDOWN_AT - time.time()))
            assert all(procs.alive().values()), {n: procs.log(n) for n, a in
                                                 procs.alive().items() if not a}
            t_down = time.time()
            lab.tear_down_host("base")  # the base station's host leaves the network
            procs.stop_one("base")
            time.sleep(AFTER_S)
            t_end = time.time()
            alive = {n: a for n, a in procs.alive().items() if n != "base"}
            assert all(alive.values()), {n: procs.log(n) for n, a in alive.items() if not a}
        finally:
            procs.stop()
    logs = {v: read_records(run_dir / v / f"{v}.mcap") for v in ("t", *AGENTS)}
    base = read_records(run_dir / "base" / "base.mcap")

    # 1. the mesh formed across hosts
    for vid in AGENTS:
        other = "a2" if vid == "a1" else "a1"
        heard = _topics_from(logs[vid], r"pfleet/[^/]+/(state|filter/[^/]+/particles)")
        assert f"pfleet/{other}/filter/{FILTER}/particles" in heard, (vid, heard)
        assert "pfleet/t/state" in heard and f"pfleet/{other}/state" in heard, (vid, heard)
    base_heard = _topics_from(base, r"pfleet/[^/]+/state")
    assert base_heard == {"pfleet/a1/state", "pfleet/a2/state", "pfleet/t/state"}, base_heard

    # preflight saw the fleet across hosts through the deploy Zenoh config
    doc = json.loads(pre.stdout)
    checks = {c["name"]: c for c in doc["checks"]}
    assert pre.returncode == 0 and doc["ok"], pre.stdout + pre.stderr
    peers = checks["peers"]["data"]
    assert set(peers["members"]) >= {"a2", "t", "base"}
    assert checks["security"]["status"] == "pass", checks["security"]
    assert peers["endpoints"] == {f"tls/{lab.address[h]}:7447": ("self" if h == "a1" else "ok")
                                  for h in HOSTS}
    assert set(checks["clock"]["data"]["median_offset_s"]) >= {"a2", "t"}

    # 3. the base station's scheduled dropout reached the agents and stopped consensus
    for vid in AGENTS:
        cmds = [r for r in logs[vid] if r.topic.endswith("/cmd/link") and r.message is not None
                and r.message.action == "apply"]
        assert cmds, f"{vid} got no link command from the base station"
        t_cmd = cmds[0].log_time_ns / 1e9
        assert t_clock + DROP_START - 1 <= t_cmd <= t_clock + DROP_START + 3, (t_cmd - t_clock)
        acks = [r for r in base if r.topic == f"pfleet/{vid}/ack" and r.message is not None
                and r.message.command_id == cmds[0].message.command_id]
        assert acks and acks[0].message.ok, f"{vid}'s ack of the dropout not heard by the base"
        h = _health(logs[vid], vid)
        name = "consensus_in.particles"
        t0, before0 = _counter_at(h, t_cmd - 4.0, name, before=True)
        t1, before1 = _counter_at(h, t_cmd, name, before=True)
        assert before1 > before0, f"{vid}: no consensus received before the dropout"
        # the window as the agent got it: the command carries the time left (<= DROP_LEN)
        length = cmds[0].message.spec["duration"]
        assert DROP_LEN - 2.0 <= length <= DROP_LEN, length
        end = t_cmd + length
        ta, during0 = _counter_at(h, t_cmd + 1.1, name, before=False)
        tb, during1 = _counter_at(h, end - 0.2, name, before=True)
        assert tb - ta >= 2.5, (ta - t_cmd, tb - t_cmd, length)  # >= 3 health reports
        assert during1 == during0, f"{vid}: consensus received during the dropout"
        drops = [c.get("dropped.particles.dropout", 0) for t, c in h if ta <= t <= tb]
        assert drops[-1] > drops[0], f"{vid}: the emulator dropped nothing"
        tc, after0 = _counter_at(h, end + 1.0, name, before=False)
        td, after1 = _counter_at(h, t_down, name, before=True)
        assert after1 > after0 > during1 - 1, f"{vid}: consensus did not resume"

    # 2. + 5. tracking with the base station, and gossip + tracking after it is gone
    for vid in AGENTS:
        err = estimate_errors(logs[vid], vid, FILTER, t_clock + 4.0, t_clock + DROP_START)
        assert len(err) > 20 and statistics.median(err) < TRACK_M, (vid, err[-10:])
        err_after = estimate_errors(logs[vid], vid, FILTER, t_down + 3.0, t_end)
        assert len(err_after) > 20 and statistics.median(err_after) < TRACK_M, (
            vid, err_after[-10:])
        h = _health(logs[vid], vid)
        _, c0 = _counter_at(h, t_down + 1.0, "consensus_in.particles", before=False)
        _, c1 = _counter_at(h, t_end, "consensus_in.particles", before=True)
        assert c1 > c0 + 5, f"{vid}: gossip stopped without the base station"
        other = "a2" if vid == "a1" else "a1"
        late = _topics_from(logs[vid], rf"pfleet/{other}/filter/{FILTER}/particles",
                            t_from=t_down + 3.0)
        assert late, f"{vid} heard nothing from {other} after the base station left"
    # the base station was really cut off: nothing from the fleet after the teardown
    last = max(r.log_time_ns for r in base if r.topic.endswith("/state")) / 1e9
    assert last < t_down + 1.0
