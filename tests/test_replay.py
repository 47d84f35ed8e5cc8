"""pfleet replay: recorded inputs through AgentCore, deterministic, with dropouts."""

from __future__ import annotations

import json

import numpy as np
import pytest

import sim.missions as missions
from sim.generate import simulate, write_run
from sim.replay import (
    Replayer,
    inputs_from_sim,
    load_run,
    load_schedule,
    main,
    periodic_dropouts,
    replay,
    select_filters,
)

P = 300  # particles: enough to track, fast in tests


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    sim = simulate(missions.load(1), 40, 2, 4)
    write_run(d, sim, missions.path(1), with_filters=False)
    return d


def test_loaded_run_equals_the_simulated_inputs(run_dir):
    a = inputs_from_sim(simulate(missions.load(1), 40, 2, 4))
    b = load_run(run_dir)
    assert sorted(b.agents) == ["a1", "a2"] and b.target == "t"
    for k in a.agents:
        for f in ("state_t", "state_pos", "state_heading", "bear_t", "bearing", "sigma"):
            np.testing.assert_array_equal(getattr(a.agents[k], f), getattr(b.agents[k], f))
    np.testing.assert_array_equal(a.target_pos, b.target_pos)
    assert b.duration == pytest.approx(40.0)


def test_replay_twice_with_the_same_seed_is_identical(run_dir):
    inputs = load_run(run_dir)
    r1 = replay(inputs, seed=7, particles=P)
    r2 = replay(load_run(run_dir), seed=7, particles=P)
    r3 = replay(inputs, seed=8, particles=P)
    assert set(r1.mean) == {(a, f) for a in ("a1", "a2")
                            for f in ("pf", "pf-spread", "bayes", "pf-fused")}
    for k in r1.mean:
        np.testing.assert_array_equal(r1.mean[k], r2.mean[k])
        np.testing.assert_array_equal(r1.tiled[k], r2.tiled[k])
        np.testing.assert_array_equal(r1.cov[k], r2.cov[k])
    assert not np.array_equal(r1.mean["a1", "pf"], r3.mean["a1", "pf"])
    assert np.all(np.isfinite(r1.mean["a1", "pf"]))


def test_filters_replayed_separately_equal_together(run_dir):
    inputs = load_run(run_dir)
    together = replay(inputs, seed=1, particles=P)
    alone = replay(inputs, select_filters(inputs.mission, ["pf-spread"]), seed=1, particles=P)
    np.testing.assert_array_equal(together.mean["a2", "pf-spread"], alone.mean["a2", "pf-spread"])


def test_fork_equals_a_replay_with_that_dropout(run_dir):
    inputs = load_run(run_dir)
    fs = select_filters(inputs.mission, ["pf", "bayes"])
    spec = {"links": ["*"], "model": "dropout", "params": {}, "start": 0.0, "duration": 5.0}
    full = replay(inputs, fs, seed=3, particles=P, links=[dict(spec, start=20.0)])
    base = Replayer(inputs, fs, seed=3, particles=P)
    base.run_until(base.tick_of(20.0))
    fork = base.fork()
    fork.add_links([spec], now=20.0)
    fork.run_until()
    nominal = base.run_until()
    for k in full.mean:
        np.testing.assert_array_equal(full.mean[k], fork.res.mean[k])
    # the dropout is felt: filters in dropout mode 20 <= t < 25 (and not before)
    t = full.t
    d = full.dropout["a1", "pf"]
    assert d[(t >= 20.0) & (t < 25.0)].all() and not d[t < 20.0].any()
    assert not nominal.dropout["a1", "pf"][(t >= 20.0) & (t < 25.0)].any()
    assert not np.array_equal(nominal.mean["a1", "pf"], full.mean["a1", "pf"])


def test_periodic_dropouts_leave_room_for_recovery():
    specs = periodic_dropouts(100.0, 10.0, 30.0)
    assert [s["start"] for s in specs] == [30.0, 60.0]  # 90 + 10 + 15 > 100
    assert all(s["model"] == "dropout" and s["links"] == ["*"] for s in specs)
    with pytest.raises(ValueError):
        periodic_dropouts(100.0, 0.0, 30.0)


def test_schedule_file_formats(tmp_path):
    toml = tmp_path / "s.toml"
    toml.write_text("[[dropout]]\nstart = 5.0\nduration = 2.5\nlinks = ['a1>a2']\n")
    js = tmp_path / "s.json"
    js.write_text(json.dumps([{"start": 1, "duration": 2, "model": "bernoulli",
                               "params": {"p": 0.5}}]))
    (a,) = load_schedule(toml)
    assert a["links"] == ["a1>a2"] and a["model"] == "dropout" and a["duration"] == 2.5
    (b,) = load_schedule(js)
    assert b["model"] == "bernoulli" and b["links"] == ["*"]


def test_cli_writes_outputs_and_reports_speed(run_dir, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main([str(run_dir), "--filters", "pf", "--dropout", "5", "--every", "15",
               "--particles", str(P), "--seed", "2", "--out", str(out)])
    assert rc == 0
    meta = json.loads((out / "replay.json").read_text())
    assert [s["start"] for s in meta["links"]] == [15.0]
    assert meta["speed_factor_per_agent_filter"] > 0
    z = np.load(out / "replay.npz")
    assert z["a1/pf/mean"].shape == (401, 2) and z["truth"].shape == (401, 2)
    assert z["a1/pf/dropout"][150:200].all()
    assert "real time per agent and filter" in capsys.readouterr().out
    assert main([str(run_dir), "--dropout", "5", "--out", str(out)]) == 2
    assert main([str(run_dir), "--filters", "nope", "--out", str(out)]) == 2  # bad input
