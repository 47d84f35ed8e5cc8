"""Mission file parsing and validation (agent.mission): pure, no I/O."""

from __future__ import annotations

import dataclasses
import math

import pytest

import sim.missions
from agent.layout import with_agents
from agent.mission import (
    MissionError,
    consensus_neighbours,
    estimator_params,
    from_dict,
    gossip_hz,
    parse,
    to_document,
)

BASE = """
[datum]
lat = 42.0
lon = -71.0
[area]
xmin = -10.0
ymin = 0.0
xmax = 60.0
ymax = 80.0
[vehicles.a1]
role = "agent"
start = [0.0, 0.0]
[vehicles.a2]
role = "agent"
start = [50.0, 0.0]
[vehicles.t]
role = "target"
start = [10.0, 40.0]
plan = [
  { type = "goto", at = [20.0, 40.0], speed = 1.0 },
  { type = "station_keep", radius = 2.0, duration = 5.0 },
  { type = "back_and_forth", a = [0.0, 40.0], b = [40.0, 40.0], speed = 1.5, repeat = 2 },
]
"""


def _err(text: str) -> str:
    with pytest.raises(MissionError) as e:
        parse(text)
    return str(e.value)


def test_minimal_mission_parses_with_defaults() -> None:
    m = parse(BASE)
    assert [v.id for v in m.agents] == ["a1", "a2"]
    assert m.target.id == "t"
    assert [v.sysid for v in m.vehicles] == [1, 2, 3]
    assert [f.kind for f in m.agent.filters] == ["pf", "pf-spread", "bayes"]
    assert m.agent.step_hz == 10.0 and m.agent.subset_size == 100
    assert m.dropouts == ()
    assert m.target.plan[2].repeat == 2
    assert m.target.plan[2].speeds == (1.5, 1.5)


def test_bad_speed_names_the_key() -> None:
    text = BASE.replace("speed = 1.5, repeat = 2", "speed = -1.0, repeat = 2")
    assert _err(text).startswith("vehicles.t.plan[2].speed: expected number in (0, 20]")


def test_missing_and_unknown_keys_are_named() -> None:
    assert _err(BASE.replace("lat = 42.0\n", "")) == "datum.lat: required key missing"
    msg = _err(BASE.replace('role = "target"', 'role = "target"\ncolour = "red"'))
    assert msg.startswith("vehicles.t.colour: unknown key")
    assert _err(BASE.replace('role = "target"', 'role = "boat"')).startswith(
        "vehicles.t.role: expected one of agent, target"
    )


def test_wrong_types_are_named() -> None:
    assert (
        _err(BASE.replace("xmax = 60.0", 'xmax = "60"')) == "area.xmax: expected number, got string"
    )
    assert _err(BASE.replace("xmax = 60.0", "xmax = -20.0")).startswith(
        "area.xmax: expected number > xmin"
    )
    assert _err(BASE.replace("start = [0.0, 0.0]", "start = [0.0]")).startswith(
        "vehicles.a1.start: expected [east, north]"
    )
    assert _err(BASE.replace("repeat = 2", "repeat = 1.5")).startswith(
        "vehicles.t.plan[2].repeat: expected integer"
    )


def test_station_keep_forever_only_last() -> None:
    text = BASE.replace("radius = 2.0, duration = 5.0", "radius = 2.0")
    assert _err(text).startswith("vehicles.t.plan[1]: station_keep without duration")


def test_roles_counted() -> None:
    text = BASE.replace('role = "target"', 'role = "agent"')
    assert "exactly one vehicle with role" in _err(text)


def test_lat_lon_positions_convert_to_local() -> None:
    text = BASE.replace("start = [50.0, 0.0]", "start = { lat = 42.0, lon = -70.999 }")
    m = parse(text)
    e, n = m.vehicle("a2").start
    # 0.001 deg of longitude at 42 N is about 82.9 m east
    assert 82.0 < e < 84.0 and abs(n) < 0.1


def test_duplicate_sysid_rejected() -> None:
    text = BASE.replace(
        'role = "agent"\nstart = [50.0, 0.0]', 'role = "agent"\nsysid = 1\nstart = [50.0, 0.0]'
    )
    assert "sysid 1 already used by a1" in _err(text)


