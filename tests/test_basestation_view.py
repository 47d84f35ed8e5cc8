"""The monitor (fleet picture) and the live view renderer: pure, fed real messages."""

from __future__ import annotations

import numpy as np
import pytest

from basestation.monitor import Monitor, counter_totals
from basestation.view import ViewInput, render
from protocol import Estimate, Health, VehicleState


def _state(vid: str, role: str, t: float, e: float, n: float, mode: str = "GUIDED",
           armed: bool = True) -> VehicleState:
    return VehicleState(vid, role, t, e, n, 42.0, -71.0, 0.0, 1.0, 0.0, 3, mode=mode,
                        armed=armed)


def _est(agent: str, filt: str, t: float, e: float, n: float, dropout=False) -> Estimate:
    return Estimate(agent, filt, t, np.array([e, n]), np.eye(2), np.array([e, n]), 3.5, 0.25,
                    dropout)


def _fleet() -> Monitor:
    m = Monitor()
    m.on_message("pfleet/t/state", _state("t", "target", 10.0, 0.0, 40.0), 10.0)
    m.on_message("pfleet/t/state", _state("t", "target", 11.0, 1.0, 40.0), 11.0)
    m.on_message("pfleet/a1/state", _state("a1", "agent", 11.0, 0.0, 0.0), 11.0)
    m.on_message("pfleet/a2/state", _state("a2", "agent", 5.0, 50.0, 0.0, "HOLD", False), 5.0)
    m.on_message("k", _est("a1", "pf", 10.5, 0.5, 43.0), 11.0)
    m.on_message("k", _est("a1", "bayes", 11.0, 1.0, 41.0, dropout=True), 11.0)
    m.on_message("k", Health("a1", "agent", 11.0, {"consensus_in.particles": 40,
                                                  "consensus_in.tiles": 10,
                                                  "inbox.received.state": 99,
                                                  "drop.particles": 7, "rejected.particles": 2},
                             1, 0.2, {"pf": {"dropout": False}}), 11.0)
    return m


def test_error_uses_truth_at_estimate_time() -> None:
    m = _fleet()
    assert m.target == "t"
    assert m.truth_at(10.5) == pytest.approx((0.5, 40.0))
    assert m.estimates[("a1", "pf")].error == pytest.approx(3.0)
    assert m.estimates[("a1", "bayes")].error == pytest.approx(1.0)
    assert m.truth_at(20.0) is None  # too old to say
    assert counter_totals({"consensus_in.a": 3, "consensus_in.b": 4, "dropped.x.dropout": 2,
                           "inbox.rejected.state": 1, "sent.estimate": 9}) == {
        "rx": 7, "drop": 2, "reject": 1}


def test_truth_at_interpolates_like_a_bisection_anywhere_in_the_track() -> None:
    # truth_at walks back from the newest sample; it must agree with the interpolation
    # at every time, inside, between, on and beyond the samples
    m = Monitor()
    for i in range(300):
        m.on_message("pfleet/t/state", VehicleState(
            "t", "target", i * 0.2, i * 0.1, 40.0 - i, 0.0, 0.0, 0.0), i * 0.2)
    for t in (-3.0, -1.0, 0.0, 0.05, 13.3, 30.0, 59.7, 59.8, 59.9, 61.7, 62.0):
        k = min(max(t / 0.2, 0.0), 299.0)
        want = None if t < -2.0 or t > 59.8 + 2.0 else (k * 0.1, 40.0 - k)
        got = m.truth_at(t)
        assert (got is None) == (want is None), t
        if want is not None:
            assert got == pytest.approx(want), t


