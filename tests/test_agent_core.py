"""Unit tests of the pure agent core (agent/core.py) with the real estimators."""

from __future__ import annotations

import numpy as np
import pytest

from agent.core import AgentCore
from agent.feed import feed
from protocol import VehicleState
from protocol.keys import Keys
from tests.fleetdoc import mission, running

TARGET = np.array([10.0, 60.0])


_MISSION = mission(starts={"a1": (-40.0, 0.0), "a2": (40.0, 0.0), "a3": (0.0, 80.0),
                           "t": (10.0, 60.0)})


def _core(vid: str = "a1", seed: int = 5) -> AgentCore:
    return AgentCore(*running(vid, seed, _MISSION))


def _pair(seed_a: int = 5, seed_b: int = 6):
    a, b = _core("a1", seed_a), _core("a2", seed_b)
    a.on_own_state(0.0, np.array([-40.0, 0.0]), 0.0)
    b.on_own_state(0.0, np.array([40.0, 0.0]), 0.0)
    return a, b


def _run(a: AgentCore, b: AgentCore, steps: int, t0: float = 0.0, gossip: bool = True):
    outs = []
    for k in range(steps):
        t = t0 + k * 0.1
        for c in (a, b):
            c.on_target_truth(t, TARGET)
        oa, ob = a.step(t), b.step(t)
        if gossip:
            for src, dst, out in (("a1", b, oa), ("a2", a, ob)):
                for f in out.filters:
                    if f.gossip is not None:
                        dst.on_consensus(t, src, f.name, f.gossip)
        outs.append((oa, ob))
    return outs


def _fingerprint(outs) -> list:
    fp = []
    for oa, ob in outs:
        for o in (oa, ob):
            for f in o.filters:
                fp.append(f.estimate.mean.tobytes())
                if f.gossip is not None:
                    g = f.gossip if isinstance(f.gossip, tuple) else (f.gossip,)
                    fp.extend(np.asarray(x).tobytes() for x in g)
            fp.extend(np.float64(b.bearing).tobytes() for b in o.bearings)
    return fp


@pytest.fixture(scope="module")
def converged():
    a, b = _pair()
    return a, b, _run(a, b, 150)


def test_both_agents_converge_for_every_filter(converged):
    _, _, outs = converged
    oa, ob = outs[-1]
    for out in (oa, ob):
        assert [f.name for f in out.filters] == ["pf-spread", "pf", "bayes"]
        for f in out.filters:
            err = np.hypot(*(f.estimate.mean - TARGET))
            # 2 deg bearings from 80 m baseline at ~70 m range: the cross-fix is good to
            # ~3 m (1 sigma); 10 m leaves room for the random-walk spread (r_max 0.8 m).
            assert err < 10.0, (out.index, f.name, f.estimate.mean)
            assert not f.dropout


def test_same_seed_same_outputs_bit_for_bit(converged):
    _, _, outs = converged
    a, b = _pair()
    again = _run(a, b, 150)
    assert _fingerprint(outs) == _fingerprint(again)
    a2, b2 = _pair(seed_a=99)
    other = _run(a2, b2, 20)
    assert _fingerprint(other) != _fingerprint(outs[:20])


def test_not_ready_without_own_state_and_gossip_schedule():
    core = _core()
    assert not core.step(0.0).ready
    core.on_own_state(0.0, np.array([0.0, 0.0]), 0.0)
    outs = [core.step(k * 0.1) for k in range(20)]
    assert outs[0].index == 0 and outs[-1].index == 19
    pf_due = [k for k, o in enumerate(outs) if o.filters[0].gossip is not None]
    bayes_due = [k for k, o in enumerate(outs) if o.filters[2].gossip is not None]
    assert pf_due == [0, 5, 10, 15]  # 2 Hz gossip at 10 Hz steps
    assert bayes_due == [0, 10]  # its own 1 Hz rate
    assert outs[0].filters[0].gossip.shape == (100, 2)
    assert outs[0].bearings == ()  # no ground truth yet: the simulated sensor is silent


