"""The agent runs the Mission it receives (agent/applied.py + AgentCore.on_mission): pure."""

from __future__ import annotations

import numpy as np
import pytest

from agent.applied import MissionRefused, accept, describe
from agent.core import AgentCore
from tests.fleetdoc import FILTERS, mission_doc, vehicle

TARGET = np.array([10.0, 60.0])


def _drive(core: AgentCore, t0: float, n: int) -> list:
    outs = []
    for k in range(n):
        t = t0 + 0.1 * k
        core.on_target_truth(t, TARGET)
        outs.append(core.step(t))
    return outs


def test_no_mission_not_ready_then_applied_at_the_next_step() -> None:
    core = AgentCore(vehicle("a1"))
    core.on_own_state(0.0, np.array([-40.0, 0.0]), 0.0)
    assert not core.step(0.0).ready and core.filter_health(0.0) == {}
    v = core.on_mission(0.05, "m", 1, mission_doc())
    assert v.ok and v.new and "applied at the next step" in v.detail
    assert core.applied is None and core.accepted is not None  # pending: step boundary
    out = core.step(0.1)
    assert out.ready and out.index == 0 and out.mission == ("m", 1)
    assert [f.name for f in out.filters] == ["pf-spread", "pf", "bayes"]
    again = core.on_mission(0.15, "m", 1, mission_doc())
    assert again.ok and not again.new and core.step(0.2).mission is None
    assert describe(core.applied) == {"name": "test", "id": "m", "version": 1}


@pytest.mark.parametrize(("change", "key"), [
    (lambda d: d["agents"]["filters"][1]["params"].update(r_maxx=0.3),
     "agents.filters[1].params.r_maxx: unknown key"),
    (lambda d: d["agents"]["filters"][1]["params"].update(num_particles=-5),
     "agents.filters[1].params.num_particles: must be > 0"),
    (lambda d: d["vehicles"].pop("a1"), "vehicles: 'a1' is not a vehicle of mission"),
    (lambda d: (d["vehicles"]["a1"].update(role="target"),
                d["vehicles"]["t"].update(role="agent")), "vehicles.a1.role: the mission says"),
    (lambda d: d.update(mesh={"prefix": "other"}), "mesh.prefix: the mission's 'other'"),
])
def test_a_mission_the_agent_cannot_run_is_refused_naming_the_key(change, key) -> None:
    doc = mission_doc()
    change(doc)
    with pytest.raises(MissionRefused, match="^" + key.replace("[", r"\[").replace("]", r"\]")
                       .replace("(", r"\(")):
        accept(vehicle("a1"), "m", 2, doc)
    core = AgentCore(vehicle("a1"))
    v = core.on_mission(0.0, "m", 2, doc)
    assert not v.ok and not v.new and key in v.detail and core.accepted is None


def test_live_switch_rebuilds_filters_at_a_step_boundary_and_is_deterministic() -> None:
    """A new version mid-run: filters rebuilt with its parameters at the next step; two
    cores fed the same calls give the same estimates bit for bit, across the switch."""
    small = [dict(FILTERS[1], params={"num_particles": 300, "r_max": 0.5})]

    def run() -> tuple[list, AgentCore]:
        core = AgentCore(vehicle("a1"))
        core.on_own_state(0.0, np.array([-40.0, 0.0]), 0.0)
        core.on_mission(0.0, "m", 1, mission_doc())
        outs = _drive(core, 0.0, 20)
        assert core.estimator("pf").M == 600
        core.on_mission(2.05, "m", 2, mission_doc(filters=small, gossip_hz=5.0))
        outs += _drive(core, 2.1, 20)
        return outs, core

    outs, core = run()
    switch = [o.index for o in outs if o.mission is not None]
    assert switch == [0, 20]
    assert [f.name for f in outs[19].filters] == ["pf-spread", "pf", "bayes"]
    assert [f.name for f in outs[20].filters] == ["pf"]
    health = core.filter_health(4.0)["pf"]
    assert (health["num_particles"], health["r_max"], health["gossip_hz"]) == (300, 0.5, 5.0)
    assert health["kind"] == "pf" and health["sigma_deg"] == 2.0
    gossip = [k for k, o in enumerate(outs[20:]) if o.filters[0].gossip is not None]
    assert gossip == [0, 2, 4, 6, 8, 10, 12, 14, 16, 18]  # 5 Hz from the switch on
    assert outs[20].filters[0].gossip.shape == (100, 2)
    again, _ = run()
    assert all(np.array_equal(a.mean, b.mean) for o, p in zip(outs, again, strict=True)
               for a, b in zip([f.estimate for f in o.filters], [f.estimate for f in p.filters],
                               strict=True))
    est = core.estimator("pf")  # rebuilt with the new parameters
    assert (est.M, est.r_max, est._p.shape) == (300, 0.5, (300, 2))


