"""pfleet generate: synthetic runs in the recorded format (sim/generate.py)."""

from __future__ import annotations

import numpy as np
import pytest

import sim.missions as missions
from protocol.log import read_log, scan_log
from protocol.messages import Bearing, Estimate, ParticleSubset, TileMessage, VehicleState
from sim.generate import bearing_sigma, main, mission_items, simulate
from sim.usv import ItemKind


def test_simulate_is_deterministic_and_seeded():
    m = missions.load(1)
    a, b, c = simulate(m, 20, 2, 5), simulate(m, 20, 2, 5), simulate(m, 20, 2, 6)
    np.testing.assert_array_equal(a.bearings["a1"].bearing, b.bearings["a1"].bearing)
    assert not np.array_equal(a.bearings["a1"].bearing, c.bearings["a1"].bearing)
    # one bearing per agent per 10 Hz step, noise ~ the mission's sigma: a 201-sample std
    # estimate is within +-20 % of sigma with > 99.5 % probability
    br = a.bearings["a1"]
    assert br.t.size == 201
    tr = a.tracks["t"]
    truth = np.stack([np.interp(br.t, tr.t[::2], tr.pos[::2, i]) for i in (0, 1)], 1)
    from agent.geo import bearing, wrap_angle

    resid = wrap_angle(br.bearing - bearing(br.pos, truth))
    assert np.std(resid) == pytest.approx(bearing_sigma(m), rel=0.2)


def test_plans_repeat_to_fill_the_duration():
    m = missions.load(1)
    target = m.target
    short = [i for i in mission_items(target, 60) if i.kind == ItemKind.WAYPOINT]
    long = [i for i in mission_items(target, 1200) if i.kind == ItemKind.WAYPOINT]
    assert len(long) > 2 * len(short)
    run = simulate(m, 400, 2, 0)
    x = run.tracks["t"].pos[:, 0]
    # mission 1's target goes back and forth between x = -5 and 55 (2 m acceptance):
    # still moving after the plan's nominal 240 s
    late = x[run.tracks["t"].t > 300]
    assert np.ptp(late) > 40


def test_too_many_agents_is_an_error(capsys):
    assert main(["--mission", "1", "--duration", "5", "--agents", "3", "--run-dir", "/tmp/x"]) == 2
    assert "agents" in capsys.readouterr().err


def test_generated_run_has_the_recorded_topics(tmp_path):
    out = tmp_path / "run"
    assert main(["--mission", "1", "--duration", "6", "--seed", "2", "--particles", "200",
                 "--run-dir", str(out)]) == 0
    assert (out / "mission.toml").read_text() == missions.path(1).read_text()
    info = scan_log(out / "a1.mcap")
    assert info.complete
    t = info.topics
    assert t["local/a1/own_state"] == 61 and t["local/a1/step"] == 61
    assert t["pfleet/a1/state"] == 31 and t["pfleet/t/state"] == 31 and t["pfleet/a2/state"] == 31
    assert t["pfleet/a1/bearing"] == 61
    for f in ("pf", "pf-spread", "bayes"):
        assert t[f"pfleet/a1/filter/{f}/estimate"] == 61
    # gossip at 2 Hz, sent and received
    assert t["pfleet/a1/filter/pf/particles"] == 13 and t["pfleet/a2/filter/pf/particles"] == 13
    assert t["pfleet/a2/filter/bayes/tiles"] == 13
    kinds = {type(r.message) for r in read_log(out / "a1.mcap")}
    assert {VehicleState, Bearing, Estimate, ParticleSubset, TileMessage} <= kinds
    assert scan_log(out / "t.mcap").topics == {"pfleet/t/state": 31}


def test_inputs_only_skips_the_filters(tmp_path):
    out = tmp_path / "run"
    assert main(["--mission", "2", "--duration", "3", "--inputs-only", "--run-dir", str(out)]) == 0
    topics = scan_log(out / "a2.mcap").topics
    assert not any("/filter/" in k for k in topics)
    assert topics["pfleet/a2/bearing"] == 31


def test_tiles_carry_their_own_filters_grid(tmp_path, capsys):
    """Two Bayes filters with different tiles: each one's TileMessages describe its grid."""
    text = missions.path(1).read_text().replace(
        'name = "bayes"\nkind = "bayes"\nparams = { tile_side = 1.0 }',
        'name = "bayes"\nkind = "bayes"\nparams = { tile_side = 1.0 }\n\n'
        '[[agents.filters]]\nname = "bayes2"\nkind = "bayes"\nparams = { tile_side = 2.0 }')
    assert "bayes2" in text
    mf = tmp_path / "m.toml"
    mf.write_text(text)
    out = tmp_path / "run"
    # (the old spellings --mission-file and --out still work, with a warning)
    assert main(["--mission-file", str(mf), "--duration", "2", "--particles", "100",
                 "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "--mission-file is deprecated, use --mission" in err
    assert "--out is deprecated, use --run-dir" in err
    sides = {}
    for r in read_log(out / "a1.mcap"):
        if isinstance(r.message, TileMessage):
            sides.setdefault(r.message.filter, set()).add(r.message.tile_side)
    assert sides == {"bayes": {1.0}, "bayes2": {2.0}}