def test_starved_then_restored_and_dropout_command():
    a, b = _pair()
    _run(a, b, 10)
    # 2.5 s without any consensus reaching a1: starved (> 2 s) on every filter
    outs = _run(a, b, 25, t0=1.0, gossip=False)
    last = outs[-1][0]
    assert all(f.dropout and f.dropout_reason == "starved" for f in last.filters)
    assert all(f.estimate.dropout for f in last.filters)  # passed to the estimators
    outs = _run(a, b, 10, t0=3.5)
    assert not any(f.dropout for f in outs[-1][0].filters)
    # a dropout link command on a2>a1: messages dropped, dropout mode at once
    a.on_link_spec(4.5, {"links": ["a2>a1"], "model": "dropout", "duration": 1.0})
    v = a.on_consensus(4.5, "a2", "pf", np.zeros((5, 2)))
    assert not v.accepted and v.reason == "dropout"
    o = a.step(4.6)
    assert all(f.dropout_reason == "command" for f in o.filters)
    assert a.on_consensus(5.6, "a2", "pf", np.zeros((5, 2)) + 10.0).accepted  # window over
    a.set_dropout(True)
    assert all(f.dropout_reason == "forced" for f in a.step(5.7).filters)


def test_refusals_latency_and_rejections():
    core = _core()
    core.on_own_state(0.0, np.array([0.0, 0.0]), 0.0)
    core.step(0.0)
    assert core.on_consensus(0.0, "a1", "pf", np.zeros((3, 2))).reason == "self"
    assert core.on_consensus(0.0, "a2", "kalman", np.zeros((3, 2))).reason == "unknown_filter"
    core.on_link_spec(0.0, {"links": ["*"], "model": "latency", "params": {"latency_ms": 300}})
    v = core.on_consensus(0.05, "a2", "pf", np.full((4, 2), 5.0))
    assert v.accepted and v.delayed_until == pytest.approx(0.35)
    assert core.step(0.1).released == 0
    o = core.step(0.4)
    assert o.released == 1 and o.filters[1].consensus_applied == ("a2",)
    core.clear_links(0.4, ["*"])
    bad = np.array([[np.nan, 1.0]] * 3)
    assert core.on_consensus(0.45, "a2", "pf", bad).accepted
    o = core.step(0.5)
    assert [(r.filter, r.sender) for r in o.rejected] == [("pf", "a2")]
    assert np.all(np.isfinite(o.filters[1].estimate.mean))
    assert core.filter_health(0.5)["pf"]["rejected"] == 1


def test_relative_bearings_are_made_global_with_heading():
    core = _core()
    core.on_own_state(0.0, np.array([0.0, 0.0]), np.pi / 2)  # bow pointing east
    assert core.on_bearing(0.0, -np.pi / 2, 0.05, relative=True)  # 90 deg to port: north
    assert not core.on_bearing(0.0, np.nan, 0.05)
    o = core.step(0.0)
    (b,) = o.bearings
    assert b.bearing == pytest.approx(np.pi / 2) and b.relative == pytest.approx(-np.pi / 2)


def test_a_link_lost_in_one_direction_or_from_one_peer_only():
    """a1>a2 cut: a2 (the receiver) is in dropout, a1 (still hearing a2) is not; with a
    third agent still getting through to a2, cutting a1>a2 is no dropout for a2."""
    a, b = _pair()
    _run(a, b, 10)
    for c in (a, b):
        c.on_link_spec(1.0, {"links": ["a1>a2"], "model": "dropout", "duration": 5.0})
    outs = _run(a, b, 10, t0=1.0)
    oa, ob = outs[-1]
    assert all(f.dropout_reason == "command" for f in ob.filters)
    assert not any(f.dropout for f in oa.filters)
    assert all(f.consensus_applied == () for o in outs[1:] for f in o[1].filters)
    assert any(f.consensus_applied for o in outs for f in o[0].filters)  # a1 still hears a2
    # a3 keeps reaching a2: a2 hears someone, so the cut from a1 alone is no dropout
    c3 = _core("a3", 7)
    c3.on_own_state(2.0, np.array([0.0, 80.0]), 0.0)
    for k in range(10):
        t = 2.0 + k * 0.1
        o3 = c3.step(t)
        for f in o3.filters:
            if f.gossip is not None:
                b.on_consensus(t, "a3", f.name, f.gossip)
        assert b.on_consensus(t, "a1", "pf", np.zeros((5, 2))).reason == "dropout"
        ob = b.step(t)
    assert not any(f.dropout for f in ob.filters), [f.dropout_reason for f in ob.filters]