def test_render_shows_rows_errors_and_silent_mark() -> None:
    m = _fleet()
    m.on_reject("pfleet/a9/state", "bad version")
    text = render(ViewInput(m, 11.5, "mission1", 42.0, (("a1", "agent"), ("a2", "agent"),
                                                      ("t", "target"), ("a3", "agent")),
                            {"a1": "1/1 hold r2 ok"},
                            ((10.0, 20.0, {"links": ["*"], "model": "dropout", "params": {}},
                              "schedule"),)))
    lines = text.splitlines()
    assert "mission1" in lines[0] and "rejected 1" in lines[0]
    assert "!! 2 SILENT: a2, a3" in lines[0]
    assert lines[1].startswith("LINK LOSS: dropout on * [schedule, 8.5s left]")
    a2 = next(x for x in lines if x.startswith("a2 "))
    assert a2.endswith("!! SILENT")
    a1 = next(x for x in lines if x.startswith("a1 ") and "hold" in x)
    assert "1/1 hold r2 ok" in a1 and a1.endswith("ok")
    assert " GUIDED " in a1 and " HOLD (disarmed) " in a2  # the autopilot's mode
    pf = next(x for x in lines if x.startswith("a1 ") and " pf " in x)
    assert "3.00" in pf and "3.50" in pf and "0.25" in pf
    bayes = next(x for x in lines if x.startswith("a1 ") and " bayes " in x)
    assert "DROPOUT" in bayes
    health = next(x for x in lines if x.startswith("a1 ") and " agent " in x and "0.2s" in x)
    assert health.split()[3:6] == ["50", "7", "2"]
    assert "last rejected: pfleet/a9/state: bad version" in text


def test_render_empty_fleet_and_nominal_links() -> None:
    text = render(ViewInput(Monitor(), 0.0, "m", 0.0, (("a1", "agent"),)))
    assert "links: nominal" in text and "!! 1 SILENT: a1" in text


def test_real_outages_are_shown_apart_from_the_commanded_link_loss() -> None:
    m = _fleet()
    peers = {"a1": {"up": False, "alive": False, "heard_age": 12.0, "lost": 1,
                    "down_since": 20.0},
             "t": {"up": True, "alive": True, "heard_age": 0.1, "lost": 0, "down_since": None}}
    m.on_message("k", Health("a2", "agent", 32.0, {}, peers=peers), 32.0)
    text = render(ViewInput(m, 32.5, "mission1", 42.0, (("a1", "agent"), ("a2", "agent"))))
    assert "links: nominal" in text  # nothing commanded ...
    assert "REAL OUTAGES (sender>receiver, as the receiver hears it): a1>a2 12s gone" in text
    assert "t>a2" not in text  # ... and t is heard


def test_render_flags_a_vehicle_running_another_mission_version() -> None:
    m = _fleet()
    mission = {"name": "mission1", "id": "mission1", "version": 7}
    m.on_message("k", Health("a1", "agent", 11.0, mission=mission), 11.0)
    m.on_message("k", Health("a2", "agent", 11.0, mission={**mission, "version": 6}), 11.0)
    m.on_message("k", Health("t", "target", 11.0), 11.0)  # nothing applied yet
    m.on_message("k", Health("base", "base", 11.0), 11.0)
    lines = render(ViewInput(m, 11.5, "mission1", 1.0, (("a1", "agent"),),
                             mission_version=7)).splitlines()
    assert "mission1 v7" in lines[0] and "!! OTHER MISSION: a2, t" in lines[0]
    rows = {x.split()[0]: x.split()[2] if x.split()[2] != "!!" else " ".join(x.split()[2:4])
            for x in lines if x.split() and x.split()[0] in ("a1", "a2", "t", "base")
            and ("agent" in x or "target" in x or " base " in x) and "s" in x.split()[-2]}
    assert rows["a1"] == "v7" and rows["a2"] == "!! v6" and rows["t"] == "!! none"
    assert rows["base"] == "-"
def test_render_shows_log_loss_and_why_a_process_is_degraded() -> None:
    from protocol import Health

    m = Monitor(target="t")
    m.on_message("pfleet/a1/health", Health("a1", "agent", 1.0, {"log.lost": 443},
                                            status={"log": "log writes failing (full)"}), 1.0)
    m.on_message("pfleet/a2/health", Health("a2", "agent", 1.0, {"log.disabled": 1}), 1.0)
    text = render(ViewInput(m, 1.5, "m", 1.0, (("a1", "agent"), ("a2", "agent")), {}, ()))
    a1 = [x for x in text.splitlines() if x.startswith("a1 ") and " agent " in x][-1]
    a2 = [x for x in text.splitlines() if x.startswith("a2 ") and " agent " in x][-1]
    assert a1.split()[-1] == "443" and a2.split()[-1] == "LOG"
    assert "!! a1 log: log writes failing (full)" in text