def test_dropout_schedule_validated() -> None:
    ok = (
        BASE
        + """
[[dropout]]
start = 10.0
duration = 5.0
links = ["a1>a2"]
model = "bernoulli"
params = { p = 0.5 }
"""
    )
    m = parse(ok)
    assert m.dropouts[0].links == ("a1>a2",) and m.dropouts[0].params == {"p": 0.5}
    assert _err(ok.replace("p = 0.5", "p = 1.5")).startswith(
        "dropout[0].params.p: expected number in [0, 1]"
    )
    assert _err(ok.replace('"a1>a2"', '"a1>zz"')).startswith(
        "dropout[0].links[0]: 'zz' is not an agent"
    )
    assert _err(ok.replace('"a1>a2"', '"a1-a2"')).startswith("dropout[0].links[0]: expected")
    assert _err(ok.replace("params = { p = 0.5 }", "")).startswith("dropout[0].params.p: required")
    assert _err(ok.replace("start = 10.0\n", "")).startswith("dropout[0].start: required")


def test_filters_validated() -> None:
    text = (
        BASE
        + """
[agents]
sigma_deg = 1.0
[[agents.filters]]
kind = "pf"
params = { num_particles = 500 }
[[agents.filters]]
kind = "pf"
"""
    )
    assert "agents.filters[1].name: duplicate filter name 'pf'" in _err(text)
    m = parse(
        text.replace('[[agents.filters]]\nkind = "pf"\n', "", 1).replace(
            "params = { num_particles = 500 }\n", ""
        )
    )
    assert m.agent.sigma_deg == 1.0 and m.agent.filters[0].kind == "pf"
    assert _err(text.replace('kind = "pf"\nparams', 'kind = "ekf"\nparams')).startswith(
        "agents.filters[0].kind: expected one of pf, pf-spread, bayes"
    )


FILTERS = BASE + """
[agents]
subset_size = 50
[[agents.filters]]
name = "pf"
kind = "pf"
params = { num_particles = 500, r_max = 0.3 }
[[agents.filters]]
name = "bayes"
kind = "bayes"
gossip_hz = 1.0
"""


def test_filter_params_validated_through_the_estimator_factory() -> None:
    """An unknown or out-of-range parameter fails at load, naming its key path."""
    m = parse(FILTERS)
    pf, bayes = m.agent.filters
    p = estimator_params(m.agent, pf)
    assert (p["M"], p["M_j"], p["r_max"], p["sigma_deg"], p["dt"]) == (500, 50, 0.3, 2.0, 0.1)
    assert gossip_hz(m.agent, bayes) == 1.0 and gossip_hz(m.agent, pf) == 2.0
    assert "M" not in estimator_params(m.agent, bayes)
    assert _err(FILTERS.replace("r_max = 0.3", "r_maxx = 0.3")).startswith(
        "agents.filters[0].params.r_maxx: unknown key (valid: ")
    assert _err(FILTERS.replace("num_particles = 500", "num_particles = -5")) == (
        "agents.filters[0].params.num_particles: must be > 0, got -5")
    assert _err(FILTERS.replace("r_max = 0.3", "r_max = -1.0")) == (
        "agents.filters[0].params.r_max: must be > 0, got -1.0")
    assert _err(FILTERS.replace("r_max = 0.3", 'resampling = "best"')).startswith(
        "agents.filters[0].params.resampling: 'best' not one of")
    assert _err(FILTERS.replace("r_max = 0.3", "M = 10")).startswith(
        "agents.filters[0].params.M: unknown key (use num_particles)")
    assert _err(FILTERS.replace("gossip_hz = 1.0", "params = { num_particles = 9 }")).startswith(
        "agents.filters[1].params.num_particles: unknown key")
    assert _err(FILTERS.replace("subset_size = 50", "subset_size = 600")) == (
        "agents.filters[0].subset_size: expected <= num_particles (500), got 600")


_F0 = "agents.filters[0]"


@pytest.mark.parametrize(("old", "new", "message"), [
    ("num_particles = 500", "num_particles = -3", f"{_F0}.params.num_particles: must be > 0"),
    ("num_particles = 500", "num_particles = 2.5", f"{_F0}.params.num_particles: expected an "
                                                   "integer"),
    ('kind = "pf"\n', 'kind = "kalman"\n', f"{_F0}.kind: expected one of"),
    ("r_max = 0.3", 'resampling = "cubic"', f"{_F0}.params.resampling: 'cubic' not one of"),
    ("r_max = 0.3", 'fusion = "product"', f"{_F0}.params.fusion: unknown key"),
    ("r_max = 0.3", "sigma_deg = 0", f"{_F0}.params.sigma_deg: must be > 0"),
    ('name = "pf"', 'name = "p f"', f"{_F0}.name: filter name must match"),
    ("gossip_hz = 1.0", "gossip_hz = 0", "agents.filters[1].gossip_hz: expected number in"),
    ("subset_size = 50", "subset_size = 0", "agents.subset_size: expected integer in [1"),
    ("subset_size = 50", "step_hz = 1000.0", "agents.step_hz: expected number in"),
    ("subset_size = 50", "step_rate_hz = 5.0", "agents.step_rate_hz: unknown key"),
])
def test_filter_and_rate_errors_name_the_key(old: str, new: str, message: str) -> None:
    assert old in FILTERS
    assert _err(FILTERS.replace(old, new, 1)).startswith(message)