def test_a_late_step_first_predicts_the_steps_the_loop_skipped():
    """An overrun loop skips steps; the next step predicts once per missed period (at
    most MAX_CATCH_UP), so a filter's step count follows the clock (pf-fused turns
    bearing ages into steps with dt). On time (jitter under half a period) nothing
    changes."""
    from agent.core import MAX_CATCH_UP

    core = _core()
    core.on_own_state(0.0, np.array([-40.0, 0.0]), 0.0)
    n = len(core.applied.filters)
    for t in (0.0, 0.1, 0.2, 0.34):  # 0.14 s: late, but by less than half a period
        core.step(t)
    assert core.catch_up_steps == 0
    est = next(iter(core._slots.values())).est
    calls = []
    real_predict = est.predict
    est.predict = lambda pos: (calls.append(1), real_predict(pos))  # count, then predict
    core.step(0.64)  # 3 periods after the last step: 2 missed
    assert core.catch_up_steps == 2 * n
    assert len(calls) == 3  # the two missed steps and this one
    core.step(5.0)  # 44 periods: capped
    assert core.catch_up_steps == (2 + MAX_CATCH_UP) * n


def test_consensus_from_an_agent_that_is_not_a_neighbour_is_refused():
    """``agents.neighbours = 1``: a1 fuses a2 (80 m) only, not a3 (89 m), and a refused
    sender does not count as one that offered consensus (the dropout decision)."""
    m = mission(starts={"a1": (-40.0, 0.0), "a2": (40.0, 0.0), "a3": (0.0, 80.0),
                        "t": (10.0, 60.0)}, neighbours=1)
    core = AgentCore(*running("a1", 5, m))
    assert core.applied.neighbours == ("a2",)
    core.on_own_state(0.0, np.array([-40.0, 0.0]), 0.0)
    core.step(0.0)
    assert core.on_consensus(0.0, "a3", "pf", np.full((4, 2), 5.0)).reason == "not_neighbour"
    assert core.on_consensus(0.0, "a2", "pf", np.full((4, 2), 5.0)).accepted
    o = core.step(0.1)
    assert o.filters[1].consensus_applied == ("a2",)
    assert "a3" not in core._offered
    # unset (the default): anyone (the shell's roster refuses ids outside the mission)
    assert AgentCore(*running("a1", 5, _MISSION)).applied.neighbours is None


def test_a_stale_target_state_is_no_ground_truth():
    """A target starting up published east/north 0, 0 (no frame yet) marked stale; fed
    as truth it gave a simulated bearing 180 degrees off that stranded pf-fused ~30 m
    away for 25 s (a loaded CI run). Stale states move nothing; a fresh one does."""
    core, keys = _core(), Keys("pfleet")
    core.on_own_state(0.0, np.array([-40.0, 0.0]), 0.0)

    def target(t: float, east: float, north: float, stale: bool) -> str:
        msg = VehicleState("t", "target", t, east, north, 41.7, -71.3, 0.0, stale=stale)
        return feed(core, keys, keys.state("t"), msg, t).kind

    assert target(0.0, 0.0, 0.0, stale=True) == "stale_state"
    assert [o.bearings for o in (core.step(0.0), core.step(0.1))] == [(), ()]  # no truth
    assert target(0.15, 10.0, 60.0, stale=False) == "truth"
    bearings = [b for k in range(2, 6) for b in core.step(0.1 * k).bearings]
    want = np.arctan2(60.0, 50.0)  # from (-40, 0) to (10, 60), east-counterclockwise
    assert bearings and all(abs(b.bearing - want) < np.radians(10) for b in bearings)


def test_after_a_dropout_pf_fused_catches_up_at_every_step():
    """Starved, then restored: pf-fused's core gossips at every step until its resend
    cycle covered the window (estimator's ``gossip_now``), the paper's filters keep 2 Hz."""
    m = mission(starts={"a1": (-40.0, 0.0), "a2": (40.0, 0.0), "t": (10.0, 60.0)},
                filters=[{"name": "pf", "kind": "pf", "params": {"num_particles": 300}},
                         {"name": "fused", "kind": "pf-fused",
                          "params": {"num_particles": 300}}])
    a, b = AgentCore(*running("a1", 5, m)), AgentCore(*running("a2", 6, m))
    a.on_own_state(0.0, np.array([-40.0, 0.0]), 0.0)
    b.on_own_state(0.0, np.array([40.0, 0.0]), 0.0)
    _run(a, b, 30)
    _run(a, b, 30, t0=3.0, gossip=False)  # 3 s: both starved
    outs = _run(a, b, 20, t0=6.0)
    sends = {name: [k for k, (oa, _ob) in enumerate(outs) for f in oa.filters
                    if f.name == name and f.gossip is not None] for name in ("pf", "fused")}
    assert len(sends["pf"]) == 4  # 2 Hz over 2 s
    fused = set(sends["fused"])
    # the step after the first message back ends the starvation: then three in a row
    assert any({k, k + 1, k + 2} <= fused for k in fused), sends
    assert len(sends["fused"]) > len(sends["pf"]) + 2, sends

