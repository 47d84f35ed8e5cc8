"""Issue 13's goals for pf-fused, on a short synthetic mission 1 (fixed seed).

One simulated run (100 s, two agents, seed 3) replayed three times per filter: without
dropout, and with two 15 s dropouts (at 30 s and 65 s). The full-length numbers (four
missions, 10 min, the whole sweep) are in docs/results.md; these are the same
comparisons on a run short enough for the test suite (~6 s of CPU).
"""

from __future__ import annotations

import numpy as np
import pytest

from agent.estimators import pcrlb
from basestation.mission import FilterSpec
from basestation.mission import load as load_mission
from sim import missions
from sim.evaluation import metrics as m
from sim.evaluation.results import Series, dropout_rows
from sim.evaluation.sweep import team_geometry
from sim.generate import simulate
from sim.replay import Replayer, inputs_from_sim

STARTS, D = (30.0, 65.0), 15.0


@pytest.fixture(scope="module")
def runs():
    mission = load_mission(missions.path(1))
    inp = inputs_from_sim(simulate(mission, 100.0, seed=3), "m1")
    links = [{"links": ["*"], "model": "dropout", "params": {}, "start": s, "duration": D}
             for s in STARTS]
    out = {}
    for kind in ("pf", "pf-fused"):
        spec = FilterSpec(kind, kind, {"num_particles": 2000})
        base = Replayer(inp, [spec], seed=3).run_until()
        drop = Replayer(inp, [spec], seed=3, links=links).run_until()
        out[kind] = (base, drop)
    t = out["pf"][0].t
    truth, team = team_geometry(inp, t)
    bound = pcrlb(truth, team, np.radians(mission.agent.sigma_deg), 0.8)
    return out, t, truth, bound


def _pooled(runs, kind, what):
    out, t, truth, _ = runs
    base, drop = out[kind]
    res = base if what == "base" else drop
    w = t >= 10.0
    return [(m.position_errors(res.tiled[a, kind], truth)[w], res.cov[a, kind][w],
             res.tiled[a, kind][w]) for a in res.agents]


def test_more_accurate_than_pf_and_consistent(runs):
    """Measured (seeds 0-3 of this run, pf-fused's constant-velocity model): RMSE
    0.73-0.84 m against 1.04-1.10 for pf; NEES mean 1.43-1.82. The goal band for the
    NEES mean is [1, 3.5]."""
    _, t, truth, bound = runs
    rmse = {k: m.rmse(np.concatenate([e for e, _, _ in _pooled(runs, k, "base")]))
            for k in ("pf", "pf-fused")}
    assert rmse["pf-fused"] < 0.95 * rmse["pf"], rmse
    w = t >= 10.0
    nees = np.concatenate([m.nees(x, truth[w], c) for _, c, x in _pooled(runs, "pf-fused",
                                                                        "base")])
    assert 1.0 <= np.mean(nees) <= 3.5
    # efficiency: RMSE / sqrt(trace PCRLB) at most 1.3 on mission 1 (measured 0.75-0.86)
    err = np.concatenate([e for e, _, _ in _pooled(runs, "pf-fused", "base")])
    assert m.pcrlb_ratio(err, np.concatenate([bound[w]] * 2)) <= 1.3


def test_back_at_once_after_a_dropout_unlike_pf(runs):
    """In the second after each 15 s dropout pf-fused's error is back near its baseline
    (the neighbour's newest bearings arrive in the first message and intersect its own
    line of bearing), while pf's linear pool is still diluting its range error: mean
    error over [end + 0.5, end + 1.5] s within 1.5x baseline for pf-fused, above that for
    pf (mean over the 4 events, measured on seeds 0-3 and 5: 0.80-1.11x for pf-fused,
    4.8-7.0x for pf)."""
    out, t, truth, _ = runs
    ratios = {}
    for kind in ("pf", "pf-fused"):
        _, drop = out[kind]
        r = []
        for a in drop.agents:
            e = m.position_errors(drop.tiled[a, kind], truth)
            for s in STARTS:
                base = e[(t >= s - 5.0) & (t < s)].mean()
                r.append(e[(t >= s + D + 0.5) & (t <= s + D + 1.5)].mean() / base)
        ratios[kind] = float(np.mean(r))
    assert ratios["pf-fused"] < 1.5 < ratios["pf"], ratios


def test_dropout_rows_carry_the_no_dropout_control():
    """The evaluation's control: each event's recovery time measured on the replay
    without dropout (same run, agent, filter, baseline window and horizon), matched by
    (run, agent, filter). Synthetic: the undisturbed error is flat (control 0 s), the
    disturbed one stays high for 3 s after the dropout (recovery 3 s)."""
    t = np.round(np.arange(0.0, 60.0, 0.1), 9)
    truth = np.zeros((t.size, 2))
    flat = np.column_stack((np.ones(t.size), np.zeros(t.size)))
    bumped = flat.copy()
    bumped[(t >= 20.0) & (t < 33.0), 0] = 5.0
    cov = np.broadcast_to(np.eye(2), (t.size, 2, 2))
    ev = (m.DropoutEvent(20.0, 10.0),)
    nominal = Series("r", "a1", "pf-fused", t, truth, flat, flat, cov, np.ones(t.size))
    sweep = Series("r", "a1", "pf-fused", t, truth, bumped, bumped, cov, np.ones(t.size),
                   events=ev, duration=10.0)
    (row,) = [r for r in dropout_rows([sweep], [nominal]) if r["estimate"] == "tiled"]
    assert row["recovery_s"] == pytest.approx(3.0)
    assert row["recovery_control_s"] == 0.0
    assert row["recovery_first_s"] == pytest.approx(3.0)
    (alone,) = [r for r in dropout_rows([sweep]) if r["estimate"] == "tiled"]
    assert np.isnan(alone["recovery_control_s"])  # no nominal series: no control
