"""Bounded memory (pure): link specs, positions, the command backlog, rosters."""

from __future__ import annotations

import time

import numpy as np

from agent.commands import MAX_BACKLOG, CommandRunner
from agent.geo import LocalFrame
from agent.linkemu import MAX_POSITIONS, MAX_SPECS, LinkEmulator
from agent.lostlink import roster_from
from protocol.linkspec import parse_link_spec
from protocol.messages import VehicleCommand


def test_link_specs_and_their_random_streams_stay_bounded():
    em = LinkEmulator("a2", seed=1)
    for i in range(2000):
        em.add(parse_link_spec({"links": ["a1>a2"], "model": "bernoulli",
                                "params": {"p": 0.5}}), float(i))
        em.offer(float(i), "a1", i)
    assert len(em._specs) == MAX_SPECS and em.evicted == 2000 - MAX_SPECS
    assert len(em._rngs) <= MAX_SPECS
    em.clear()
    assert em._rngs == {} and em._specs == []
    for i in range(MAX_POSITIONS + 50):
        em.set_position(f"v{i}", np.zeros(2))
    assert len(em._positions) == MAX_POSITIONS and "v0" not in em._positions


class _SlowLink:
    """A vehicle link whose every command takes ``delay`` s (a busy autopilot)."""

    def __init__(self, delay: float) -> None:
        self.delay = delay

    def stop(self):
        time.sleep(self.delay)

        class Out:
            result, detail = "ok", "stopped"

            def __bool__(self) -> bool:
                return True
        return Out()


def test_the_command_backlog_is_bounded_and_stale_commands_expire():
    r = CommandRunner(_SlowLink(0.3), LocalFrame(41.7, -71.3))
    try:
        refused = [r.submit(VehicleCommand(f"c{i}", "a1", "stop")) for i in range(MAX_BACKLOG + 5)]
        assert refused[:MAX_BACKLOG] == [None] * MAX_BACKLOG
        assert all(x is not None and not x[0] and "backlog full" in x[1]
                   for x in refused[MAX_BACKLOG:])
        r.expire_s = 0.5  # what waited longer than this is refused, not run late
        results = [r.results.get(timeout=10) for _ in range(4)]
    finally:
        r.close()
    assert results[0][1] is True
    assert any(not ok and detail.startswith("expired") for _c, ok, detail in results)


def test_roster_from_a_mission_document():
    assert roster_from({"vehicles": {"a1": {}, "t": {}}}) == {"a1", "t"}
    assert roster_from({}) is None and roster_from({"vehicles": []}) is None


def test_the_base_station_refuses_ids_outside_the_mission_roster(tmp_path):
    from pathlib import Path

    from basestation.main import BaseStation
    from basestation.mission import load
    from protocol import Keys
    from protocol.codec import encode
    from protocol.inbox import Inbox, Received
    from protocol.log import LogWriter, scan_log
    from protocol.samples import examples

    m = load(Path(__file__).resolve().parents[1] / "sim" / "missions" / "mission1.toml")
    with LogWriter(tmp_path / "base.mcap") as log:
        base = BaseStation(m, Keys("pfleet"), Inbox(), 0.0, log=log)
        state = next(x for x in examples() if x.TYPE == "vehicle_state")
        for i in range(500):  # a flood of made-up ids
            msg = type(state)(**{**vars(state), "vehicle": f"x{i}"})
            base.handle(Received(f"pfleet/x{i}/state", encode(msg), msg, 0), 0.0)
        assert base.counters.get("refused.not_in_roster") == 500 and base.monitor.states == {}
        ok = type(state)(**{**vars(state), "vehicle": "a1"})
        base.handle(Received("pfleet/a1/state", encode(ok), ok, 0), 0.0)
        assert set(base.monitor.states) == {"a1"}
    assert set(scan_log(tmp_path / "base.mcap").topics) == {"pfleet/a1/state"}


def test_restart_policy_backs_off_like_the_units_and_gives_up_on_a_crash_loop():
    from sim.supervise import RestartPolicy

    p = RestartPolicy()
    assert p.on_exit(0, 10.0, 0.0) is None and p.on_exit(2, 10.0, 0.0) is None
    assert "configuration" in (p.gave_up or "")
    p = RestartPolicy()
    delays = [p.on_exit(-9, 10.0 + i, 9.0 + i) for i in range(6)]
    assert delays[:5] == [1.0, 2.0, 4.0, 8.0, 8.0] and delays[5] is None
    assert "crash loop" in (p.gave_up or "")
    q = RestartPolicy()
    q.on_exit(1, 5.0, 0.0)
    assert q.on_exit(1, 100.0, 50.0) == 1.0  # ran 50 s: the backoff starts again


def test_fault_spec_is_validated():
    import pytest

    from sim.faults import parse_faults

    names = ["a1", "a2", "t", "base"]
    f = parse_faults("9:disk:all:2;1:kill:a1;4:clock:a2", names)
    assert [(x.at, x.kind, x.target, x.arg) for x in f] == [
        (1.0, "kill", "a1", None), (4.0, "clock", "a2", -3600.0), (9.0, "disk", "all", 2.0)]
    assert parse_faults("3:restart-base", names)[0].target == "base"
    assert parse_faults("2:kill:sim-t;3:stop:sim-a1:1", names)[0].target == "sim-t"
    for bad in ("x:kill:a1", "1:explode:a1", "1:kill:a9", "1:autopilot:base:3", "1:stop:a1:0",
                "1:kill", "1:kill:sim-base", "1:clock:sim-a1", "1:disk:sim-a1"):
        with pytest.raises(ValueError):
            parse_faults(bad, names)
