"""Integration: an autopilot that reboots under a running node is commanded again.

One mission-1 loopback fleet (real processes) whose a2 vehicle simulator is SIGKILLed
4 s after the fleet is up and restarted by loopback's supervisor: the new simulator is
a rebooted autopilot, its clock (``time_boot_ms``) from 0, disarmed in HOLD, while a2's
node keeps running. a2's vehicle link counts the reboot, its VehicleState says so
(``autopilot_reboots``), and the base station, seeing the count grow, sends a2 its
mission and current command again (docs/faults.md), which a2 runs although it had
acknowledged that command before. Before this, a2's boat sat still for the rest of
the run.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from protocol import VehicleState
from protocol.log import read_log
from tests.test_loopback import _gone, _pids

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]


def test_a_rebooted_autopilot_is_armed_again_by_the_base_stations_resend(tmp_path):
    rd = tmp_path / "run"
    p = subprocess.run(
        [sys.executable, "-m", "pfleet_cli", "loopback", "--mission", "1",
         "--duration", "14", "--run-dir", str(rd), "--view", "none", "--seed", "4",
         "--dropout-schedule", "none", "--faults", "4:kill:sim-a2", "--web", "off"],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    s = json.loads((rd / "summary.json").read_text())
    assert s["restarts"] == {"sim-a2": 1}
    assert all(_gone(pid) for pid in _pids(rd).values())
    t_kill = next(f["time"] for f in s["faults"] if f["fault"] == "4:kill:sim-a2")
    states = [(r.log_time_ns / 1e9, r.message) for r in read_log(rd / "a2.mcap",
                                                                  ["pfleet/a2/state"])
              if isinstance(r.message, VehicleState)]
    before = [m for t, m in states if t < t_kill]
    after = [(t, m) for t, m in states if t > t_kill and not m.stale]
    assert before and before[-1].armed and before[-1].autopilot_reboots == 0
    rebooted = [(t, m) for t, m in after if m.autopilot_reboots == 1]
    assert rebooted, "a2's node did not see its autopilot reboot"
    # it comes back disarmed; the base station's re-send arms it again within a few
    # seconds (its next tick, a2's command runner, the simulator's arming)
    t_back = rebooted[0][0]
    assert not rebooted[0][1].armed
    armed = [t for t, m in rebooted if m.armed]
    assert armed, "nothing armed the rebooted autopilot again"
    assert armed[0] - t_back < 5.0
    assert [m.armed for _, m in rebooted][-1]
    events = [r.data for r in read_log(rd / "a2.mcap", ["local/a2/autopilot_reboot"])]
    assert events == [{"reboots": 1}]
    assert "a2: autopilot rebooted: mission and current command sent again" in (
        rd / "logs" / "base.log").read_text()
