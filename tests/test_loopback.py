"""`pfleet loopback`: the pure planning parts, and two real runs of the whole fleet.

Documented bound (docs/missions.md): on mission 1 with 2 agents, every filter's RMSE
after the 10 s warm-up is under RMSE_BOUND_M (measured runs: 1.5-3 m).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
import urllib.request
from pathlib import Path

import numpy as np
import pytest

import sim.missions
from agent.applied import applied
from agent.config import load_config
from agent.layout import with_agents
from agent.mission import MissionError
from agent.mission import load as load_mission
from basestation.summary import NOT_LINK_DROPS
from protocol import Estimate, LinkCommand, VehicleState
from protocol.log import read_log, scan_log
from sim.loopback import Fleet, agent_config, announce_web, parse_schedule, plan, toml_text
from sim.replay import recorded_mission

ROOT = Path(__file__).resolve().parents[1]
RMSE_BOUND_M = 6.0


def test_toml_writer_round_trips_any_text(tmp_path: Path) -> None:
    d = {"a": 1, "b": 2.5, "c": "x\"y", "d": [1, 2], "e": {"f": True, "g": {"h": "i"}},
         "t": [{"k": 1}, {"k": 2}], "inline": [{"p": [1.0, 2.0]}], "key with space": 0,
         "emoji": "lake \U0001f6a4 run", "cjk": "\u6e56"}
    text = toml_text(d, header="hi\nthere")
    assert text.startswith("# hi\n# there\n") and tomllib.loads(text) == d
    # a mission whose description has an emoji is written and read back (it was written
    # as surrogate escapes that the TOML reader rejected)
    m = sim.missions.load(1)
    m = dataclasses.replace(m, description="boats \U0001f6a4\U0001f6a4 on the lake")
    plan(m, tmp_path, seed=1, particles=None, view="none", duration=5.0)
    assert load_mission(tmp_path / "mission.toml").description == m.description


def test_schedule_option() -> None:
    s = parse_schedule("5:10;1:2:a1>a2,a2>a1:bernoulli:p=0.3", ["a1", "a2"])
    assert [x.start for x in s] == [1.0, 5.0]
    assert s[0].links == ("a1>a2", "a2>a1") and s[0].params == {"p": 0.3}
    assert s[1].model == "dropout" and s[1].links == ("*",) and s[1].duration == 10.0
    assert parse_schedule("none", ["a1"]) == ()
    for bad in ("5", "x:1", "1:0", "1:2:a1>a9", "1:2:*:burst", "1:2:*:bernoulli"):
        with pytest.raises(MissionError):
            parse_schedule(bad, ["a1", "a2"])


def test_insecure_plan_is_plain_tcp_and_says_so(tmp_path: Path) -> None:
    m = with_agents(sim.missions.load(1), 2)
    fleet = plan(m, tmp_path, seed=5, particles=700, view="none", duration=10.0, insecure=True)
    assert all(e.startswith("tcp/127.0.0.1:") for e in fleet.endpoints.values())
    assert not (tmp_path / "keys").exists()
    assert "--insecure" in next(p for p in fleet.procs if p.name == "base").argv
    cfg = load_config(tmp_path / "config" / "a1.toml")
    assert cfg.security.insecure


def test_generated_configs_are_valid_agent_configs(tmp_path: Path) -> None:
    m = with_agents(sim.missions.load(3), 4)
    fleet = plan(m, tmp_path, seed=5, particles=700, view="none", duration=10.0)
    names = [p.name for p in fleet.procs]
    assert names.count("base") == 1 and sum(n.startswith("sim-") for n in names) == 5
    assert len(set(fleet.endpoints.values())) == 6  # one port per process
    # secure by default: mutual TLS with a throwaway fleet CA in the run dir
    assert all(e.startswith("tls/127.0.0.1:") for e in fleet.endpoints.values())
    assert (tmp_path / "keys" / "roster.json").exists() and fleet.keys == tmp_path / "keys"
    assert "--keys" in next(p for p in fleet.procs if p.name == "base").argv
    # the mission copy is the fleet actually run (K = 4, default layout, particles)
    again = load_mission(tmp_path / "mission.toml")
    assert again == fleet.mission and again.vehicles == m.vehicles
    assert [f.params.get("num_particles") for f in again.agent.filters] == [700, 700, None, 700]
    for v in m.vehicles:
        path = tmp_path / "config" / f"{v.id}.toml"
        data = tomllib.loads(path.read_text())
        # exactly the field form: the vehicle only, no mission settings
        assert set(data) <= {"seed", "run_dir", "mission_cache", "vehicle", "mavlink", "zenoh",
                             "mesh", "sensor", "security"}
        cfg = load_config(path)
        assert cfg.deprecations == ()
        assert cfg.vehicle.id == v.id and cfg.vehicle.role == v.role
        # every endpoint, its own too: one dialler per pair (protocol/dialling.py)
        assert not cfg.zenoh.multicast_scouting and len(cfg.zenoh.connect) == 6
        assert fleet.endpoints[v.id] in cfg.zenoh.connect
        assert cfg.mission_cache_path == tmp_path / "cache" / f"{v.id}.mission"
        ap = applied(cfg, again)  # and it can run the mission the base station sends
        assert cfg.security.keys_dir == tmp_path / "keys" and not cfg.security.insecure
        if v.role == "agent":
            assert [f.name for f in ap.filters] == ["pf", "pf-spread", "bayes", "pf-fused"]
            assert ap.filter("pf").params["M"] == 700
            assert ap.sigma_deg == m.agent.sigma_deg
    d = agent_config(m, "t", tmp_path, 1, "tcp/127.0.0.1:1", [], 0)
    assert "sensor" not in d and d["vehicle"]["role"] == "target"


def test_sixteen_agent_fleet_plan(tmp_path: Path) -> None:
    """K = 16 (issue 15): 35 processes, one port each, every vehicle process listing
    every endpoint, the mission's default rates and 2,000 particles on every agent, and
    the written mission reloads as the fleet run."""
    m = with_agents(sim.missions.load(1), 16)
    fleet = plan(m, tmp_path, seed=1, particles=None, view="none", duration=10.0)
    kinds = [p.kind for p in fleet.procs]
    assert kinds.count("vehicle-sim") == 17 and kinds.count("agent") == 16
    assert kinds.count("target") == 1 and kinds.count("base") == 1
    assert len(set(fleet.endpoints.values())) == 18
    sent = load_mission(tmp_path / "mission.toml")
    for v in m.agents:
        cfg = load_config(tmp_path / "config" / f"{v.id}.toml")
        ap = applied(cfg, sent)
        assert len(cfg.zenoh.connect) == 18 and ap.step_rate_hz == m.agent.step_hz
        assert ap.filter("pf").params["M"] == 2000 and ap.filter("pf").gossip_rate_hz == 2.0
    assert sent == m


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    stat = Path(f"/proc/{pid}/stat")
    return not stat.exists() or stat.read_text().split(")")[-1].split()[0] == "Z"


def _pids(run: Path) -> dict[str, int]:
    info = json.loads((run / "fleet.json").read_text())
    return {n: p["pid"] for n, p in info["processes"].items() if p["pid"]}


def _start_mission1(run: Path, settle_s: float,
                    *extra: str) -> tuple[subprocess.Popen, dict[str, int]]:
    """A 60 s mission-1 loopback fleet, once every process is up and ``settle_s`` later."""
    p = subprocess.Popen(
        [sys.executable, "-m", "pfleet_cli", "loopback", "--mission", "1", "--duration", "60",
         "--run-dir", str(run), "--view", "none", "--dropout-schedule", "none", *extra],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True)
    deadline = time.time() + 30
    while time.time() < deadline and not (
            (run / "fleet.json").exists() and "base" in _pids(run)
            and (run / "a1.mcap").exists() and (run / "a2.mcap").exists()):
        time.sleep(0.3)
    time.sleep(settle_s)
    return p, _pids(run)


def _windows(run: Path) -> list[tuple[float, float]]:
    """Link-loss windows from the base station's own record of what it sent."""
    first: dict[str, tuple[float, float]] = {}
    for r in read_log(run / "base.mcap"):
        if isinstance(r.message, LinkCommand):
            g = r.message.command_id.rsplit(".", 1)[0]
            t = r.log_time_ns / 1e9
            if g not in first:
                first[g] = (t, t + r.message.spec["duration"])
    return sorted(first.values())


