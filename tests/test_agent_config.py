"""Unit tests of agent config validation (agent/config.py)."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import pytest

from agent.config import ConfigError, load_config, parse_config

BASE = {
    "vehicle": {"id": "a1", "role": "agent"},
    "mavlink": {"endpoint": "udpin:127.0.0.1:14550"},
    "datum": {"lat": 41.7, "lon": -71.3},
    "area": {"xmin": -100, "ymin": -100, "xmax": 100, "ymax": 100},
    "filters": {"pf-spread": {"num_particles": 1000}},
}


def _with(path: str, value) -> dict:
    d = copy.deepcopy(BASE)
    *head, last = path.split(".")
    node = d
    for k in head:
        node = node.setdefault(k, {})
    node[last] = value
    return d


def test_minimal_config_defaults():
    cfg = parse_config(BASE, "/cfg")
    assert cfg.vehicle.id == "a1" and cfg.is_agent
    assert cfg.zenoh.mode == "peer" and cfg.zenoh.multicast_scouting
    assert cfg.step_rate_hz == 10.0 and cfg.gossip_rate_hz == 2.0 and cfg.subset_size == 100
    assert cfg.starved_after_s == 2.0 and cfg.seed == 0 and cfg.prefix == "pfleet"
    f = cfg.filter("pf-spread")
    assert (f.kind, f.key, f.subset_size, f.gossip_rate_hz) == ("pf-spread", "pf-spread", 100, 2.0)
    assert f.params == {"M": 1000, "M_j": 100, "sigma_deg": 5.0, "dt": 0.1}
    assert cfg.sensor.kind == "simulated" and cfg.sensor.rate_hz == 10.0
    assert cfg.run_dir == Path("/cfg/runs/latest")


def test_several_filters_side_by_side_with_own_keys_and_params():
    d = copy.deepcopy(BASE)
    d["filters"] = {
        "pf-spread": {"num_particles": 2000, "r_max": 0.3, "spread_f": "linear"},
        "pf-big": {"kind": "pf", "num_particles": 5000, "subset_size": 500, "key": "pfbig"},
        "bayes": {"gossip_rate_hz": 0.5, "tile_side": 2.0, "sigma_deg": 3.0},
    }
    cfg = parse_config(d)
    assert [f.name for f in cfg.filters] == ["pf-spread", "pf-big", "bayes"]
    big = cfg.filter("pf-big")
    assert (big.kind, big.key, big.subset_size) == ("pf", "pfbig", 500)
    assert (big.params["M"], big.params["M_j"]) == (5000, 500)
    assert cfg.filter("pf-spread").params["spread_f"] == "linear"
    bayes = cfg.filter("bayes")
    assert bayes.gossip_rate_hz == 0.5
    assert bayes.params == {"tile_side": 2.0, "sigma_deg": 3.0, "dt": 0.1}


_NP = "filters.pf-spread.num_particles"
_SS = "filters.pf-spread.subset_size"


@pytest.mark.parametrize(
    "path, value, message",
    [
        (_NP, -3, f"{_NP}: expected int > 0, got -3"),
        (_NP, 2.5, f"{_NP}: expected int > 0"),
        (_SS, 5000, f"{_SS}: expected <= num_particles"),
        ("filters.mystery", {}, "filters.mystery.kind: required key missing"),
        ("filters.x.kind", "kalman", "filters.x.kind: expected one of"),
        ("filters.pf-spread.spread_f", "cubic", "filters.pf-spread.spread_f: 'cubic' not one of"),
        ("filters.pf-spread.r_max", -1.0, "filters.pf-spread.r_max: must be > 0"),
        ("filters.pf-spread.M", 10, "filters.pf-spread.M: unknown key (use num_particles)"),
        ("filters.pf-spread.fusion", "product", "filters.pf-spread.fusion: unknown key"),
        ("filters.bayes.num_particles", 10, "filters.bayes.num_particles: not a parameter"),
        ("vehicle.role", "boss", "vehicle.role: expected one of 'agent', 'target'"),
        ("vehicle.id", "a 1", "vehicle.id: expected a name"),
        ("vehicle.id", "a" * 65, "vehicle.id: expected a name"),  # a key chunk is <= 64
        ("filters.pf-spread.key", "k" * 65, "filters.pf-spread.key: expected a name"),
        ("vehicle.colour", "red", "vehicle.colour: unknown key"),
        ("datum.lat", 91, "datum.lat: expected latitude"),
        ("area.xmax", -200, "area.xmax: expected number > xmin"),
        ("zenoh.mode", "mesh", "zenoh.mode: expected one of"),
        ("zenoh.listen", "tcp/127.0.0.1:7447", "zenoh.listen: expected a list of strings"),
        ("zenoh.multicast_scouting", "no", "zenoh.multicast_scouting: expected true or false"),
        ("sensor.sigma_deg", 0, "sensor.sigma_deg: expected number > 0"),
        ("sensor.kind", "driver", "sensor.driver: kind 'driver' needs"),
        ("step_rate_hz", float("inf"), "step_rate_hz: expected number > 0"),
        ("seed", True, "seed: expected int >= 0"),
        ("fleet.prefix", "a b", "fleet.prefix: expected"),
        ("links", [{"model": "bernoulli", "params": {"p": 3}}], "links[0].params.p: expected"),
        ("links", {"model": "dropout"}, "links: expected an array"),
        ("typo_key", 1, "typo_key: unknown key"),
    ],
)
def test_errors_name_the_bad_key(path, value, message):
    with pytest.raises(ConfigError, match="^" + re.escape(message)):
        parse_config(_with(path, value))


def test_missing_sections_and_agent_without_filters():
    d = copy.deepcopy(BASE)
    del d["mavlink"]
    with pytest.raises(ConfigError, match="^mavlink: required key missing"):
        parse_config(d)
    d = copy.deepcopy(BASE)
    del d["filters"]
    with pytest.raises(ConfigError, match="^filters: an agent needs"):
        parse_config(d)
    d["vehicle"]["role"] = "target"
    assert parse_config(d).filters == ()


def test_duplicate_gossip_key_rejected():
    d = _with("filters.other", {"kind": "pf", "key": "pf-spread"})
    with pytest.raises(ConfigError, match="share the gossip key 'pf-spread'"):
        parse_config(d)


def test_zenoh_file_is_exclusive(tmp_path):
    ok = parse_config(_with("zenoh", {"config_file": "z.json5"}), tmp_path)
    assert ok.zenoh.config_file == tmp_path / "z.json5"
    # listen may join the file: one shared zenoh.json5, each host on its own address
    own = parse_config(_with("zenoh", {"config_file": "z.json5",
                                       "listen": ["tls/10.0.0.1:7447"]}), tmp_path)
    assert own.zenoh.listen == ("tls/10.0.0.1:7447",)
    bad = _with("zenoh", {"config_file": "z.json5", "connect": ["tcp/127.0.0.1:1"]})
    with pytest.raises(ConfigError, match="^zenoh.connect: cannot be combined"):
        parse_config(bad)


def test_load_file_and_examples(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[vehicle\nid=1")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    examples = sorted((Path(__file__).parent.parent / "agent" / "examples").glob("*.toml"))
    assert examples, "agent/examples/*.toml must exist"
    for ex in examples:
        cfg = load_config(ex)
        assert cfg.vehicle.id
