"""Lost links (pure): the silence watch, the mission's policy, a stale own pose, the clock."""

from __future__ import annotations

import numpy as np
import pytest

from agent.lostlink import LostLinkPolicy, LostLinkWatch, policy_from
from agent.mission import MissionError, parse, to_document
from protocol.clock import Clock
from protocol.peers import PeerTracker
from protocol.shell import RateLimiter, Timer
from tests.test_agent_core import TARGET, _core
from tests.test_mission import BASE


def test_silence_triggers_the_action_once_and_hearing_rearms_it():
    peers = PeerTracker("a1")  # who was heard when: the process's one tracker
    w = LostLinkWatch(peers, 0.0, LostLinkPolicy(after_s=5.0))
    assert [w.check(t) for t in (1.0, 4.9)] == [None, None]
    assert w.check(5.0) == "station_keep" and w.check(6.0) is None and w.events == 1
    assert "silent 6 s" in (w.status(6.0) or "")
    peers.heard("a1", 7.0)  # itself: not a peer
    assert w.status(7.0) is not None
    peers.heard("base", 7.0)
    assert w.status(7.0) is None and w.check(11.0) is None
    assert w.check(12.0) == "station_keep" and w.events == 2
    peers.heard("a2", 13.0)
    w.resumed(20.0)  # this process was stopped 13-20 s: its own pause is not a silence
    assert w.check(24.0) is None and w.check(25.0) == "station_keep" and w.events == 3


def test_policy_from_the_mission_document_and_defaults_for_bad_input():
    assert policy_from({"lost_link": {"after_s": 12, "action": "continue"}}) == \
        LostLinkPolicy(12.0, "continue")
    for bad in (None, {}, {"lost_link": 3}, {"lost_link": {"after_s": -1, "action": "x"}},
                {"lost_link": {"after_s": True}}, {"lost_link": {"after_s": float("nan")}}):
        assert policy_from(bad) == LostLinkPolicy()


def test_mission_lost_link_table_round_trips_and_is_validated():
    m = parse(BASE + '[lost_link]\nafter_s = 20.0\naction = "continue"\n')
    assert m.lost_link == (20.0, "continue")
    assert policy_from(to_document(m)) == LostLinkPolicy(20.0, "continue")
    assert parse(BASE).lost_link == (30.0, "station_keep")
    with pytest.raises(MissionError, match="lost_link.action"):
        parse(BASE + '[lost_link]\naction = "drift"\n')
    with pytest.raises(MissionError, match="lost_link.after_s"):
        parse(BASE + '[lost_link]\nafter_s = 0\n')


def test_a_stale_pose_discards_bearings_and_the_filters_only_predict():
    core = _core()
    core.on_own_state(0.0, np.array([-40.0, 0.0]), 0.0)
    for k in range(20):
        core.on_target_truth(k * 0.1, TARGET)
        out = core.step(k * 0.1)
    used = sum(len(core.step(2.0 + k * 0.1).bearings) for k in range(10))
    assert used > 0
    core.set_pose_stale(True)
    before = core.bearings_unused
    outs = []
    for k in range(10):
        core.on_target_truth(3.0 + k * 0.1, TARGET)
        assert core.on_bearing(3.0 + k * 0.1, 0.5, 0.05)  # a driver reading, buffered
        outs.append(core.step(3.0 + k * 0.1))
    assert all(o.ready and not o.bearings for o in outs)
    assert core.bearings_unused - before >= 10
    core.set_pose_stale(False)
    core.on_target_truth(4.0, TARGET)
    assert any(core.step(4.0 + k * 0.1).bearings for k in range(10)) and out.ready


def test_the_timeline_ignores_a_system_clock_step_and_reports_it(tmp_path):
    wall = [1_000 * 10**9]
    mono = [5 * 10**9]
    ctl = tmp_path / "clock"
    c = Clock(ctl, wall_ns=lambda: wall[0], mono_ns=lambda: mono[0])
    assert c.now_ns() == 1_000 * 10**9 and not c.check()
    wall[0] += 10**9
    mono[0] += 10**9
    assert c.now_ns() == 1_001 * 10**9
    ctl.write_text("-3600")  # the process's own control file: the system clock steps back
    mono[0] += 2 * 10**9
    wall[0] += 2 * 10**9
    assert c.check() and c.steps == 1 and c.offset_ns == -3600 * 10**9
    assert c.now_ns() == 1_003 * 10**9  # the timeline kept going
    assert c.system_wall_ns() == (1_003 - 3600) * 10**9
    assert "-3600.0 s" in (c.status() or "")
    mono[0] += 2 * 10**9
    wall[0] += 2 * 10**9
    assert not c.check() and c.steps == 1  # one step, counted once


def test_timer_reanchors_after_an_overrun_and_rate_limiter_bursts():
    t = Timer("x", 100, lambda _t: None, next_ns=0)
    t.advance(10)
    assert t.next_ns == 100
    t.advance(450)  # more than a period late: next slot one period from now
    assert t.next_ns == 550
    r = RateLimiter(1.0, burst=2, max_keys=3)
    assert [r.allow("a", 0.0), r.allow("a", 0.1), r.allow("a", 0.2)] == [True, True, False]
    assert r.allow("a", 1.05) and r.take_suppressed("a") == 1
    for k in "bcdef":
        r.allow(k, 2.0)
    assert len(r._events) <= 3  # bounded, whatever keys arrive
