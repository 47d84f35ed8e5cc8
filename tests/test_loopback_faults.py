"""Integration: one loopback fleet (real processes) survives every fault of ``--faults``,
all in the same run (issue 12's "Done": SIGKILL of any process, the loss of the base
station, a clock step, a full disk and a flood, together).

One mission-1 run (2 agents, the target, 3 vehicle sims, the base station) with
``--faults`` (seconds after the fleet is up): a -1 h system-clock step of a2 through its
own clock source, SIGKILL of a1 and a base-station restart (0 s); SIGKILL of the target
(3 s); a2's disk full while its vehicle simulator is SIGKILLed (4 s); the base station
SIGKILLed while a1's autopilot link is cut and a1 is flooded with bad and oversized
payloads (6 s); the base station and a1's peers hung (SIGSTOP, 12 s) long enough for
a1's lost-link action (the mission says 3 s). Restarts are staggered (a cold start
costs a core for a few seconds). Faults whose recovery is measured on the same
records never overlap, so each recovery is measured alone. Each test below checks one
property on the run's logs and summary (shared fixture: one run). (The base station's
own clock step is tests/test_basestation_cli.py's: here each of its restarts would
re-anchor its timeline on the stepped clock.)
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from protocol import Estimate, Health, VehicleState
from protocol.log import read_log, segments
from tests.test_loopback import RMSE_BOUND_M, _gone, _pids

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
# (same-time faults are injected in this order: restart-base waits for the old process)
FAULTS = ("0:clock:a2:-3600;0:kill:a1;0:restart-base;3:kill:t;4:disk:a2:3;4:kill:sim-a2;"
          "6:kill:base;6:autopilot:a1:3;6:flood:a1:3;12:stop:a2:5;12:stop:t:5;12:stop:base:5")
#: estimates: mission 1's filters x 10 Hz; one second of them is the "at most one second
#: lost" bound
EST_PER_S = 10 * (ROOT / "sim" / "missions" / "mission1.toml").read_text().count(
    "[[agents.filters]]")
#: the target's state: 5 Hz
STATE_PER_S = 5


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, dict, subprocess.CompletedProcess]:
    root = tmp_path_factory.mktemp("faults")
    mission = root / "m.toml"
    mission.write_text((ROOT / "sim" / "missions" / "mission1.toml").read_text()
                       + "\n[lost_link]\nafter_s = 3.0\n")
    rd = root / "run"
    p = subprocess.run(
        [sys.executable, "-m", "pfleet_cli", "loopback", "--mission", str(mission),
         "--duration", "24", "--run-dir", str(rd), "--view", "none", "--seed", "4",
         "--dropout-schedule", "none", "--faults", FAULTS,
         # no web view (not under test here): its base station restarts three times,
         # and each restart would take a fleet beside it off the default port
         "--web", "off",
         "--insecure"],  # the flood joins as an outsider: plain TCP (TLS keeps it out)
        cwd=ROOT, capture_output=True, text=True, timeout=150)
    assert p.returncode == 0, p.stdout + p.stderr
    return rd, json.loads((rd / "summary.json").read_text()), p


def _faults(summary: dict) -> dict[str, dict]:
    return {f["fault"]: f for f in summary["faults"]}


def _health(rd: Path, who: str, log: str = "base") -> list[Health]:
    """``who``'s Health as heard by the base station (or as recorded in ``log``)."""
    return [r.message for r in read_log(rd / f"{log}.mcap", [f"pfleet/{who}/health"])
            if r.message is not None]


def test_the_fleet_restarts_what_died_and_leaves_nothing_behind(run):
    rd, s, p = run
    assert s["outcome"] == "done" and s["gave_up"] == {}
    assert s["restarts"] == {"a1": 1, "t": 1, "sim-a2": 1, "base": 2}
    assert all(_gone(pid) for pid in _pids(rd).values())
    assert "0:clock:a2:-3600" in p.stdout and "recovery s" in p.stdout
    # the restarted processes continued their logs in a new segment (nothing overwritten)
    assert [len(segments(rd / f"{n}.mcap")) for n in ("a1", "t", "base")] == [2, 2, 3]