def test_document_round_trip_keeps_per_filter_overrides() -> None:
    m = parse(FILTERS)
    assert from_dict(to_document(m)) == m


def test_nan_and_toml_errors() -> None:
    assert _err(BASE.replace("xmin = -10.0", "xmin = nan")) == "area.xmin: expected number, got nan"
    assert _err("[datum\n").startswith("<mission>: invalid TOML")


def test_orbit_parses() -> None:
    text = BASE.replace(
        'plan = [\n  { type = "goto"',
        'plan = [\n  { type = "orbit", centre = [25.0, 40.0], radius = 20.0, speed = 1.0, '
        'clockwise = true },\n  { type = "goto"',
    )
    step = parse(text).target.plan[0]
    assert step.kind == "orbit" and step.clockwise and math.isclose(step.radius, 20.0)


def test_base_check_names_the_bad_filter_key(tmp_path, capsys) -> None:
    """``pfleet base --check``: exit 0 for a valid mission, 2 naming the key path of a bad one."""
    from basestation.main import main

    good = tmp_path / "good.toml"
    good.write_text(FILTERS)
    assert main(["--mission", str(good), "--check"]) == 0
    assert "ok (mission mission: 2 agent(s), filters pf, bayes)" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text(FILTERS.replace("r_max = 0.3", "r_maxx = 0.3"))
    assert main(["--mission", str(bad), "--check"]) == 2
    assert "agents.filters[0].params.r_maxx: unknown key" in capsys.readouterr().err


def test_consensus_neighbours_are_the_nearest_agents_by_start_position() -> None:
    """Unset (the shipped missions): every other agent, a full mesh as the paper's;
    ``agents.neighbours = N``: the N nearest by start, ties by id."""
    for n in (1, 2, 3, 4):
        m = sim.missions.load(n)
        assert m.agent.neighbours is None
        for v in m.agents:
            assert set(consensus_neighbours(m, v.id)) == {a.id for a in m.agents} - {v.id}
    m = with_agents(sim.missions.load(1), 16)  # a line at 25 m spacing
    assert len(consensus_neighbours(m, "a1")) == 15
    assert "neighbours" not in to_document(m)["agents"]  # the document is as before
    m = dataclasses.replace(m, agent=dataclasses.replace(m.agent, neighbours=5))
    assert from_dict(to_document(m)) == m
    start = {v.id: v.start for v in m.agents}
    for v in m.agents:
        nb = consensus_neighbours(m, v.id)
        d = {a: math.dist(start[a], v.start) for a in start if a != v.id}
        assert len(nb) == 5 and v.id not in nb
        assert [d[a] for a in nb] == sorted(d[a] for a in nb)  # nearest first
        assert max(d[a] for a in nb) <= min(d[a] for a in d if a not in nb)
    # on the line a1 (0 m) is between a4 (-25) and a2 (50), a6 (-50) ties with a2: by id
    assert consensus_neighbours(m, "a1")[:3] == ("a4", "a2", "a6")
    text = BASE.replace("[vehicles.a1]", "[agents]\nneighbours = 1\n[vehicles.a1]")
    m1 = parse(text.replace("[vehicles.t]", '[vehicles.a3]\nrole = "agent"\n'
                                             "start = [60.0, 0.0]\n[vehicles.t]"))
    assert [consensus_neighbours(m1, a) for a in ("a1", "a2", "a3")] == [
        ("a2",), ("a3",), ("a2",)]  # directed: a1 listens to a2, nobody to a1
    assert from_dict(to_document(m1)) == m1 and m1.agent.neighbours == 1
    assert _err(text.replace("neighbours = 1", "neighbours = 0")).startswith(
        "agents.neighbours: expected integer in [1, 15]")
