"""The paper's four missions (sim/missions): valid, and with the geometry docs/missions.md claims.

The singularity score here is the paper's s = tanh(sigma_min(J)) with J in degrees per
metre (the unit docs/missions.md argues for), computed on the nominal tracks.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import sim.missions
from agent.layout import with_agents
from basestation.plan import plan_commands, position_at


def _score(p, a, b) -> float:
    rows = []
    for q in (a, b):
        d = np.subtract(p, q)
        rows.append([-d[1], d[0]] / (d @ d))
    return float(np.tanh(np.linalg.svd(np.degrees(np.array(rows)), compute_uv=False)[-1]))


def _tracks(n: int, k: int = 2, step: float = 1.0):
    m = with_agents(sim.missions.load(n), k)
    cmds = {v.id: plan_commands(v) for v in m.vehicles}
    times = np.arange(0.0, m.duration, step)
    return m, {
        v.id: np.array([position_at(cmds[v.id], v.start, t) for t in times]) for v in m.vehicles
    }


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_mission_valid_and_at_lake_scale(n: int) -> None:
    m, tr = _tracks(n)
    assert m.name == f"mission{n}"
    a1, a2, t = tr["a1"], tr["a2"], tr["t"]
    sep = np.linalg.norm(a1 - a2, axis=1)
    assert sep.min() >= 40.0 and sep.max() <= 60.0
    for v in m.vehicles:
        for c in plan_commands(v):
            for w in getattr(c, "waypoints", ()):
                assert 0.5 <= w.speed <= 2.0
    # the target's track lies in the search area
    assert all(m.area.contains(tuple(p)) for p in t)
    # every mission with K = 6 is still valid geometry: distinct starts
    six = with_agents(m, 6)
    starts = [v.start for v in six.vehicles]
    assert min(math.dist(p, q) for i, p in enumerate(starts) for q in starts[i + 1 :]) > 5.0


def test_mission1_agents_still_target_back_and_forth_in_front() -> None:
    m, tr = _tracks(1)
    assert np.ptp(tr["a1"], axis=0).max() == 0.0 and np.ptp(tr["a2"], axis=0).max() == 0.0
    rng = np.linalg.norm(tr["t"] - tr["a1"], axis=1)
    assert rng.min() >= 30.0 and rng.max() <= 80.0
    x = tr["t"][:, 0]
    turns = np.sum(np.diff(np.sign(np.diff(x))) != 0)
    assert turns >= 2  # back and forth, not one pass
    scores = [_score(p, a, b) for p, a, b in zip(tr["t"], tr["a1"], tr["a2"], strict=True)]
    assert min(scores) > 0.33 and np.median(scores) > 0.5
    assert [d.duration for d in m.dropouts][0] == 10.0


def test_mission2_target_far_score_low_throughout() -> None:
    _, tr = _tracks(2)
    scores = [_score(p, a, b) for p, a, b in zip(tr["t"], tr["a1"], tr["a2"], strict=True)]
    assert max(scores) < 0.33
    assert np.linalg.norm(tr["t"] - tr["a1"], axis=1).min() > 90.0


def test_mission3_target_passes_between_agents_repeatedly() -> None:
    _, tr = _tracks(3)
    a1, a2, t = tr["a1"], tr["a2"], tr["t"]
    # signed side of the target w.r.t. the agents' baseline flips on every pass
    base = a2 - a1
    side = np.sign(base[:, 0] * (t - a1)[:, 1] - base[:, 1] * (t - a1)[:, 0])
    crossings = np.flatnonzero(np.diff(side) != 0)
    assert len(crossings) >= 3
    for i in crossings:  # ... and it crosses between them, not outside
        f = np.dot(t[i] - a1[i], base[i]) / np.dot(base[i], base[i])
        assert 0.2 < f < 0.8
    scores = [_score(p, a, b) for p, a, b in zip(t, a1, a2, strict=True)]
    assert min(scores) < 0.1 and np.median(scores) > 0.5
    moves = np.ptp(a1, axis=0).max()
    assert 2.0 <= moves <= 10.0  # agents move back and forth slightly


def test_mission4_target_stationary_agents_go_around() -> None:
    m, tr = _tracks(4, k=6)
    assert np.ptp(tr["t"], axis=0).max() == 0.0
    for vid in ("a1", "a2", "a3", "a4", "a5", "a6"):
        d = tr[vid] - tr["t"]
        ang = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        assert abs(ang[-1] - ang[0]) > math.pi  # at least half way round in the mission
        assert np.abs(np.linalg.norm(d, axis=1) - 30.0).max() < 2.0
    assert len(m.agents) == 6