def test_same_document_under_a_new_version_keeps_the_filters() -> None:
    """A restarted base station sends the same mission as a new version: relabelled only."""
    core = AgentCore(vehicle("a1"))
    core.on_own_state(0.0, np.array([-40.0, 0.0]), 0.0)
    core.on_mission(0.0, "m", 1, mission_doc())
    _drive(core, 0.0, 5)
    est = core.estimator("pf")
    v = core.on_mission(0.5, "m", 9, mission_doc())
    assert v.ok and v.new and "filters kept" in v.detail
    out = core.step(0.6)
    assert out.mission is None and core.estimator("pf") is est and core.applied.version == 9
    assert out.index == 5  # no restart of anything


def test_target_applies_at_once_and_old_form_keys_are_listed_as_deprecated() -> None:
    core = AgentCore(vehicle("t"))
    assert core.on_mission(0.0, "m", 1, mission_doc()).new
    assert core.applied is not None and core.applied.filters == ()
    cfg = vehicle("a1", datum={"lat": 1.0, "lon": 2.0}, step_rate_hz=5.0,
                  filters={"pf": {}}, fleet={"prefix": "pfleet"})
    assert cfg.prefix == "pfleet"
    assert [n.split(":")[0] for n in cfg.deprecations] == [
        "step_rate_hz", "datum", "filters", "fleet.prefix"]


def test_intake_records_acks_and_caches_and_a_restart_goes_on_from_the_cache(tmp_path) -> None:
    """The shell's side (agent/mission_intake.py) with a real cache file."""
    from agent.mission_cache import load_cached
    from agent.mission_intake import MissionIntake
    from protocol.messages import Mission

    cfg = vehicle("a1", mission_cache=str(tmp_path / "a1.mission"))
    records, acks, counts = [], [], []

    def intake() -> MissionIntake:
        return MissionIntake(AgentCore(cfg), lambda *r: records.append(r),
                             lambda *a: acks.append(a), counts.append)

    first = intake()
    first.start(1)  # nothing cached yet
    assert records == [] and first.core.accepted is None
    bad = mission_doc()
    bad["agents"]["filters"][0]["params"]["r_maxx"] = 1.0
    assert not first.offer(Mission("m", 1, bad), 2).ok
    assert acks[-1][:2] == ("m", False) and "r_maxx" in acks[-1][2]
    assert counts == ["commands.mission_refused"] and load_cached(cfg.mission_cache_path) == (
        None, None)
    assert first.offer(Mission("m", 2, mission_doc()), 3).new
    assert acks[-1] == ("m", True, "mission m v2 applied at the next step", 3)
    assert [r[0] for r in records] == ["local/a1/mission"] * 2
    cached, why = load_cached(cfg.mission_cache_path)
    assert why is None and cached == Mission("m", 2, mission_doc())
    # a restart without the base station: the cached mission, recorded, not acked
    n_acks = len(acks)
    again = intake()
    again.start(10)
    assert again.core.accepted is not None and again.core.accepted.version == 2
    assert len(acks) == n_acks and records[-1] == ("local/a1/mission", cached, 10)
    again.core.on_own_state(0.0, np.array([-40.0, 0.0]), 0.0)
    out = again.core.step(0.1)
    assert out.ready and again.applied(out, 11)
    assert records[-1] == ("local/a1/mission_applied",
                           {"mission_id": "m", "version": 2, "t_ns": 11}, 11)
    # a corrupt cache is reported and ignored
    cfg.mission_cache_path.write_bytes(b"\x93garbage")
    assert load_cached(cfg.mission_cache_path)[0] is None
    assert "not a mission" in load_cached(cfg.mission_cache_path)[1]