def test_every_fault_recovers_in_bounded_time(run):
    _rd, s, _p = run
    f = _faults(s)
    # restart: 1 s backoff + a cold start of Python, Zenoh and the filters (~3 s here)
    for kill in ("0:kill:a1", "3:kill:t", "6:kill:base", "0:restart-base:base"):
        assert f[kill]["recovery_s"] < 8.0, kill
    # the simulator is back (1 s backoff + a cold start) before or soon after the agent's
    # link goes stale (2 s): None = it never went stale
    assert f["4:kill:sim-a2"]["recovery_s"] is None or f["4:kill:sim-a2"]["recovery_s"] < 8.0
    assert f["0:clock:a2:-3600"]["recovery_s"] < 0.5  # never missed more than a beat
    assert f["6:autopilot:a1:3"]["recovery_s"] < 2.0
    assert f["4:disk:a2:3"]["recovery_s"] < 2.0  # the log retries every 1 s
    assert f["12:stop:a2:5"]["recovery_s"] < 1.0 and f["12:stop:base:5"]["recovery_s"] < 2.0
    assert f["6:flood:a1:3"]["recovery_s"] < 0.5  # a flood never stalls the agent


def test_at_most_one_second_of_records_lost_per_fault(run):
    rd, s, _p = run
    f = _faults(s)
    assert f["0:kill:a1"]["records_lost"] <= EST_PER_S  # the log flushes every 0.5 s
    assert f["3:kill:t"]["records_lost"] <= STATE_PER_S
    assert f["6:kill:base"]["records_lost"] <= 2 * EST_PER_S  # both agents' estimates
    # a full disk loses what is written while it is full (3 s) and until the next retry
    # (<= 1 s), plus at most one second: the hole it leaves in a2's log is at most 5 s.
    # (Measured as the hole, not as records lost / the record rate before the fault: the
    # rate changes while a2's simulator is killed and the base restarts around it.)
    t_disk = f["4:disk:a2:3"]["time"]
    times = sorted(r.log_time_ns / 1e9 for r in read_log(rd / "a2.mcap",
                                                          decode_messages=False))
    near = [t for t in times if t_disk - 2.0 <= t <= t_disk + 10.0]
    hole = max(b - a for a, b in zip(near, near[1:], strict=False))
    assert f["4:disk:a2:3"]["records_lost"] > 0 and 2.0 <= hole <= 3.0 + 1.0 + 1.0, hole
    h = _health(rd, "a2")
    assert any("log" in x.status for x in h) and h[-1].status.get("log") is None
    assert h[-1].counters["log.lost"] == f["4:disk:a2:3"]["records_lost"]


def test_a_clock_step_neither_stops_nor_reorders_the_agent(run):
    rd, _s, _p = run
    ests = [r for r in read_log(rd / "a2.mcap", ["pfleet/a2/filter/pf/estimate"])]
    times = [r.message.time for r in ests if isinstance(r.message, Estimate)]
    assert times == sorted(times) and len(times) > 60  # 10 Hz, minus the hang and the disk
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    t_step = _faults(_s)["0:clock:a2:-3600"]["time"]
    # the 3 s after the step (the disk fills 4 s later): no beat missed
    assert max(g for g, t in zip(gaps, times[1:], strict=True)
               if t_step - 1 < t < t_step + 3) < 0.5
    # seen and reported; Health kept the timeline's stamps. (A shared VM's clock may also
    # step by itself, by a few seconds, when the host pauses it: seen once here by every
    # process, so the step is checked as "about -1 h" and counted as "at least once".)
    h = _health(rd, "a2")
    assert h[-1].counters["clock.steps"] >= 1
    step = float(re.search(r"stepped ([-+0-9.]+) s", h[-1].status["clock"]).group(1))
    assert abs(step + 3600) < 30, h[-1].status
    assert abs(h[-1].time - time.time()) < 600  # not an hour behind