@pytest.mark.integration
def test_loopback_mission1_with_scheduled_dropout(tmp_path: Path) -> None:
    run = tmp_path / "run"
    t0 = time.time()
    p = subprocess.run(
        # a run dir relative to the caller's folder, as a user types it
        [sys.executable, "-m", "pfleet_cli", "loopback", "--mission", "1", "--duration", "40",
         "--dropout-schedule", "16:10", "--run-dir", "run", "--seed", "3",
         "--view", "plain"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    # start-up (processes, every vehicle accepting the mission) + 40 s + the summary
    assert time.time() - t0 < 80
    pids = _pids(run)
    assert len(pids) == 7 and all(_gone(pid) for pid in pids.values()), pids
    s = json.loads((run / "summary.json").read_text())
    assert s["outcome"] == "done" and s["crashed"] == []
    assert len(s["rows"]) == 8  # 2 agents x 4 filters (pf, pf-spread, bayes, pf-fused)
    assert "RMSE m" in p.stdout and "a2     pf-spread" in p.stdout
    assert f"figure: {run / 'run.png'}" in p.stdout  # the run's picture (run_figure)
    assert (run / "run.png").read_bytes()[:4] == b"\x89PNG"

    windows = _windows(run)
    assert len(windows) == 1 and windows[0][1] - windows[0][0] == pytest.approx(10.0, abs=0.2)
    (w0, w1), = windows
    truth = sorted((r.message.time, r.message.east, r.message.north)
                   for r in read_log(run / "t.mcap") if isinstance(r.message, VehicleState))
    assert truth[-1][1] - truth[0][1] > 15.0  # the target did sail (commands got through)
    # ... in AUTO, armed: the autopilot's mode reaches the mesh with the state
    modes = {(r.message.mode, r.message.armed) for r in read_log(run / "t.mcap")
             if isinstance(r.message, VehicleState) and r.message.vehicle == "t"}
    assert ("AUTO", True) in modes, modes
    for row in s["rows"]:
        a, f = row["agent"], row["filter"]
        recs = list(read_log(run / f"{a}.mcap"))
        ests = [r.message for r in recs if isinstance(r.message, Estimate)
                and r.message.filter == f]
        drops = [r.log_time_ns / 1e9 for r in recs
                 if r.topic == f"local/{a}/drop" and r.data.get("filter") == f
                 # (gossip for a filter not running yet, before the mission, is no link loss)
                 and r.data.get("reason") not in NOT_LINK_DROPS]
        rx = [r for r in recs if r.topic.endswith(f"/filter/{f}/particles")
              or r.topic.endswith(f"/filter/{f}/tiles")]
        rx = [r for r in rx if not r.topic.startswith(f"pfleet/{a}/")]
        # consistent with the logs
        assert row["estimates"] == len(ests) > 300
        assert row["consensus_dropped"] == len(drops) > 0
        assert row["consensus_received"] == len(rx) > row["consensus_dropped"]
        assert row["dropped_outside_windows"] == 0
        # dropped only inside the window (the agent applies it on receipt: slack 0.5 s)
        assert all(w0 - 0.5 <= t <= w1 + 0.5 for t in drops), (a, f, drops, windows)
        # ... and the gossip rate says nearly the whole window was dropped
        rate = 1.0 if f == "bayes" else 2.0
        assert len(drops) >= 0.8 * 10.0 * rate * (len(s["agents"]) - 1)
        # RMSE recomputed independently (nearest truth sample, 5 Hz) agrees, and is bounded
        first = ests[0].time
        errs = []
        for e in ests:
            if e.time < first + s["warmup_s"]:
                continue
            tt = min(truth, key=lambda x: abs(x[0] - e.time))
            errs.append(math.hypot(e.mean[0] - tt[1], e.mean[1] - tt[2]))
        rmse = math.sqrt(sum(x * x for x in errs) / len(errs))
        assert rmse == pytest.approx(row["rmse"], abs=0.35)
        assert row["rmse"] < RMSE_BOUND_M, row
        assert row["rejected"] == 0

    # Every agent ran the mission the base station sent (recorded in its log), and the
    # joint replay uses that recorded mission; Health named it.
    sent = load_mission(run / "mission.toml")
    assert recorded_mission(run) == sent
    health = [r.message for r in read_log(run / "base.mcap", topics=["pfleet/a1/health"])]
    assert health and health[-1].mission["name"] == "mission1"
    assert health[-1].filters["pf"]["num_particles"] == 2000
    # `pfleet replay --as-recorded`: every agent's live log through its core again, from
    # what the log holds (config, mission, inputs): the estimates, bit for bit
    from sim.replay import main as replay_main

    assert replay_main([str(run), "--as-recorded", "--out", str(tmp_path / "asrec")]) == 0
    doc = json.loads((tmp_path / "asrec" / "as_recorded.json").read_text())
    assert doc["identical"] and set(doc["agents"]) == {"a1", "a2"}
    for a in doc["agents"].values():
        assert set(a["filters"]) == {"pf", "pf-spread", "bayes", "pf-fused"}
        assert all(f["replayed"] == f["recorded"] > 300 for f in a["filters"].values())

    # Replaying the recorded loopback run twice with the same seed (and an injected
    # dropout) gives identical estimates: replay is deterministic on live recordings.
    replays = []
    for i in range(2):
        out = tmp_path / f"replay{i}"
        r = subprocess.run(
            [sys.executable, "-m", "pfleet_cli", "replay", str(run), "--seed", "11",
             "--dropout", "5", "--every", "15", "--out", str(out)],
            cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        replays.append(np.load(out / "replay.npz"))
    a, b = replays
    assert sorted(a.files) == sorted(b.files) and len(a.files) > 0
    for k in a.files:
        assert np.array_equal(a[k], b[k], equal_nan=True), k


@pytest.mark.integration
def test_loopback_reports_a_killed_agent_and_stops_everything(tmp_path: Path) -> None:
    run = tmp_path / "run"
    p, pids = _start_mission1(run, settle_s=3.0)
    try:
        assert len(pids) == 7
        t_kill = time.time()
        os.kill(pids["a2"], signal.SIGKILL)
        out, err = p.communicate(timeout=40)
        assert time.time() - t_kill < 15
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 1
    assert f"a2 (pid {pids['a2']}) killed by signal SIGKILL" in err
    assert "stopped the rest of the fleet" in err
    assert all(_gone(pid) for pid in pids.values()), pids
    s = json.loads((run / "summary.json").read_text())
    assert s["outcome"] == "crashed" and s["crashed"][0].startswith("a2 (pid")
    assert json.loads((run / "fleet.json").read_text())["exits"]["a2"] == -9


@pytest.mark.integration
def test_loopback_ctrl_c_stops_everything_and_keeps_the_data(tmp_path: Path) -> None:
    run = tmp_path / "run"
    # ... with its web port taken by another program (a second fleet started at the same
    # moment used to pick the same free port, and one base station exited): it serves on
    # another port and loopback says which
    with socket.socket() as taker:
        taker.bind(("127.0.0.1", 0))
        taker.listen()
        taken = taker.getsockname()[1]
        p, pids = _start_mission1(run, 6.0, "--web", f"127.0.0.1:{taken}")  # 6 s: estimates
        url = (run / "logs" / "web_url").read_text().strip()
        assert url.startswith("http://127.0.0.1:") and url != f"http://127.0.0.1:{taken}/"
        with urllib.request.urlopen(url, timeout=5) as page:
            assert page.status == 200 and b"<html" in page.read(4096).lower()
    try:
        assert len(pids) == 7
        t_int = time.time()
        os.kill(p.pid, signal.SIGINT)  # what Ctrl-C sends to the foreground process
        out, err = p.communicate(timeout=30)
        assert time.time() - t_int < 10
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, out + err
    assert f"pfleet loopback: live web view at {url}" in out
    assert all(_gone(pid) for pid in pids.values()), pids
    s = json.loads((run / "summary.json").read_text())
    assert s["outcome"] == "interrupted" and s["crashed"] == []
    # nothing lost: the logs are complete and hold what the summary counts
    for a in ("a1", "a2"):
        assert scan_log(run / f"{a}.mcap").complete
    assert all(row["estimates"] > 0 for row in s["rows"])


@pytest.mark.integration
def test_agents_hear_only_their_consensus_neighbours(tmp_path: Path) -> None:
    """Issue 15: ``agents.neighbours = 1`` on three agents in a line (a1 at 0 m, a2 at
    50 m, a3 at 75 m): a1 listens to a2, a2 and a3 to each other. Once the mission runs,
    Zenoh delivers no other gossip (the subscriptions name the neighbours: no gossip of
    a non-neighbour reaches the log, let alone the filters), every state still arrives,
    and every filter runs on what its neighbours send."""
    text = (ROOT / "sim" / "missions" / "mission1.toml").read_text()
    assert "\nstep_hz = 10.0\n" in text  # in [agents]
    mission_file = tmp_path / "m.toml"
    mission_file.write_text(text.replace("\nstep_hz = 10.0\n",
                                         "\nstep_hz = 10.0\nneighbours = 1\n"))
    run = tmp_path / "run"
    p = subprocess.run(
        [sys.executable, "-m", "pfleet_cli", "loopback", "--mission", str(mission_file),
         "--agents", "3", "--duration", "25", "--dropout-schedule", "none",
         "--run-dir", str(run), "--view", "none", "--particles", "1000"],
        cwd=ROOT, capture_output=True, text=True, timeout=150)
    assert p.returncode == 0, p.stdout + p.stderr
    s = json.loads((run / "summary.json").read_text())
    assert s["outcome"] == "done" and len(s["rows"]) == 12
    heard = {"a1": {"a2"}, "a2": {"a3"}, "a3": {"a2"}}
    for a, expected in heard.items():
        recs = list(read_log(run / f"{a}.mcap"))
        first = min(r.log_time_ns for r in recs if isinstance(r.message, Estimate))
        owners = {r.topic.split("/")[1] for r in recs if r.log_time_ns > first + 1e9
                  and "/filter/" in r.topic and not r.topic.startswith(f"pfleet/{a}/")}
        assert owners == expected, (a, owners)
        # ... while every vehicle's state still arrives (who it really hears)
        states = {r.message.vehicle for r in recs if r.log_time_ns > first + 1e9
                  and isinstance(r.message, VehicleState) and r.message.vehicle != a}
        assert states == {"a1", "a2", "a3", "t"} - {a}, (a, states)
    for row in s["rows"]:
        # every filter runs and is fed by its neighbour. No accuracy bound: a2 and a3 hear
        # only each other, 25 m apart with the target 45 m off, a poor fix (measured: the
        # grid at ~18 m), and test_loopback_mission1_with_scheduled_dropout bounds K = 2
        assert row["estimates"] > 100 and math.isfinite(row["rmse"]), row
        assert row["consensus_received"] > 0 and row["rejected"] == 0, row



def test_loopback_announces_the_web_url_once_and_again_when_it_moves(tmp_path, capsys):
    f = Fleet(mission=None, run_dir=tmp_path,  # type: ignore[arg-type]
              web_url_file=tmp_path / "web_url")
    announce_web(f)  # not serving yet: nothing
    (tmp_path / "web_url").write_text("http://127.0.0.1:8765/\n")
    announce_web(f)
    announce_web(f)  # the same: once
    (tmp_path / "web_url").write_text("http://127.0.0.1:40123/\n")  # a restart moved it
    announce_web(f)
    assert capsys.readouterr().out.splitlines() == [
        "pfleet loopback: live web view at http://127.0.0.1:8765/",
        "pfleet loopback: the web view moved to http://127.0.0.1:40123/"]