def test_stale_autopilot_means_no_bearings_and_health_says_why(run):
    rd, s, _p = run
    h = _health(rd, "a1", "a1")  # its own record: the base station was down meanwhile
    assert any("autopilot" in x.status for x in h)
    assert h[-1].counters["bearings.unused_stale_pose"] > 0
    # from the cut on: a (re)started a1 may also see a stale pose for a moment before its
    # first heartbeat (the sim still streams positions to the restarted process)
    t_cut = _faults(s)["6:autopilot:a1:3"]["time"]
    poses = [r.data["stale"] for r in read_log(rd / "a1.mcap", ["local/a1/pose"])
             if r.log_time_ns / 1e9 >= t_cut]
    assert poses[:2] == [True, False]  # (a stalled machine may make it stale once more)


def test_silence_of_base_and_peers_makes_the_vehicle_hold_then_resume(run):
    rd, s, _p = run
    t_fault = _faults(s)["12:stop:a2:5"]["time"]
    events = [r.log_time_ns / 1e9 for r in read_log(rd / "a1.mcap", ["local/a1/lost_link"])]
    # 3 s after the last message heard, which may precede the fault by a 5 Hz state
    # period (0.2 s) plus the scheduler's jitter (measured once: 2.97 s)
    assert len(events) == 1 and 2.7 <= events[0] - t_fault <= 5.5
    # its own record of its Health (the base station was hung meanwhile)
    assert any("links" in h.status for h in _health(rd, "a1", "a1"))


def test_a_killed_vehicle_simulator_comes_back_and_its_agent_uses_it_again(run):
    rd, s, _p = run
    f = _faults(s)
    t_kill, t_stop = f["4:kill:sim-a2"]["time"], f["12:stop:a2:5"]["time"]
    # restarted after 1 s, a cold start of ~1-3 s: fresh states from 4 s on, until a2
    # itself is stopped (its own link is stale for a moment after it resumes)
    states = [r.message for r in read_log(rd / "a2.mcap", ["pfleet/a2/state"])
              if r.message is not None and t_kill + 4.0 < r.log_time_ns / 1e9 < t_stop]
    assert len(states) > 8 and not any(x.stale for x in states)


def test_a_flood_is_rejected_and_counted(run):
    rd, _s, _p = run
    h = _health(rd, "a1")[-1]
    assert sum(v for k, v in h.counters.items() if k.startswith("inbox.rejected.")) >= 30
    assert "flood: " in (rd / "logs" / "flood-a1.log").read_text()


def test_tracking_is_bounded_after_all_of_it(run):
    """Once the last fault is over (and 1 s more, for the first bearings and gossip),
    every filter of every agent tracks inside the K = 2 bound. During the faults the
    error is the filters' answer to them, and how long they last depends on the
    machine (restarts take longer on a loaded one): a2, starved of consensus while a1
    restarted, with no bearings while its simulator did, had pf-spread spread along its
    line of bearing to 11-20 m for ~4 s, 8.4 m over the run, then 2 m after its hang."""
    rd, s, _p = run
    t_quiet = max(f["end"] for f in s["faults"]) + 1.0
    truth = np.array(sorted(
        (r.message.time, r.message.east, r.message.north) for r in read_log(rd / "t.mcap")
        if isinstance(r.message, VehicleState) and r.message.vehicle == "t"
        and not r.message.stale))
    for row in s["rows"]:  # 24 s at 10 Hz, but a2 hung for 5 s, its disk full for 3 s
        assert row["estimates"] > 60, row
        a, f = row["agent"], row["filter"]
        ests = [r.message for r in read_log(rd / f"{a}.mcap", [f"pfleet/{a}/filter/{f}/estimate"])
                if isinstance(r.message, Estimate) and r.message.time >= t_quiet]
        assert len(ests) >= 40, (a, f, len(ests))  # >= 4 s of the quiet tail at 10 Hz
        t = np.array([e.time for e in ests])
        tx = np.interp(t, truth[:, 0], truth[:, 1])
        ty = np.interp(t, truth[:, 0], truth[:, 2])
        err = np.hypot([e.mean[0] for e in ests] - tx, [e.mean[1] for e in ests] - ty)
        assert float(np.sqrt(np.mean(err ** 2))) < RMSE_BOUND_M, (a, f, err.max())
